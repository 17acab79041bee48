"""Decoding speed of the policy: full attention vs prefix mask + KV cache, same model, same run.

Baseline: full bidirectional attention, the whole sequence (observation and response) recomputed
at every decoding step. Measured: the prefix mask with the observation's keys/values computed once
per observation (exact), and the dLLM-Cache-style refresh on top (response features recomputed
every K steps; approximate). One observation at a time, as a robot asks; the target is >= 2x
(the dVLA paper: 1.3 -> 2.9 Hz).

Without --run the model is the config's size with random weights (speed does not depend on the
weights) over the default layout: two 256-token cameras, subgoal image, reasoning and FAST actions.

    .venv/bin/python benchmarks/decode_speed.py [--run RUN] [--config YAML] [--observations 8]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import torch


def synthetic_setup(config_path: Path | None, seed: int):
    """A random-weight model of the config's size and random prefixes over the default layout."""
    from dvla_data.train.config import load_config
    from dvla_data.train.model import DiffusionTransformer, ModelConfig
    from dvla_data.train.policy import slot_vocab
    from dvla_data.train.sequence import Layout
    from dvla_data.train.vocab import Vocabulary

    run_config = load_config(config_path)
    layout = Layout(cameras=("observation.images.image", "observation.images.wrist_image"), image_tokens=256, instruction_len=16,
                    state_dim=8, subgoal=run_config.data.subgoal, reasoning_len=16 if run_config.data.reasoning else 0, action_len=32)
    vocab = Vocabulary(text=run_config.data.text_vocab_size, state=run_config.data.state_bins, image=512, action=2048)
    torch.manual_seed(seed)
    model = DiffusionTransformer(ModelConfig(vocab_size=vocab.size, max_len=layout.length, **asdict(run_config.model))).eval()
    prefixes = torch.randint(8, vocab.size, (64, layout.prefix_len))
    template = torch.from_numpy(layout.response_template())
    slots = slot_vocab(layout, vocab, torch.device("cpu"))
    return model, prefixes, template, slots, layout, run_config.decode.steps, 5


def run_setup(run: Path, device: str | None):
    from dvla_data.train.data import Samples
    from dvla_data.train.policy import Policy
    from dvla_data.train.trainer import SAMPLES_FILE

    policy = Policy.load(run, device)
    prefixes = torch.from_numpy(Samples.load(run / SAMPLES_FILE).tokens[:, : policy.layout.prefix_len]).to(policy.device)
    return policy.model, prefixes, policy.template, policy.slots, policy.layout, policy.decode_steps, policy.tokenizers.fast.time_horizon


def actions_per_second(model, prefixes, template, slots, steps: int, horizon: int, modes: list[tuple[str, int]]) -> list[float]:
    """Per (mode, refresh_every): actions per second, the modes interleaved observation by
    observation so that a change in machine load affects them alike."""
    from dvla_data.train.model import decode

    def timed(prefix, mode: str, refresh: int) -> float:
        started = time.perf_counter()
        decode(model, prefix[None], template, slots, steps, mode, refresh)
        if prefix.device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - started

    for mode, refresh in modes:
        timed(prefixes[0], mode, refresh)  # warm-up
    seconds = [0.0] * len(modes)
    for prefix in prefixes:
        for i, (mode, refresh) in enumerate(modes):
            seconds[i] += timed(prefix, mode, refresh)
    return [horizon * len(prefixes) / s for s in seconds]


def main() -> None:
    from dvla_data.train.model import FULL, PREFIX, PREFIX_CACHE

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, help="a `dvla train` run (default: a random-weight model of --config's size)")
    parser.add_argument("--config", type=Path, help="run config YAML for the synthetic model (default: configs/tiny.yaml)")
    parser.add_argument("--observations", type=int, default=8, help="observations decoded per mode")
    parser.add_argument("--refresh-every", type=int, default=4, help="K for the dLLM-Cache-style row")
    parser.add_argument("--device", help="cuda or cpu (default: CUDA when available)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    if args.run:
        model, prefixes, template, slots, layout, steps, horizon = run_setup(args.run, args.device)
    else:
        model, prefixes, template, slots, layout, steps, horizon = synthetic_setup(args.config, args.seed)
        device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        model, prefixes, template, slots = model.to(device), prefixes.to(device), template.to(device), slots.to(device)
    prefixes = prefixes[: args.observations]
    print(f"model: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters on {prefixes.device}; "
          f"prefix {layout.prefix_len} tokens, response {layout.response_len} tokens, {steps} decoding steps, "
          f"chunks of {horizon} actions, {len(prefixes)} observations, batch 1, {torch.get_num_threads()} CPU threads")
    rows = [
        ("full attention (baseline)", FULL, 1),
        ("prefix mask, no cache", PREFIX, 1),
        ("prefix mask + KV cache (exact)", PREFIX_CACHE, 1),
        (f"prefix mask + KV cache + refresh every {args.refresh_every} (approx.)", PREFIX_CACHE, args.refresh_every),
    ]
    rates = actions_per_second(model, prefixes, template, slots, steps, horizon, [(mode, refresh) for _, mode, refresh in rows])
    print(f"{'mode':<58} {'actions/s':>10} {'x full':>7}")
    for (name, _, _), rate in zip(rows, rates):
        print(f"{name:<58} {rate:>10.1f} {rate / rates[0]:>7.2f}")
    speedup = rates[2] / rates[0]
    print(f"speedup, prefix mask + KV cache over full attention: {speedup:.2f}x (target >= 2x): {'ok' if speedup >= 2 else 'BELOW TARGET'}")


if __name__ == "__main__":
    main()
