"""Per-dimension action normalisation, fitted on chunks and saved with the tokenizer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

QUANTILE, MEANSTD, MINMAX, NONE = "quantile", "meanstd", "minmax", "none"
KINDS = (QUANTILE, MEANSTD, MINMAX, NONE)
QUANTILES = (0.01, 0.99)


@dataclass(frozen=True)
class Normalizer:
    """`(x - center) / half_range` per dimension; `quantile` also clips to [-1, 1].

    quantile: the 1st / 99th percentiles go to -1 / +1 (as openpi normalises for FAST);
    minmax: the minimum / maximum go to -1 / +1; meanstd: zero mean, unit variance;
    none: identity. A constant dimension gets half_range 1, so it is shifted but not blown up.
    """

    kind: str
    center: np.ndarray
    half_range: np.ndarray
    stats: dict[str, list[float]]

    @classmethod
    def fit(cls, kind: str, values: np.ndarray) -> "Normalizer":
        """Fit on `values` [n, dim] (the frames of the fit chunks, or a sample of them)."""
        if kind not in KINDS:
            raise ValueError(f"unknown normalisation {kind!r}: choose one of {', '.join(KINDS)}")
        values = np.asarray(values, dtype=np.float64)
        dim = values.shape[1]
        if kind == NONE:
            return cls(kind, np.zeros(dim), np.ones(dim), {})
        if kind == MEANSTD:
            mean, std = values.mean(axis=0), values.std(axis=0)
            return cls(kind, mean, _nonzero(std), {"mean": mean.tolist(), "std": std.tolist()})
        if kind == QUANTILE:
            low, high = np.quantile(values, QUANTILES, axis=0)
            stats = {"q01": low.tolist(), "q99": high.tolist()}
        else:
            low, high = values.min(axis=0), values.max(axis=0)
            stats = {"min": low.tolist(), "max": high.tolist()}
        return cls(kind, (low + high) / 2, _nonzero((high - low) / 2), stats)

    def apply(self, x: np.ndarray) -> np.ndarray:
        y = (x - self.center) / self.half_range
        return np.clip(y, -1.0, 1.0, out=y) if self.kind == QUANTILE else y

    def invert(self, y: np.ndarray) -> np.ndarray:
        return y * self.half_range + self.center

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "center": self.center.tolist(), "half_range": self.half_range.tolist(), **self.stats}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Normalizer":
        stats = {k: v for k, v in data.items() if k not in ("kind", "center", "half_range")}
        return cls(data["kind"], np.asarray(data["center"], np.float64), np.asarray(data["half_range"], np.float64), stats)


def _nonzero(half_range: np.ndarray) -> np.ndarray:
    return np.where(half_range > 1e-12, half_range, 1.0)
