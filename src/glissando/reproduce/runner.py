"""``glissando reproduce``: train and evaluate every run of the benchmark's plan, resumably.

Layout (``OUT`` default ``runs/reproduce``; ``RESULTS`` default ``docs/reproduction``)::

    OUT/data/                    the benchmark dataset (generated when missing)
    OUT/<run id>/                a glissando train run folder (resumed from last.ckpt)
    OUT/<run id>/eval/<record>/  glissando evaluate output of each evaluated checkpoint
    RESULTS/<record id>.json     the small metrics record of each evaluated checkpoint
    RESULTS/baseline.json        the category-mean baseline (fitted on camera_train)

A run whose records all exist in ``RESULTS`` is finished and skipped; a run folder holding a
finished training is only evaluated; an interrupted training resumes from its last checkpoint.
Two ``glissando reproduce`` processes can share the work: each run is taken under a lock file
(``OUT/<run id>/.reproduce.lock``, with the owner's process id), and a run another live process
holds is left to it. A run that fails is reported, counted and left for the next invocation; the
others go on. Records are written atomically, so a killed process leaves whole files only.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from glissando.devices import cpu_description
from glissando.errors import UserError, write_crash_report
from glissando.outputs import atomic_write_text, output_dir
from glissando.reproduce.benchmark import (
    BASE_CONFIG,
    BASELINE_ID,
    BENCHMARK_DATA,
    RECORD_METRICS,
    TEST_SPLIT,
    TRAIN_SPLIT,
    RunSpec,
    plan,
)

RECORD_SCHEMA = 1
LOCK_NAME = ".reproduce.lock"


def repository_root() -> Path:
    """The checkout this package runs from (configs/ and the git commit are read there)."""
    return Path(__file__).resolve().parents[3]


def base_config_path() -> Path:
    path = repository_root() / "configs" / BASE_CONFIG
    if not path.is_file():
        raise UserError(f"{path}: the reproduction's base config is missing from this checkout")
    return path


def source_commit() -> str | None:
    """``git describe``-like id of the checkout: short hash, ``+dirty`` when a tracked file that
    can change a result (``src/``, ``configs/``) differs from it; the records and the tables the
    runs themselves write (``docs/``) do not count."""
    root = repository_root()

    def git(*args: str) -> str:
        command = ["git", "-C", str(root), *args]
        return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()

    try:
        head = git("rev-parse", "--short=7", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", "src", "configs")
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{head}+dirty" if dirty else head


def machine_info() -> dict[str, Any]:
    """CPU, threads, torch version, load and the float32 matmul rate measured now."""
    import torch

    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    cpu = cpu_description()
    return {
        "cpu": cpu["model"],
        "cpu_capability": cpu["capability"],
        "int8_dot_product": cpu["int8_dot_product"],
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "matmul_gflops_1024": round(2 * 1024**3 / best / 1e9, 1),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


class RunBusy(Exception):
    """Another live process holds the run's lock."""


class RunLock:
    """``RUN/.reproduce.lock`` holding this process's id; a dead owner's lock is taken over."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LOCK_NAME

    @staticmethod
    def _alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    owner = int(self.path.read_text().strip() or "0")
                except (OSError, ValueError):
                    owner = 0
                if owner and owner != os.getpid() and self._alive(owner):
                    raise RunBusy(f"process {owner}") from None
                self.path.unlink(missing_ok=True)  # a dead owner's (or unreadable) lock
                continue
            with os.fdopen(fd, "w") as handle:
                handle.write(str(os.getpid()))
            return self
        raise RunBusy(f"lock {self.path} could not be taken")

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def record_path(results: Path, record_id: str) -> Path:
    return Path(results) / f"{record_id}.json"


def select_runs(only: Sequence[str] | None) -> list[RunSpec]:
    """The plan, or its runs named in ``only`` (run ids, variant names or ``budget``)."""
    runs = plan()
    if not only:
        return runs
    known = {r.run_id for r in runs} | {r.variant.name for r in runs} | {"budget"}
    unknown = [name for name in only if name not in known]
    if unknown:
        raise UserError(
            f"--only: unknown run {', '.join(map(repr, unknown))} (runs: "
            f"{', '.join(r.run_id for r in runs)}; or a variant name, or 'budget')"
        )
    wanted = set(only)
    return [
        r
        for r in runs
        if r.run_id in wanted
        or (r.variant.name in wanted and not r.run_id.startswith("budget-"))
        or ("budget" in wanted and r.run_id.startswith("budget-"))
    ]


def training_config(spec: RunSpec, data: Path, base_overrides: Sequence[str] = ()) -> dict:
    from glissando.train import load_config

    return load_config(base_config_path(), [f"data.root={data}", *base_overrides, *spec.overrides])


def _metrics_block(entry: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(entry[k]) for k in RECORD_METRICS if k in entry}


def _test_block(method: Mapping[str, Any]) -> dict[str, Any]:
    """A method's block of ``metrics.json`` (overall, all_objects, one entry per category)."""
    categories = [c for c in method if c not in ("overall", "all_objects")]
    return {
        "overall": _metrics_block(method["overall"]),
        "per_category": {
            c: {**_metrics_block(method[c]), "count": int(method[c]["count"])} for c in categories
        },
    }


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def _write_record(results: Path, record: Mapping[str, Any]) -> None:
    atomic_write_text(record_path(results, record["id"]), json.dumps(record, indent=2) + "\n")


def shown_path(path: Path) -> str:
    """``path`` relative to the working folder when it lies below it (records are committed:
    they name the repository's folders, not one machine's)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def reproduce_data_option(data: Path) -> str:
    """The ``--data`` option that re-runs a record (none for the default runs/reproduce/data)."""
    shown = shown_path(data)
    return "" if shown == "runs/reproduce/data" else f" --data {shown}"


def make_record(
    spec: RunSpec,
    record_id: str,
    step: int,
    metrics: Mapping[str, Any],
    train_summary: Mapping[str, Any],
    data: Path,
    machine: Mapping[str, Any],
) -> dict[str, Any]:
    """The committed metrics record of one evaluated checkpoint."""
    from glissando.train.callbacks import snapshot_path

    model = metrics["methods"]["Glissando-Net"]
    done = train_summary["global_step"] - (train_summary.get("resumed_from_step") or 0)
    seconds = float(train_summary["seconds"])
    settings = " ".join(spec.overrides)
    checkpoint_name = (
        "last.ckpt" if step == train_summary["global_step"] else snapshot_path(".", step).name
    )
    record = {
        "schema": RECORD_SCHEMA,
        "id": record_id,
        "run": spec.run_id,
        "variant": spec.variant.name,
        "label": spec.variant.label,
        "seed": spec.seed,
        "steps": int(step),
        "overrides": list(spec.overrides),
        "command": f"glissando reproduce{reproduce_data_option(data)} --only {spec.run_id}",
        "equivalent": [
            f"glissando train configs/{BASE_CONFIG} --out RUN --set data.root={shown_path(data)} "
            f"{settings}",
            f"glissando evaluate RUN/checkpoints/{checkpoint_name} --data {shown_path(data)} "
            f"--split {TEST_SPLIT} --train-split none --out EVAL"
            + ("" if spec.variant.occlusion else " --no-occlusion"),
        ],
        "date": _utc_now(),
        "commit": source_commit(),
        "machine": dict(machine),
        "train": {
            "total_steps": int(train_summary["global_step"]),
            "seconds_last_session": round(seconds, 1),
            "steps_per_second": round(done / seconds, 3) if seconds > 0 and done > 0 else None,
            "resumed_from_step": train_summary.get("resumed_from_step"),
            "train_samples": train_summary.get("train_samples"),
            "skipped_samples": train_summary.get("skipped_samples", 0),
        },
        "test": {
            "split": TEST_SPLIT,
            "objects": int(metrics["summary"]["objects"]),
            "skipped": metrics["summary"].get("skipped", 0),
            **_test_block(model),
        },
        "occlusion": (
            {k: _metrics_block(v) for k, v in metrics["occlusion"].items()}
            if metrics.get("occlusion")
            else None
        ),
    }
    return record


def baseline_record(metrics: Mapping[str, Any], data: Path, machine, from_run: str) -> dict:
    """The category-mean baseline's record (from the evaluation that fitted it)."""
    from glissando.evaluation.run import BASELINE_NAME

    method = metrics["methods"][BASELINE_NAME]
    return {
        "schema": RECORD_SCHEMA,
        "id": BASELINE_ID,
        "run": from_run,
        "variant": BASELINE_ID,
        "label": BASELINE_NAME,
        "seed": None,
        "steps": None,
        "fitted_on": TRAIN_SPLIT,
        "command": f"glissando reproduce{reproduce_data_option(data)} --only {from_run}",
        "date": _utc_now(),
        "commit": source_commit(),
        "machine": dict(machine),
        "test": {
            "split": TEST_SPLIT,
            "objects": int(metrics["summary"]["objects"]),
            **_test_block(method),
        },
    }


def ensure_data(
    data: Path, say: Callable[[str], None], data_kwargs: Mapping[str, Any] = BENCHMARK_DATA
) -> None:
    """Generate the benchmark dataset (``data_kwargs``) in ``data`` unless it is complete there;
    an interrupted generation resumes; a dataset generated with other arguments is an error (it
    would be another benchmark)."""
    from glissando.demo import generate_demo_data

    stamp = data / ".demo-complete"
    if stamp.is_file():
        info = json.loads(stamp.read_text())
        expected = json.loads(json.dumps(dict(data_kwargs, progress=None)))
        if dict(info.get("arguments", {}), progress=None) != expected:
            raise UserError(
                f"{data}: generated with other arguments than the benchmark's "
                f"({stamp}); pass another --data folder"
            )
        return
    say(f"reproduce: generating the benchmark dataset in {data}")
    generate_demo_data(data, data_kwargs=data_kwargs)


def check_run_config(config: dict, run_dir: Path) -> None:
    """A run folder trained with another config (an older base config, other overrides) is an
    error naming the keys that differ, never silently evaluated as this run."""
    import yaml

    saved_path = run_dir / "config.yaml"
    if not saved_path.is_file():
        return
    saved = yaml.safe_load(saved_path.read_text())
    wanted = yaml.safe_load(yaml.safe_dump(config, sort_keys=False))
    if saved == wanted:
        return

    def flat(node, prefix=""):
        if not isinstance(node, dict):
            return {prefix[:-1]: node}
        out = {}
        for key, value in node.items():
            out.update(flat(value, f"{prefix}{key}."))
        return out

    a, b = flat(saved or {}), flat(wanted)
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    shown = ", ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in keys[:5])
    raise UserError(
        f"{run_dir}: trained with another config ({shown}); pass --rerun to train it again, or "
        "another --out"
    )


def _train(config: dict, run_dir: Path, say) -> dict:
    from glissando.train import fit

    check_run_config(config, run_dir)
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary["global_step"] >= config["trainer"]["max_steps"]:
            return summary
    resume = (run_dir / "checkpoints" / "last.ckpt").is_file()
    say(f"  train: {'resuming' if resume else 'training'} {run_dir}")
    summary = fit(config, run_dir, resume=resume)
    if summary["interrupted"] or summary["global_step"] < config["trainer"]["max_steps"]:
        raise KeyboardInterrupt
    return summary


def _evaluate(checkpoint: Path, data: Path, eval_dir: Path, spec: RunSpec, baseline: bool):
    from glissando.evaluation.run import evaluate

    metrics_path = eval_dir / "metrics.json"
    if metrics_path.is_file():
        return json.loads(metrics_path.read_text())
    if eval_dir.exists():
        shutil.rmtree(eval_dir)  # an interrupted evaluation
    return evaluate(
        checkpoint,
        data,
        TEST_SPLIT,
        eval_dir,
        train_split=TRAIN_SPLIT if baseline else None,
        occlusion=spec.variant.occlusion,
        figures=False,
        progress=False,
    )


def run_one(
    spec: RunSpec,
    data: Path,
    out: Path,
    results: Path,
    base_overrides: Sequence[str],
    say: Callable[[str], None],
) -> list[str]:
    """Train (or resume) ``spec`` and write its records; returns the record ids written."""
    from glissando.train.callbacks import snapshot_path

    run_dir = out / spec.run_id
    config = training_config(spec, data, base_overrides)
    summary = _train(config, run_dir, say)
    machine = machine_info()
    written = []
    for record_id, step in spec.records:
        checkpoint = (
            run_dir / "checkpoints" / "last.ckpt"
            if step is None
            else snapshot_path(run_dir / "checkpoints", step)
        )
        if not checkpoint.is_file():
            raise UserError(f"{checkpoint}: missing after training {spec.run_id}")
        say(f"  evaluate: {record_id} on {TEST_SPLIT}")
        baseline = spec.baseline and step is None
        metrics = _evaluate(checkpoint, data, run_dir / "eval" / record_id, spec, baseline)
        record = make_record(
            spec,
            record_id,
            summary["global_step"] if step is None else step,
            metrics,
            summary,
            data,
            machine,
        )
        _write_record(results, record)
        written.append(record_id)
        if baseline:
            _write_record(results, baseline_record(metrics, data, machine, spec.run_id))
            written.append(BASELINE_ID)
    return written


def finished(spec: RunSpec, results: Path) -> bool:
    ids = [rid for rid, _ in spec.records] + ([BASELINE_ID] if spec.baseline else [])
    return all(record_path(results, rid).is_file() for rid in ids)


def run_reproduction(
    out: str | Path = "runs/reproduce",
    data: str | Path | None = None,
    results: str | Path = "docs/reproduction",
    doc: str | Path | None = None,
    only: Sequence[str] | None = None,
    rerun: bool = False,
    base_overrides: Sequence[str] = (),
    say: Callable[[str], None] = print,
    data_kwargs: Mapping[str, Any] = BENCHMARK_DATA,
) -> dict[str, list[str]]:
    """Run the plan (or the runs of ``only``); returns ``{"done", "finished", "busy", "failed"}``.

    ``data`` default ``OUT/data`` (generated when missing). ``doc``: a Markdown file whose
    generated block (:func:`glissando.reproduce.tables.update_document`) is rewritten from the
    records after every run. ``rerun`` deletes the selected runs' folders and records first.
    ``base_overrides`` are applied before each variant's and ``data_kwargs`` replaces the
    benchmark's dataset arguments (tests shrink both).
    """
    from glissando.reproduce.tables import update_document

    out = output_dir(out, "--out")
    results = output_dir(results, "--results")
    data = Path(data) if data is not None else out / "data"
    runs = select_runs(only)
    ensure_data(data, say, data_kwargs)
    outcome: dict[str, list[str]] = {"done": [], "finished": [], "busy": [], "failed": []}
    with stop_on_sigterm() as stopping:
        for index, spec in enumerate(runs, 1):
            head = f"reproduce [{index}/{len(runs)}] {spec.run_id}"
            _run_spec(spec, head, data, out, results, doc, rerun, base_overrides, say, outcome)
            if stopping():
                say("reproduce: terminated (SIGTERM); rerun the command to go on")
                raise KeyboardInterrupt
    if doc is not None:
        update_document(doc, results)
    return outcome


@contextlib.contextmanager
def stop_on_sigterm():
    """Note a SIGTERM (a scheduler's or ``kill``'s) instead of dying mid-write; yields a function
    that says whether one came. The run in progress fails (Lightning stops its training, the
    DataLoader workers die), and the plan then stops instead of starting the next run."""
    received = []
    previous = signal.getsignal(signal.SIGTERM)

    def note(signum, frame):
        received.append(signum)

    try:
        signal.signal(signal.SIGTERM, note)
    except ValueError:  # not the main thread: leave signals alone
        yield lambda: False
        return
    try:
        yield lambda: bool(received)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_spec(spec, head, data, out, results, doc, rerun, base_overrides, say, outcome) -> None:
    """One run of :func:`run_reproduction`: skipped, left to its lock's owner, done or failed."""
    from glissando.reproduce.tables import update_document

    if rerun:
        shutil.rmtree(out / spec.run_id, ignore_errors=True)
        for rid, _ in spec.records:
            record_path(results, rid).unlink(missing_ok=True)
    elif finished(spec, results):
        say(f"{head}: finished (records in {results}) - skipped")
        outcome["finished"].append(spec.run_id)
        return
    try:
        with RunLock(out / spec.run_id):
            say(f"{head}: {' '.join(spec.overrides)}")
            start = time.perf_counter()
            written = run_one(spec, data, out, results, base_overrides, say)
    except RunBusy as busy:
        say(f"{head}: taken by {busy} - left to it")
        outcome["busy"].append(spec.run_id)
        return
    except KeyboardInterrupt:
        say(f"{head}: interrupted; rerun the command to resume it")
        raise
    except UserError:
        raise
    except Exception as error:  # one failed run never stops the others
        trace = write_crash_report(f"reproduce-{spec.run_id}", None)
        say(
            f"{head}: FAILED ({type(error).__name__}: {error}; trace in {trace}); "
            "the next runs go on"
        )
        outcome["failed"].append(spec.run_id)
        return
    say(f"{head}: done in {time.perf_counter() - start:.0f} s ({', '.join(written)})")
    outcome["done"].append(spec.run_id)
    if doc is not None:
        update_document(doc, results)
