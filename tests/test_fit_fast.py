"""FAST action tokenizer: fitting on a dataset, report, round trips, relaxed decoding, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from scipy.fft import idct

from dvla_data import lerobot_io
from dvla_data.reports import validate_report
from dvla_data.stages.fit_fast import FitFastConfig, FitFastInputError, FitFastStage, parse_index_list
from dvla_data.tokenizers.chunks import ChunkWindows, episode_bounds, window_starts
from dvla_data.tokenizers.fast import CODE_POINT_BASE, FastActionTokenizer, VocabularyTooSmallError

H, D = 10, 4


def smooth_windows(frames: int = 6000, dim: int = D, seed: int = 0, horizon: int = H) -> ChunkWindows:
    """One long smooth trajectory (sines of different periods plus a little noise)."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None]
    values = np.sin(t / (5.0 + 3.0 * np.arange(dim)) + rng.uniform(0, 6, dim)) + rng.normal(0, 0.02, (frames, dim))
    return ChunkWindows(values, np.arange(frames - horizon + 1), horizon)


@pytest.fixture(scope="module")
def smooth_tokenizer() -> FastActionTokenizer:
    return FastActionTokenizer.fit(smooth_windows(), vocab_size=512, norm="none")


def write_vector_dataset(root: Path, episodes: list[dict[str, np.ndarray]], names: dict[str, list[str]]) -> Path:
    spec = lerobot_io.DatasetSpec(fps=10, features={k: lerobot_io.vector_feature(v) for k, v in names.items()})
    lerobot_io.write_dataset(root, spec, iter([(frames, "move") for frames in episodes]))
    return root


@pytest.fixture(scope="module")
def vector_dataset(tmp_path_factory) -> Path:
    """Six smooth episodes (one of 6 frames, shorter than H) with state and 3-D actions."""
    rng = np.random.default_rng(1)
    episodes = []
    for length in (60, 80, 6, 70, 90, 75):
        t = np.arange(length)[:, None]
        state = np.cumsum(rng.normal(0, 0.01, (length, 3)), axis=0) + rng.uniform(-2, 2, 3)
        action = state + 0.1 * np.sin(t / 6.0 + rng.uniform(0, 6, 3))
        episodes.append({"observation.state": state.astype(np.float32), "action": action.astype(np.float32)})
    names = {"observation.state": ["sx", "sy", "sz"], "action": ["x", "y", "z"]}
    return write_vector_dataset(tmp_path_factory.mktemp("vectors") / "dataset", episodes, names)


# -- the regenerated LIBERO fixture -------------------------------------------------------------
def test_fit_on_libero_round_trips_within_reported_error(libero_dataset, tmp_path):
    outcome = FitFastStage(FitFastConfig(dataset=libero_dataset, out=tmp_path / "fast")).run()
    report = outcome.report
    assert outcome.ok and report["decode_failures"] == 0
    validate_report(json.loads((tmp_path / "fast" / "report.json").read_text()), "fast_report")
    assert report["episodes"] == {"total": 3, "fit": 2, "heldout": 1, "skipped_short": 0}
    assert report["num_fit_chunks"] + report["num_heldout_chunks"] == 405 - 3 * (H - 1)
    assert report["action_names"] == ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    assert report["compression_ratio"] > 3  # smooth actions compress well below one token per value
    assert report["tokens_per_chunk"]["max"] <= 70
    assert len(report["rmse"]) == len(report["max_abs_error"]) == 7
    assert (tmp_path / "fast" / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    config = json.loads((tmp_path / "fast" / "processor_config.json").read_text())
    assert {"scale": 10.0, "vocab_size": 2048, "time_horizon": 10, "action_dim": 7}.items() <= config.items()
    assert config["min_token"] == report["alphabet"]["min_token"] and config["normalization"]["kind"] == "quantile"
    assert config["fitting"]["horizon"] == 10 and config["fitting"]["dataset"] == str(libero_dataset)

    # The saved tokenizer reproduces the report's errors on the held-out episode's chunks.
    tokenizer = FastActionTokenizer.load(tmp_path / "fast")
    columns = lerobot_io.read_columns(libero_dataset, ["action"])
    episode_ids, firsts, lengths = episode_bounds(columns["episode_index"])
    heldout = np.isin(episode_ids, report["heldout_episodes"])
    chunks = ChunkWindows(columns["action"], window_starts(firsts[heldout], lengths[heldout], H), H).take(slice(None))
    assert len(chunks) == report["num_heldout_chunks"]
    decoded, info = tokenizer.decode(tokenizer.encode(chunks), return_info=True)
    assert info.repaired_chunks == 0
    error = decoded - chunks
    np.testing.assert_allclose(np.sqrt((error**2).mean(axis=(0, 1))), report["rmse"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.abs(error).max(axis=(0, 1)), report["max_abs_error"], rtol=1e-9, atol=1e-12)
    # The gripper is exactly +-1: reconstructed to well within its gap of 2.
    assert np.all(np.abs(error[..., 6]) < 0.2)


# -- synthetic chunks with known structure ---------------------------------------------------
def test_chunks_made_of_integer_coefficients_round_trip_exactly(smooth_tokenizer):
    rng = np.random.default_rng(3)
    low, high = smooth_tokenizer.min_token, smooth_tokenizer.max_token
    coefficients = np.zeros((200, H, D))
    coefficients[:, :3] = rng.integers(low, high + 1, (200, 3, D))  # energy in the low frequencies
    chunks = idct(coefficients / smooth_tokenizer.scale, type=2, norm="ortho", axis=1)
    ids, info = smooth_tokenizer.encode(chunks, return_info=True)
    assert info.clamped_coefficients == 0
    decoded = smooth_tokenizer.decode(ids, H, D)
    np.testing.assert_allclose(decoded, chunks, atol=1e-12)
    quantized, _ = smooth_tokenizer.quantize(chunks)
    np.testing.assert_array_equal(quantized.reshape(200, H, D), coefficients)  # frequency-major
    # Zero high frequencies are what BPE merges: far fewer tokens than coefficients.
    assert np.mean([len(i) for i in ids]) < H * D / 3


def test_smooth_round_trip_error_is_bounded_by_the_quantisation_step(smooth_tokenizer):
    chunks = smooth_windows(frames=3000, seed=7).take(slice(None))  # unseen trajectory
    decoded, info = smooth_tokenizer.decode(smooth_tokenizer.encode(chunks), return_info=True)
    assert info.repaired_chunks == 0
    # Each coefficient is off by at most 0.5 / scale; the orthonormal inverse DCT spreads that to
    # at most sqrt(H) * 0.5 / scale per value (norm "none": the original units).
    assert np.abs(decoded - chunks).max() <= 0.5 * np.sqrt(H) / smooth_tokenizer.scale + 1e-12


def test_normalisations_round_trip_in_original_units():
    windows = smooth_windows(frames=2000)
    windows = ChunkWindows(windows.values * [1, 10, 100, 0.01] + [0, 5, -50, 3], windows.starts, H)
    chunks = windows.take(slice(None))
    for norm in ("quantile", "meanstd", "minmax"):
        tokenizer = FastActionTokenizer.fit(windows, vocab_size=1024, norm=norm)
        error = np.abs(tokenizer.decode(tokenizer.encode(chunks)) - chunks).max(axis=(0, 1))
        bound = 0.5 * np.sqrt(H) / tokenizer.scale * tokenizer.normalizer.half_range
        if norm == "quantile":  # values beyond the 1st / 99th percentiles are clipped to them
            low, high = (np.asarray(tokenizer.normalizer.stats[k]) for k in ("q01", "q99"))
            bound += np.abs(chunks - np.clip(chunks, low, high)).max(axis=(0, 1))
        assert np.all(error <= bound + 1e-9), (norm, error, bound)
        assert np.all(error > 0)


def test_vocabulary_too_small_names_the_smallest_that_works():
    windows = smooth_windows(frames=1500)
    with pytest.raises(VocabularyTooSmallError, match=r"smallest vocabulary that works is (\d+)") as caught:
        FastActionTokenizer.fit(windows, vocab_size=20, norm="none")
    smallest = caught.value.smallest
    tokenizer = FastActionTokenizer.fit(windows, vocab_size=smallest, norm="none")  # no room for merges: still works
    assert tokenizer.trained_vocab_size == smallest == tokenizer.max_token - tokenizer.min_token + 1
    chunks = windows.take(slice(0, 50))
    ids = tokenizer.encode(chunks)
    assert all(len(i) == H * D for i in ids)
    assert np.abs(tokenizer.decode(ids) - chunks).max() <= 0.5 * np.sqrt(H) / tokenizer.scale + 1e-12


def test_out_of_range_coefficients_are_clamped_and_counted(smooth_tokenizer):
    chunks = smooth_windows(frames=500, seed=5).take(slice(None))
    chunks[:10] *= 4  # far outside the fitted range
    quantized, clamped = smooth_tokenizer.quantize(chunks)
    assert quantized.min() >= smooth_tokenizer.min_token and quantized.max() <= smooth_tokenizer.max_token
    ids, info = smooth_tokenizer.encode(chunks, return_info=True)
    assert info.clamped_coefficients == clamped > 0
    assert info.clamped_fraction == clamped / chunks.size
    coefficients, decode_info = smooth_tokenizer.coefficients_from_tokens(ids)
    assert decode_info.repaired_chunks == 0
    np.testing.assert_array_equal(coefficients, quantized)  # clamped values survive BPE intact


# -- relaxed decoding -------------------------------------------------------------------------
def test_decoding_truncated_padded_and_garbage_token_lists_never_raises(smooth_tokenizer):
    tok = smooth_tokenizer
    chunks = smooth_windows(frames=200, seed=9).take(slice(0, 6))
    ids = tok.encode(chunks)
    exact, _ = tok.coefficients_from_tokens(ids)
    rng = np.random.default_rng(0)
    token_lists = [
        ids[0][: len(ids[0]) // 2],  # truncated
        ids[1] + ids[2],  # too long
        [-1, tok.vocab_size + 5, 10**30, None, 2.5] + ids[3],  # garbage around a real chunk
        [],  # nothing
        rng.integers(-50, 2 * tok.vocab_size, 40).tolist(),  # random ids
        list(range(tok.trained_vocab_size)),  # every token once
    ]
    decoded, info = tok.decode(token_lists, return_info=True)
    assert decoded.shape == (6, H, D) and np.isfinite(decoded).all()
    assert info.repaired.tolist() == [True, True, True, True, True, True]
    assert info.unknown_ids >= 5 and info.padded_chunks >= 2 and info.cut_chunks >= 2
    coefficients, _ = tok.coefficients_from_tokens(token_lists)
    truncated_len = H * D - tok.coefficients_from_tokens([ids[0][: len(ids[0]) // 2]])[1].padded_coefficients
    assert 0 < truncated_len < H * D
    np.testing.assert_array_equal(coefficients[0, :truncated_len], exact[0, :truncated_len])
    assert not coefficients[0, truncated_len:].any()  # missing high frequencies are zero
    np.testing.assert_array_equal(coefficients[1], exact[1])  # the extra chunk is cut
    np.testing.assert_array_equal(coefficients[2], exact[3])  # unknown ids dropped
    assert not coefficients[3].any()
    assert coefficients.min() >= tok.min_token and coefficients.max() <= tok.max_token


def test_decoding_accepts_arrays_and_tensors(smooth_tokenizer):
    import torch

    chunks = smooth_windows(frames=100, seed=2).take(slice(0, 3))
    ids = smooth_tokenizer.encode(chunks)
    width = max(map(len, ids))
    padded = np.full((3, width), -1)  # -1 pads: unknown ids, dropped
    for row, i in zip(padded, ids):
        row[: len(i)] = i
    expected = smooth_tokenizer.decode(ids)
    np.testing.assert_allclose(smooth_tokenizer.decode(padded), expected)
    np.testing.assert_allclose(smooth_tokenizer.decode(torch.as_tensor(padded)), expected)
    with pytest.raises(ValueError, match="horizon 10 and dim 4"):
        smooth_tokenizer.decode(ids, horizon=12, dim=4)


def test_every_token_decodes_to_whole_coefficients(smooth_tokenizer):
    """No token string holds a character outside the coefficient alphabet (no U+FFFD, no
    surrogates, no half coefficients), so any id decodes to in-range values."""
    alphabet = smooth_tokenizer.max_token - smooth_tokenizer.min_token + 1
    for string in smooth_tokenizer.bpe.get_vocab():
        points = [ord(c) for c in string]
        assert all(CODE_POINT_BASE <= p < CODE_POINT_BASE + alphabet for p in points), string
    assert smooth_tokenizer.bpe.pre_tokenizer is None and smooth_tokenizer.bpe.normalizer is None


def test_saved_tokenizer_reloads_identical(smooth_tokenizer, tmp_path):
    smooth_tokenizer.save(tmp_path / "tok")
    loaded = FastActionTokenizer.load(tmp_path / "tok")
    chunks = smooth_windows(frames=800, seed=11).take(slice(None))
    ids = smooth_tokenizer.encode(chunks)
    assert loaded.encode(chunks) == ids
    np.testing.assert_array_equal(loaded.decode(ids), smooth_tokenizer.decode(ids))
    assert loaded.processor_config() == smooth_tokenizer.processor_config()
    with pytest.raises(FileNotFoundError, match="processor_config.json"):
        FastActionTokenizer.load(tmp_path)


def test_fitting_is_reproducible():
    windows = smooth_windows(frames=3000)
    first = FastActionTokenizer.fit(windows, vocab_size=400, bpe_max_chunks=1000, seed=4)
    second = FastActionTokenizer.fit(windows, vocab_size=400, bpe_max_chunks=1000, seed=4)
    assert first.bpe.to_str() == second.bpe.to_str()
    assert first.fitting["num_bpe_chunks"] == 1000 and first.fitting["num_fit_chunks"] == len(windows)


def test_encode_rejects_wrong_shapes_and_non_finite_values(smooth_tokenizer):
    with pytest.raises(ValueError, match=r"expected chunks \[N, 10, 4\]"):
        smooth_tokenizer.encode(np.zeros((2, 10, 3)))
    chunks = np.zeros((3, H, D))
    chunks[2, 4, 1] = np.inf
    with pytest.raises(ValueError, match="chunk 2 has a non-finite value at step 4, dimension 1"):
        smooth_tokenizer.encode(chunks)


# -- chunking ---------------------------------------------------------------------------------
def test_windows_stay_inside_episodes_and_relative_dims_subtract_the_first_state():
    episode_index = np.repeat([0, 1, 2], [12, 5, 11])
    ids, firsts, lengths = episode_bounds(episode_index)
    assert ids.tolist() == [0, 1, 2] and firsts.tolist() == [0, 12, 17] and lengths.tolist() == [12, 5, 11]
    starts = window_starts(firsts, lengths, horizon=10)
    assert starts.tolist() == [0, 1, 2, 17, 18]  # the 5-frame episode gives none
    assert window_starts(firsts, lengths, horizon=4, stride=4).tolist() == [0, 4, 8, 12, 17, 21]
    values = np.arange(28.0)[:, None] * [1, 1]
    offsets = np.zeros_like(values)
    offsets[:, 0] = 100 + np.arange(28.0)
    chunk = ChunkWindows(values, starts, 10, offsets).take(np.array([3]))[0]
    np.testing.assert_array_equal(chunk[:, 1], np.arange(17, 27))
    np.testing.assert_array_equal(chunk[:, 0], np.arange(17, 27) - 117)


def test_parse_index_list():
    assert parse_index_list("0:3,6") == [0, 1, 2, 6]
    with pytest.raises(FitFastInputError, match="--dims 'a:b'"):
        parse_index_list("a:b")


# -- the stage on small datasets, and bad input ------------------------------------------------
def test_stage_with_dims_relative_dims_and_short_episodes(vector_dataset, tmp_path):
    config = FitFastConfig(dataset=vector_dataset, out=tmp_path / "fast", horizon=H, dims=[0, 2], relative_dims=[0, 2], holdout=0.2, seed=1)
    report = FitFastStage(config).run().report
    assert report["episodes"] == {"total": 6, "fit": 4, "heldout": 1, "skipped_short": 1}
    assert report["action_names"] == ["x", "z"] and report["decode_failures"] == 0
    tokenizer = FastActionTokenizer.load(tmp_path / "fast")
    assert tokenizer.action_dim == 2 and tokenizer.fitting["relative_dims"] == [0, 2]
    # Relative chunks are the action's small wiggle around the first state, not the -2..2 offsets.
    assert np.all(np.abs(tokenizer.normalizer.center) < 0.2)

    again = FitFastStage(config).run().report  # same seed, same folder: replaced, same result
    assert again["rmse"] == report["rmse"] and again["tokens_per_chunk"] == report["tokens_per_chunk"]
    assert not (tmp_path / "fast.dvla-partial").exists()


def test_max_chunks_samples_fit_and_heldout_together(vector_dataset, tmp_path):
    report = FitFastStage(FitFastConfig(dataset=vector_dataset, out=tmp_path / "fast", max_chunks=100, holdout=0.2)).run().report
    assert report["num_fit_chunks"] + report["num_heldout_chunks"] == 100
    assert report["num_heldout_chunks"] > 0


def test_bad_settings_and_inputs_are_clear_errors(vector_dataset, tmp_path):
    def fit(**kwargs):
        return FitFastStage(FitFastConfig(dataset=kwargs.pop("dataset", vector_dataset), out=tmp_path / "o", **kwargs)).run()

    with pytest.raises(FitFastInputError, match="--horizon 500 is longer than every episode .the longest has 90 frames"):
        fit(horizon=500)
    with pytest.raises(FitFastInputError, match=r"--relative-dims \[1\] are not among the encoded --dims \[0, 2\]"):
        fit(dims=[0, 2], relative_dims=[1])
    with pytest.raises(FitFastInputError, match=r"--dims \[3\] outside the 3 dimensions"):
        fit(dims=[3])
    with pytest.raises(FitFastInputError, match="--norm 'zscore'"):
        fit(norm="zscore")
    with pytest.raises(FitFastInputError, match="not a LeRobot dataset"):
        fit(dataset=tmp_path)
    with pytest.raises(FitFastInputError, match="no feature 'joints'; the dataset has action, episode_index, frame_index, index, observation.state"):
        fit(action_feature="joints")
    assert not (tmp_path / "o").exists()


def test_dataset_without_action_or_with_nan_names_the_problem(tmp_path):
    t = np.linspace(0, 1, 30)[:, None]
    no_action = write_vector_dataset(tmp_path / "no_action", [{"observation.state": np.hstack([t, t]).astype(np.float32)}], {"observation.state": ["a", "b"]})
    with pytest.raises(FitFastInputError, match=r"no feature 'action'; the dataset has episode_index, frame_index, index, observation.state, task_index, timestamp"):
        FitFastStage(FitFastConfig(dataset=no_action, out=tmp_path / "o")).run()

    actions = [np.hstack([t, t]).astype(np.float32) for _ in range(3)]
    actions[2][17, 1] = np.nan
    with_nan = write_vector_dataset(tmp_path / "nan", [{"action": a} for a in actions], {"action": ["a", "b"]})
    with pytest.raises(FitFastInputError, match=r"action\[1\] is nan at episode 2, frame 17"):
        FitFastStage(FitFastConfig(dataset=with_nan, out=tmp_path / "o")).run()


def test_cli_prints_the_report_and_where_the_files_went(vector_dataset, tmp_path):
    def cli(*args):
        code = "import sys; from dvla_data.cli import main; sys.argv[0] = 'dvla-data'; main()"
        return subprocess.run([sys.executable, "-c", code, "fit-fast", *map(str, args)], capture_output=True, text=True, env={**os.environ, "COLUMNS": "160"})

    result = cli(vector_dataset, "--out", tmp_path / "fast", "--horizon", "8", "--dims", "0:2", "--holdout", "0.2")
    assert result.returncode == 0, result.stderr
    for text in ("compression ratio", "tokens per chunk", "decode failures", "RMSE", "report.json", "report.png", "tokenizer.json"):
        assert text in result.stderr
    report = json.loads((tmp_path / "fast" / "report.json").read_text())
    assert report["settings"]["dims"] == [0, 1] and report["settings"]["horizon"] == 8

    too_small = cli(vector_dataset, "--out", tmp_path / "x", "--vocab-size", "3", "--norm", "none")
    assert too_small.returncode == 2 and "smallest vocabulary that works is" in too_small.stderr
    assert not (tmp_path / "x").exists()


def test_report_schema_rejects_a_broken_report(vector_dataset, tmp_path):
    report = FitFastStage(FitFastConfig(dataset=vector_dataset, out=tmp_path / "fast", holdout=0.2)).run().report
    broken = {k: v for k, v in report.items() if k != "decode_failures"}
    with pytest.raises(jsonschema.ValidationError, match="'decode_failures' is a required property"):
        validate_report(broken, "fast_report")
    with pytest.raises(jsonschema.ValidationError):
        validate_report({**report, "clamped_fraction": 1.5}, "fast_report")
