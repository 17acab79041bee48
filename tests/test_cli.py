import subprocess
import sys

import jsonschema
import pytest

from dvla_data.reports import validate_report


def run(*args):
    return subprocess.run([sys.executable, "-c", "import sys; from dvla_data.%s import main; sys.argv[0] = 'x'; main()" % args[0], *args[1:]], capture_output=True, text=True)


def test_dvla_data_help_lists_commands():
    result = run("cli", "--help")
    assert result.returncode == 0
    for command in ("regenerate", "demo", "subgoals", "annotate", "fit-fast", "ingest", "run"):
        assert command in result.stdout
    regenerate = run("cli", "regenerate", "--help")
    for flag in ("--out", "--noop-filter", "--libero-assets", "--workers", "--resume", "--overwrite", "--resolution", "--settle-steps", "--rest-velocity"):
        assert flag in regenerate.stdout


def test_dvla_lists_the_trainer_commands():
    help_text = run("train.cli", "--help").stdout
    for command in ("fit-image-tokenizer", "train", "eval"):
        assert command in help_text
    result = run("train.cli", "train")
    assert result.returncode == 2  # missing arguments: a usage error


def test_missing_input_is_a_clear_error(tmp_path):
    result = run("cli", "regenerate", str(tmp_path / "nothing.hdf5"), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "nothing.hdf5: no such file or folder" in result.stderr


def test_report_schema_rejects_a_broken_report():
    with pytest.raises(jsonschema.ValidationError, match="'totals' is a required property"):
        validate_report({"stage": "regenerate", "settings": {}, "versions": {}, "tasks": [], "demos": [], "errors": [], "seconds": 1}, "regenerate_report")
