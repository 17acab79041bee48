"""Benchmark fitting the FAST tokenizer against the common way of doing it, in the same run.

Data: LIBERO-Object demo actions (H = 10, D = 7), resampled in time (0.7x to 1.4x speed) with
smooth noise on the arm dimensions and a jittered gripper switch, into as many episodes as
`--chunks` fit chunks need (every 10-frame window), plus separate held-out episodes.

Baseline (the public `physical-intelligence/fast` processor's `fit`, `__call__` and `decode`):
chunks as a list of arrays, `scipy.fftpack.dct` per chunk, `chr(x - min_token)` strings built
per chunk, a `ByteLevelBPETokenizer` trained with `tokenizers`, encoding and decoding one chunk
at a time. Both get the same quantile normalisation (1st / 99th percentiles to [-1, 1]).
Ours: `FastActionTokenizer.fit` (batched DCT, character alphabet, BPE merges learned on at most
`--bpe-chunks` chunks).

Each fit runs in its own process, so its peak resident memory (Rust allocations included) is
its own. Ours is measured at several sizes to show memory stays bounded as chunks grow, and once
with BPE merges learned on every chunk (ours*) to show what the sample gives away. Wall and CPU
time are both printed: CPU time is the steadier one on a shared machine.

    .venv/bin/python benchmarks/fit_fast.py [--chunks 1000000] [--dataset DIR]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LIBERO_RAW = REPO.parent / "shared" / "libero" / "raw" / "libero_object"
H, SCALE, VOCAB = 10, 10.0, 2048


# -- data ---------------------------------------------------------------------------------------
def source_episodes(dataset: Path | None) -> list[np.ndarray]:
    """Action arrays [T, 7] of real demos: a LeRobot dataset's, or the raw LIBERO files'."""
    if dataset is not None:
        from dvla_data import lerobot_io

        columns = lerobot_io.read_columns(dataset, ["action"])
        return [columns["action"][columns["episode_index"] == e].astype(np.float64) for e in np.unique(columns["episode_index"])]
    from dvla_data.sources.demo_files import find_demo_files, load_demo, open_demo_file

    episodes = []
    for path in find_demo_files(LIBERO_RAW):
        demo_file = open_demo_file(path)
        episodes += [np.asarray(load_demo(path, key).actions, np.float64) for key in demo_file.demo_keys]
    return episodes


def synthetic_episodes(sources: list[np.ndarray], windows: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Resampled, noised copies of the source demos until they hold `windows` chunks of H."""
    from scipy.ndimage import gaussian_filter1d

    episodes, total = [], 0
    while total < windows:
        source = sources[rng.integers(len(sources))]
        length = max(H, int(len(source) * rng.uniform(0.7, 1.4)))
        time_points = np.linspace(0, len(source) - 1, length)
        resampled = np.stack([np.interp(time_points, np.arange(len(source)), source[:, d]) for d in range(source.shape[1])], axis=1)
        arm = resampled[:, :-1] + gaussian_filter1d(rng.normal(0, 1, (length, source.shape[1] - 1)), 3, axis=0) * 0.05
        gripper = np.sign(np.roll(resampled[:, -1:], rng.integers(-3, 4), axis=0) + 1e-9)
        episodes.append(np.clip(np.hstack([arm, gripper]), -1, 1))
        total += length - H + 1
    return episodes


def starts_of(episodes: list[np.ndarray], offset: int) -> np.ndarray:
    lengths = np.array([len(e) for e in episodes])
    firsts = offset + np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return np.concatenate([f + np.arange(n - H + 1) for f, n in zip(firsts, lengths)])


# -- the two fits (run in a worker process each) ------------------------------------------------
def quantile_stats(chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    low, high = np.quantile(chunks.reshape(-1, chunks.shape[-1]), [0.01, 0.99], axis=0)
    return low, high


def normalize(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    half = np.where(high - low > 1e-12, (high - low) / 2, 1.0)
    return np.clip((x - (low + high) / 2) / half, -1, 1)


def unnormalize(y: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    half = np.where(high - low > 1e-12, (high - low) / 2, 1.0)
    return y * half + (low + high) / 2


def fit_ours(values, fit_starts, heldout_starts, bpe_chunks) -> dict:
    from dvla_data.stages.fit_fast import evaluate
    from dvla_data.tokenizers.chunks import ChunkWindows
    from dvla_data.tokenizers.fast import FastActionTokenizer

    started, cpu_started = time.perf_counter(), time.process_time()
    tokenizer = FastActionTokenizer.fit(ChunkWindows(values, fit_starts, H), scale=SCALE, vocab_size=VOCAB, bpe_max_chunks=bpe_chunks)
    fit_seconds, fit_cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started
    quality = evaluate(tokenizer, ChunkWindows(values, heldout_starts, H))
    return {
        "fit_seconds": fit_seconds,
        "fit_cpu_seconds": fit_cpu_seconds,
        "tokens_per_chunk": quality["tokens_per_chunk"]["mean"],
        "rmse": float(np.sqrt(np.mean(np.square(quality["rmse"])))),
        "decode_failures": quality["decode_failures"],
        "vocab": tokenizer.trained_vocab_size,
    }


def fit_baseline(values, fit_starts, heldout_starts, bpe_chunks) -> dict:
    """The public FAST processor, step for step (UniversalActionProcessor.fit / __call__ / decode)."""
    from scipy.fftpack import dct, idct
    from tokenizers import ByteLevelBPETokenizer
    from tokenizers.trainers import BpeTrainer

    started, cpu_started = time.perf_counter(), time.process_time()
    chunks = values[fit_starts[:, None] + np.arange(H)]
    low, high = quantile_stats(chunks)
    action_data = list(normalize(chunks, low, high))
    del chunks
    dct_tokens = [dct(a, axis=0, norm="ortho").flatten() for a in action_data]
    max_token = int(np.around(np.concatenate(dct_tokens) * SCALE).max())
    min_token = int(np.around(np.concatenate(dct_tokens) * SCALE).min())

    def token_iter():
        for tokens in dct_tokens:
            rounded = (np.around(tokens * SCALE) - min_token).astype(int)
            yield "".join(map(chr, rounded))

    bpe = ByteLevelBPETokenizer()
    trainer = BpeTrainer(
        vocab_size=VOCAB, min_frequency=2, show_progress=False, special_tokens=[],
        initial_alphabet=[chr(i) for i in range(max_token - min_token + 1)], max_token_length=10000,
    )
    bpe._tokenizer.train_from_iterator(token_iter(), trainer=trainer)
    fit_seconds, fit_cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started

    heldout = values[heldout_starts[:, None] + np.arange(H)]
    coefficients = np.around(dct(normalize(heldout, low, high), axis=1, norm="ortho") * SCALE)
    token_counts, decoded, failures = [], [], 0
    for chunk in coefficients:
        ids = bpe.encode("".join(map(chr, np.maximum(chunk.flatten() - min_token, 0).astype(int)))).ids
        token_counts.append(len(ids))
        try:
            text = bpe.decode(ids)
            restored = (np.array(list(map(ord, text))) + min_token).reshape(H, values.shape[1])
        except Exception:  # noqa: BLE001 - as the public decode: a failed chunk becomes zeros
            restored = np.zeros((H, values.shape[1]))
            failures += 1
        decoded.append(idct(restored / SCALE, axis=0, norm="ortho"))
    error = unnormalize(np.stack(decoded), low, high) - heldout
    return {
        "fit_seconds": fit_seconds,
        "fit_cpu_seconds": fit_cpu_seconds,
        "tokens_per_chunk": float(np.mean(token_counts)),
        "rmse": float(np.sqrt(np.mean(error**2))),
        "decode_failures": failures,
        "vocab": bpe.get_vocab_size(),
    }


def worker(args) -> None:
    data = np.load(args.data)
    fit_starts = data["fit_starts"][: args.worker_chunks]
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fit = {"ours": fit_ours, "baseline": fit_baseline}[args.worker]
    result = fit(data["values"], fit_starts, data["heldout_starts"], args.bpe_chunks)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({**result, "chunks": len(fit_starts), "peak_rss_mb": peak / 1024, "rss_before_mb": rss_before / 1024}))


def run_worker(method: str, data: Path, chunks: int, bpe_chunks: int | None) -> dict:
    command = [sys.executable, __file__, "--worker", method, "--data", str(data), "--worker-chunks", str(chunks)]
    command += ["--bpe-chunks", str(bpe_chunks or 0)]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{method} worker failed:\n{result.stderr}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunks", type=int, default=1_000_000, help="fit chunks at the largest size")
    parser.add_argument("--heldout-chunks", type=int, default=20_000)
    parser.add_argument("--bpe-chunks", type=int, default=50_000, help="ours: BPE merges learned on at most this many chunks (0: all)")
    parser.add_argument("--dataset", type=Path, help="a LeRobot dataset whose actions seed the data (default: the raw LIBERO-Object demos)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worker", choices=["ours", "baseline"], help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--worker-chunks", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        args.bpe_chunks = args.bpe_chunks or None
        return worker(args)

    rng = np.random.default_rng(args.seed)
    sources = source_episodes(args.dataset)
    fit_episodes = synthetic_episodes(sources, args.chunks, rng)
    heldout_episodes = synthetic_episodes(sources, args.heldout_chunks, rng)
    fit_starts = starts_of(fit_episodes, 0)[: args.chunks]
    heldout_starts = starts_of(heldout_episodes, sum(map(len, fit_episodes)))[: args.heldout_chunks]
    values = np.concatenate(fit_episodes + heldout_episodes).astype(np.float32)
    print(f"data: {len(sources)} demos -> {len(fit_episodes)} fit episodes ({len(fit_starts)} chunks), "
          f"{len(heldout_episodes)} held-out episodes ({len(heldout_starts)} chunks); H={H}, D={values.shape[1]}, "
          f"scale {SCALE:g}, vocab {VOCAB}")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "chunks.npz"
        np.savez(data, values=values, fit_starts=fit_starts, heldout_starts=heldout_starts)
        sizes = sorted({max(1, args.chunks // 8), max(1, args.chunks // 4), max(1, args.chunks // 2), args.chunks})
        ours = {n: run_worker("ours", data, n, args.bpe_chunks) for n in sizes}
        # What learning merges on a sample gives away: ours with BPE on every chunk of the smallest size.
        full_bpe = {sizes[0]: run_worker("ours", data, sizes[0], None)}
        baseline = {n: run_worker("baseline", data, n, None) for n in (sizes[0], sizes[-1])}

    print(f"\n{'method':<10}{'chunks':>10}{'fit s':>9}{'CPU s':>8}{'chunks/s':>11}{'tokens/chunk':>14}{'held-out RMSE':>15}{'decode fails':>14}{'peak RSS MB':>13}")
    for name, runs in (("ours", ours), ("ours*", full_bpe), ("baseline", baseline)):
        for n, r in runs.items():
            print(f"{name:<10}{n:>10}{r['fit_seconds']:>9.1f}{r['fit_cpu_seconds']:>8.1f}{n / r['fit_seconds']:>11.0f}{r['tokens_per_chunk']:>14.2f}"
                  f"{r['rmse']:>15.5f}{r['decode_failures']:>14}{r['peak_rss_mb']:>13.0f}")
    largest, smallest = sizes[-1], sizes[0]
    print(f"\nours: BPE merges on at most {args.bpe_chunks or 'all'} chunks; ours*: on all of them")
    sampled, full = ours[smallest], full_bpe[smallest]
    print(f"BPE sample vs all at {smallest} chunks: {sampled['tokens_per_chunk']:.3f} vs {full['tokens_per_chunk']:.3f} tokens/chunk "
          f"({sampled['tokens_per_chunk'] / full['tokens_per_chunk'] - 1:+.2%}), fit {sampled['fit_seconds']:.1f} s vs {full['fit_seconds']:.1f} s")
    a, b = ours[largest], baseline[largest]
    print(f"fit-time ratio at {largest} chunks: baseline {b['fit_seconds']:.1f} s / ours {a['fit_seconds']:.1f} s = {b['fit_seconds'] / a['fit_seconds']:.1f}x "
          f"(CPU time: {b['fit_cpu_seconds']:.1f} s / {a['fit_cpu_seconds']:.1f} s = {b['fit_cpu_seconds'] / a['fit_cpu_seconds']:.1f}x)")
    print(f"tokens per chunk: ours {a['tokens_per_chunk']:.2f}, baseline {b['tokens_per_chunk']:.2f}; "
          f"held-out RMSE: ours {a['rmse']:.5f}, baseline {b['rmse']:.5f}")
    for name, runs, pair in (("ours", ours, (smallest, largest)), ("baseline", baseline, (smallest, largest))):
        first, last = runs[pair[0]], runs[pair[1]]
        grew = (last["peak_rss_mb"] - last["rss_before_mb"]) - (first["peak_rss_mb"] - first["rss_before_mb"])
        print(f"peak memory {name}: {first['peak_rss_mb']:.0f} MB at {pair[0]} chunks -> {last['peak_rss_mb']:.0f} MB at {pair[1]} "
              f"(fitting's own share grew {grew:+.0f} MB for {pair[1] / pair[0]:.0f}x the chunks)")


if __name__ == "__main__":
    main()
