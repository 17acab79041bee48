"""Torch datasets over the project's LeRobot datasets, for trainers."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from dvla_data import lerobot_io


class SubgoalFrameDataset(torch.utils.data.Dataset):
    """The frames of a dataset with subgoals (`dvla-data subgoals`), each with its subgoal image.

    Item i is lerobot's item i (every feature, the cameras decoded) plus `subgoal_image`: frame
    `subgoal_index` of the same episode from `camera` (default: the camera recorded in
    `meta/dvla/subgoals.json`), decoded from the dataset's video the way lerobot decodes its
    cameras ([3, H, W] float32 in [0, 1]).
    """

    def __init__(self, root: Path, camera: str | None = None):
        self.root = Path(root).absolute()
        features = lerobot_io.read_info(self.root)["features"]
        if "subgoal_index" not in features:
            raise ValueError(f"{self.root}: no subgoal_index feature; run `dvla-data subgoals` on the dataset first")
        if camera is None:
            camera = lerobot_io.read_meta_json(self.root, "subgoals")["camera"]
        if features.get(camera, {}).get("dtype") != "video":
            videos = sorted(k for k, f in features.items() if f["dtype"] == "video")
            raise ValueError(f"{self.root}: no video camera {camera!r}; the dataset has {', '.join(videos) or 'none'}")
        self.camera = camera
        self.frames = lerobot_io.load_dataset(self.root)
        # A subgoal's timestamp, looked up by its dataset index (episode's first index + subgoal_index).
        self._timestamps = lerobot_io.read_columns(self.root, ["timestamp"])["timestamp"]
        episodes = self.frames.meta.episodes
        self._first_index = dict(zip(episodes["episode_index"], episodes["dataset_from_index"], strict=True))

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        row = self.frames.hf_dataset[idx]  # the frame's columns, no video decoded
        episode = int(row["episode_index"])
        subgoal = self._first_index[episode] + int(row["subgoal_index"])
        # The subgoal frame decodes while lerobot decodes the frame's own cameras (PyAV releases
        # the GIL): an item costs about what lerobot's own item costs, not one decode more.
        with ThreadPoolExecutor(max_workers=1) as pool:
            subgoal_image = pool.submit(self._decode, episode, float(self._timestamps[subgoal]))
            item = self.frames[idx]
            item["subgoal_image"] = subgoal_image.result()
        return item

    def _decode(self, episode: int, timestamp: float) -> torch.Tensor:
        # As lerobot's reader does: an episode's frames sit at from_timestamp + t in its video file.
        from lerobot.datasets.video_utils import decode_video_frames

        meta = self.frames.meta
        start = meta.episodes[episode][f"videos/{self.camera}/from_timestamp"]
        path = self.root / meta.get_video_file_path(episode, self.camera)
        frames = decode_video_frames(path, [start + timestamp], self.frames.tolerance_s, lerobot_io.VIDEO_BACKEND)
        return frames.squeeze(0)

