"""`dvla fit-image-tokenizer`, `dvla train`, `dvla eval` on the regenerated LIBERO fixture.

The pipeline runs for real: regenerate (session fixture) -> subgoals C=5 -> annotate (heuristic)
-> fit-fast -> fit-image-tokenizer -> train a tiny model -> eval. Images are tokenized at 32x32
(4x4 tokens) here so that training fits a test's time; the reconstruction test uses the
default 256x256 -> 16x16 grid.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dvla_data.reports import validate_report
from dvla_data.train.cli import app

TINY_CONFIG = """
model: {d_model: 64, n_layers: 2, n_heads: 4, mlp_ratio: 4, dropout: 0.0}
data: {frame_stride: 20, holdout: 0.0}
train: {steps: 300, batch_size: 16, lr: 3.0e-3, min_lr: 3.0e-4, warmup_steps: 20, log_every: 20, checkpoint_every: 100}
decode: {steps: 8}
"""
REPORT_KEYS = {
    "action_rmse", "action_token_accuracy", "reasoning_exact_match", "subgoal_token_accuracy", "decode_repairs",
    "actions_per_second_full", "actions_per_second_prefix_cache", "speedup",
}


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    # Tiny models on a shared 2-core machine: one thread is several times faster than two.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def dvla(*args: str):
    result = CliRunner().invoke(app, [str(a) for a in args])
    if result.exception and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("train")


@pytest.fixture(scope="module")
def cot_dataset(libero_dataset, work) -> Path:
    """The fixture with subgoals (C = 5) and heuristic reasoning."""
    from dvla_data.stages.annotate import AnnotateConfig, AnnotateStage
    from dvla_data.stages.subgoals import SubgoalConfig, SubgoalStage

    root = work / "dataset"
    shutil.copytree(libero_dataset, root)
    SubgoalStage(SubgoalConfig(dataset=root, chunk=5)).run()
    assert AnnotateStage(AnnotateConfig(dataset=root, labeler="heuristic")).run().ok
    return root


@pytest.fixture(scope="module")
def fast_dir(cot_dataset, work) -> Path:
    from dvla_data.stages.fit_fast import FitFastConfig, FitFastStage

    return FitFastStage(FitFastConfig(dataset=cot_dataset, out=work / "fast", horizon=5, vocab_size=256)).run().out


@pytest.fixture(scope="module")
def image_dir(cot_dataset, work) -> Path:
    out = work / "image_tokenizer"
    result = dvla("fit-image-tokenizer", cot_dataset, "--out", out, "--image-size", 32, "--patch-size", 8,
                  "--codebook-size", 128, "--max-frames", 100, "--iterations", 8)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def config_file(work) -> Path:
    path = work / "tiny_test.yaml"
    path.write_text(TINY_CONFIG)
    return path


@pytest.fixture(scope="module")
def trained_run(cot_dataset, fast_dir, image_dir, config_file, work) -> Path:
    run = work / "run"
    result = dvla("train", cot_dataset, "--fast", fast_dir, "--image-tokenizer", image_dir, "--out", run, "--config", config_file)
    assert result.exit_code == 0, result.output
    assert str(run) in result.output
    return run


def test_help_lists_the_commands():
    result = dvla("--help")
    for command in ("fit-image-tokenizer", "train", "eval"):
        assert command in result.output


def test_tiny_model_overfits_and_reproduces_its_training_samples(trained_run, cot_dataset):
    log = [json.loads(line) for line in (trained_run / "train_log.jsonl").read_text().splitlines()]
    assert [line["step"] for line in log] == [1, *range(20, 301, 20)]
    assert log[-1]["loss"] < 0.2 * log[0]["loss"], log

    result = dvla("eval", trained_run, "--dataset", cot_dataset, "--frame-stride", 20, "--speed-samples", 2)
    assert result.exit_code == 0, result.output
    report_path = trained_run / "eval" / "report.json"
    assert str(report_path) in result.output
    report = json.loads(report_path.read_text())
    validate_report(report, "train_eval_report")
    assert REPORT_KEYS <= set(report)
    config = json.loads((trained_run / "config.json").read_text())
    assert report["split"] == "train" and report["samples"] == config["samples"]
    # Inference from the prefix alone gives back what the model was trained on.
    assert report["action_token_accuracy"] >= 0.9
    assert report["subgoal_token_accuracy"] >= 0.9
    assert report["reasoning_exact_match"] >= 0.9
    assert len(report["action_rmse"]) == 7 and max(report["action_rmse"]) < 0.5
    assert report["decode_repairs"] <= 2
    assert report["actions_per_second_full"] > 0 and report["actions_per_second_prefix_cache"] > 0
    assert Path(report["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_prefix_cache_decoding_equals_decoding_without_cache():
    from dvla_data.train.model import FULL, PREFIX, PREFIX_CACHE, DiffusionTransformer, ModelConfig, decode, prefix_attention_mask
    from dvla_data.train.policy import slot_vocab
    from dvla_data.train.sequence import FIXED, Layout
    from dvla_data.train.vocab import MASK, Vocabulary

    layout = Layout(cameras=("a", "b"), image_tokens=16, instruction_len=6, state_dim=8, subgoal=True, reasoning_len=6, action_len=12)
    vocab = Vocabulary(text=50, state=256, image=64, action=128)
    torch.manual_seed(0)
    model = DiffusionTransformer(ModelConfig(vocab_size=vocab.size, max_len=layout.length, d_model=32, n_layers=2, n_heads=4)).double().eval()
    prefix = torch.randint(8, vocab.size, (3, layout.prefix_len))
    template = torch.from_numpy(layout.response_template())
    slots = slot_vocab(layout, vocab, torch.device("cpu"))

    # The cached prefix is what the prefix-masked forward computes for the prefix, whatever the response.
    response = torch.randint(8, vocab.size, (3, layout.response_len))
    mask = prefix_attention_mask(layout.prefix_len, layout.length)
    with torch.no_grad():
        masked = model(torch.cat([prefix, response], 1), mask)[:, : layout.prefix_len]
        other = model(torch.cat([prefix, torch.flip(response, [1])], 1), mask)[:, : layout.prefix_len]
        full = model(torch.cat([prefix, response], 1))[:, : layout.prefix_len]
        cache = model.prefix_cache(prefix)
        alone = model.embed(prefix, torch.arange(layout.prefix_len))
        for block in model.blocks:
            alone, _ = block(alone)
    assert torch.equal(masked, other)
    assert torch.allclose(masked, alone, atol=1e-12) and not torch.allclose(masked, full, atol=1e-6)
    assert len(cache) == 2 and cache[0][0].shape == (3, 4, layout.prefix_len, 8)

    uncached = decode(model, prefix, template, slots, steps=5, mode=PREFIX)
    cached = decode(model, prefix, template, slots, steps=5, mode=PREFIX_CACHE)
    assert torch.equal(uncached, cached)
    assert not (cached == MASK).any()
    fixed = torch.from_numpy(layout.response_slots() == FIXED)
    assert torch.equal(cached[:, fixed], template[fixed].expand(3, -1))
    allowed = layout.slot_vocab_mask(vocab)[torch.from_numpy(layout.response_slots())]
    assert allowed.gather(1, cached.T).all()

    # dLLM-Cache-style refresh: approximate, but a complete, well-typed response.
    refreshed = decode(model, prefix, template, slots, steps=5, mode=PREFIX_CACHE, refresh_every=3)
    assert not (refreshed == MASK).any() and allowed.gather(1, refreshed.T).all()
    assert decode(model, prefix, template, slots, steps=5, mode=FULL).shape == cached.shape


def test_sequence_layout_round_trip_and_relaxed_action_slot():
    from dvla_data.train.sequence import ACTION_SLOT, Layout
    from dvla_data.train.vocab import ACTION, EOA, PAD, Vocabulary

    layout = Layout(cameras=("a",), image_tokens=4, instruction_len=3, state_dim=2, subgoal=True, reasoning_len=4, action_len=6)
    vocab = Vocabulary(text=20, state=256, image=10, action=30)
    prefix = layout.prefix(vocab, [np.array([1, 2, 3, 4])], [5, 6], np.array([0, 255]))
    response, cut = layout.response(vocab, np.array([9, 8, 7, 6]), [1, 2], [3, 4, 5])
    assert len(prefix) == layout.prefix_len and len(response) == layout.response_len and not cut
    parsed = layout.parse(vocab, response)
    assert parsed.subgoal.tolist() == [9, 8, 7, 6] and parsed.reasoning_ids == [1, 2]
    assert parsed.action_ids == [3, 4, 5] and not parsed.structure_repaired

    broken = response.copy()
    slot = layout.response_span(ACTION_SLOT)
    broken[slot] = [vocab.offset(ACTION) + 3, vocab.offset(ACTION) + 4, PAD, vocab.offset(ACTION) + 5, EOA, PAD]
    parsed = layout.parse(vocab, broken)
    assert parsed.action_ids == [3, 4] and parsed.structure_repaired
    _, cut = layout.response(vocab, np.array([0, 0, 0, 0]), [1], list(range(10)))
    assert cut


def test_relative_fast_dimensions_are_encoded_from_the_observed_state(cot_dataset, work):
    from dvla_data.stages.fit_fast import FitFastConfig, FitFastStage
    from dvla_data.train.config import DataSection
    from dvla_data.train.data import ActionCoding, DatasetInputError, read_columns
    from dvla_data.train.image_tokenizer import FrameReader

    data = DataSection()
    columns = read_columns(cot_dataset, data, FrameReader(cot_dataset))
    relative = FitFastStage(FitFastConfig(dataset=cot_dataset, out=work / "fast_relative", horizon=5, vocab_size=256, relative_dims=[0, 1, 2])).run()
    coding = ActionCoding.of(relative.tokenizer, columns, data)
    assert coding.relative_dims == (0, 1, 2)
    rows = np.arange(0, 120, 10)
    chunks = np.stack([columns.action_chunk(r, 5) for r in rows])
    encoded = coding.to_encoded(chunks, columns.state[rows])
    assert np.allclose(encoded[:, :, :3], chunks[:, :, :3] - columns.state[rows][:, None, :3])
    assert np.array_equal(encoded[:, :, 3:], chunks[:, :, 3:])
    assert np.allclose(coding.to_actions(encoded, columns.state[rows]), chunks)

    subset = FitFastStage(FitFastConfig(dataset=cot_dataset, out=work / "fast_subset", horizon=5, vocab_size=256, dims=[0, 1, 2])).run()
    with pytest.raises(DatasetInputError, match="must predict every dimension"):
        ActionCoding.of(subset.tokenizer, columns, data)


def test_image_tokenizer_reconstructs_frames_recognisably(libero_dataset, tmp_path):
    from dvla_data.train.image_tokenizer import FitImageTokenizerConfig, FitImageTokenizerStage, FrameReader, load_image_tokenizer, psnr

    config = FitImageTokenizerConfig(dataset=libero_dataset, out=tmp_path / "image", codebook_size=256, max_frames=24,
                                     max_patches=20_000, iterations=8, holdout=0.25)
    outcome = FitImageTokenizerStage(config).run()
    assert outcome.report["psnr_on"] == "held-out frames" and outcome.report["psnr_db"] > 22

    frame = FrameReader(libero_dataset).frames(300, ["observation.images.image"])["observation.images.image"]
    tokenizer = load_image_tokenizer(outcome.out)
    tokens = tokenizer.encode(frame[None])
    assert tokens.shape == (1, 256) and tokenizer.num_tokens == 256
    assert np.array_equal(tokens, outcome.tokenizer.encode(frame[None]))
    reconstruction = tokenizer.decode(tokens)[0]
    flat = np.broadcast_to(frame.mean(axis=(0, 1)), frame.shape)
    assert psnr(reconstruction, frame) > 22
    assert psnr(reconstruction, frame) > psnr(flat, frame) + 8


def test_training_is_seeded_and_an_interrupted_run_resumes_exactly(cot_dataset, fast_dir, image_dir, work):
    from safetensors.torch import load_file

    from dvla_data.train.trainer import TrainConfig, TrainStage

    config_path = work / "resume.yaml"
    config_path.write_text(TINY_CONFIG.replace("steps: 300", "steps: 12").replace("log_every: 20, checkpoint_every: 100", "log_every: 2, checkpoint_every: 4"))

    def train(out: Path, resume: bool = False, on_step=None):
        config = TrainConfig(dataset=cot_dataset, fast=fast_dir, image_tokenizer=image_dir, out=out, config=config_path, resume=resume)
        return TrainStage(config, on_step=on_step).run()

    straight = train(work / "straight")

    class Interrupted(Exception):
        pass

    def interrupt(step: int, loss: float) -> None:
        if step == 6:
            raise Interrupted

    with pytest.raises(Interrupted):
        train(work / "interrupted", on_step=interrupt)
    resumed = train(work / "interrupted", resume=True)
    assert resumed.resumed_from == 4 and resumed.steps == 12

    def losses(run: Path):
        return [(line["step"], line["loss"]) for line in map(json.loads, (run / "train_log.jsonl").read_text().splitlines())]

    assert losses(work / "straight") == losses(work / "interrupted")
    assert len(losses(work / "straight")) == 7
    a = load_file(str(work / "straight" / "checkpoint" / "model.safetensors"))
    b = load_file(str(work / "interrupted" / "checkpoint" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert straight.last_loss == resumed.last_loss


def test_train_input_errors_name_what_is_missing(libero_dataset, cot_dataset, fast_dir, image_dir, config_file, trained_run, work):
    result = dvla("train", libero_dataset, "--fast", fast_dir, "--image-tokenizer", image_dir, "--out", work / "no_cot", "--config", config_file)
    assert result.exit_code == 2
    assert "subgoal_index" in result.output and "dvla-data subgoals" in result.output

    result = dvla("train", cot_dataset, "--fast", fast_dir, "--image-tokenizer", image_dir, "--out", trained_run, "--config", config_file)
    assert result.exit_code == 2 and "--resume" in result.output

    bad = work / "bad.yaml"
    bad.write_text("train: {stpes: 3}\n")
    result = dvla("train", cot_dataset, "--fast", fast_dir, "--image-tokenizer", image_dir, "--out", work / "bad_run", "--config", bad)
    assert result.exit_code == 2 and "stpes" in result.output

    result = dvla("eval", work / "nothing_here", "--dataset", cot_dataset)
    assert result.exit_code == 2 and "not a training run" in result.output


def test_vanilla_policy_with_full_attention_needs_no_cot_features(libero_dataset, fast_dir, image_dir, work):
    config = work / "vanilla.yaml"
    config.write_text(TINY_CONFIG.replace("frame_stride: 20", "subgoal: false, reasoning: false, frame_stride: 40").replace("steps: 300", "steps: 5"))
    run = work / "vanilla"
    result = dvla("train", libero_dataset, "--fast", fast_dir, "--image-tokenizer", image_dir, "--out", run, "--config", config, "--no-prefix-mask")
    assert result.exit_code == 0, result.output
    record = json.loads((run / "config.json").read_text())
    assert record["config"]["train"]["prefix_mask"] is False
    assert not record["layout"]["subgoal"] and record["layout"]["reasoning_len"] == 0

    result = dvla("eval", run, "--dataset", libero_dataset, "--episodes", "0,2", "--max-samples", 4, "--speed-samples", 1)
    assert result.exit_code == 0, result.output
    report = json.loads((run / "eval" / "report.json").read_text())
    assert report["split"] == "given" and report["episodes"] == [0, 2] and report["samples"] == 4
    assert report["subgoal_token_accuracy"] is None and report["reasoning_exact_match"] is None
    assert report["action_token_accuracy"] is not None


@pytest.mark.slow
def test_closed_loop_runs_a_libero_episode(trained_run, libero_assets):
    import av

    result = dvla("eval", trained_run, "--sim", "libero", "--suite", "libero_object", "--tasks", "0", "--episodes", 1,
                  "--max-steps", 15, "--speed-samples", 1, "--libero-assets", libero_assets)
    assert result.exit_code == 0, result.output
    report = json.loads((trained_run / "eval" / "report.json").read_text())
    validate_report(report, "train_eval_report")
    (task,) = report["closed_loop"]["tasks"]
    assert set(report["success_rate"]) == {task["instruction"]}
    (episode,) = task["episodes"]
    assert episode["steps"] == 15 or episode["success"]
    with av.open(episode["video"]) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == episode["steps"] + 1 and frames[0].shape == (256, 256, 3)
