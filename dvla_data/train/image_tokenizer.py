"""Image tokenizers: images <-> grids of discrete tokens.

The default, `patch_vq`, is a VQ codebook over non-overlapping RGB patches fitted with k-means
on the dataset's own frames (256x256 with 16x16 patches -> 16x16 = 256 tokens, the grid MAGVIT-v2
gives). It is small, needs no pre-trained weights and decodes tokens back to an image (each token
is its codebook patch). Other tokenizers plug in by type name: `register_image_tokenizer`, or the
entry-point group `dvla.image_tokenizers`, each a class with `load(dir)` and the attributes and
methods of `ImageTokenizer`.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from dvla_data import lerobot_io

CONFIG_FILE = "image_tokenizer.json"
ENTRY_POINT_GROUP = "dvla.image_tokenizers"


class ImageTokenizer(Protocol):
    type_name: str
    image_size: int  # images are resized to image_size x image_size before encoding
    num_tokens: int  # tokens per image
    vocab_size: int

    def encode(self, images: np.ndarray) -> np.ndarray: ...  # uint8 [N, H, W, 3] -> int64 [N, num_tokens]

    def decode(self, tokens: np.ndarray) -> np.ndarray: ...  # [N, num_tokens] -> uint8 [N, S, S, 3]

    def save(self, directory: Path) -> None: ...


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 [N, H, W, 3] -> [N, size, size, 3]; area averaging when shrinking."""
    images = np.asarray(images, dtype=np.uint8)
    if images.shape[1:3] == (size, size):
        return images
    return np.stack([cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA) for image in images])


class PatchVQTokenizer:
    """Each `patch_size` square of the resized image becomes the index of its nearest codebook patch."""

    type_name = "patch_vq"

    def __init__(self, codebook: np.ndarray, image_size: int, patch_size: int, fit_info: dict[str, Any] | None = None):
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch_size {patch_size}")
        self.codebook = torch.as_tensor(np.asarray(codebook, dtype=np.float32))  # [K, 3 * p * p], values in [0, 1]
        self.image_size = image_size
        self.patch_size = patch_size
        self.grid = image_size // patch_size
        self.num_tokens = self.grid * self.grid
        self.vocab_size = int(self.codebook.shape[0])
        self.fit_info = fit_info or {}

    def patches(self, images: np.ndarray) -> torch.Tensor:
        """uint8 [N, H, W, 3] -> float [N, num_tokens, 3 * p * p] in raster order."""
        x = torch.from_numpy(resize_images(images, self.image_size)).float().div_(255.0)
        n, p, g = len(x), self.patch_size, self.grid
        return x.reshape(n, g, p, g, p, 3).permute(0, 1, 3, 2, 4, 5).reshape(n, g * g, p * p * 3)

    def encode(self, images: np.ndarray) -> np.ndarray:
        patches = self.patches(images)
        return nearest_code(patches.reshape(-1, patches.shape[-1]), self.codebook).reshape(len(patches), -1).numpy()

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        tokens = torch.as_tensor(np.asarray(tokens, dtype=np.int64)).clamp_(0, self.vocab_size - 1)
        n, p, g = len(tokens), self.patch_size, self.grid
        patches = self.codebook[tokens.reshape(-1)].reshape(n, g, g, p, p, 3)
        images = patches.permute(0, 1, 3, 2, 4, 5).reshape(n, g * p, g * p, 3)
        return (images * 255.0).round_().clamp_(0, 255).to(torch.uint8).numpy()

    def save(self, directory: Path) -> None:
        from safetensors.torch import save_file

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_file({"codebook": self.codebook.contiguous()}, str(directory / "codebook.safetensors"))
        config = {"type": self.type_name, "image_size": self.image_size, "patch_size": self.patch_size,
                  "codebook_size": self.vocab_size, "num_tokens": self.num_tokens, "fit": self.fit_info}
        lerobot_io.write_json_atomic(directory / CONFIG_FILE, config)

    @classmethod
    def load(cls, directory: Path) -> "PatchVQTokenizer":
        from safetensors.torch import load_file

        directory = Path(directory)
        config = json.loads((directory / CONFIG_FILE).read_text())
        codebook = load_file(str(directory / "codebook.safetensors"))["codebook"].numpy()
        return cls(codebook, config["image_size"], config["patch_size"], config.get("fit"))


_REGISTRY: dict[str, type] = {PatchVQTokenizer.type_name: PatchVQTokenizer}


def register_image_tokenizer(cls: type) -> type:
    _REGISTRY[cls.type_name] = cls
    return cls


def load_image_tokenizer(directory: Path) -> ImageTokenizer:
    """Load whichever tokenizer type `directory/image_tokenizer.json` names."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{directory}: no {CONFIG_FILE}; fit one with `dvla fit-image-tokenizer DATASET --out DIR`")
    type_name = json.loads(path.read_text()).get("type")
    if type_name not in _REGISTRY:
        for entry in entry_points(group=ENTRY_POINT_GROUP):
            if entry.name == type_name:
                register_image_tokenizer(entry.load())
    if type_name not in _REGISTRY:
        raise ValueError(f"{path}: unknown image tokenizer type {type_name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[type_name].load(directory)


def nearest_code(x: torch.Tensor, codebook: torch.Tensor, rows: int = 8192) -> torch.Tensor:
    """Index of the nearest codebook row (squared L2) for each row of x, in bounded memory."""
    norms = (codebook * codebook).sum(1)
    out = torch.empty(len(x), dtype=torch.int64)
    for start in range(0, len(x), rows):
        block = x[start : start + rows]
        out[start : start + rows] = (norms - 2.0 * block @ codebook.T).argmin(1)
    return out


def kmeans(x: torch.Tensor, k: int, iterations: int, generator: torch.Generator, on_iteration=None) -> tuple[torch.Tensor, float]:
    """Lloyd's k-means from k distinct random samples; empty clusters restart at random samples.
    Returns the centroids and the final mean squared error per element."""
    centroids = x[torch.randperm(len(x), generator=generator)[:k]].clone()
    for _ in range(iterations):
        if on_iteration is not None:
            on_iteration()
        assign = nearest_code(x, centroids)
        sums = torch.zeros_like(centroids).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k).float()
        restart = x[torch.randint(len(x), (k,), generator=generator)]
        centroids = torch.where(counts[:, None] > 0, sums / counts.clamp(min=1)[:, None], restart)
    mse = float(((x - centroids[nearest_code(x, centroids)]) ** 2).mean())
    return centroids, mse


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


# -- reading frames -----------------------------------------------------------------------------
def video_features(root: Path) -> list[str]:
    features = lerobot_io.read_info(root)["features"]
    return [name for name, feature in features.items() if feature["dtype"] == "video"]


class FrameReader:
    """Decoded camera frames of a dataset by dataset index, as uint8 [H, W, 3] (lerobot's decoding)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.dataset = lerobot_io.load_dataset(self.root, return_uint8=True)

    def __len__(self) -> int:
        return len(self.dataset)

    def frames(self, index: int, cameras: list[str]) -> dict[str, np.ndarray]:
        item = self.dataset[int(index)]
        return {camera: item[camera].permute(1, 2, 0).numpy() for camera in cameras}


# -- the fitting stage --------------------------------------------------------------------------
@dataclass
class FitImageTokenizerConfig:
    dataset: Path
    out: Path
    image_size: int = 256
    patch_size: int = 16
    codebook_size: int = 512
    cameras: list[str] | None = None  # None: every camera of the dataset
    max_frames: int = 1000  # frames sampled per camera (uniformly, seeded)
    max_patches: int = 100_000  # patches k-means is fitted on
    iterations: int = 20
    holdout: float = 0.1  # share of the sampled frames kept out of fitting, for the PSNR check
    seed: int = 0
    overwrite: bool = False


@dataclass
class FitImageTokenizerOutcome:
    out: Path
    tokenizer: PatchVQTokenizer
    report: dict[str, Any] = field(default_factory=dict)


class FitImageTokenizerStage:
    """A dataset's camera frames -> a fitted `patch_vq` tokenizer in `out` (codebook + config with the fit report)."""

    def __init__(self, config: FitImageTokenizerConfig, progress: Any = None):
        self.config = config
        self.progress = progress

    def run(self) -> FitImageTokenizerOutcome:
        config = self.config
        root = lerobot_io.require_dataset(config.dataset)
        out = Path(config.out).absolute()
        if out.exists() and not config.overwrite:
            raise lerobot_io.OutputExistsError(f"{out} already exists: pass --overwrite to replace it")
        if config.image_size % config.patch_size:
            raise ValueError(f"--image-size {config.image_size} is not a multiple of --patch-size {config.patch_size}")
        cameras = config.cameras or video_features(root)
        known = video_features(root)
        unknown = [c for c in cameras if c not in known]
        if unknown or not cameras:
            raise ValueError(f"{root}: no camera {', '.join(unknown) or '(none given)'}; the dataset has {', '.join(known) or 'no cameras'}")
        started = time.perf_counter()
        generator = torch.Generator().manual_seed(config.seed)

        reader = FrameReader(root)
        count = min(config.max_frames, len(reader))
        picked = np.sort(torch.randperm(len(reader), generator=generator)[:count].numpy())
        images = self._decode(reader, picked, cameras)
        order = torch.randperm(len(images), generator=generator).numpy()
        n_holdout = int(round(config.holdout * len(images))) if len(images) > 1 else 0
        heldout, fit = images[order[:n_holdout]], images[order[n_holdout:]]

        shape = PatchVQTokenizer(np.zeros((1, 3 * config.patch_size**2)), config.image_size, config.patch_size)
        patches = shape.patches(fit).reshape(-1, 3 * config.patch_size**2)
        if len(patches) < config.codebook_size:
            raise ValueError(f"{root}: {len(patches)} patches cannot fit {config.codebook_size} codes; lower --codebook-size")
        patches = patches[torch.randperm(len(patches), generator=generator)[: config.max_patches]]
        bar = self.progress.add_task("k-means", total=config.iterations) if self.progress is not None else None
        codebook, fit_mse = kmeans(patches, config.codebook_size, config.iterations, generator,
                                   on_iteration=(lambda: self.progress.advance(bar)) if bar is not None else None)

        check = heldout if len(heldout) else fit[:16]
        tokenizer = PatchVQTokenizer(codebook.numpy(), config.image_size, config.patch_size)
        reconstructed = tokenizer.decode(tokenizer.encode(check))
        target = resize_images(check, config.image_size)
        tokenizer.fit_info = {
            "dataset": str(root),
            "cameras": cameras,
            "images": int(len(images)),
            "patches": int(len(patches)),
            "iterations": config.iterations,
            "seed": config.seed,
            "fit_mse": round(fit_mse, 6),
            "psnr_db": round(float(np.mean([psnr(a, b) for a, b in zip(reconstructed, target)])), 3),
            "psnr_on": "held-out frames" if len(heldout) else "fitted frames",
            "seconds": round(time.perf_counter() - started, 3),
        }
        staging = out.with_name(out.name + ".dvla-partial")
        with lerobot_io.fresh_dir(staging):
            tokenizer.save(staging)
        shutil.rmtree(out, ignore_errors=True)
        staging.replace(out)
        return FitImageTokenizerOutcome(out=out, tokenizer=tokenizer, report=tokenizer.fit_info)

    def _decode(self, reader: FrameReader, picked: np.ndarray, cameras: list[str]) -> np.ndarray:
        bar = self.progress.add_task("decoding frames", total=len(picked)) if self.progress is not None else None
        images = []
        for index in picked:
            images.extend(reader.frames(index, cameras).values())
            if bar is not None:
                self.progress.advance(bar)
        return np.stack(images)
