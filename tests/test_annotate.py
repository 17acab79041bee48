"""`dvla-data annotate`: labelers against a real local OpenAI-compatible server, the heuristic
labeler on the regenerated LIBERO fixture, the cache, replay, plugins and the command line."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from typer.testing import CliRunner

from dvla_data import lerobot_io
from dvla_data.cli import app
from dvla_data.labelers import LabelerOptions, SegmentRequest, available_labelers, create_labeler
from dvla_data.labelers.heuristic import PHASE_ORDER, parse_instruction
from dvla_data.labelers.openai import extract_json_object, parse_retry_after
from dvla_data.reports import validate_report
from dvla_data.stages.annotate import AnnotateConfig, AnnotateStage, split_segments
from tests.fake_vlm_server import FakeVLMServer

FPS = 10
EPISODE_LENGTHS = (25, 31, 12, 40)  # at 1 s segments: 3 + 4 + 2 + 4 = 13 segments
SEGMENTS = 13
TASKS = ("pick up the ketchup and place it in the basket", "put the black bowl on the plate")
STATE_NAMES = ["eef_pos_x", "eef_pos_y", "eef_pos_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z", "gripper_qpos_left", "gripper_qpos_right"]


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    """4 short episodes at 10 fps with two small cameras, written through lerobot_io."""
    root = tmp_path_factory.mktemp("annotate") / "small"
    spec = lerobot_io.DatasetSpec(
        fps=FPS,
        features={
            "observation.images.image": lerobot_io.video_feature(64, 64),
            "observation.images.wrist_image": lerobot_io.video_feature(48, 48),
            "observation.state": lerobot_io.vector_feature(STATE_NAMES),
            "action": lerobot_io.vector_feature(["x", "y", "z", "roll", "pitch", "yaw", "gripper"]),
        },
    )
    rng = np.random.default_rng(0)

    def episodes():
        for e, length in enumerate(EPISODE_LENGTHS):
            t = np.arange(length)
            top = np.zeros((length, 64, 64, 3), np.uint8)
            top[..., 0] = (t[:, None, None] * 9) % 256
            top[..., 1] = np.linspace(0, 255, 64, dtype=np.uint8)[None, None, :]
            top[..., 2] = 60 * e
            wrist = rng.integers(0, 255, (length, 48, 48, 3), dtype=np.uint8)
            action = np.zeros((length, 7), np.float32)
            action[:, -1] = np.where((t > length // 3) & (t < 2 * length // 3), 1.0, -1.0)
            yield {
                "observation.images.image": top,
                "observation.images.wrist_image": wrist,
                "observation.state": rng.normal(size=(length, 8)).astype(np.float32),
                "action": action,
            }, TASKS[e % 2]

    lerobot_io.write_dataset(root, spec, episodes())
    return root


@pytest.fixture
def dataset(tmp_path, small_dataset) -> Path:
    return Path(shutil.copytree(small_dataset, tmp_path / "ds"))


@pytest.fixture
def server():
    with FakeVLMServer() as running:
        yield running


def openai_config(dataset: Path, server: FakeVLMServer, **overrides) -> AnnotateConfig:
    settings = dict(
        dataset=dataset,
        labeler="openai",
        base_url=overrides.pop("base_url", None) or server.base_url,
        model="fake-vlm",
        segment_seconds=1.0,
        frames_per_segment=3,
        cache_dir=dataset.parent / "cache",
        timeout_s=5.0,
        backoff_s=0.05,
        concurrency=2,
    )
    settings.update(overrides)
    return AnnotateConfig(**settings)


def annotations_of(root: Path) -> list[dict]:
    lines = (root / "meta" / "dvla" / "annotations.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def labels(records: list[dict]) -> list[tuple]:
    """What a run decided, without how (cache hits, latency, attempts)."""
    return [(r["episode_index"], r["start_frame"], r["end_frame"], r["start_time"], r["end_time"], r["status"], r["text"]) for r in records]


def language_columns(root: Path) -> tuple[list[str], list[list[dict]], np.ndarray]:
    data = lerobot_io.load_dataset(root).hf_dataset
    return list(data["reasoning"]), list(data["language_persistent"]), np.asarray(data["timestamp"])


def check_language_columns(root: Path, records: list[dict]) -> None:
    """lerobot reads both columns, and its own resolver agrees with `reasoning` on every frame."""
    from lerobot.datasets.language_render import active_at

    dataset = lerobot_io.load_dataset(root)
    assert {"reasoning", "language_persistent"} <= set(dataset.features)
    assert dataset.features["language_persistent"]["dtype"] == "language"
    data = dataset.hf_dataset
    by_episode = {}
    for r in records:
        by_episode.setdefault(r["episode_index"], []).append(r)
    for episode, reasoning, rows, timestamp, frame in zip(data["episode_index"], data["reasoning"], data["language_persistent"], data["timestamp"], data["frame_index"]):
        episode, frame = int(episode), int(frame)
        expected = [{"role": "assistant", "content": r["text"], "style": "subtask", "timestamp": np.float32(r["start_time"]), "camera": None, "tool_calls": None} for r in by_episode[episode]]
        assert rows == expected
        segment = next(r for r in by_episode[episode] if r["start_frame"] <= frame < r["end_frame"])
        assert reasoning == segment["text"]
        assert active_at(float(timestamp), persistent=rows, style="subtask")["content"] == reasoning
    item = dataset[0]  # through __getitem__ (videos decoded) as a trainer reads it
    assert item["reasoning"] == by_episode[0][0]["text"]


# -- segments ---------------------------------------------------------------------------------
def test_segments_cover_the_episode_and_keep_the_short_last_one():
    timestamps = np.arange(31) / FPS
    segments = split_segments(7, timestamps, FPS, segment_seconds=1.0, frames_per_segment=4)
    assert [(s.start_frame, s.end_frame) for s in segments] == [(0, 10), (10, 20), (20, 30), (30, 31)]
    assert [s.segment_count for s in segments] == [4] * 4 and segments[0].episode_index == 7
    assert segments[0].frame_indices == (0, 3, 6, 9) and segments[-1].frame_indices == (30,)
    assert segments[1].start_time == pytest.approx(1.0) and segments[1].end_time == pytest.approx(2.0)
    assert segments[-1].end_time == pytest.approx(3.1)
    assert [s.start_frame for s in split_segments(0, np.arange(127) / 20, 20, 3.0, 4)] == [0, 60, 120]


# -- the openai labeler against the local server ------------------------------------------------
def test_openai_labeler_writes_reasoning_and_language_columns_that_lerobot_loads(tmp_path, dataset, server, monkeypatch):
    monkeypatch.setenv("FAKE_VLM_KEY", "sk-test-123")
    server.latency_s = 0.1
    out = tmp_path / "annotated"
    outcome = AnnotateStage(openai_config(dataset, server, out=out, api_key_env="FAKE_VLM_KEY", concurrency=3)).run()

    assert outcome.ok and outcome.out == out
    records = annotations_of(out)
    assert len(records) == SEGMENTS and all(r["status"] == "labeled" for r in records)
    for record in records:
        validate_report(record, "annotation_record")
    validate_report(json.loads((out / "meta/dvla/annotate_report.json").read_text()), "annotate_report")
    assert [r["text"] for r in records if r["episode_index"] == 1] == [f"do step {i} from {i - 1:.2f} s" for i in (1, 2, 3, 4)]
    assert {r["model"] for r in records} == {"fake-vlm"} and {r["labeler"] for r in records} == {"openai"}
    check_language_columns(out, records)
    assert "reasoning" not in lerobot_io.read_info(dataset)["features"]  # the input is untouched

    # What the server received: real images, the schema, the key, the earlier labels.
    assert len(server.requests) == SEGMENTS and all(r.status == 200 for r in server.requests)
    for request in server.requests:
        assert request.authorization == "Bearer sk-test-123"
        assert request.images and all(image == ("image/png", (64, 64, 3)) for image in request.images)
        assert request.response_format["type"] == "json_schema"
        assert request.response_format["json_schema"]["schema"]["required"] == ["subtask"]
    third = next(r for r in server.requests if "Segment 3 of 4" in r.prompt and "from 2.00 s" in r.prompt)
    assert "1. do step 1 from 0.00 s\n2. do step 2 from 1.00 s" in third.prompt
    assert len(third.images) == 3
    assert 2 <= server.peak_in_flight <= 3  # episodes in parallel, never more than --concurrency

    report = outcome.report
    assert report["totals"] == {"episodes": 4, "segments": SEGMENTS, "labeled": SEGMENTS, "failed": 0, "cache_hits": 0, "labeler_calls": SEGMENTS, "model_calls": SEGMENTS}
    assert report["latency_s"]["calls"] == SEGMENTS and 0.1 <= report["latency_s"]["mean"] <= report["latency_s"]["p95"]


def test_openai_labeler_survives_every_fault(dataset, server):
    """One segment meets each fault in turn (concurrency 1: requests in a fixed order)."""
    server.slow_s = 1.5
    server.fail_next("500", "429", "slow", "malformed", "bad_schema", "prose")
    config = openai_config(dataset, server, concurrency=1, timeout_s=0.5, reply_attempts=3, out=dataset.parent / "out")
    outcome = AnnotateStage(config).run()

    assert outcome.ok, outcome.report["failures"]
    faults = [(r.fault, r.status) for r in server.requests[:6]]
    assert faults == [("500", 500), ("429", 429), ("slow", faults[2][1]), ("malformed", 200), ("bad_schema", 200), ("prose", 200)]
    arrivals = [r.arrived for r in server.requests]
    assert arrivals[2] - arrivals[1] >= server.retry_after_s * 0.95  # waited out Retry-After
    assert arrivals[3] - arrivals[2] >= config.timeout_s * 0.9  # gave up on the slow reply
    first = annotations_of(outcome.out)[0]
    # transport faults are retried inside one ask; the malformed and off-schema replies cost an ask each
    assert first["status"] == "labeled" and first["attempts"] == 3 and first["text"] == "do step 1 from 0.00 s"
    assert outcome.report["totals"]["model_calls"] == SEGMENTS + 5
    assert outcome.report["totals"]["labeler_calls"] == SEGMENTS + 2


def test_server_without_response_format_gets_plain_prompts_and_prose_is_parsed(dataset):
    with FakeVLMServer(supports_response_format=False) as server:
        outcome = AnnotateStage(openai_config(dataset, server, concurrency=1, image_format="jpeg", out=dataset.parent / "out")).run()
    assert outcome.ok
    assert {image for r in server.requests for image in r.images} == {("image/jpeg", (64, 64, 3))}
    assert [r.status for r in server.requests[:2]] == [400, 200]  # asked once with the schema, then never again
    assert sum(r.response_format is not None for r in server.requests) == 1
    assert len(server.requests) == SEGMENTS + 1
    assert annotations_of(outcome.out)[0]["text"] == "do step 1 from 0.00 s"


def test_a_reply_that_always_breaks_the_schema_fails_its_segment_and_the_run(tmp_path, dataset, server):
    server.fail_always("Segment 2 of 4 of", "bad_schema")  # episodes 1 and 3 have 4 segments
    out = tmp_path / "out"
    config = openai_config(dataset, server, out=out, reply_attempts=2)
    outcome = AnnotateStage(config).run()

    assert not outcome.ok and outcome.out is None and not out.exists()  # nothing half-labeled is written
    failed = {(f["episode_index"], f["segment_index"]) for f in outcome.report["failures"]}
    assert failed == {(1, 1), (1, 2), (1, 3), (3, 1), (3, 2), (3, 3)}
    errors = {(f["episode_index"], f["segment_index"]): f["error"] for f in outcome.report["failures"]}
    assert "breaks schemas/labeler_reply.schema.json" in errors[(1, 1)] and "after 2 attempts" in errors[(1, 1)]
    assert "not asked: segment 1 of episode 1 failed" in errors[(1, 2)]
    assert sum("Segment 2 of 4 of" in r.prompt for r in server.requests) == 4  # 2 asks x 2 episodes
    assert outcome.report["totals"]["labeled"] == SEGMENTS - 6 and outcome.report["totals"]["failed"] == 6

    # The command line says so with exit code 1; with --allow-failed it writes, without labels for them.
    result = CliRunner().invoke(app, ["annotate", str(dataset), "--labeler", "openai", "--base-url", server.base_url, "--model", "m", "--segment-seconds", "1", "--cache-dir", str(tmp_path / "cache2"), "--out", str(out), "--allow-failed"], env={"COLUMNS": "200"})
    assert result.exit_code == 1, result.output
    assert "failed" in result.output and "episode 1 segment 1" in result.output
    records = annotations_of(out)
    assert sum(r["status"] == "failed" and r["text"] is None for r in records) == 6
    reasoning, rows, _ = language_columns(out)
    episode_of = lerobot_io.read_columns(out, [])["episode_index"]
    assert {reasoning[i] for i in np.flatnonzero(episode_of == 1)[10:]} == {""}
    assert [row["content"] for row in rows[int(np.flatnonzero(episode_of == 1)[0])]] == ["do step 1 from 0.00 s"]


def test_an_unreachable_server_fails_the_segments_with_the_reason(dataset, server):
    url = server.base_url
    server.stop()
    outcome = AnnotateStage(openai_config(dataset, server, base_url=url, max_retries=1, concurrency=4)).run()
    assert outcome.report["totals"]["labeled"] == 0 and outcome.report["totals"]["model_calls"] == 2 * 4
    assert "gave up after 2 attempts" in outcome.report["failures"][0]["error"]
    assert "cannot reach the server" in outcome.report["failures"][0]["error"]


# -- cache and resume -----------------------------------------------------------------------------
def test_second_run_makes_no_request_and_writes_identical_annotations(dataset, server):
    first = AnnotateStage(openai_config(dataset, server)).run()  # in place
    assert first.ok and first.out == dataset
    first_records, first_columns = annotations_of(dataset), language_columns(dataset)
    assert len(server.requests) == SEGMENTS and first.report["totals"]["cache_hits"] == 0

    server.reset()
    second = AnnotateStage(openai_config(dataset, server)).run()  # again, on the annotated dataset
    assert second.ok and server.requests == []
    assert second.report["totals"]["cache_hits"] == SEGMENTS and second.report["totals"]["model_calls"] == 0
    assert second.report["latency_s"] == {"calls": 0, "mean": None, "p95": None}
    second_records = annotations_of(dataset)
    assert labels(second_records) == labels(first_records) and all(r["cache_hit"] for r in second_records)
    assert language_columns(dataset)[0] == first_columns[0] and language_columns(dataset)[1] == first_columns[1]

    # Other settings are other questions: a different model misses the cache.
    server.reset()
    AnnotateStage(openai_config(dataset, server, model="another-model")).run()
    assert len(server.requests) == SEGMENTS


def test_a_killed_run_resumes_where_it_stopped(tmp_path, dataset):
    before = lerobot_io.read_info(dataset)
    with FakeVLMServer(latency_s=0.3) as server:
        command = [sys.executable, "-m", "dvla_data.cli", "annotate", str(dataset), "--labeler", "openai", "--base-url", server.base_url, "--model", "fake-vlm", "--segment-seconds", "1", "--frames-per-segment", "3", "--concurrency", "1", "--cache-dir", str(tmp_path / "cache")]
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        try:
            deadline = time.monotonic() + 120
            while sum(r.status == 200 for r in server.requests) < 4:
                assert process.poll() is None, process.stderr.read().decode()
                assert time.monotonic() < deadline, "the annotate run never got going"
                time.sleep(0.05)
            time.sleep(0.1)  # let the 4th reply reach the cache
        finally:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
        answered = sum(r.status == 200 for r in server.requests)
        assert answered < SEGMENTS
        assert lerobot_io.read_info(dataset) == before  # killed mid-way: the dataset is as it was
        assert sorted(p.name for p in dataset.parent.iterdir() if p.name.startswith("ds.dvla-build")) == []

        server.reset()
        outcome = AnnotateStage(openai_config(dataset, server, concurrency=1, cache_dir=tmp_path / "cache", frames_per_segment=3)).run()
    assert outcome.ok
    hits = outcome.report["totals"]["cache_hits"]
    assert hits >= 3 and len(server.requests) == SEGMENTS - hits  # only what the killed run had not got
    check_language_columns(dataset, annotations_of(dataset))


# -- replay ---------------------------------------------------------------------------------------
def test_replay_reproduces_an_earlier_run_and_refuses_what_it_lacks(tmp_path, dataset, server):
    labeled = AnnotateStage(openai_config(dataset, server, out=tmp_path / "labeled")).run()
    replay_file = tmp_path / "labeled" / "meta" / "dvla" / "annotations.jsonl"
    replayed = AnnotateStage(AnnotateConfig(dataset=dataset, labeler="replay", replay_file=replay_file, segment_seconds=1.0, out=tmp_path / "replayed")).run()
    assert replayed.ok
    assert [r["text"] for r in replayed.annotations] == [r["text"] for r in labeled.annotations]
    assert language_columns(tmp_path / "replayed")[:2] == language_columns(tmp_path / "labeled")[:2]
    assert {r["model"] for r in replayed.annotations} == {"fake-vlm"}

    other = AnnotateStage(AnnotateConfig(dataset=dataset, labeler="replay", replay_file=replay_file, segment_seconds=2.0, out=tmp_path / "other")).run()
    assert not other.ok and other.report["totals"]["failed"] > 0
    assert "has no label for episode 0 frames 0-20" in other.report["failures"][0]["error"]


# -- the heuristic labeler ------------------------------------------------------------------------
def phases_of(texts: list[str]) -> list[str]:
    words = {"reach for": "reach", "pick up": "pick", "move": "move", "place": "place"}
    return [next(phase for start, phase in words.items() if text.startswith(start)) for text in texts]


def test_heuristic_labels_libero_demos_in_pick_move_place_order(tmp_path, libero_dataset):
    outcome = AnnotateStage(AnnotateConfig(dataset=libero_dataset, labeler="heuristic", out=tmp_path / "annotated")).run()
    assert outcome.ok and outcome.report["totals"]["model_calls"] == 0
    by_episode: dict[int, list[str]] = {}
    for record in annotations_of(outcome.out):
        by_episode.setdefault(record["episode_index"], []).append(record["text"])
    assert by_episode[0] == ["pick up the alphabet soup", "move the alphabet soup to the basket", "place the alphabet soup in the basket"]
    for texts in by_episode.values():
        ranks = [PHASE_ORDER[p] for p in phases_of(texts)]
        assert ranks == sorted(ranks), texts
    check_language_columns(outcome.out, annotations_of(outcome.out))

    # At 1 s every demo shows the whole sequence, in order.
    fine = AnnotateStage(AnnotateConfig(dataset=libero_dataset, labeler="heuristic", segment_seconds=1.0, out=tmp_path / "fine")).run()
    for episode in range(3):
        texts = [r["text"] for r in fine.annotations if r["episode_index"] == episode]
        phases = phases_of(texts)
        assert [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p] == ["reach", "pick", "move", "place"], texts
        assert phases[-1] == "place"


def test_instruction_nouns():
    soup = parse_instruction("pick up the alphabet soup and place it in the basket")
    assert [soup.phrase(p, 0) for p in ("reach", "pick", "move", "place")] == [
        "reach for the alphabet soup",
        "pick up the alphabet soup",
        "move the alphabet soup to the basket",
        "place the alphabet soup in the basket",
    ]
    bowl = parse_instruction("put the black bowl on top of the cabinet.")
    assert bowl.objects == ("the black bowl",) and bowl.phrase("place", 0) == "place the black bowl on top of the cabinet"
    both = parse_instruction("put both the alphabet soup and the tomato sauce in the basket")
    assert both.objects == ("the alphabet soup", "the tomato sauce") and both.phrase("pick", 1) == "pick up the tomato sauce"
    assert parse_instruction("lift the red cube").phrase("move", 0) == "lift the red cube"
    drawer = parse_instruction("open the top drawer of the cabinet")
    assert drawer.phrase("pick", 0) == "grasp the top drawer of the cabinet" and drawer.phrase("move", 0) == "open the top drawer of the cabinet"


# -- plugins, the command line, schemas -----------------------------------------------------------
def test_third_party_labeler_registers_through_an_entry_point(tmp_path, dataset, monkeypatch):
    site = tmp_path / "site"
    (site / "constant_labeler-1.0.dist-info").mkdir(parents=True)
    (site / "constant_labeler-1.0.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: constant-labeler\nVersion: 1.0\n")
    (site / "constant_labeler-1.0.dist-info" / "entry_points.txt").write_text("[dvla_data.labelers]\nconstant = constant_labeler:ConstantLabeler\n")
    (site / "constant_labeler.py").write_text(
        textwrap.dedent(
            """
            from dvla_data.labelers import Labeler

            class ConstantLabeler(Labeler):
                name = "constant"
                needs_images = False
                cacheable = False

                @classmethod
                def from_options(cls, options):
                    return cls(options.extra.get("text", "do the task"))

                def __init__(self, text):
                    self.text = text

                def label(self, request):
                    return {"subtask": f"{self.text} #{request.segment_index}"}
            """
        )
    )
    monkeypatch.syspath_prepend(str(site))
    assert "constant" in available_labelers()
    labeler = create_labeler("constant", LabelerOptions(extra={"text": "wave"}))
    request = SegmentRequest(0, 2, 3, "t", 0, 1, 0.0, 0.1, (0,), (0.0,), ())
    assert labeler.label(request) == {"subtask": "wave #2"}

    result = CliRunner().invoke(app, ["annotate", str(dataset), "--labeler", "constant", "--segment-seconds", "1"])
    assert result.exit_code == 0, result.output
    assert [r["text"] for r in annotations_of(dataset)][:3] == ["do the task #0", "do the task #1", "do the task #2"]


def test_command_line_usage_errors_exit_2(tmp_path, dataset):
    runner = CliRunner(env={"COLUMNS": "200"})
    unknown = runner.invoke(app, ["annotate", str(dataset), "--labeler", "nope"])
    assert unknown.exit_code == 2 and "unknown labeler 'nope'" in unknown.output and "heuristic" in unknown.output
    no_url = runner.invoke(app, ["annotate", str(dataset), "--labeler", "openai", "--model", "m"])
    assert no_url.exit_code == 2 and "--base-url" in no_url.output
    no_key = runner.invoke(app, ["annotate", str(dataset), "--labeler", "openai", "--model", "m", "--base-url", "http://127.0.0.1:9/v1", "--api-key-env", "DVLA_SURELY_UNSET_VAR"])
    assert no_key.exit_code == 2 and "DVLA_SURELY_UNSET_VAR" in no_key.output
    missing = runner.invoke(app, ["annotate", str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and "not a LeRobot dataset" in missing.output
    camera = runner.invoke(app, ["annotate", str(dataset), "--labeler", "openai", "--model", "m", "--base-url", "http://127.0.0.1:9/v1", "--camera", "observation.images.side"])
    assert camera.exit_code == 2 and "observation.images.wrist_image" in camera.output
    help_text = runner.invoke(app, ["annotate", "--help"]).output
    for flag in ("--labeler", "--segment-seconds", "--frames-per-segment", "--base-url", "--model", "--api-key-env", "--concurrency", "--replay-file", "--out"):
        assert flag in help_text


def test_heuristic_from_the_command_line_prints_the_report(dataset):
    result = CliRunner().invoke(app, ["annotate", str(dataset), "--labeler", "heuristic", "--segment-seconds", "1"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for column in ("segments", "labeled", "failed", "cache hits", "model calls", "p95 latency"):
        assert column in result.output
    assert len(annotations_of(dataset)) == SEGMENTS


def test_reply_parsing_and_schemas():
    assert extract_json_object('Here:\n```json\n{"subtask": "open the {lid}"}\n```') == {"subtask": "open the {lid}"}
    assert extract_json_object('{"a": 1} and {"b": 2}') == {"a": 1}
    with pytest.raises(Exception, match="no JSON object"):
        extract_json_object("I think the robot picks up the soup.")
    assert parse_retry_after("2") == 2.0 and parse_retry_after(None) is None
    assert 0 < parse_retry_after(time.strftime("%a, %d %b %Y %H:%M:%S GMT", time.gmtime(time.time() + 30))) <= 31
    validate_report({"subtask": "pick up the soup"}, "labeler_reply")
    for bad in ({"subtask": ""}, {"subtask": "   "}, {"subtask": "x", "extra": 1}, {"label": "x"}):
        with pytest.raises(jsonschema.ValidationError):
            validate_report(bad, "labeler_reply")
    with pytest.raises(jsonschema.ValidationError, match="'totals' is a required property"):
        validate_report({"stage": "annotate", "dataset": "d", "out": None, "settings": {}, "latency_s": {}, "failures": [], "labeling_seconds": 0, "seconds": 0}, "annotate_report")
