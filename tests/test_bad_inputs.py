"""Bad and unusual input, command by command: one row per input class.

Every row is a command line with ``{placeholders}`` for input files that `Inputs` builds once per
module, the exit code it must give, and a regular expression its standard error must match. For
every row the test also checks that no Python traceback reached the user (an unexpected error
would print ``internal error`` and exit 1), that nothing was written to ``{out}`` and that no
input file changed. Adding a case is one line in `CASES`; a new kind of input file is one method
of `Inputs`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pickle
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from glissando import cli

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
GOOD_K = "150 150 79.5 59.5"


@dataclasses.dataclass(frozen=True)
class Case:
    argv: str  # shell-like command line; {name} is a file of `Inputs`, {out} a fresh output path
    code: int  # expected exit code
    message: str  # regular expression that standard error must match


def _predict(objects: str, *, model: str = "{weights}", image: str = "{image}", k: str = GOOD_K):
    return f"predict {model} --image {image} --intrinsics {k} {objects} --out {{out}}"


def _train(setting: str) -> str:
    return f"train {{demo_yaml}} --out {{out}} --set {setting}"


CASES: dict[str, Case] = {
    # --- glissando predict: intrinsics, boxes, margins, devices --------------------------------
    "predict/intrinsics-degenerate": Case(
        _predict("--box 10 10 50 50", k="1e-30 1e-30 80 60"), 2, r"--intrinsics: focal lengths"
    ),
    "predict/intrinsics-nan": Case(_predict("--box 10 10 50 50", k="nan 150 80 60"), 2, r"NaN"),
    "predict/intrinsics-aspect": Case(
        _predict("--box 10 10 50 50", k="150 1500 80 60"), 2, r"pixel aspect"
    ),
    "predict/box-outside": Case(_predict("--box 500 500 600 600"), 2, r"not inside"),
    "predict/box-empty": Case(_predict("--box 10 10 10 50"), 2, r"positive area"),
    "predict/box-subpixel": Case(
        _predict("--box 10 10 10.001 10.001"), 2, r"boxes\[0\].*at least 1 pixel"
    ),
    "predict/intrinsics-negative-exponent": Case(
        _predict("--box 10 10 50 50", k="577.5 577.5 1e9 -1e9"), 2, r"--intrinsics: principal"
    ),
    "predict/crop-margin": Case(
        _predict("--box 10 10 50 50 --crop-margin -0.99"), 2, r"crop_margin: expected"
    ),
    "predict/device-missing": Case(
        _predict("--box 10 10 50 50 --device cuda:7"), 2, r"--device: 'cuda:7' is not available"
    ),
    "predict/device-typo": Case(_predict("--box 10 10 50 50 --device gpu"), 2, r"not a device"),
    "predict/batch-size": Case(_predict("--box 10 10 50 50 --batch-size 0"), 2, r"--batch-size"),
    # --- predict: photos without intrinsics or category -----------------------------------------
    "predict/fov-zero": Case(
        "predict {weights} --image {image} --fov-deg 0 --box 10 10 50 50 --out {out}",
        2,
        r"--fov-deg: expected a horizontal field of view",
    ),
    "predict/fov-nan": Case(
        "predict {weights} --image {image} --fov-deg nan --box 10 10 50 50 --out {out}",
        2,
        r"--fov-deg: expected",
    ),
    "predict/fov-and-intrinsics": Case(
        _predict("--box 10 10 50 50 --fov-deg 60"), 2, r"not allowed with argument"
    ),
    "predict/category-unknown": Case(
        _predict("--box 10 10 50 50 --category teapot"), 2, r"--category: 'teapot' is not one"
    ),
    "predict/category-id-range": Case(
        _predict("--box 10 10 50 50 --category 0"), 2, r"--category: id 0 is not one"
    ),
    "predict/box-mask-typo": Case(
        _predict("--box 10 10 50 50 --box-mask grab"), 2, r"--box-mask: invalid choice"
    ),
    # --- predict: image and mask files ----------------------------------------------------------
    "predict/image-missing": Case(_predict("--box 1 1 5 5", image="{tmp}/no.png"), 2, "not found"),
    "predict/image-truncated": Case(
        _predict("--box 1 1 5 5", image="{image_truncated}"), 2, r"image_truncated\.png: cannot"
    ),
    "predict/image-not-an-image": Case(
        _predict("--box 1 1 5 5", image="{text_png}"), 2, r"text\.png: cannot read image"
    ),
    "predict/image-bomb": Case(
        _predict("--box 1 1 5 5", image="{image_bomb}"), 2, r"above the 50 MP limit"
    ),
    "predict/mask-empty": Case(_predict("--mask {mask_empty}"), 2, r"mask is empty"),
    "predict/mask-size": Case(_predict("--mask {mask_small}"), 2, r"does not match the image"),
    "predict/mask-no-background": Case(
        _predict("--mask {mask_no_background}"), 2, r"--mask-background"
    ),
    # --- predict: detection files ----------------------------------------------------------------
    "predict/detections-not-json": Case(
        _predict("--detections {text_png}"), 2, r"text\.png: .*JSON"
    ),
    "predict/detections-not-a-list": Case(
        _predict("--detections {dets_dict}"), 2, r"expected a JSON list"
    ),
    "predict/detections-bbox-type": Case(
        _predict("--detections {dets_bbox_string}"), 2, r"detection 0: 'bbox' must be"
    ),
    "predict/detections-score-type": Case(
        _predict("--detections {dets_score_string}"), 2, r"'score' must be a finite number"
    ),
    "predict/detections-absurd-box": Case(
        _predict("--detections {dets_huge}"), 2, r"detection 0 .*not inside"
    ),
    "predict/detections-rle-sum": Case(
        _predict("--detections {dets_rle_overflow}"), 2, r"RLE counts sum to"
    ),
    "predict/detections-empty": Case(_predict("--detections {dets_empty}"), 2, r"no objects"),
    "predict/detections-rle-size-null": Case(
        _predict("--detections {dets_rle_size_null}"), 2, r"detection 0 .*'size' must be \[H, W\]"
    ),
    "predict/detections-rle-size-text": Case(
        _predict("--detections {dets_rle_size_text}"), 2, r"detection 0 .*'size' must be \[H, W\]"
    ),
    "predict/detections-rle-huge": Case(
        _predict("--detections {dets_rle_huge}"), 2, r"RLE size 200000x200000 .*does not match"
    ),
    # --- predict: models and output paths --------------------------------------------------------
    "predict/model-absurd-points": Case(
        _predict("--box 1 1 5 5", model="{weights_absurd_points}"),
        2,
        r"num_points must be at most 100,000",
    ),
    "predict/model-missing": Case(_predict("--box 1 1 5 5", model="{tmp}/nothing"), 2, r"nothing"),
    "predict/model-random-onnx": Case(
        _predict("--box 1 1 5 5", model="{random_onnx}"), 2, r"random\.onnx"
    ),
    "predict/model-onnx-with-torch": Case(
        _predict("--box 1 1 5 5 --backend torch", model="{onnx}"), 2, r"onnxruntime"
    ),
    "predict/out-is-a-file": Case(
        "predict {weights} --image {image} --intrinsics " + GOOD_K + " --box 1 1 5 5 "
        "--out {text_png}",
        2,
        r"--out: .*text\.png is a file",
    ),
    "predict/out-under-a-file": Case(
        "predict {weights} --image {image} --intrinsics " + GOOD_K + " --box 1 1 5 5 "
        "--out {text_png}/sub",
        2,
        r"--out: .* which is a file",
    ),
    # --- glissando export -------------------------------------------------------------------------
    "export/model-missing": Case("export {tmp}/none --format onnx --out {out}/m.onnx", 2, r"none"),
    "export/onnx-suffix": Case(
        "export {weights} --format onnx --out {out}/m.txt", 2, r"must be a \.onnx file"
    ),
    "export/opset": Case("export {weights} --format onnx --out {out}/m.onnx --opset 9", 2, "opset"),
    # --- glissando nocs-eval ----------------------------------------------------------------------
    "nocs-eval/missing": Case("nocs-eval {tmp}/none", 2, r"folder not found"),
    "nocs-eval/no-results": Case("nocs-eval {empty_dir}", 2, r"no results_\*\.pkl"),
    "nocs-eval/pickled-code": Case("nocs-eval {results_evil}", 2, r"refusing to unpickle"),
    "nocs-eval/random-bytes": Case("nocs-eval {results_random}", 2, r"not a readable pickle"),
    "nocs-eval/wrong-field-type": Case(
        "nocs-eval {results_wrong_type}", 2, r"gt_RTs must be numbers"
    ),
    "nocs-eval/json-is-a-folder": Case(
        "nocs-eval {results_wrong_type} --json {empty_dir}", 2, r"--json: .* is a folder"
    ),
    # --- glissando evaluate -----------------------------------------------------------------------
    "evaluate/data-missing": Case(
        "evaluate {weights} --data {tmp}/none --out {out}", 2, r"--data .*not found"
    ),
    "evaluate/batch-size": Case(
        "evaluate {weights} --data {empty_dir} --out {out} --batch-size 0", 2, r"--batch-size"
    ),
    "evaluate/num-workers": Case(
        "evaluate {weights} --data {empty_dir} --out {out} --num-workers -1",
        2,
        r"--num-workers must be >= 0",
    ),
    "evaluate/ckpt-is-an-image": Case(
        "evaluate {image} --data {empty_dir} --out {out}", 2, r"image\.png: .*it is a PNG image"
    ),
    "evaluate/ckpt-is-onnx": Case(
        "evaluate {onnx} --data {empty_dir} --out {out}", 2, r"\.onnx: .*it is an ONNX model"
    ),
    "evaluate/ckpt-random-bytes": Case(
        "evaluate {random_ckpt} --data {empty_dir} --out {out}", 2, r"random\.ckpt: .*not a known"
    ),
    "evaluate/device": Case(
        "evaluate {weights} --data {empty_dir} --out {out} --device cuda:5", 2, r"--device"
    ),
    # --- glissando train: config files and values (refused before any work) ---------------------
    "train/config-missing": Case("train {tmp}/none.yaml --out {out}", 2, r"config file not found"),
    "train/config-binary": Case("train {binary_yaml} --out {out}", 2, r"not a YAML text file"),
    "train/config-not-yaml": Case("train {broken_yaml} --out {out}", 2, r"not valid YAML"),
    "train/config-not-mapping": Case("train {list_yaml} --out {out}", 2, r"must be a YAML mapping"),
    "train/unknown-key": Case(_train("trainer.max_epoch=3"), 2, r"trainer\.max_epoch"),
    "train/max-epochs-text": Case(
        _train("trainer.max_epochs=abc"), 2, r"trainer\.max_epochs must be an integer"
    ),
    "train/max-epochs-negative": Case(_train("trainer.max_epochs=-3"), 2, r"trainer\.max_epochs"),
    "train/lr-zero": Case(_train("optim.lr=0"), 2, r"optim\.lr must be a number > 0"),
    "train/batch-size": Case(_train("trainer.batch_size=0"), 2, r"trainer\.batch_size"),
    "train/workers": Case(_train("data.num_workers=-1"), 2, r"data\.num_workers"),
    "train/precision": Case(_train("trainer.precision=17"), 2, r"trainer\.precision must be"),
    "train/accelerator-unknown": Case(
        _train("trainer.accelerator=quantum"), 2, r"trainer\.accelerator must be one of"
    ),
    "train/accelerator-missing": Case(
        _train("trainer.accelerator=cuda"), 2, r"trainer\.accelerator: 'cuda' is not available"
    ),
    "train/strategy": Case(_train("trainer.strategy=dpp"), 2, r"trainer\.strategy"),
    "train/split": Case(_train("data.val_split=camera_tset"), 2, r"data\.val_split"),
    "train/augment-type": Case(_train("data.augment=maybe"), 2, r"data\.augment must be true"),
    "train/model-field": Case(_train("model.latent_dim=-5"), 2, r"latent_dim"),
    "train/out-is-a-file": Case("train {demo_yaml} --out {text_png}", 2, r"--out: .* is a file"),
    # --- glissando train --resume -----------------------------------------------------------------
    "train/resume-nothing": Case("train --resume --out {empty_dir}", 2, r"config\.yaml not found"),
    "train/resume-empty-ckpt": Case(
        "train --resume --out {run_empty_ckpt}", 2, r"last\.ckpt: not a readable PyTorch"
    ),
    "train/resume-truncated-ckpt": Case(
        "train --resume --out {run_truncated_ckpt}", 2, r"last\.ckpt: not a readable PyTorch"
    ),
    "train/resume-refused-ckpt": Case(
        "train --resume --out {run_code_ckpt}", 2, r"last\.ckpt: refused to load"
    ),
    "train/resume-foreign-ckpt": Case(
        "train --resume --out {run_foreign_ckpt}", 2, r"not a Lightning training checkpoint"
    ),
    # --- glissando evaluate: checkpoints --------------------------------------------------------
    "evaluate/out-holds-a-run": Case(
        "evaluate {list_ckpt} --data {empty_dir} --out {results_random}",
        2,
        r"--out: .*results_random already holds results of an earlier run; pass --overwrite",
    ),
    "evaluate/out-is-a-file": Case(
        "evaluate {list_ckpt} --data {empty_dir} --out {text_png}", 2, r"--out: .* is a file"
    ),
    "evaluate/ckpt-list": Case(
        "evaluate {list_ckpt} --data {empty_dir} --out {out}", 2, r"not a Glissando training"
    ),
    "evaluate/ckpt-empty": Case(
        "evaluate {run_empty_ckpt}/checkpoints/last.ckpt --data {empty_dir} --out {out}",
        2,
        r"last\.ckpt: not a readable PyTorch checkpoint",
    ),
    "evaluate/ckpt-is-weights-folder": Case(
        "evaluate {weights} --data {empty_dir} --out {out}", 2, r"is a folder, not a checkpoint"
    ),
}


class Inputs:
    """Input files, each written on first use into one folder shared by the module's cases."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._made: dict[str, Path] = {}

    def get(self, name: str) -> Path:
        if name not in self._made:
            self._made[name] = getattr(self, f"make_{name}")(self.folder / name)
        return self._made[name]

    def snapshot(self) -> dict[str, str]:
        return {
            str(p.relative_to(self.folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(self.folder.rglob("*"))
            if p.is_file()
        }

    # --- models -----------------------------------------------------------------------------------
    def make_weights(self, path: Path) -> Path:
        from glissando.model import GlissandoConfig, GlissandoNet
        from glissando.weights import save_pretrained

        torch.manual_seed(0)
        save_pretrained(GlissandoNet(GlissandoConfig.tiny()).eval(), path, CATEGORIES)
        return path

    def make_weights_absurd_points(self, path: Path) -> Path:  # 2e9 points: a 144 GB decoder
        import shutil

        shutil.copytree(self.get("weights"), path)
        meta = json.loads((path / "config.json").read_text())
        meta["model"]["num_points"] = 2_000_000_000
        (path / "config.json").write_text(json.dumps(meta))
        return path

    def make_random_ckpt(self, path: Path) -> Path:
        path = path.with_name("random.ckpt")
        path.write_bytes(bytes(range(250, 256)) * 300)
        return path

    def make_onnx(self, path: Path) -> Path:
        from glissando.export import export_onnx
        from glissando.weights import load_model

        model, meta = load_model(self.get("weights"))
        export_onnx(model, path.with_suffix(".onnx"), meta=meta)
        return path.with_suffix(".onnx")

    def make_random_onnx(self, path: Path) -> Path:
        path = path.with_name("random.onnx")
        path.write_bytes(np.random.default_rng(0).bytes(2048))
        return path

    # --- images and masks -------------------------------------------------------------------------
    def make_image(self, path: Path) -> Path:
        path = path.with_suffix(".png")
        pixels = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(path)
        return path

    def make_image_truncated(self, path: Path) -> Path:
        path = path.with_suffix(".png")
        path.write_bytes(self.get("image").read_bytes()[:300])
        return path

    def make_image_bomb(self, path: Path) -> Path:
        path = path.with_suffix(".png")
        Image.new("L", (12000, 12000)).save(path)  # ~140 kB on disk, 144 MP decoded
        return path

    def make_text_png(self, path: Path) -> Path:
        path = path.with_name("text.png")
        path.write_text("this is not an image\n")
        return path

    def _mask(self, path: Path, labels: np.ndarray) -> Path:
        path = path.with_suffix(".png")
        Image.fromarray(labels.astype(np.uint8)).save(path)
        return path

    def make_mask_empty(self, path: Path) -> Path:
        return self._mask(path, np.zeros((120, 160)))

    def make_mask_small(self, path: Path) -> Path:
        labels = np.zeros((60, 80))
        labels[10:20, 10:20] = 1
        return self._mask(path, labels)

    def make_mask_no_background(self, path: Path) -> Path:
        labels = np.full((120, 160), 7)
        labels[10:40, 10:40] = 3
        return self._mask(path, labels)

    # --- detection files --------------------------------------------------------------------------
    def _json(self, path: Path, data) -> Path:
        path = path.with_suffix(".json")
        path.write_text(json.dumps(data))
        return path

    def make_dets_dict(self, path: Path) -> Path:
        return self._json(path, {"bbox": [1, 1, 5, 5]})

    def make_dets_bbox_string(self, path: Path) -> Path:
        return self._json(path, [{"bbox": "wide"}])

    def make_dets_score_string(self, path: Path) -> Path:
        return self._json(path, [{"bbox": [1, 1, 5, 5], "score": "high"}])

    def make_dets_huge(self, path: Path) -> Path:
        return self._json(path, [{"bbox": [1e300, 1, 1e300, 3]}])

    def make_dets_rle_overflow(self, path: Path) -> Path:
        return self._json(path, [{"segmentation": {"size": [120, 160], "counts": [10**12]}}])

    def make_dets_rle_size_null(self, path: Path) -> Path:
        return self._json(path, [{"segmentation": {"size": [None, 5], "counts": [5]}}])

    def make_dets_rle_size_text(self, path: Path) -> Path:
        return self._json(path, [{"segmentation": {"size": ["abc", "def"], "counts": "ab"}}])

    def make_dets_rle_huge(self, path: Path) -> Path:  # 37 GiB if decoded
        rle = {"size": [200_000, 200_000], "counts": [200_000**2]}
        return self._json(path, [{"segmentation": rle}])

    def make_dets_empty(self, path: Path) -> Path:
        return self._json(path, [])

    # --- configs, runs and checkpoints -----------------------------------------------------------
    def make_demo_yaml(self, path: Path) -> Path:
        source = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
        path = path.with_suffix(".yaml")
        path.write_text(source.read_text())
        return path

    def make_binary_yaml(self, path: Path) -> Path:
        path = path.with_suffix(".yaml")
        path.write_bytes(bytes(range(256)) * 4)
        return path

    def make_broken_yaml(self, path: Path) -> Path:
        path = path.with_suffix(".yaml")
        path.write_text("model: {preset: demo\ntrainer: [1, 2\n")
        return path

    def make_list_yaml(self, path: Path) -> Path:
        path = path.with_suffix(".yaml")
        path.write_text("- 1\n- 2\n")
        return path

    def make_list_ckpt(self, path: Path) -> Path:
        path = path.with_suffix(".ckpt")
        torch.save([1, 2, 3], path)
        return path

    def _run(self, path: Path, checkpoint: bytes) -> Path:
        from glissando.train.config import load_config, save_config

        save_config(load_config(self.get("demo_yaml")), path / "config.yaml")
        (path / "checkpoints").mkdir(parents=True)
        (path / "checkpoints" / "last.ckpt").write_bytes(checkpoint)
        return path

    def make_run_empty_ckpt(self, path: Path) -> Path:
        return self._run(path, b"")

    def make_run_truncated_ckpt(self, path: Path) -> Path:
        import io

        buffer = io.BytesIO()
        torch.save({"state_dict": {"model.x": torch.zeros(1000)}, "global_step": 5}, buffer)
        return self._run(path, buffer.getvalue()[:700])

    def make_run_code_ckpt(self, path: Path) -> Path:
        return self._run(path, pickle.dumps({"global_step": 3, "hook": dataclasses.replace}))

    def make_run_foreign_ckpt(self, path: Path) -> Path:
        import io

        buffer = io.BytesIO()
        torch.save({"weights": torch.zeros(3)}, buffer)
        return self._run(path, buffer.getvalue())

    # --- folders and results pickles -------------------------------------------------------------
    def make_empty_dir(self, path: Path) -> Path:
        path.mkdir()
        return path

    def _results(self, path: Path, data: bytes) -> Path:
        path.mkdir()
        (path / "results_real_test_scene_1_0000.pkl").write_bytes(data)
        return path

    def make_results_evil(self, path: Path) -> Path:
        return self._results(path, b"cos\nsystem\n(S'true'\ntR.")

    def make_results_random(self, path: Path) -> Path:
        return self._results(path, np.random.default_rng(1).bytes(500))

    def make_results_wrong_type(self, path: Path) -> Path:
        entry = {
            "gt_class_ids": np.array([1]),
            "gt_RTs": "identity",
            "gt_scales": np.ones((1, 3)),
            "pred_class_ids": np.array([1]),
            "pred_RTs": np.eye(4)[None],
            "pred_scales": np.ones((1, 3)),
            "pred_scores": np.ones(1),
        }
        return self._results(path, pickle.dumps(entry))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    return Inputs(tmp_path_factory.mktemp("bad_inputs"))


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input(name, inputs, tmp_path, capsys, monkeypatch):
    case = CASES[name]
    crash_dir = tmp_path / "crashes"
    monkeypatch.setenv("GLISSANDO_CRASH_DIR", str(crash_dir))
    out = tmp_path / "out"
    names = set(re.findall(r"\{(\w+)\}", case.argv)) - {"out", "tmp"}
    values = {n: str(inputs.get(n)) for n in names}
    before = inputs.snapshot()
    argv = shlex.split(case.argv.format(out=out, tmp=tmp_path, **values))
    try:
        code = cli.main(argv)
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and not crash_dir.exists(), captured.err
    assert code == case.code, f"exit {code}, expected {case.code}: {captured.err}"
    assert re.search(case.message, captured.err), captured.err
    assert not out.exists() or not any(out.rglob("*")), "something was written to --out"
    assert inputs.snapshot() == before, "an input file changed"
