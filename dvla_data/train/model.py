"""The policy network, its masked-diffusion loss and its parallel decoder.

A bidirectional transformer over the whole token sequence (nanoGPT's blocks without the causal
mask). With the prefix mask the observation block never attends to the response block, so its
keys and values do not depend on the response: they are computed once per observation and reused
for every decoding step, which is exact (`decode(..., mode=PREFIX_CACHE)`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dvla_data.train.vocab import MASK

FULL, PREFIX, PREFIX_CACHE = "full", "prefix", "prefix_cache"
KV = tuple[torch.Tensor, torch.Tensor]


@dataclass
class ModelConfig:
    vocab_size: int
    max_len: int
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    mlp_ratio: int = 4
    dropout: float = 0.0


class SelfAttention(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.n_heads = config.n_heads
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model)
        self.proj = nn.Linear(config.d_model, config.d_model)
        self.dropout = config.dropout

    def project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, t, d = x.shape
        q, k, v = self.qkv(x).split(d, dim=2)
        return tuple(y.view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2) for y in (q, k, v))

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        dropout = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
        b, h, t, hd = y.shape
        return self.proj(y.transpose(1, 2).reshape(b, t, h * hd))


class Block(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.d_model)
        self.attn = SelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.d_model)
        hidden = config.mlp_ratio * config.d_model
        self.mlp = nn.Sequential(nn.Linear(config.d_model, hidden), nn.GELU(), nn.Linear(hidden, config.d_model), nn.Dropout(config.dropout))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, context: KV | None = None) -> tuple[torch.Tensor, KV]:
        """`context`: keys/values of earlier tokens (the cached prefix) that x attends to as well.
        Returns the output and x's own keys/values."""
        q, k, v = self.attn.project(self.ln_1(x))
        keys, values = (k, v) if context is None else (torch.cat([context[0], k], 2), torch.cat([context[1], v], 2))
        x = x + self.attn.attend(q, keys, values, mask)
        return x + self.mlp(self.ln_2(x)), (k, v)

    def forward_partial(self, x: torch.Tensor, context: KV, stale: KV, active: torch.Tensor) -> tuple[torch.Tensor, KV]:
        """x: only the `active` response positions; the other positions' keys/values come from
        `stale` (dLLM-Cache-style reuse). Returns the output and the refreshed response keys/values."""
        q, k, v = self.attn.project(self.ln_1(x))
        k, v = stale[0].index_copy(2, active, k), stale[1].index_copy(2, active, v)
        x = x + self.attn.attend(q, torch.cat([context[0], k], 2), torch.cat([context[1], v], 2))
        return x + self.mlp(self.ln_2(x)), (k, v)


class DiffusionTransformer(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        if config.d_model % config.n_heads:
            raise ValueError(f"d_model {config.d_model} is not a multiple of n_heads {config.n_heads}")
        self.config = config
        self.tok_emb = nn.Embedding(config.vocab_size, config.d_model)
        self.pos_emb = nn.Embedding(config.max_len, config.d_model)
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layers))
        self.ln_f = nn.LayerNorm(config.d_model)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2's scaled init of residual projections
            if name.endswith("proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * config.n_layers))

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)

    def logits(self, hidden: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """Logits over the vocabulary ids `ids` only (tied input/output embeddings)."""
        return self.ln_f(hidden) @ self.tok_emb.weight[ids].T

    def embed(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        return self.drop(self.tok_emb(tokens) + self.pos_emb(positions))

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Hidden states of the whole sequence (call `logits` on the positions you need)."""
        x = self.embed(tokens, torch.arange(tokens.shape[1], device=tokens.device))
        for block in self.blocks:
            x, _ = block(x, mask)
        return x

    def prefix_cache(self, prefix: torch.Tensor) -> list[KV]:
        """Per-layer keys/values of the prefix alone: exactly what the prefix-masked forward
        computes for it, since prefix tokens attend only to prefix tokens."""
        x = self.embed(prefix, torch.arange(prefix.shape[1], device=prefix.device))
        cache = []
        for block in self.blocks:
            x, kv = block(x)
            cache.append(kv)
        return cache

    def forward_response(self, response: torch.Tensor, cache: list[KV], offset: int) -> tuple[torch.Tensor, list[KV]]:
        x = self.embed(response, offset + torch.arange(response.shape[1], device=response.device))
        own = []
        for block, context in zip(self.blocks, cache):
            x, kv = block(x, context=context)
            own.append(kv)
        return x, own

    def forward_response_partial(self, response: torch.Tensor, cache: list[KV], stale: list[KV], active: torch.Tensor, offset: int) -> tuple[torch.Tensor, list[KV]]:
        x = self.embed(response[:, active], offset + active)
        refreshed = []
        for block, context, old in zip(self.blocks, cache, stale):
            x, kv = block.forward_partial(x, context, old, active)
            refreshed.append(kv)
        return x, refreshed


class SlotVocab:
    """Which ids each kind of position may take (`sequence.Layout.slot_vocab_mask`). Logits are
    computed over those ids only: the same softmax as masking the others out, for a fraction of
    the cost (an image slot needs its codebook, not the whole vocabulary)."""

    def __init__(self, allowed: torch.Tensor, kinds: torch.Tensor):
        self.kinds = kinds  # [length] the kind of every sequence position
        self.ids = [row.nonzero(as_tuple=True)[0] for row in allowed]
        self.index = torch.full(allowed.shape, -1, dtype=torch.int64)  # id -> its place in ids[kind]
        for kind, ids in enumerate(self.ids):
            self.index[kind, ids] = torch.arange(len(ids))

    def to(self, device: torch.device | str) -> "SlotVocab":
        moved = object.__new__(SlotVocab)
        moved.kinds, moved.index = self.kinds.to(device), self.index.to(device)
        moved.ids = [ids.to(device) for ids in self.ids]
        return moved

    def groups(self, positions: torch.Tensor):
        """(kind's ids, its index table, selector over `positions`) for each kind among them."""
        kinds = self.kinds[positions]
        for kind in kinds.unique().tolist():
            yield self.ids[kind], self.index[kind], kinds == kind


def prefix_attention_mask(prefix_len: int, length: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Block-causal, two blocks: True where attention is allowed; the prefix never sees the response."""
    allowed = torch.ones(length, length, dtype=torch.bool, device=device)
    allowed[:prefix_len, prefix_len:] = False
    return allowed


def diffusion_loss(
    model: DiffusionTransformer,
    tokens: torch.Tensor,
    maskable: torch.Tensor,
    slots: SlotVocab,
    generator: torch.Generator,
    mask: torch.Tensor | None = None,
    eps: float = 1e-3,
) -> torch.Tensor:
    """The unified masked-diffusion loss: per sequence t ~ U(eps, 1), each maskable token masked
    with probability t, loss = (1/t) * cross-entropy summed over the masked tokens, divided by the
    number of maskable tokens; averaged over the batch.

    Each position's prediction is over the ids its slot may hold (`slots`). Random draws come from
    `generator` (on the CPU) so runs repeat on any device."""
    b, length = tokens.shape
    t = torch.rand(b, generator=generator) * (1 - eps) + eps
    masked = (torch.rand(b, length, generator=generator) < t[:, None]) & maskable.cpu()[None]
    t, masked = t.to(tokens.device), masked.to(tokens.device)
    inputs = torch.where(masked, torch.full_like(tokens, MASK), tokens)
    hidden = model(inputs, mask)
    rows, cols = masked.nonzero(as_tuple=True)
    ce = torch.zeros(len(rows), device=tokens.device)
    for ids, index, chosen in slots.groups(cols):
        logits = model.logits(hidden[rows[chosen], cols[chosen]], ids)
        ce[chosen] = F.cross_entropy(logits.float(), index[tokens[rows[chosen], cols[chosen]]], reduction="none")
    per_sequence = torch.zeros(b, device=tokens.device).index_add_(0, rows, ce) / (t * maskable.sum())
    return per_sequence.mean()


@torch.no_grad()
def decode(
    model: DiffusionTransformer,
    prefix: torch.Tensor,
    template: torch.Tensor,
    slots: SlotVocab,
    steps: int,
    mode: str = PREFIX_CACHE,
    refresh_every: int = 1,
) -> torch.Tensor:
    """Parallel iterative decoding of the response block (greedy, low-confidence remasking).

    Starts from `template` (the response with MASK where tokens are predicted); each of `steps`
    steps predicts every masked position and keeps the most confident ones, so that all are
    unmasked after the last step. `mode`: FULL (no mask, the whole sequence recomputed each
    step), PREFIX (prefix mask, recomputed each step), PREFIX_CACHE (prefix keys/values computed
    once). With PREFIX_CACHE and refresh_every K > 1, the response's features are recomputed in
    full only every K steps; between, only masked and newly unmasked positions are recomputed and
    the other positions' keys/values are reused (dLLM-Cache's approximation).
    Returns the response tokens [B, response length]."""
    b, p = prefix.shape
    response = template.to(prefix.device).expand(b, -1).clone()
    still_masked = response == MASK
    total = int(still_masked[0].sum())
    cache = model.prefix_cache(prefix) if mode == PREFIX_CACHE else None
    mask = prefix_attention_mask(p, p + response.shape[1], prefix.device) if mode == PREFIX else None
    stale: list[KV] | None = None
    changed = torch.zeros_like(still_masked[0])  # unmasked since the last full refresh
    for step in range(steps):
        # How many to unmask now: an even share of the masked count, all of them by the last step.
        reveal = (total * (step + 1)) // steps - (total * step) // steps
        if reveal == 0:
            continue
        if mode == PREFIX_CACHE:
            refresh = stale is None or refresh_every <= 1 or step % refresh_every == 0
            if refresh:
                hidden, stale = model.forward_response(response, cache, p)
                changed[:] = False
                active = torch.arange(response.shape[1], device=prefix.device)
            else:
                active = (still_masked.any(0) | changed).nonzero(as_tuple=True)[0]
                hidden, stale = model.forward_response_partial(response, cache, stale, active, p)
        else:
            active = torch.arange(response.shape[1], device=prefix.device)
            hidden = model(torch.cat([prefix, response], 1), mask)[:, p:]
        wanted = still_masked[:, active].any(0)  # only masked positions need logits
        candidates, hidden = active[wanted], hidden[:, wanted]
        confidence = torch.full(candidates.shape, -1.0, dtype=hidden.dtype, device=prefix.device).expand(b, -1).clone()
        predicted = torch.zeros(b, len(candidates), dtype=torch.int64, device=prefix.device)
        for ids, _, chosen in slots.groups(p + candidates):
            best, where = model.logits(hidden[:, chosen], ids).softmax(-1).max(-1)
            confidence[:, chosen], predicted[:, chosen] = best, ids[where]
        confidence = torch.where(still_masked[:, candidates], confidence, torch.full_like(confidence, -1.0))
        chosen = confidence.topk(reveal, dim=1).indices
        rows = torch.arange(b, device=prefix.device)[:, None].expand_as(chosen)
        columns = candidates[chosen]
        response[rows, columns] = predicted[rows, chosen]
        still_masked[rows, columns] = False
        changed[columns.reshape(-1)] = True
    return response
