"""The fuzz sweep of tools/cli_fuzz.py in a short form: a seeded sample of its runs over the
command line arguments, the fields of the files the commands read and files of another kind
must give no internal error, wrong success or silent drop. (The long run, by hand:
``.venv/bin/python tools/cli_fuzz.py``; docs/results.md.)"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "cli_fuzz.py"


def _tool():
    spec = importlib.util.spec_from_file_location("cli_fuzz", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules["cli_fuzz"] = module
    spec.loader.exec_module(module)
    return module


def test_fuzz_outcomes_are_classified():
    fuzz = _tool()
    assert fuzz.run_once(["predict", "--no-such-option"], Path("/nonexistent"))[0] == "refused"
    doc = {"a": [{"b": 1}], "c": "x"}
    assert list(fuzz.field_paths(doc)) == [("a",), ("a", 0), ("a", 0, "b"), ("c",)]
    assert fuzz.with_field(doc, ("a", 0, "b"), fuzz.MISSING) == {"a": [{}], "c": "x"}
    assert doc == {"a": [{"b": 1}], "c": "x"}  # the base document is left as it is


@pytest.mark.slow
def test_short_fuzz_sweep_finds_no_internal_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("GLISSANDO_CRASH_DIR", str(tmp_path / "crashes"))
    fuzz = _tool()
    code = fuzz.main(
        [
            "--out", str(tmp_path),
            "--kinds", "args,fields,files",
            "--targets", "detections-json,weights-config,results-pickle,"
            + ",".join(fuzz.FILE_SLOTS),
            "--max-runs", "60",
            "--seed", "27",
        ]
    )  # fmt: skip
    report = capsys.readouterr().out
    assert "| **all** | | 60 |" in report, report
    assert code == 0, report
    assert "0 failures: 0 internal errors, 0 wrong successes, 0 silent drops" in report
