"""Replies kept on disk, keyed by (labeler name and settings, prompt, image bytes).

One small JSON file per reply, written atomically as soon as the reply arrives, so a re-run
costs no model call and a killed run resumes where it stopped. The key hashes everything the
reply depends on, so one cache folder can safely serve many datasets and runs; delete it to
forget. Default location: beside the dataset, `<dataset>.dvla-cache/annotate/` (outside the
dataset folder, so atomic in-place updates of the dataset keep it).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvla_data.labelers.base import Labeler, SegmentRequest


def default_cache_dir(dataset: Path) -> Path:
    dataset = Path(dataset).absolute()
    return dataset.with_name(dataset.name + ".dvla-cache") / "annotate"


def cache_key(labeler: Labeler, request: SegmentRequest) -> str:
    identity = {
        "labeler": labeler.name,
        "settings": labeler.settings(),
        "prompt": labeler.prompt(request),
        "image_mime": request.image_mime if request.images else None,
        "images": [hashlib.sha256(image).hexdigest() for image in request.images],
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class CachedReply:
    reply: dict[str, Any]
    model: str | None
    latency_s: float  # of the call that produced it


class LabelCache:
    def __init__(self, root: Path):
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> CachedReply | None:
        path = self._path(key)
        try:
            entry = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError):
            return None  # a damaged entry is a miss; the new reply overwrites it
        return CachedReply(reply=entry["reply"], model=entry.get("model"), latency_s=float(entry.get("latency_s", 0.0)))

    def put(self, key: str, entry: CachedReply) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        # A temporary name per thread: two workers may store the same key at once.
        tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps({"reply": entry.reply, "model": entry.model, "latency_s": entry.latency_s}))
        os.replace(tmp, path)
