"""Fuzz sweep over the command line and the files it reads, run in-process; outcomes counted.

Usage: python tools/cli_fuzz.py [--out DIR] [--kinds args,fields,files,resume] [--commands ...]
                                [--targets ...] [--max-runs N] [--seed S] [--list]

Kinds of runs:
- ``args``: every argument of a working command line replaced by each of a list of bad values
  (numbers, paths);
- ``fields``: every field of the files a command reads (a detection JSON, a weights
  ``config.json``, a NOCS results pickle, a training YAML config), at every depth, replaced in
  turn by wrong types (null, text, a bool, a list, a mapping) and absurd sizes (-1, 0, 2e9,
  1e308, 10**30, NaN, a list of 100,000 items), or left out;
- ``files``: files that are not what a command expects (random bytes, an empty file, a PNG, an
  ONNX model, JSON, a lone safetensors file, a folder) where a checkpoint, weights, an image,
  a mask or a detection file is expected;
- ``resume``: ``train --resume`` of a finished tiny run with changed settings (more or fewer
  epochs, another architecture, batch size, learning rate or data root).

Outcomes per run:
- ``refused``: exit 2 with a one-line message (``glissando CMD: error: ...`` or argparse's usage
  error) and no traceback: what bad input must give.
- ``internal``: a Python traceback or an ``internal error`` line (exit 1): a bug.
- ``wrong``: exit 0 but the result contradicts the input (a resumed run that trained fewer
  epochs than asked): a bug.
- ``dropped``: exit 0 but fewer results than inputs without a message (a detection file of N
  objects predicted as fewer): a bug.
- ``accepted``: exit 0. For a value that is invalid by construction this is a candidate silent
  wrong result; each is listed for review (many are valid: an optional field left out).
- ``other``: any other exit code.

``--max-runs N`` runs a seeded sample of N runs of the plan (``make test`` runs a short sample:
tests/test_cli_fuzz.py); without it every run. The exit code is 1 when any run was ``internal``,
``wrong`` or ``dropped``. The inputs (a tiny model, images, masks, detection files, results
pickles, a tiny dataset and run for ``resume``) are built under ``--out`` (default: a temporary
folder). The run prints a table and the first lines of every failure and acceptance;
docs/results.md records the counts.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import os
import pickle
import random
import shlex
import shutil
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Values that no argument of Glissando's commands should accept as given, by kind.
BAD_NUMBERS = ["-1", "0", "nan", "inf", "-inf", "1e308", "abc", "", "1e-30", "3.5.1"]
BAD_PATHS = ["{missing}", "{random_bytes}", "{empty_file}", "{a_folder}", "{text_file}"]
# Files of another kind than the one expected (``files`` runs).
OTHER_FILES = [
    "{random_bytes}",
    "{empty_file}",
    "{image}",
    "{onnx}",
    "{json_file}",
    "{lone_safetensors}",
    "{a_folder}",
]
# Replacements of one field of a file: wrong types, absurd sizes (JSON/YAML/pickle values).
WRONG_TYPES = [None, "abc", True, [], {}]
ABSURD_SIZES = [-1, 0, 2_000_000_000, 1e308, -1e308, 10**30, math.nan]
HUGE_LIST = [0] * 100_000
MISSING = object()  # the field left out


def build_inputs(folder: Path) -> dict[str, str]:
    """The files the base command lines and the bad values refer to."""
    import torch
    from PIL import Image

    from glissando.export import export_onnx
    from glissando.model import GlissandoConfig, GlissandoNet
    from glissando.weights import save_pretrained

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    model = GlissandoNet(GlissandoConfig.tiny()).eval()
    save_pretrained(model, folder / "weights", ["bottle", "bowl", "camera", "can", "laptop", "mug"])
    export_onnx(model, folder / "model.onnx", categories=["bottle"] * 6)
    Image.fromarray(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)).save(folder / "img.png")
    labels = np.zeros((120, 160), np.uint8)
    labels[20:60, 30:70] = 1
    Image.fromarray(labels).save(folder / "mask.png")
    (folder / "dets.json").write_text(json.dumps([{"bbox": [10, 10, 40, 40], "score": 0.9}]))
    (folder / "random.bin").write_bytes(rng.bytes(4096))
    (folder / "empty.bin").write_bytes(b"")
    (folder / "text.txt").write_text("not what you expected\n")
    (folder / "a_folder").mkdir(exist_ok=True)
    (folder / "data.json").write_text(json.dumps({"format": "something else", "value": 1}))
    shutil.copy(folder / "weights" / "model.safetensors", folder / "lone.safetensors")
    torch.save(  # a checkpoint of the documented layout (docs/internals.md)
        {
            "epoch": 1,
            "global_step": 10,
            "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
            "hyper_parameters": {"model": model.config.to_dict(), "categories": ["bottle"] * 6},
        },
        folder / "model.ckpt",
    )
    results = folder / "results"
    results.mkdir(exist_ok=True)
    entry = {
        "gt_class_ids": np.array([1, 2]),
        "gt_RTs": np.stack([np.eye(4), np.eye(4)]),
        "gt_scales": np.ones((2, 3)) * 0.2,
        "pred_class_ids": np.array([1, 2]),
        "pred_RTs": np.stack([np.eye(4), np.eye(4)]),
        "pred_scales": np.ones((2, 3)) * 0.2,
        "pred_scores": np.array([0.9, 0.8]),
    }
    (results / "results_real_test_scene_1_0000.pkl").write_bytes(pickle.dumps(entry))
    return {
        "weights": str(folder / "weights"),
        "ckpt": str(folder / "model.ckpt"),
        "json_file": str(folder / "data.json"),
        "lone_safetensors": str(folder / "lone.safetensors"),
        "onnx": str(folder / "model.onnx"),
        "image": str(folder / "img.png"),
        "mask": str(folder / "mask.png"),
        "dets": str(folder / "dets.json"),
        "results": str(results),
        "missing": str(folder / "does_not_exist"),
        "random_bytes": str(folder / "random.bin"),
        "empty_file": str(folder / "empty.bin"),
        "a_folder": str(folder / "a_folder"),
        "text_file": str(folder / "text.txt"),
    }


# Working command lines; each token marked with a kind is replaced by that kind's bad values.
# (token, kind): kind "number", "path" or None (kept).
BASE_COMMANDS: dict[str, list[tuple[str, str | None]]] = {
    "predict-box": [("predict", None), ("{weights}", "path"), ("--image", None),
                    ("{image}", "path"), ("--intrinsics", None), ("150", "number"),
                    ("150", "number"),
                    ("79.5", "number"), ("59.5", "number"), ("--box", None), ("10", "number"),
                    ("10", "number"), ("60", "number"), ("70", "number"),
                    ("--crop-margin", None), ("0.1", "number"), ("--batch-size", None),
                    ("4", "number"), ("--out", None), ("{out}", "path")],
    "predict-mask": [("predict", None), ("{weights}", None), ("--image", None), ("{image}", None),
                     ("--intrinsics", None), ("150", None), ("150", None), ("79.5", None),
                     ("59.5", None), ("--mask", None), ("{mask}", "path"),
                     ("--mask-background", None), ("0", "number"), ("--out", None),
                     ("{out}", None)],
    "predict-dets": [("predict", None), ("{onnx}", "path"), ("--image", None), ("{image}", None),
                     ("--intrinsics", None), ("150", None), ("150", None), ("79.5", None),
                     ("59.5", None), ("--detections", None), ("{dets}", "path"), ("--out", None),
                     ("{out}", None)],
    "export": [("export", None), ("{weights}", "path"), ("--format", None), ("onnx", None),
               ("--out", None), ("{out}/m.onnx", "path"), ("--opset", None), ("17", "number")],
    "nocs-eval": [("nocs-eval", None), ("{results}", "path"), ("--json", None),
                  ("{out}/map.json", "path")],
    "evaluate": [("evaluate", None), ("{weights}", "path"), ("--data", None),
                 ("{a_folder}", "path"), ("--out", None), ("{out}", "path"),
                 ("--batch-size", None), ("4", "number"), ("--max-samples", None),
                 ("8", "number")],
    "data-check": [("data", None), ("check", None), ("nocs", None), ("{a_folder}", "path"),
                   ("--workers", None), ("1", "number"), ("--quiet", None)],
    "generate": [("generate", None), ("{out}", "path"), ("--scenes-train", None),
                 ("1", "number"), ("--scenes-val", None), ("0", "number"),
                 ("--scenes-test", None), ("0", "number"), ("--images-per-scene", None),
                 ("1", "number"), ("--seed", None), ("0", "number"), ("--no-progress", None)],
}  # fmt: skip


K_ARGS = ["--intrinsics", "150", "150", "79.5", "59.5"]


@dataclass
class Run:
    """One command line of the plan: ``argv`` with ``{placeholders}`` (the inputs, ``{out}`` a
    fresh folder, and what ``prepare`` writes); ``check`` judges an exit 0."""

    kind: str
    name: str
    desc: str
    argv: list[str]
    prepare: Callable[[Path, dict], dict] | None = None
    check: Callable[[Path, dict], tuple[str, str] | None] | None = None
    review: Callable[[int, str, dict], str | None] | None = None
    extra: dict = field(default_factory=dict)


def variants(tokens: list[tuple[str, str | None]]):
    """(description, argv template) for every (position, bad value) pair."""
    for i, (token, kind) in enumerate(tokens):
        if kind is None:
            continue
        for bad in BAD_NUMBERS if kind == "number" else BAD_PATHS:
            argv = [t for t, _ in tokens]
            argv[i] = bad
            yield f"arg {i} ({token!r}) = {bad!r}", argv


# --- fields: every field of a file, replaced or left out ---------------------------------------


def field_paths(doc, prefix: tuple = ()) -> Iterator[tuple]:
    """Paths (keys and list indices) to every value of a JSON/YAML/pickle document, depth first:
    every mapping value, and of each list the whole list and its first item (numpy arrays are
    values)."""
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield (*prefix, key)
            yield from field_paths(value, (*prefix, key))
    elif isinstance(doc, list) and doc:
        yield (*prefix, 0)
        yield from field_paths(doc[0], (*prefix, 0))


def with_field(doc, path: tuple, value):
    """A deep copy of ``doc`` with the value at ``path`` replaced (`MISSING`: left out)."""
    doc = copy.deepcopy(doc)
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if value is MISSING:
        del parent[path[-1]]
    else:
        parent[path[-1]] = copy.deepcopy(value)
    return doc


def field_values(current) -> list:
    values = [*WRONG_TYPES, *ABSURD_SIZES, MISSING]
    if isinstance(current, list):
        values.append(HUGE_LIST)
    return [v for v in values if not (type(v) is type(current) and v == current)]


def _show(value) -> str:
    if value is MISSING:
        return "left out"
    if value is HUGE_LIST:
        return "[0] * 100000"
    return repr(value)


def _write_json(path: Path, doc) -> None:
    path.write_text(json.dumps(doc))  # NaN as JSON's NaN, which Python's reader accepts


def _detections_doc(values: dict) -> list:
    from glissando.predict_io import rle_encode

    mask = np.zeros((120, 160), bool)
    mask[20:60, 30:70] = True
    return [
        {"bbox": [10, 10, 40, 40], "score": 0.9, "category_id": 1},
        {"segmentation": rle_encode(mask), "score": 0.5, "category": "bowl"},
    ]


def _count_check(doc_of: Callable[[dict], object], stem: str):
    """An exit 0 of predict must write one object per detection of the file."""

    def check(out: Path, extra: dict):
        doc = doc_of(extra)
        entries = doc.get("detections") if isinstance(doc, dict) else doc
        if not isinstance(entries, list):
            return None
        written = out / stem / "predictions.json"
        count = len(json.loads(written.read_text())) if written.is_file() else 0
        if count != len(entries):
            return "dropped", f"{len(entries)} detections in the file, {count} predicted"
        return None

    return check


def field_runs(values: dict) -> list[Run]:
    import yaml

    runs: list[Run] = []

    def add(name, doc, argv, write, check=None, review=None):
        for path in field_paths(doc):
            current = doc
            for key in path:
                current = current[key]
            for value in field_values(current):
                mutated = with_field(doc, path, value)

                def prepare(work: Path, extra: dict, mutated=mutated, write=write) -> dict:
                    extra["doc_content"] = mutated
                    return {"doc": str(write(work, mutated))}

                desc = f"{'.'.join(str(k) for k in path)} = {_show(value)}"
                runs.append(Run("fields", name, desc, argv, prepare, check, review))

    def json_file(work: Path, doc) -> Path:
        _write_json(work / "doc.json", doc)
        return work / "doc.json"

    add(
        "detections-json",
        _detections_doc(values),
        ["predict", "{weights}", "--image", "{image}", *K_ARGS, "--detections", "{doc}",
         "--out", "{out}"],
        json_file,
        check=_count_check(lambda extra: extra["doc_content"], "img"),
    )  # fmt: skip

    def weights_folder(work: Path, doc) -> Path:
        folder = work / "weights"
        folder.mkdir()
        shutil.copy(Path(values["weights"]) / "model.safetensors", folder)
        _write_json(folder / "config.json", doc)
        return folder

    config = json.loads((Path(values["weights"]) / "config.json").read_text())
    add(
        "weights-config",
        config,
        ["predict", "{doc}", "--image", "{image}", *K_ARGS, "--box", "10", "10", "60", "70",
         "--out", "{out}"],
        weights_folder,
    )  # fmt: skip

    def results_folder(work: Path, doc) -> Path:
        folder = work / "results"
        folder.mkdir()
        (folder / "results_real_test_scene_1_0000.pkl").write_bytes(pickle.dumps(doc))
        return folder

    entry = pickle.loads(next(Path(values["results"]).glob("*.pkl")).read_bytes())
    add("results-pickle", entry, ["nocs-eval", "{doc}", "--json", "{out}/map.json"],
        results_folder)  # fmt: skip

    def yaml_file(work: Path, doc) -> Path:
        (work / "config.yaml").write_text(yaml.safe_dump(doc))
        return work / "config.yaml"

    def reached_data(code: int, err: str, extra: dict) -> str | None:
        # A training config whose values all passed reaches the (empty) data folder: accepted.
        return "accepted" if code == 2 and values["a_folder"] in err else None

    source = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
    train = yaml.safe_load(source.read_text())
    train["data"]["root"] = values["a_folder"]
    add("train-config", train, ["train", "{doc}", "--out", "{out}"], yaml_file,
        review=reached_data)  # fmt: skip
    return runs


# --- files of another kind -----------------------------------------------------------------------


def _run_with_checkpoint(values: dict, slot: str):
    def prepare(work: Path, extra: dict) -> dict:
        from glissando.train.config import load_config, save_config

        run = work / "run"
        source = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
        save_config(load_config(source), run / "config.yaml")
        (run / "checkpoints").mkdir()
        given = Path(values[slot])
        if given.is_dir():
            (run / "checkpoints" / "last.ckpt").mkdir()
        elif given.exists():
            shutil.copy(given, run / "checkpoints" / "last.ckpt")
        return {"doc": str(run)}

    return prepare


FILE_SLOTS: dict[str, list[str]] = {
    "evaluate-checkpoint": ["evaluate", "{X}", "--data", "{a_folder}", "--out", "{out}"],
    "export-model": ["export", "{X}", "--format", "onnx", "--out", "{out}/m.onnx"],
    "predict-model": ["predict", "{X}", "--image", "{image}", *K_ARGS, "--box", "10", "10",
                      "60", "70", "--out", "{out}"],
    "predict-image": ["predict", "{weights}", "--image", "{X}", *K_ARGS, "--box", "1", "1", "5",
                      "5", "--out", "{out}"],
    "predict-mask": ["predict", "{weights}", "--image", "{image}", *K_ARGS, "--mask", "{X}",
                     "--out", "{out}"],
    "predict-detections": ["predict", "{weights}", "--image", "{image}", *K_ARGS,
                           "--detections", "{X}", "--out", "{out}"],
    "train-resume": ["train", "--resume", "--out", "{doc}"],
}  # fmt: skip


def file_runs(values: dict) -> list[Run]:
    runs = []
    for name, template in FILE_SLOTS.items():
        for given in OTHER_FILES:
            slot = given.strip("{}")
            argv = [given if t == "{X}" else t for t in template]
            prepare = _run_with_checkpoint(values, slot) if name == "train-resume" else None
            runs.append(Run("files", name, f"{slot}", argv, prepare))
    return runs


# --- train --resume of a finished run with changed settings ------------------------------------


def resume_runs(values: dict, work: Path) -> list[Run]:
    def finished_run() -> tuple[Path, int]:
        """A tiny dataset and a finished one-epoch run of it (built once)."""
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from _synth_fixture import TINY_DATA, tiny_overrides
        from glissando.synth.generate import generate_dataset
        from glissando.train import fit, load_config

        base = work / "resume-base"
        if not (base / "run" / "summary.json").is_file():
            os.environ.setdefault("GLISSANDO_CACHE", str(base / "cache"))
            generate_dataset(base / "data", **TINY_DATA)
            settings = {"trainer.max_epochs": 1, "trainer.checkpoint_every_n_steps": 1000}
            config = load_config(
                Path(__file__).resolve().parents[1] / "configs" / "demo.yaml",
                tiny_overrides(base / "data", **settings),
            )
            with (
                contextlib.redirect_stdout(io.StringIO()),
                contextlib.redirect_stderr(io.StringIO()),
            ):
                fit(config, base / "run")
        summary = json.loads((base / "run" / "summary.json").read_text())
        return base / "run", int(summary["global_step"])

    def prepare(work_dir: Path, extra: dict) -> dict:
        run, per_epoch = finished_run()
        copy_of = work_dir / "run"
        shutil.copytree(run, copy_of)
        extra["per_epoch"] = per_epoch
        return {"doc": str(copy_of)}

    def steps_check(epochs: int):
        def check(out: Path, extra: dict):
            summary = json.loads((Path(extra["values"]["doc"]) / "summary.json").read_text())
            expected = epochs * extra["per_epoch"]
            if summary["global_step"] != expected:
                return "wrong", (
                    f"{epochs} epochs of {extra['per_epoch']} steps asked, "
                    f"{summary['global_step']} steps trained"
                )
            return None

        return check

    cases = [
        ("trainer.max_epochs=3", steps_check(3)),
        ("trainer.max_epochs=1", steps_check(1)),
        ("trainer.max_epochs=2 trainer.checkpoint_every_n_steps=1", steps_check(2)),
        ("model.latent_dim=32", None),
        ("model.num_points=2000000000", None),
        ("trainer.batch_size=3 trainer.max_epochs=2", None),
        ("optim.lr=0", None),
        ("data.root={missing}", None),
        ("trainer.max_epochs=-1", None),
    ]
    runs = []
    for setting, check in cases:
        argv = ["train", "--resume", "--out", "{doc}", "--set", *setting.split()]
        runs.append(Run("resume", "train-resume", setting, argv, prepare, check))
    return runs


def run_once(argv: list[str], crash_dir: Path) -> tuple[str, int, str]:
    """Run ``glissando argv`` in-process; (outcome, exit code, standard error)."""
    from glissando import cli

    os.environ["GLISSANDO_CRASH_DIR"] = str(crash_dir)
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = cli.main(argv)
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 2
        except BaseException as exc:  # noqa: BLE001 - counting escapes is the point
            code = -1
            err.write(f"Traceback (escaped cli.main): {type(exc).__name__}: {exc}\n")
    text = err.getvalue()
    if "Traceback" in text or "internal error" in text or code == 1 or code == -1:
        return "internal", code, text
    if code == 2:
        return "refused", code, text
    if code == 0:
        return "accepted", code, text
    return "other", code, text


KINDS = ("args", "fields", "files", "resume")
FAILURES = ("internal", "wrong", "dropped")
OUTCOMES = ("refused", "internal", "wrong", "dropped", "accepted", "other")


def build_plan(kinds, names, values: dict, work: Path) -> list[Run]:
    plan: list[Run] = []
    if "args" in kinds:
        for name in names:
            for desc, argv in variants(BASE_COMMANDS[name]):
                plan.append(Run("args", name, desc, argv))
    if "fields" in kinds:
        plan += field_runs(values)
    if "files" in kinds:
        plan += file_runs(values)
    if "resume" in kinds:
        plan += resume_runs(values, work)
    return plan


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: temporary)")
    parser.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, of {KINDS}")
    parser.add_argument(
        "--commands", default=",".join(BASE_COMMANDS), help="comma-separated (args runs)"
    )
    parser.add_argument(
        "--targets", default=None, help="comma-separated targets of the fields/files/resume runs"
    )
    parser.add_argument("--max-runs", type=int, default=None, help="a seeded sample of N runs")
    parser.add_argument("--seed", type=int, default=0, help="seed of the --max-runs sample")
    parser.add_argument("--list", action="store_true", help="list the runs and exit")
    args = parser.parse_args(argv)
    work = args.out or Path(tempfile.mkdtemp(prefix="glissando-fuzz-"))
    names = [n for n in args.commands.split(",") if n]
    kinds = [k for k in args.kinds.split(",") if k]
    unknown = sorted(set(names) - set(BASE_COMMANDS)) + sorted(set(kinds) - set(KINDS))
    if unknown:
        parser.error(f"unknown {unknown}; commands: {sorted(BASE_COMMANDS)}, kinds: {KINDS}")
    if args.max_runs is not None and args.max_runs < 1:
        parser.error(f"--max-runs: must be at least 1, got {args.max_runs}")
    values = build_inputs(work / "inputs")
    plan = build_plan(kinds, names, values, work)
    if args.targets is not None:
        targets = {t for t in args.targets.split(",") if t}
        unknown = sorted(targets - {run.name for run in plan if run.kind != "args"})
        if unknown:
            parser.error(f"--targets: unknown {unknown}")
        plan = [run for run in plan if run.kind == "args" or run.name in targets]
    if args.max_runs is not None and args.max_runs < len(plan):
        chosen = sorted(random.Random(args.seed).sample(range(len(plan)), args.max_runs))
        plan = [plan[i] for i in chosen]
    if args.list:
        for run in plan:
            print(run.kind, run.name, run.desc, shlex.join(run.argv))
        return 0
    counts: dict[tuple[str, str], Counter] = {}
    findings: list[str] = []
    for k, run in enumerate(plan):
        folder = work / "runs" / f"{k:05d}"
        folder.mkdir(parents=True, exist_ok=True)
        extra = dict(run.extra)
        extra["values"] = dict(values)
        if run.prepare is not None:
            extra["values"].update(run.prepare(folder, extra))
        out = folder / "out"
        argv = [t.format(out=out, **extra["values"]) for t in run.argv]
        outcome, code, err = run_once(argv, work / "crashes")
        if outcome == "accepted" and run.check is not None:
            verdict = run.check(out, extra)
            if verdict is not None:
                outcome, err = verdict[0], verdict[1]
        elif run.review is not None:
            outcome = run.review(code, err, extra) or outcome
        counts.setdefault((run.kind, run.name), Counter())[outcome] += 1
        if outcome != "refused":
            first = err.strip().splitlines()[-1] if err.strip() else ""
            findings.append(f"{outcome:9s} {run.name} {run.desc}: exit {code}: {first[:160]}")
        shutil.rmtree(folder, ignore_errors=True)
        print(f"\r{k + 1}/{len(plan)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print("| kind | target | runs | " + " | ".join(OUTCOMES) + " |")
    print("|---|---|---|" + "---|" * len(OUTCOMES))
    total = Counter()
    for (kind, name), c in counts.items():
        total.update(c)
        cells = " | ".join(str(c[o]) for o in OUTCOMES)
        print(f"| {kind} | {name} | {sum(c.values())} | {cells} |")
    cells = " | ".join(f"**{total[o]}**" if o in FAILURES else str(total[o]) for o in OUTCOMES)
    print(f"| **all** | | {sum(total.values())} | {cells} |")
    failed = sum(total[o] for o in FAILURES)
    print(
        f"\n{failed} failures: {total['internal']} internal errors, {total['wrong']} wrong "
        f"successes, {total['dropped']} silent drops"
    )
    if findings:
        print("\nfor review (internal, wrong and dropped are bugs; acceptances may be valid):")
        for line in sorted(findings, key=lambda text: OUTCOMES.index(text.split()[0])):
            print(" ", line)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
