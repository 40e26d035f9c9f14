"""Learning curves of training runs: training-crop against held-out rotation error over steps.

Usage: python tools/learning_curves.py OUT.png RUN [RUN ...] [--metric NAME ...]

Reads each ``RUN/metrics.csv`` (the long-format log of ``glissando train``: step, epoch, name,
value) and, per run, prints a table of ``train/rot_err_deg`` (the training batch's mean rotation
error under the evaluation's symmetry rule, logged every ``trainer.log_every_n_steps``; smoothed
over the last 10 logged values) and ``val/rot_err_deg`` / ``val/rot_under_10deg`` (the held-out
split, every validation), then draws them into ``OUT.png``. The pose probes of docs/results.md
("Why the pose was not learned") are read with it: a training curve that falls while the
held-out one stays flat is memorisation; both flat is a signal the network does not get.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

DEFAULT_METRICS = ("train/rot_err_deg", "val/rot_err_deg", "val/rot_under_10deg")


def read_curves(run: Path) -> dict[str, list[tuple[int, float]]]:
    """``RUN/metrics.csv`` -> ``{name: [(step, value), ...]}`` in step order."""
    path = run / "metrics.csv"
    if not path.is_file():
        raise SystemExit(f"learning_curves: {path} not found (is {run} a glissando train run?)")
    curves: dict[str, list[tuple[int, float]]] = defaultdict(list)
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            try:
                curves[row["name"]].append((int(row["step"]), float(row["value"])))
            except (KeyError, ValueError) as exc:
                raise SystemExit(f"learning_curves: {path}: malformed row {row} ({exc})") from exc
    return {name: sorted(points) for name, points in curves.items()}


def smoothed(points: list[tuple[int, float]], window: int = 10) -> list[tuple[int, float]]:
    """Running mean over the last ``window`` values (training batches are noisy)."""
    out = []
    for i, (step, _) in enumerate(points):
        values = [v for _, v in points[max(0, i - window + 1) : i + 1]]
        out.append((step, sum(values) / len(values)))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("runs", type=Path, nargs="+", help="glissando train run folders")
    parser.add_argument("--metric", action="append", help="metric names (default: rotation)")
    args = parser.parse_args(argv)
    names = tuple(args.metric or DEFAULT_METRICS)
    curves = {run: read_curves(run) for run in args.runs}

    for run, by_name in curves.items():
        print(f"## {run}")
        val_steps = [s for s, _ in by_name.get(names[1], [])] if len(names) > 1 else []
        header = ["step", *names]
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        train = dict(smoothed(by_name.get(names[0], [])))
        for step in val_steps:
            nearest = max((s for s in train if s <= step), default=None)
            row = [str(step), f"{train[nearest]:.1f}" if nearest is not None else "-"]
            for name in names[1:]:
                values = dict(by_name.get(name, []))
                row.append(f"{values[step]:.3g}" if step in values else "-")
            print("| " + " | ".join(row) + " |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        for run, by_name in curves.items():
            points = by_name.get(name, [])
            if name.startswith("train/"):
                points = smoothed(points)
            if points:
                ax.plot([s for s, _ in points], [v for _, v in points], label=run.name)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
