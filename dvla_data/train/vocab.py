"""The shared vocabulary and the small tokenizers that feed it: BPE text and binned state.

Every modality owns a contiguous id range of one vocabulary: special tokens first, then text,
state bins, image codes and FAST action tokens, each at its own offset. The counts and offsets
are stored in the run's config, so a checkpoint says exactly what each id means.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

SPECIALS = ("<pad>", "<mask>", "<bos>", "<eos>", "<boi>", "<eoi>", "<boa>", "<eoa>")
PAD, MASK, BOS, EOS, BOI, EOI, BOA, EOA = range(len(SPECIALS))
TEXT, STATE, IMAGE, ACTION = "text", "state", "image", "action"
MODALITIES = (TEXT, STATE, IMAGE, ACTION)


@dataclass(frozen=True)
class Vocabulary:
    """Sizes of each modality; offsets follow in the order of MODALITIES after the specials."""

    text: int
    state: int
    image: int
    action: int

    def offset(self, modality: str) -> int:
        start = len(SPECIALS)
        for name in MODALITIES:
            if name == modality:
                return start
            start += getattr(self, name)
        raise KeyError(modality)

    def span(self, modality: str) -> tuple[int, int]:
        start = self.offset(modality)
        return start, start + getattr(self, modality)

    @property
    def size(self) -> int:
        return len(SPECIALS) + sum(getattr(self, name) for name in MODALITIES)

    def as_dict(self) -> dict:
        return {"specials": list(SPECIALS), "sizes": asdict(self), "offsets": {m: self.offset(m) for m in MODALITIES}, "size": self.size}


class TextTokenizer:
    """A BPE over instructions and reasoning texts (HF `tokenizers`), SentencePiece-style spaces so
    that decoding gives back the text exactly."""

    def __init__(self, tokenizer):
        self.tokenizer = tokenizer
        self.vocab_size = tokenizer.get_vocab_size()

    @classmethod
    def fit(cls, texts: list[str], vocab_size: int) -> "TextTokenizer":
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

        tokenizer = Tokenizer(models.BPE(unk_token="<unk>"))
        tokenizer.pre_tokenizer = pre_tokenizers.Metaspace()
        tokenizer.decoder = decoders.Metaspace()
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=["<unk>"], show_progress=False)
        tokenizer.train_from_iterator([t for t in texts if t], trainer=trainer)
        return cls(tokenizer)

    def encode(self, text: str) -> list[int]:
        return self.tokenizer.encode(text).ids if text else []

    def decode(self, ids: list[int]) -> str:
        return self.tokenizer.decode([int(i) for i in ids])

    def save(self, path: Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save(str(path))

    @classmethod
    def load(cls, path: Path) -> "TextTokenizer":
        from tokenizers import Tokenizer

        return cls(Tokenizer.from_file(str(path)))


@dataclass
class StateBinner:
    """Each state dimension cut into `bins` equal bins between its min and max over the training
    frames; values outside are clipped to the end bins."""

    low: list[float]
    high: list[float]
    bins: int = 256

    @classmethod
    def fit(cls, states: np.ndarray, bins: int) -> "StateBinner":
        states = np.asarray(states, dtype=np.float64)
        return cls(low=states.min(0).tolist(), high=states.max(0).tolist(), bins=bins)

    def encode(self, states: np.ndarray) -> np.ndarray:
        low, high = np.asarray(self.low), np.asarray(self.high)
        unit = (np.asarray(states, dtype=np.float64) - low) / np.maximum(high - low, 1e-8)
        return np.clip(np.floor(unit * self.bins), 0, self.bins - 1).astype(np.int64)

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> "StateBinner":
        return cls(**json.loads(Path(path).read_text()))
