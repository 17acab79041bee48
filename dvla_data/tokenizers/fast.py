"""FAST action tokenizer (Pertsch et al. 2025): DCT along time, scale and round, then BPE.

Layout and files follow the public FAST processor (`processor_config.json` with `scale`,
`vocab_size`, `min_token`, `time_horizon`, `action_dim`, and the BPE in `tokenizer.json`), with
three of its defects avoided:

- Its byte-level pre-tokenizer splits the coefficient string at arbitrary code points (GPT-2's
  regex sees spaces, digits and punctuation there) and turns code points >= 128 into two bytes,
  so merges straddle half coefficients and some token sequences decode to U+FFFD. Here each
  coefficient is one character of a fixed alphabet (U+0100 upwards, surrogates skipped), the
  BPE has no normaliser and no pre-tokenizer, and decoding reads coefficient values straight
  from a per-token table: every known id decodes to whole coefficients.
- It silently drops coefficients outside the range seen at fit time; here they are clamped to
  that range and counted.
- A vocabulary smaller than the alphabet fails deep inside training; here it is checked first
  and the error names the smallest size that works.

Coefficients are flattened frequency-major (every dimension's lowest frequency first), so a
truncated token sequence loses the highest frequencies first, and decoding model output never
raises: missing coefficients are zero, extra ones are cut, unknown ids are dropped, all counted.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np
from scipy.fft import dct, idct

from dvla_data.tokenizers.chunks import ChunkWindows
from dvla_data.tokenizers.normalize import QUANTILE, Normalizer

TOKENIZER_FILE = "tokenizer.json"
PROCESSOR_CONFIG_FILE = "processor_config.json"
REPORT_FILE = "report.json"
PROCESSOR_CLASS = "dvla_data.FastActionTokenizer"
FORMAT_VERSION = 1

CODE_POINT_BASE = 0x100  # past ASCII and the C1 controls: nothing any tool rewrites
SURROGATE_FIRST, SURROGATE_END = 0xD800, 0xE000  # cannot appear in a str: skipped
MAX_ALPHABET = 0x110000 - CODE_POINT_BASE - (SURROGATE_END - SURROGATE_FIRST)
SPECIAL_TOKENS: list[str] = []  # FAST ids are all coefficients; the policy adds its own specials

BATCH_CHUNKS = 16_384  # chunks per numpy batch: bounds memory whatever the dataset size
STATS_MAX_CHUNKS = 100_000  # normalisation statistics from a seeded sample of at most this many
BPE_MAX_CHUNKS = 50_000  # BPE merges learned on at most this many chunks (see fit)


class VocabularyTooSmallError(ValueError):
    """The vocabulary cannot hold one token per coefficient value."""

    def __init__(self, vocab_size: int, min_token: int, max_token: int, scale: float):
        self.smallest = max_token - min_token + 1 + len(SPECIAL_TOKENS)
        super().__init__(
            f"--vocab-size {vocab_size} is too small: at --scale {scale:g} the DCT coefficients take "
            f"{max_token - min_token + 1} values ({min_token}..{max_token}), so the smallest vocabulary "
            f"that works is {self.smallest}; pass --vocab-size {self.smallest} or more, or a smaller --scale"
        )


@dataclass
class EncodeInfo:
    chunks: int
    coefficients: int
    clamped_coefficients: int  # outside the fitted range, set to its nearest end

    @property
    def clamped_fraction(self) -> float:
        return self.clamped_coefficients / self.coefficients if self.coefficients else 0.0


@dataclass
class DecodeInfo:
    """The repairs decoding made to token lists that were not exactly one chunk."""

    chunks: int
    unknown_ids: int = 0  # ids outside the vocabulary, dropped
    padded_chunks: int = 0  # too few coefficients: the missing (highest) frequencies are zero
    padded_coefficients: int = 0
    cut_chunks: int = 0  # too many coefficients: the extra ones are dropped
    cut_coefficients: int = 0
    repaired: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [chunks] any repair

    @property
    def repaired_chunks(self) -> int:
        return int(self.repaired.sum())

    def as_dict(self) -> dict[str, int]:
        counts = {k: v for k, v in asdict(self).items() if k != "repaired"}
        return {**counts, "repaired_chunks": self.repaired_chunks}


class FastActionTokenizer:
    """Action chunks [N, time_horizon, action_dim] <-> lists of token ids < vocab_size."""

    def __init__(
        self,
        bpe,
        *,
        scale: float,
        vocab_size: int,
        min_token: int,
        max_token: int,
        time_horizon: int,
        action_dim: int,
        normalizer: Normalizer,
        action_names: list[str] | None = None,
        fitting: dict[str, Any] | None = None,
    ):
        self.bpe = bpe  # a `tokenizers.Tokenizer` over the coefficient alphabet
        self.scale = float(scale)
        self.vocab_size = int(vocab_size)
        self.min_token, self.max_token = int(min_token), int(max_token)
        self.time_horizon, self.action_dim = int(time_horizon), int(action_dim)
        self.normalizer = normalizer
        self.action_names = list(action_names) if action_names else [f"action_{i}" for i in range(action_dim)]
        self.fitting = dict(fitting or {})
        self._build_decode_table()

    # -- fitting ------------------------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        windows: ChunkWindows,
        *,
        scale: float = 10.0,
        vocab_size: int = 2048,
        norm: str = QUANTILE,
        bpe_max_chunks: int | None = BPE_MAX_CHUNKS,
        min_frequency: int = 2,
        seed: int = 0,
        action_names: list[str] | None = None,
        fitting: dict[str, Any] | None = None,
        progress: Any = None,
    ) -> "FastActionTokenizer":
        """Fit normalisation, coefficient range and BPE to `windows`.

        The coefficient range (the alphabet) is taken over every chunk. BPE merges are learned
        on a seeded sample of at most `bpe_max_chunks` chunks (None: all): the trainer keeps
        every distinct chunk string in memory and its time grows faster than linearly with them,
        while tens of thousands of chunks already give the merges of ten times more, to within
        about 1 % in tokens per chunk (benchmarks/fit_fast.py measures both).
        """
        from tokenizers import Tokenizer, models, trainers

        if len(windows) == 0:
            raise ValueError("no chunks to fit")
        stats_sample = windows.sample(STATS_MAX_CHUNKS, np.random.default_rng([seed, 1]))
        normalizer = Normalizer.fit(norm, stats_sample.take(slice(None)).reshape(-1, windows.dim))

        low, high = np.iinfo(np.int64).max, np.iinfo(np.int64).min
        with ProgressStep(progress, "coefficient range", len(windows)) as step:
            for batch in windows.batches(BATCH_CHUNKS):
                coefficients = _dct_coefficients(normalizer.apply(batch), scale)
                low, high = min(low, int(coefficients.min())), max(high, int(coefficients.max()))
                step.advance(len(batch))
        alphabet_size = high - low + 1
        if alphabet_size > MAX_ALPHABET:
            raise ValueError(f"--scale {scale:g} gives {alphabet_size} coefficient values, more than Unicode holds: lower --scale")
        if alphabet_size + len(SPECIAL_TOKENS) > vocab_size:
            raise VocabularyTooSmallError(vocab_size, low, high, scale)

        bpe_sample = windows.sample(bpe_max_chunks, np.random.default_rng([seed, 2]))
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            special_tokens=SPECIAL_TOKENS,
            initial_alphabet=_strings(np.arange(alphabet_size)[:, None]),  # every value has a token
            show_progress=False,
        )

        def coefficient_strings():
            for batch in bpe_sample.batches(BATCH_CHUNKS):
                yield _strings(_dct_coefficients(normalizer.apply(batch), scale) - low)

        with ProgressStep(progress, "BPE merges", None):
            bpe.train_from_iterator(coefficient_strings(), trainer=trainer, length=len(bpe_sample))
        fit_settings = {
            "norm": norm,
            "scale": float(scale),
            "vocab_size": int(vocab_size),
            "min_frequency": min_frequency,
            "seed": seed,
            "bpe_max_chunks": bpe_max_chunks,
            "num_fit_chunks": len(windows),
            "num_bpe_chunks": len(bpe_sample),
            "num_stats_chunks": len(stats_sample),
        }
        return cls(
            bpe,
            scale=scale,
            vocab_size=vocab_size,
            min_token=low,
            max_token=high,
            time_horizon=windows.horizon,
            action_dim=windows.dim,
            normalizer=normalizer,
            action_names=action_names,
            fitting={**(fitting or {}), **fit_settings},
        )

    # -- encoding -----------------------------------------------------------------------------
    @property
    def trained_vocab_size(self) -> int:
        """Ids the BPE actually has (at most `vocab_size`; fewer when merges ran out)."""
        return len(self._token_lengths)

    def quantize(self, chunks: np.ndarray) -> tuple[np.ndarray, int]:
        """Chunks in original units -> integer DCT coefficients [N, H * D] (frequency-major),
        clamped to the fitted range; also returns how many were clamped."""
        coefficients = _dct_coefficients(self.normalizer.apply(self._check_chunks(chunks)), self.scale)
        clamped = int(np.count_nonzero((coefficients < self.min_token) | (coefficients > self.max_token)))
        return np.clip(coefficients, self.min_token, self.max_token, out=coefficients), clamped

    def dequantize(self, coefficients: np.ndarray) -> np.ndarray:
        """Integer coefficients [N, H * D] -> chunks [N, H, D] in original units."""
        shaped = np.asarray(coefficients, np.float64).reshape(-1, self.time_horizon, self.action_dim) / self.scale
        return self.normalizer.invert(idct(shaped, type=2, norm="ortho", axis=1))

    def encode(self, chunks: np.ndarray, return_info: bool = False):
        """Chunks [N, H, D] in original units -> N lists of token ids (and an EncodeInfo)."""
        chunks = self._check_chunks(chunks)
        ids: list[list[int]] = []
        clamped = 0
        for first in range(0, len(chunks), BATCH_CHUNKS):
            coefficients, batch_clamped = self.quantize(chunks[first : first + BATCH_CHUNKS])
            clamped += batch_clamped
            encodings = self.bpe.encode_batch_fast(_strings(coefficients - self.min_token), add_special_tokens=False)
            ids.extend(encoding.ids for encoding in encodings)
        if not return_info:
            return ids
        return ids, EncodeInfo(len(chunks), int(chunks.size), clamped)

    # -- decoding -----------------------------------------------------------------------------
    def coefficients_from_tokens(self, tokens: Sequence[Sequence[int]]) -> tuple[np.ndarray, DecodeInfo]:
        """Token lists -> integer coefficients [N, H * D], repairing what is not one chunk.

        Batched over all lists at once: ids are looked up in a flat per-token coefficient table
        and scattered into place, with no Python loop per token or coefficient.
        """
        sequences = _id_lists(tokens)
        count, size = len(sequences), self.time_horizon * self.action_dim
        lengths = np.fromiter(map(len, sequences), np.int64, count)
        ids = _flat_ids(sequences, int(lengths.sum()))
        owner = np.repeat(np.arange(count), lengths)
        known = (ids >= 0) & (ids < self.trained_vocab_size)
        unknown = np.bincount(owner[~known], minlength=count)
        ids, owner = ids[known], owner[known]

        token_lengths = self._token_lengths[ids]
        total = int(token_lengths.sum())
        coefficient_owner = np.repeat(owner, token_lengths)
        within_token = np.arange(total) - np.repeat(np.cumsum(token_lengths) - token_lengths, token_lengths)
        values = self._token_values[np.repeat(self._token_offsets[ids], token_lengths) + within_token]
        per_chunk = np.bincount(coefficient_owner, minlength=count)
        position = np.arange(total) - np.repeat(np.cumsum(per_chunk) - per_chunk, per_chunk)
        keep = position < size
        coefficients = np.zeros((count, size), np.int64)
        coefficients[coefficient_owner[keep], position[keep]] = values[keep]

        missing, extra = np.maximum(size - per_chunk, 0), np.maximum(per_chunk - size, 0)
        info = DecodeInfo(
            chunks=count,
            unknown_ids=int(unknown.sum()),
            padded_chunks=int(np.count_nonzero(missing)),
            padded_coefficients=int(missing.sum()),
            cut_chunks=int(np.count_nonzero(extra)),
            cut_coefficients=int(extra.sum()),
            repaired=(unknown > 0) | (missing > 0) | (extra > 0),
        )
        return coefficients, info

    def decode(self, tokens: Sequence[Sequence[int]], horizon: int | None = None, dim: int | None = None, return_info: bool = False):
        """N lists of token ids -> chunks [N, H, D] in original units (and a DecodeInfo).

        Never raises on the ids themselves (model output): see `coefficients_from_tokens`.
        `horizon` and `dim` default to the fitted ones and must equal them when given.
        """
        if (horizon or self.time_horizon) != self.time_horizon or (dim or self.action_dim) != self.action_dim:
            raise ValueError(
                f"this tokenizer decodes chunks of horizon {self.time_horizon} and dim {self.action_dim}, not {horizon} x {dim}"
            )
        coefficients, info = self.coefficients_from_tokens(tokens)
        chunks = self.dequantize(coefficients)
        return (chunks, info) if return_info else chunks

    # -- files --------------------------------------------------------------------------------
    def processor_config(self) -> dict[str, Any]:
        return {
            "processor_class": PROCESSOR_CLASS,
            "format_version": FORMAT_VERSION,
            "scale": self.scale,
            "vocab_size": self.vocab_size,
            "min_token": self.min_token,
            "max_token": self.max_token,
            "time_horizon": self.time_horizon,
            "action_dim": self.action_dim,
            "trained_vocab_size": self.trained_vocab_size,
            "coefficient_layout": "frequency-major: index k * action_dim + d is DCT-II (orthonormal) frequency k of dimension d",
            "alphabet": {
                "code_point_base": CODE_POINT_BASE,
                "rule": "coefficient c is the character U+(code_point_base + c - min_token), skipping U+D800..U+DFFF",
            },
            "action_names": self.action_names,
            "normalization": self.normalizer.to_dict(),
            "fitting": self.fitting,
        }

    def save(self, directory: Path, report: dict[str, Any] | None = None) -> Path:
        """Write tokenizer.json, processor_config.json (and report.json when given)."""
        from dvla_data.lerobot_io import write_json_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tmp = directory / (TOKENIZER_FILE + ".tmp")
        self.bpe.save(str(tmp), pretty=True)
        os.replace(tmp, directory / TOKENIZER_FILE)
        write_json_atomic(directory / PROCESSOR_CONFIG_FILE, self.processor_config())
        if report is not None:
            write_json_atomic(directory / REPORT_FILE, report)
        return directory

    @classmethod
    def load(cls, directory: Path) -> "FastActionTokenizer":
        from tokenizers import Tokenizer

        directory = Path(directory)
        config_path = directory / PROCESSOR_CONFIG_FILE
        if not config_path.is_file() or not (directory / TOKENIZER_FILE).is_file():
            raise FileNotFoundError(f"{directory}: no {PROCESSOR_CONFIG_FILE} and {TOKENIZER_FILE} (write them with `dvla-data fit-fast`)")
        config = json.loads(config_path.read_text())
        if config.get("processor_class") != PROCESSOR_CLASS or config.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{config_path}: not a dvla-data FAST tokenizer of format {FORMAT_VERSION}")
        return cls(
            Tokenizer.from_file(str(directory / TOKENIZER_FILE)),
            scale=config["scale"],
            vocab_size=config["vocab_size"],
            min_token=config["min_token"],
            max_token=config["max_token"],
            time_horizon=config["time_horizon"],
            action_dim=config["action_dim"],
            normalizer=Normalizer.from_dict(config["normalization"]),
            action_names=config.get("action_names"),
            fitting=config.get("fitting"),
        )

    # -- internals ----------------------------------------------------------------------------
    def _check_chunks(self, chunks: np.ndarray) -> np.ndarray:
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim != 3 or chunks.shape[1:] != (self.time_horizon, self.action_dim):
            raise ValueError(f"expected chunks [N, {self.time_horizon}, {self.action_dim}], got shape {list(chunks.shape)}")
        bad = ~np.isfinite(chunks)
        if bad.any():
            chunk, step, dim = np.argwhere(bad)[0]
            raise ValueError(f"chunk {chunk} has a non-finite value at step {step}, dimension {dim}")
        return chunks

    def _build_decode_table(self) -> None:
        """Per id: its coefficient values, flattened (values, offsets, lengths)."""
        vocab = self.bpe.get_vocab()
        strings = [""] * len(vocab)
        for string, token_id in vocab.items():
            strings[token_id] = string
        values = [_alphabet_index(np.frombuffer(s.encode("utf-32-le"), np.uint32)) + self.min_token for s in strings]
        self._token_lengths = np.fromiter(map(len, values), np.int64, len(values))
        self._token_offsets = np.cumsum(self._token_lengths) - self._token_lengths
        self._token_values = np.concatenate(values) if values else np.zeros(0, np.int64)


class ProgressStep:
    """A task on a rich Progress (or nothing without one)."""

    def __init__(self, progress: Any, description: str, total: int | None):
        self.progress, self.description, self.total = progress, description, total

    def __enter__(self) -> "ProgressStep":
        if self.progress is not None:
            self.task = self.progress.add_task(self.description, total=self.total)
        return self

    def advance(self, amount: int) -> None:
        if self.progress is not None:
            self.progress.advance(self.task, amount)

    def __exit__(self, *exc) -> None:
        if self.progress is not None:
            self.progress.update(self.task, total=self.total or 1, completed=self.total or 1)


def _dct_coefficients(normalized: np.ndarray, scale: float) -> np.ndarray:
    """[N, H, D] -> rounded scaled DCT-II coefficients [N, H * D] int64, frequency-major."""
    coefficients = np.rint(dct(normalized, type=2, norm="ortho", axis=1) * scale)
    return coefficients.reshape(len(normalized), -1).astype(np.int64)


def _code_points(index: np.ndarray) -> np.ndarray:
    points = np.asarray(index, np.int64) + CODE_POINT_BASE
    return np.where(points >= SURROGATE_FIRST, points + (SURROGATE_END - SURROGATE_FIRST), points)


def _alphabet_index(points: np.ndarray) -> np.ndarray:
    points = points.astype(np.int64)
    return np.where(points >= SURROGATE_END, points - (SURROGATE_END - SURROGATE_FIRST), points) - CODE_POINT_BASE


def _strings(index: np.ndarray) -> list[str]:
    """Rows of alphabet indices [N, L] -> N strings of L characters, without a per-row loop."""
    points = np.ascontiguousarray(_code_points(index), dtype="<u4")
    return points.view(f"<U{points.shape[1]}").ravel().tolist()


def _id_lists(tokens: Any) -> list:
    if hasattr(tokens, "tolist"):  # a 2-D numpy array or torch tensor
        tokens = tokens.tolist()
    return [ids.tolist() if hasattr(ids, "tolist") else ids for ids in tokens]


def _flat_ids(sequences: list, total: int) -> np.ndarray:
    """All ids in one int64 array; anything that is not an integer in int64 range becomes -1."""
    try:
        return np.fromiter(itertools.chain.from_iterable(sequences), np.int64, total)
    except (TypeError, ValueError, OverflowError):
        flat = itertools.chain.from_iterable(sequences)
        return np.fromiter((int(i) if isinstance(i, Integral) and -(2**63) <= i < 2**63 else -1 for i in flat), np.int64, total)
