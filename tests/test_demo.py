"""``glissando demo`` end to end at toy size: every stage runs, the report is complete, and a rerun
skips the finished stages."""

from __future__ import annotations

import json
import os

import pytest

from _synth_fixture import TINY_DATA, tiny_overrides
from glissando.demo import BASELINE_NAME, run_demo, verdict


@pytest.mark.slow
def test_demo_runs_every_stage_then_skips_them(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("GLISSANDO_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "demo"
    # The demo's data goes to OUT/data; tiny_overrides' data.root is replaced by run_demo.
    overrides = [
        o
        for o in tiny_overrides(out / "data", **{"trainer.max_epochs": 1})
        if not o.startswith("data.root=")
    ]
    report = run_demo(out, overrides=overrides, data_kwargs=TINY_DATA)
    assert report == out / "report.md"
    text = report.read_text()
    for needle in (
        "# Glissando demo",
        "| 2. train |",
        "category mean",
        "Chamfer x1000",
        "10deg10cm",
        "Occlusion study",
        "eval/figures/qualitative.png",
        "eval/figures/curves.png",
    ):
        assert needle in text, needle
    for name in ("qualitative.png", "overlays.png", "curves.png"):
        assert (out / "eval" / "figures" / name).is_file()
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert BASELINE_NAME in metrics["methods"]
    check = verdict(metrics)
    assert check["available"] and {"beats_chamfer", "beats_10deg10cm"} <= set(check)
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings) == {"1. generate data", "2. train", "3. evaluate"}
    capsys.readouterr()
    # Rerun: nothing is recomputed.
    mtime = os.path.getmtime(out / "train" / "checkpoints" / "last.ckpt")
    run_demo(out, overrides=overrides, data_kwargs=TINY_DATA)
    printed = capsys.readouterr().out
    assert printed.count("skipped") == 3, printed
    assert os.path.getmtime(out / "train" / "checkpoints" / "last.ckpt") == mtime
