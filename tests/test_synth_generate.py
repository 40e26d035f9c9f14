"""generate_dataset / `glissando generate`: reproducibility, workers, resume, refusals, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from glissando.cli import main as cli_main
from glissando.errors import UserError
from glissando.synth.generate import generate_dataset

TINY = dict(
    scenes_train=2,
    scenes_val=1,
    scenes_test=0,
    images_per_scene=2,
    instances_per_category=(2, 1, 1),
    seed=7,
)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "data"
    summary = generate_dataset(out, workers=1, **TINY)
    return out, summary, _digest(out)


def test_summary_and_layout(reference):
    out, summary, digest = reference
    assert summary["frames"] == 2 * 2 + 1 * 2
    assert summary["generated"] == summary["frames"] and summary["failed"] == 0
    assert summary["models_written"] == 6 * (2 + 1)  # test split has no scenes: no models
    assert not summary["resumed"]
    manifest = json.loads((out / "glissando_synth.json").read_text())
    assert manifest["version"] >= 1 and manifest["arguments"]["seed"] == 7
    names = set(digest)
    assert "CAMERA/train/00001/0001_color.png" in names
    assert "gts/val/results_val_00000_0001.pkl" in names
    assert not any("tmp" in n for n in names), "no temporary files left behind"
    assert not (out / "CAMERA" / "test").exists()


def test_same_seed_same_bytes(reference, tmp_path):
    _, _, digest = reference
    generate_dataset(tmp_path / "again", workers=1, **TINY)
    assert _digest(tmp_path / "again") == digest
    other = generate_dataset(tmp_path / "other", workers=1, **{**TINY, "seed": 8})
    assert other["failed"] == 0
    other_digest = _digest(tmp_path / "other")
    assert (
        other_digest["CAMERA/train/00000/0000_color.png"]
        != digest["CAMERA/train/00000/0000_color.png"]
    )


@pytest.mark.slow
def test_workers_do_not_change_the_output(reference, tmp_path):
    _, _, digest = reference
    summary = generate_dataset(tmp_path / "par", workers=2, **TINY)
    assert summary["failed"] == 0
    assert _digest(tmp_path / "par") == digest


def test_resume_regenerates_only_incomplete_frames(reference, tmp_path):
    _, _, digest = reference
    out = tmp_path / "resume"
    generate_dataset(out, workers=1, **TINY)
    frame = out / "CAMERA" / "train" / "00001"
    # An interrupted frame: meta not yet written, colour half-written.
    (frame / "0000_meta.txt").unlink()
    (frame / "0000_color.png").write_bytes(b"\x89PNG broken")
    # Another: a file missing although the meta exists (e.g. deleted by hand).
    (frame / "0001_mask.png").unlink()
    # A killed writer's temporary file.
    (frame / "0001_depth.png.tmp12345").write_bytes(b"partial")
    summary = generate_dataset(out, workers=1, **TINY)
    assert summary["resumed"] and summary["generated"] == 2
    assert summary["already_complete"] == summary["frames"] - 2
    assert summary["models_written"] == 0
    assert _digest(out) == digest


def test_refuses_other_arguments_version_or_data(reference, tmp_path):
    out, _, _ = reference
    with pytest.raises(UserError, match="different arguments.*images_per_scene"):
        generate_dataset(out, workers=1, **{**TINY, "images_per_scene": 3})
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    with pytest.raises(UserError, match="not empty"):
        generate_dataset(foreign, **TINY)
    old = tmp_path / "old"
    old.mkdir()
    (old / "glissando_synth.json").write_text(
        json.dumps({"generator": "glissando.synth", "version": 0, "arguments": {}})
    )
    with pytest.raises(UserError, match="version 0"):
        generate_dataset(old, **TINY)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"images_per_scene": 0}, "images_per_scene"),
        ({"scenes_train": -1}, "scenes"),
        ({"instances_per_category": (2, 0, 1)}, "instances_per_category"),
        ({"instances_per_category": (2, 1)}, "three"),
        ({"min_objects": 3, "max_objects": 2}, "min_objects"),
        ({"renderer": "vulkan"}, "renderer"),
        ({"workers": -2}, "workers"),
    ],
)
def test_bad_arguments(tmp_path, kwargs, message):
    with pytest.raises(UserError, match=message):
        generate_dataset(tmp_path / "x", **{**TINY, **kwargs})
    assert not (tmp_path / "x").exists(), "nothing written before the arguments are checked"


def test_missing_egl(tmp_path, monkeypatch, capsys):
    import moderngl

    def no_egl(*args, **kwargs):
        raise RuntimeError("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(UserError, match="--renderer gl: .*EGL"):
        generate_dataset(tmp_path / "gl", workers=1, **{**TINY, "renderer": "gl"})
    tiny = {**TINY, "scenes_train": 1, "scenes_val": 0, "images_per_scene": 1}
    summary = generate_dataset(tmp_path / "auto", workers=1, **tiny)
    assert summary["renderer"] == "embree" and summary["failed"] == 0
    assert capsys.readouterr().err.count("EGL unavailable") == 1


def test_instances_are_disjoint_between_splits(reference):
    out, _, _ = reference
    models = {
        split: {p.name for p in (out / "obj_models" / split).glob("*/*")}
        for split in ("train", "val")
    }
    assert len(models["train"]) == 12 and len(models["val"]) == 6
    assert not models["train"] & models["val"]
    for split in ("train", "val"):
        for meta in (out / "CAMERA" / split).glob("*/*_meta.txt"):
            for line in meta.read_text().splitlines():
                _, class_id, _, model_id = line.split()
                if int(class_id) > 0:
                    assert model_id in models[split]


def test_cli_help_and_errors(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli_main(["generate", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for option in (
        "--scenes-train",
        "--scenes-val",
        "--scenes-test",
        "--images-per-scene",
        "--instances-per-category",
        "--seed",
        "--workers",
        "--renderer",
    ):
        assert option in text
    with pytest.raises(SystemExit) as exc:
        cli_main(["generate", str(tmp_path / "o"), "--instances-per-category", "3,x,1"])
    assert exc.value.code == 2
    assert "TRAIN,VAL,TEST" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "a").write_text("x")
    assert cli_main(["generate", str(tmp_path / "full"), "--no-progress"]) == 2
    assert "not empty" in capsys.readouterr().err


def test_cli_generates(tmp_path, capsys):
    code = cli_main(
        [
            "generate",
            str(tmp_path / "cli"),
            "--scenes-train",
            "1",
            "--scenes-val",
            "0",
            "--scenes-test",
            "1",
            "--images-per-scene",
            "1",
            "--instances-per-category",
            "1",
            "--workers",
            "0",
            "--renderer",
            "embree",
            "--no-progress",
            "--seed",
            "2",
        ]
    )
    assert code == 0
    assert "2 frames (2 generated" in capsys.readouterr().out
    gts = tmp_path / "cli" / "gts" / "test" / "results_test_00000_0000.pkl"
    assert gts.exists()
    mask = np.array(Image.open(tmp_path / "cli" / "CAMERA" / "test" / "00000" / "0000_mask.png"))
    assert mask.shape == (480, 640, 4)


def test_mug_handle_visibility_follows_the_view():
    from types import SimpleNamespace

    from glissando.synth import render as rd
    from glissando.synth.frames import CAMERA_K
    from glissando.synth.generate import _handle_visible
    from glissando.synth.shapes import instance_shape

    shape = instance_shape("mug", "train", 1, seed=0)
    mesh = rd.RenderMesh.from_shape(shape.vertices, shape.faces)
    renderer = rd.EmbreeRenderer()
    seen = {}
    for name, x_axis in (("towards", [0.0, 0.0, -1.0]), ("away", [0.0, 0.0, 1.0])):
        x = np.array(x_axis)
        y = np.array([0.0, -1.0, 0.0])  # canonical up = image up
        R = np.stack([x, y, np.cross(x, y)], axis=1)
        obj = rd.RenderObject("mug", mesh, R, np.array([0.0, 0.0, 0.6]), 0.15, 1)
        out = renderer.render(rd.SceneSpec(640, 480, CAMERA_K, [obj]))
        pixels = np.nonzero(out.instance == 1)
        assert len(pixels[0]) > 1000
        seen[name] = _handle_visible(SimpleNamespace(category="mug"), shape, out.nocs, pixels)
    assert seen == {"towards": 1, "away": 0}


@pytest.mark.slow
def test_resume_after_a_killed_run(tmp_path):
    """Kill a real `glissando generate` mid-run; the rerun completes it to the same bytes."""
    import signal
    import subprocess
    import sys
    import time

    args = dict(scenes_train=1, scenes_val=0, scenes_test=0, images_per_scene=8, seed=9)
    args["instances_per_category"] = (2, 1, 1)
    generate_dataset(tmp_path / "ref", workers=1, **args)
    out = tmp_path / "killed"
    cmd = [
        sys.executable, "-m", "glissando.cli", "generate", str(out), "--scenes-train", "1",
        "--scenes-val", "0", "--scenes-test", "0", "--images-per-scene", "8", "--seed", "9",
        "--instances-per-category", "2,1,1", "--workers", "0", "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not list(out.glob("CAMERA/train/00000/*_meta.txt")) and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list(out.glob("CAMERA/train/00000/*_meta.txt")))
    assert 1 <= done < 8, "the run should have been stopped part-way"
    summary = generate_dataset(out, workers=1, **args)
    assert summary["resumed"] and summary["generated"] == 8 - done
    assert _digest(out) == _digest(tmp_path / "ref")
