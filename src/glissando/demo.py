"""``glissando demo``: synthetic data -> training (configs/demo.yaml) -> evaluation -> report.

Stages, each skipped when its output is complete (so a rerun resumes where it stopped):

1. ``OUT/data``: a small synthetic NOCS-format dataset
   (:func:`glissando.synth.generate.generate_dataset`);
   train / val / held-out test instances (``camera_train``, ``camera_val``, ``camera_test``);
2. ``OUT/train``: training of ``configs/demo.yaml`` (an interrupted run resumes from its last
   checkpoint);
3. ``OUT/eval``: evaluation of the last checkpoint on ``camera_test`` (held-out instances), with the
   category-mean baseline fitted on ``camera_train``;
4. ``OUT/report.md``: the evaluation tables and figures, stage timings and a verdict (does the
   model beat the category-mean baseline on Chamfer and on 10deg10cm?).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from glissando.errors import UserError
from glissando.evaluation.run import BASELINE_NAME

#: Synthetic dataset of the demo (keyword arguments of generate_dataset that it accepts).
DEMO_DATA = {
    "scenes_train": 500,
    "scenes_val": 8,
    "scenes_test": 24,
    "images_per_scene": 4,
    # Train / val / test instances: disjoint sets. Measured (docs/results.md, Demo): with 24
    # training instances per category a category probe on the demo U-Net memorised them and
    # generalised poorly to held-out instances; 240 per category and scenes without distractor
    # clutter generalise better. 1-5 objects per scene keep the camera far enough that few
    # objects are cut by the image border (with 1-3 the scenes are small and the camera close).
    "instances_per_category": (240, 4, 8),
    "min_objects": 1,
    "max_objects": 5,
    "max_distractors": 0,
    "seed": 0,
    "workers": 2,
}


def _repo_configs() -> Path:
    return Path(__file__).resolve().parents[2] / "configs"


def default_config_path() -> Path:
    path = _repo_configs() / "demo.yaml"
    if not path.is_file():
        raise UserError(f"{path}: demo config not found (pass --config)")
    return path


def _say(text: str) -> None:
    print(text, flush=True)


def _stamp(path: Path, payload: Mapping[str, Any]) -> None:
    path.write_text(json.dumps(dict(payload), indent=2))


def generate_demo_data(
    folder: Path, force: bool = False, data_kwargs: Mapping[str, Any] | None = None
) -> dict:
    """Stage 1: the synthetic dataset in ``folder`` (skipped when ``folder/.demo-complete``
    exists; an interrupted generation resumes frame by frame)."""
    stamp = folder / ".demo-complete"
    if stamp.is_file() and not force:
        info = json.loads(stamp.read_text())
        _say(f"[1/4] data: {folder} already generated ({info.get('seconds', 0):.0f} s) - skipped")
        return info
    if force and folder.exists():
        shutil.rmtree(folder)
    from glissando.synth.generate import generate_dataset

    kwargs = dict(DEMO_DATA if data_kwargs is None else data_kwargs)
    kwargs.setdefault("progress", True)
    _say(f"[1/4] data: generating a synthetic NOCS-format dataset in {folder} ({kwargs})")
    start = time.perf_counter()
    result = generate_dataset(folder, **kwargs)
    seconds = time.perf_counter() - start
    info = {"seconds": seconds, "arguments": kwargs}
    if isinstance(result, Mapping):
        info["result"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str))}
    _stamp(stamp, info)
    _say(f"[1/4] data: done in {seconds:.0f} s")
    return info


def train_demo(config: dict, run_dir: Path, force: bool = False) -> dict:
    """Stage 2: train (skipped when ``RUN/summary.json`` exists; resumed from ``last.ckpt``)."""
    from glissando.train import fit

    summary_path = run_dir / "summary.json"
    if summary_path.is_file() and not force:
        summary = json.loads(summary_path.read_text())
        _say(
            f"[2/4] train: {run_dir} already trained ({summary['global_step']} steps, "
            f"{summary['seconds']:.0f} s) - skipped"
        )
        return summary
    if force and run_dir.exists():
        shutil.rmtree(run_dir)
    resume = (run_dir / "checkpoints" / "last.ckpt").is_file()
    _say(
        f"[2/4] train: {'resuming' if resume else 'training'} {config['name']} "
        f"({config['trainer']['max_epochs']} epochs, batch {config['trainer']['batch_size']}) "
        f"in {run_dir}"
    )
    summary = fit(config, run_dir, resume=resume)
    _say(f"[2/4] train: {summary['global_step']} steps in {summary['seconds']:.0f} s")
    return summary


def evaluate_demo(run_dir: Path, data: Path, eval_dir: Path, force: bool = False) -> dict:
    """Stage 3: evaluate ``last.ckpt`` on camera_test (skipped when metrics.json exists)."""
    from glissando.evaluation.run import evaluate

    metrics_path = eval_dir / "metrics.json"
    if metrics_path.is_file() and not force:
        _say(f"[3/4] evaluate: {metrics_path} exists - skipped")
        return json.loads(metrics_path.read_text())
    _say(f"[3/4] evaluate: camera_test (held-out instances) -> {eval_dir}")
    return evaluate(
        run_dir / "checkpoints" / "last.ckpt",
        data,
        "camera_test",
        eval_dir,
        train_split="camera_train",
        occlusion=True,
        metrics_csv=run_dir / "metrics.csv",
    )


def verdict(metrics: Mapping[str, Any]) -> dict:
    """Does Glissando-Net beat the category-mean baseline (overall Chamfer and 10deg10cm)?"""
    methods = metrics["methods"]
    model = methods["Glissando-Net"]["overall"]
    base = methods.get(BASELINE_NAME, {}).get("overall")
    if base is None:
        return {"available": False}
    return {
        "available": True,
        "chamfer_model": model.get("chamfer_x1000"),
        "chamfer_baseline": base.get("chamfer_x1000"),
        "acc_model": model.get("acc_10deg10cm"),
        "acc_baseline": base.get("acc_10deg10cm"),
        "beats_chamfer": model.get("chamfer_x1000", float("inf"))
        < base.get("chamfer_x1000", float("-inf")),
        "beats_10deg10cm": model.get("acc_10deg10cm", 0.0) > base.get("acc_10deg10cm", 1.0),
    }


def write_demo_report(out: Path, timings: Mapping[str, float], train: Mapping, metrics: Mapping):
    """``OUT/report.md``: timings, training summary, verdict, then the evaluation report."""
    eval_report = (out / "eval" / "report.md").read_text()
    # Figures live in OUT/eval/figures: re-root the links.
    eval_report = eval_report.replace("](figures/", "](eval/figures/")
    eval_report = eval_report.replace("# Glissando evaluation", "## Evaluation", 1)
    check = verdict(metrics)
    lines = ["# Glissando demo\n"]
    lines.append(
        "Synthetic NOCS-format data (procedural shapes of the six NOCS categories) -> "
        "`configs/demo.yaml` (`GlissandoConfig.demo()`) trained on CPU -> evaluation on held-out "
        "instances (`camera_test`).\n"
    )
    lines.append("| stage | seconds |\n|:--|--:|")
    for stage, seconds in timings.items():
        lines.append(f"| {stage} | {seconds:.0f} |")
    lines.append(
        f"\nTraining: {train.get('global_step')} optimizer steps, {train.get('train_samples')} "
        f"training objects, {train.get('skipped_samples', 0)} bad samples skipped; checkpoint "
        f"`{train.get('last_checkpoint')}`.\n"
    )
    if check.get("available"):
        lines.append(
            "**Against the category-mean baseline** (overall, held-out instances): Chamfer x1000 "
            f"{check['chamfer_model']:.2f} vs {check['chamfer_baseline']:.2f} "
            f"({'better' if check['beats_chamfer'] else 'NOT better'}); 10deg10cm "
            f"{100 * check['acc_model']:.1f}% vs {100 * check['acc_baseline']:.1f}% "
            f"({'better' if check['beats_10deg10cm'] else 'NOT better'}).\n"
        )
    lines.append(eval_report)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def run_demo(
    out: str | Path = "runs/demo",
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
    force: bool = False,
    data_kwargs: Mapping[str, Any] | None = None,
) -> Path:
    """Run (or resume) every stage; returns the path of ``OUT/report.md``.

    ``data_kwargs`` replaces :data:`DEMO_DATA` (the generator's arguments), for tests.
    """
    from glissando.train import load_config

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    timings_path = out / "timings.json"
    timings: dict[str, float] = (
        json.loads(timings_path.read_text()) if timings_path.is_file() else {}
    )
    if force:
        timings = {}
    config_path = Path(config) if config is not None else default_config_path()
    resolved = load_config(config_path, [f"data.root={data}", *overrides])
    total = time.perf_counter()

    start = time.perf_counter()
    info = generate_demo_data(data, force=force, data_kwargs=data_kwargs)
    timings.setdefault("1. generate data", info.get("seconds", time.perf_counter() - start))

    train_summary = train_demo(resolved, out / "train", force=force)
    timings["2. train"] = float(train_summary["seconds"])

    start = time.perf_counter()
    metrics = evaluate_demo(out / "train", data, out / "eval", force=force)
    timings.setdefault("3. evaluate", time.perf_counter() - start)
    timings_path.write_text(json.dumps(timings, indent=2))

    _say("[4/4] report")
    path = write_demo_report(out, timings, train_summary, metrics)
    check = verdict(metrics)
    if check.get("available"):
        _say(
            f"demo: Chamfer x1000 {check['chamfer_model']:.2f} (baseline "
            f"{check['chamfer_baseline']:.2f}), 10deg10cm {100 * check['acc_model']:.1f}% "
            f"(baseline {100 * check['acc_baseline']:.1f}%)"
        )
    _say(f"demo: report written to {path} ({time.perf_counter() - total:.0f} s this run)")
    return path
