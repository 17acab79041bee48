"""One training sample as one token sequence, in a fixed layout (the dVLA paper's order):

    prefix:   [BOS] ([BOI] image [EOI]) x cameras, instruction, state
    response: [BOI] subgoal image [EOI], reasoning, [BOA] FAST action tokens [EOA] [EOS]

Every segment has a fixed length, so a position always holds the same kind of token: the
instruction and reasoning slots are padded with PAD, the action slot holds the FAST tokens, then
EOA, EOS and PAD. The response's delimiters are given; everything else in it is what the model
learns to unmask (including where the reasoning and the actions end). Subgoal and reasoning can
be left out (the vanilla, no-CoT policy).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from dvla_data.train.vocab import ACTION, BOA, BOI, BOS, EOA, EOI, EOS, IMAGE, MASK, PAD, STATE, TEXT, Vocabulary

# What a response position may hold (decoding and the loss only consider those ids).
FIXED, IMAGE_SLOT, TEXT_SLOT, ACTION_SLOT = range(4)


@dataclass(frozen=True)
class Layout:
    cameras: tuple[str, ...]
    image_tokens: int
    instruction_len: int
    state_dim: int
    subgoal: bool
    reasoning_len: int  # 0: no reasoning segment
    action_len: int  # the slot after BOA: FAST tokens, EOA, EOS, PAD...

    @property
    def prefix_len(self) -> int:
        return 1 + len(self.cameras) * (self.image_tokens + 2) + self.instruction_len + self.state_dim

    @property
    def response_len(self) -> int:
        return (self.image_tokens + 2 if self.subgoal else 0) + self.reasoning_len + 1 + self.action_len

    @property
    def length(self) -> int:
        return self.prefix_len + self.response_len

    def as_dict(self) -> dict:
        return {**asdict(self), "cameras": list(self.cameras), "prefix_len": self.prefix_len, "response_len": self.response_len}

    @classmethod
    def from_dict(cls, payload: dict) -> "Layout":
        keys = ("image_tokens", "instruction_len", "state_dim", "subgoal", "reasoning_len", "action_len")
        return cls(cameras=tuple(payload["cameras"]), **{k: payload[k] for k in keys})

    # -- where things are in the response ---------------------------------------------------
    def response_slots(self) -> np.ndarray:
        """The slot kind of every response position."""
        slots = []
        if self.subgoal:
            slots += [FIXED] + [IMAGE_SLOT] * self.image_tokens + [FIXED]
        slots += [TEXT_SLOT] * self.reasoning_len
        slots += [FIXED] + [ACTION_SLOT] * self.action_len
        return np.asarray(slots, dtype=np.int64)

    def response_span(self, slot: int) -> slice:
        where = np.flatnonzero(self.response_slots() == slot)
        return slice(int(where[0]), int(where[-1]) + 1) if len(where) else slice(0, 0)

    def response_template(self) -> np.ndarray:
        """The response with its delimiters in place and MASK everywhere the model predicts."""
        slots = self.response_slots()
        template = np.full(len(slots), MASK, dtype=np.int64)
        fixed = np.flatnonzero(slots == FIXED)
        delimiters = ([BOI, EOI] if self.subgoal else []) + [BOA]
        template[fixed] = delimiters
        return template

    def maskable(self) -> np.ndarray:
        """Bool over the whole sequence: positions the diffusion objective masks."""
        return np.concatenate([np.zeros(self.prefix_len, dtype=bool), self.response_slots() != FIXED])

    def slot_vocab_mask(self, vocab: Vocabulary) -> torch.Tensor:
        """[slot kinds, vocab] bool: which ids a position of each kind may take."""
        allowed = torch.zeros(4, vocab.size, dtype=torch.bool)
        allowed[FIXED] = True
        allowed[IMAGE_SLOT, slice(*vocab.span(IMAGE))] = True
        allowed[TEXT_SLOT, slice(*vocab.span(TEXT))] = True
        allowed[TEXT_SLOT, PAD] = True
        allowed[ACTION_SLOT, slice(*vocab.span(ACTION))] = True
        allowed[ACTION_SLOT, [EOA, EOS, PAD]] = True
        return allowed

    # -- building ---------------------------------------------------------------------------
    def prefix(self, vocab: Vocabulary, images: list[np.ndarray], instruction: list[int], state_bins: np.ndarray) -> np.ndarray:
        parts = [[BOS]]
        for tokens in images:
            parts.append(np.concatenate([[BOI], np.asarray(tokens) + vocab.offset(IMAGE), [EOI]]))
        parts.append(_padded(np.asarray(instruction[: self.instruction_len]) + vocab.offset(TEXT), self.instruction_len))
        parts.append(np.asarray(state_bins) + vocab.offset(STATE))
        prefix = np.concatenate(parts).astype(np.int64)
        assert len(prefix) == self.prefix_len
        return prefix

    def response(self, vocab: Vocabulary, subgoal: np.ndarray | None, reasoning: list[int], actions: list[int]) -> tuple[np.ndarray, bool]:
        """The target response; also whether the reasoning or action tokens had to be cut to fit."""
        parts = []
        if self.subgoal:
            parts.append(np.concatenate([[BOI], np.asarray(subgoal) + vocab.offset(IMAGE), [EOI]]))
        cut = len(reasoning) > self.reasoning_len or len(actions) > self.action_len - 2
        if self.reasoning_len:
            parts.append(_padded(np.asarray(reasoning[: self.reasoning_len]) + vocab.offset(TEXT), self.reasoning_len))
        action_ids = np.asarray(actions[: self.action_len - 2], dtype=np.int64) + vocab.offset(ACTION)
        parts.append(np.concatenate([[BOA], _padded(np.concatenate([action_ids, [EOA, EOS]]), self.action_len)]))
        response = np.concatenate(parts).astype(np.int64)
        assert len(response) == self.response_len
        return response, cut

    # -- reading a decoded response ---------------------------------------------------------
    def parse(self, vocab: Vocabulary, response: np.ndarray) -> "ParsedResponse":
        response = np.asarray(response)
        subgoal = None
        if self.subgoal:
            subgoal = response[self.response_span(IMAGE_SLOT)] - vocab.offset(IMAGE)
        reasoning = response[self.response_span(TEXT_SLOT)]
        text_ids = reasoning[reasoning != PAD] - vocab.offset(TEXT)
        actions, repaired = relaxed_action_tokens(vocab, response[self.response_span(ACTION_SLOT)])
        return ParsedResponse(subgoal=subgoal, reasoning_ids=text_ids.tolist(), action_ids=actions, structure_repaired=repaired)


@dataclass
class ParsedResponse:
    subgoal: np.ndarray | None  # image codes
    reasoning_ids: list[int]  # text tokenizer ids
    action_ids: list[int]  # FAST tokenizer ids
    structure_repaired: bool  # the action slot was not `tokens EOA EOS PAD...`


def relaxed_action_tokens(vocab: Vocabulary, slot: np.ndarray) -> tuple[list[int], bool]:
    """FAST ids from an action slot: the action tokens before the first end marker. A slot that is
    not exactly `tokens EOA EOS PAD...` is repaired that way (and reported as repaired)."""
    low, high = vocab.span(ACTION)
    slot = np.asarray(slot)
    is_action = (slot >= low) & (slot < high)
    end = int(np.argmin(is_action)) if not is_action.all() else len(slot)
    tokens = (slot[:end] - low).tolist()
    tail = slot[end:]
    well_formed = len(tail) >= 2 and tail[0] == EOA and tail[1] == EOS and bool((tail[2:] == PAD).all())
    return tokens, not well_formed


def _padded(tokens: np.ndarray, length: int) -> np.ndarray:
    out = np.full(length, PAD, dtype=np.int64)
    out[: len(tokens)] = tokens[:length]
    return out
