"""A trained run as a policy: observation in, action chunk (and its chain of thought) out.

A run folder holds everything to rebuild it: `config.json` (run config, layout, vocabulary),
`checkpoint/model.safetensors` and `tokenizers/`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dvla_data.train.data import ActionCoding, Tokenizers
from dvla_data.train.model import PREFIX_CACHE, DiffusionTransformer, ModelConfig, SlotVocab, decode
from dvla_data.train.sequence import FIXED, Layout
from dvla_data.train.vocab import Vocabulary

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoint"
PREVIOUS_CHECKPOINT_DIR = "checkpoint-previous"  # during a checkpoint swap
MODEL_FILE = "model.safetensors"


def pick_device(device: str | None = None) -> torch.device:
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def checkpoint_dir(run: Path) -> Path:
    """The latest complete checkpoint (the previous one if a swap was interrupted)."""
    current = Path(run) / CHECKPOINT_DIR
    previous = Path(run) / PREVIOUS_CHECKPOINT_DIR
    return current if (current / MODEL_FILE).is_file() else previous


def slot_vocab(layout: Layout, vocab: Vocabulary, device: torch.device) -> SlotVocab:
    """The ids each position of the layout's sequences may take (prefix positions: any)."""
    kinds = np.concatenate([np.full(layout.prefix_len, FIXED), layout.response_slots()])
    return SlotVocab(layout.slot_vocab_mask(vocab), torch.from_numpy(kinds)).to(device)


@dataclass
class Prediction:
    chunks: np.ndarray  # [B, horizon, dim] actions in original units
    responses: np.ndarray  # [B, response_len] decoded tokens
    action_ids: list[list[int]]
    reasoning: list[str]
    subgoals: list[np.ndarray | None]  # image codes
    structure_repairs: int  # action slots not of the form `tokens EOA EOS PAD...`
    fast_repairs: int  # chunks whose FAST decoding had to pad, cut or drop ids


class Policy:
    def __init__(self, model: DiffusionTransformer, run_config: dict[str, Any], tokenizers: Tokenizers, device: torch.device):
        self.model = model.eval()
        self.run_config = run_config
        self.layout = Layout.from_dict(run_config["layout"])
        self.tokenizers = tokenizers
        self.vocab = tokenizers.vocabulary()
        self.device = device
        self.prefix_mask = bool(run_config["config"]["train"]["prefix_mask"])
        self.decode_steps = int(run_config["config"]["decode"]["steps"])
        self.refresh_every = int(run_config["config"]["decode"]["refresh_every"])
        self.coding = ActionCoding(tuple(run_config["action_coding"]["relative_dims"]))
        self.template = torch.from_numpy(self.layout.response_template())
        self.slots = slot_vocab(self.layout, self.vocab, device)

    @classmethod
    def load(cls, run: Path, device: str | None = None) -> "Policy":
        from safetensors.torch import load_file

        run = Path(run)
        if not (run / CONFIG_FILE).is_file():
            raise FileNotFoundError(f"{run}: not a training run (no {CONFIG_FILE}); train one with `dvla train`")
        weights = checkpoint_dir(run) / MODEL_FILE
        if not weights.is_file():
            raise FileNotFoundError(f"{run}: no checkpoint yet ({weights} is missing)")
        run_config = json.loads((run / CONFIG_FILE).read_text())
        target = pick_device(device)
        model = DiffusionTransformer(ModelConfig(**run_config["model"]))
        model.load_state_dict(load_file(str(weights)))
        return cls(model.to(target), run_config, Tokenizers.load(run / "tokenizers"), target)

    # -- observations to tokens -------------------------------------------------------------
    def prefix_tokens(self, images: dict[str, np.ndarray], instruction: str, state: np.ndarray) -> np.ndarray:
        """One observation (camera -> uint8 [H, W, 3] in the dataset's convention) -> prefix ids."""
        codes = [self.tokenizers.image.encode(images[camera][None])[0] for camera in self.layout.cameras]
        state_bins = self.tokenizers.state.encode(np.asarray(state, dtype=np.float64)[None])[0]
        return self.layout.prefix(self.vocab, codes, self.tokenizers.text.encode(instruction), state_bins)

    # -- decoding ---------------------------------------------------------------------------
    def decode_responses(self, prefixes: np.ndarray, mode: str | None = None, steps: int | None = None, refresh_every: int | None = None) -> np.ndarray:
        """Response tokens for a batch of prefixes; by default the way the model was trained
        (prefix mask + cache, or full attention)."""
        mode = mode or (PREFIX_CACHE if self.prefix_mask else "full")
        prefix = torch.as_tensor(np.asarray(prefixes), dtype=torch.int64, device=self.device)
        response = decode(
            self.model, prefix, self.template, self.slots,
            steps=steps or self.decode_steps, mode=mode,
            refresh_every=self.refresh_every if refresh_every is None else refresh_every,
        )
        return response.cpu().numpy()

    def read_responses(self, responses: np.ndarray, states: np.ndarray) -> Prediction:
        """Decoded responses -> action chunks in original units (`states`: each observation's state)."""
        parsed = [self.layout.parse(self.vocab, r) for r in responses]
        fast = self.tokenizers.fast
        chunks, info = fast.decode([p.action_ids for p in parsed], fast.time_horizon, fast.action_dim, return_info=True)
        return Prediction(
            chunks=self.coding.to_actions(chunks, states),
            responses=responses,
            action_ids=[p.action_ids for p in parsed],
            reasoning=[self.tokenizers.text.decode(p.reasoning_ids) for p in parsed],
            subgoals=[p.subgoal for p in parsed],
            structure_repairs=sum(p.structure_repaired for p in parsed),
            fast_repairs=int(info.repaired_chunks),
        )
