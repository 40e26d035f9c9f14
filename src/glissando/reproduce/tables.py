"""The reproduction's tables and claim verdicts, generated from the committed metrics records.

:func:`render` turns the records of ``RESULTS/*.json`` (written by
:mod:`glissando.reproduce.runner`) into Markdown: one table per claim group of the paper with our
mean and seed spread beside the paper's figures, the budget curve, the runs with the command of
each row, and one verdict per claim. :func:`update_document` writes that text between the
markers :data:`BEGIN` and :data:`END` of a document (docs/results.md), so the tables are never
typed by hand.

Verdicts. For a claim "A is better than B on metric m", ``d`` is the mean of A minus the mean of
B, signed so that positive is the claimed direction, and the noise is the seed spread: the
larger max - min over seeds of A and of B when both have two or more seeds; when either has one
seed, the largest max - min of any variant with several seeds (the full model, Glissando-Net*,
DisDe), the most cautious estimate there is for single-seed rows. ``|d| <= noise``: "within seed
spread"; ``d > noise``: "holds"; ``d < -noise``: "does not hold". Without any seed spread yet the
verdict says so. A claim of "no change" (latent 512 vs 256) holds when ``|d| <= noise``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from glissando.errors import UserError
from glissando.evaluation.report import format_value, markdown_table
from glissando.outputs import atomic_write_text
from glissando.reproduce.benchmark import (
    BASE_LATENT,
    BASELINE_ID,
    BUDGET,
    PAPER_ROWS,
    PAPER_TABLE1_SYNTHETIC,
    RECORD_METRICS,
    VARIANTS,
    VARIANTS_BY_NAME,
)

BEGIN = "<!-- glissando reproduce: generated tables begin (do not edit by hand) -->"
END = "<!-- glissando reproduce: generated tables end -->"
LOWER_IS_BETTER = {"chamfer_x1000", "rot_err_deg", "trans_err_cm", "scale_err_pct"}
PERCENT = {"acc_10deg10cm", "app_0.2", "app_0.5"}
METRIC_NAMES = {
    "chamfer_x1000": "Chamfer x1000",
    "acc_10deg10cm": "10deg10cm",
    "app_0.2": "APP 0.2",
    "app_0.5": "APP 0.5",
    "rot_err_deg": "rotation error (deg)",
    "trans_err_cm": "translation error (cm)",
    "scale_err_pct": "scale error (%)",
}


def load_records(results: str | Path) -> dict[str, dict[str, Any]]:
    """``{record id: record}`` of every ``*.json`` in ``results`` (an unreadable file is an error
    naming it: a committed record must be whole)."""
    results = Path(results)
    records: dict[str, dict[str, Any]] = {}
    for path in sorted(results.glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            raise UserError(f"{path}: not a readable reproduction record ({error})") from None
        if not isinstance(record, dict) or record.get("id") != path.stem or "test" not in record:
            raise UserError(f"{path}: not a reproduction record (no matching 'id' and 'test')")
        records[path.stem] = record
    return records


@dataclasses.dataclass(frozen=True)
class Stat:
    """Mean and spread of one metric over a variant's seeds."""

    values: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return statistics.fmean(self.values)

    @property
    def spread(self) -> float | None:
        """max - min over seeds (None with one seed)."""
        return max(self.values) - min(self.values) if self.n >= 2 else None

    @property
    def sd(self) -> float | None:
        return statistics.stdev(self.values) if self.n >= 2 else None


def seed_runs(records: Mapping[str, Mapping]) -> dict[str, list[Mapping]]:
    """The variants' seed runs (budget points and the baseline left out), by variant name."""
    out: dict[str, list[Mapping]] = {}
    for record in records.values():
        if (
            record["variant"] == BASELINE_ID
            or record["run"] != f"{record['variant']}-s{record['seed']}"
        ):
            continue
        out.setdefault(record["variant"], []).append(record)
    for runs in out.values():
        runs.sort(key=lambda r: r["seed"])
    return out


def stat(runs: Sequence[Mapping], metric: str, block: str = "overall") -> Stat | None:
    values = tuple(
        float(r["test"][block][metric])
        for r in runs
        if metric in r["test"].get(block, {}) and math.isfinite(r["test"][block][metric])
    )
    return Stat(values) if values else None


def _value(value: float | None, metric: str) -> str:
    """One cell: accuracies as percentages with one decimal, the rest with two."""
    if metric in PERCENT:
        return format_value(value, "pct", digits=1)
    return format_value(value)


def format_stat(s: Stat | None, metric: str) -> str:
    if s is None:
        return "-"
    if s.n == 1:
        return _value(s.mean, metric)
    scale, unit, digits = (100, "%", 1) if metric in PERCENT else (1, "", 2)
    return f"{scale * s.mean:.{digits}f} ± {scale * s.sd:.{digits}f}{unit} (n={s.n})"


def _paper(variant: str, table: str, metric: str) -> str:
    return _value(PAPER_ROWS.get(variant, {}).get(table, {}).get(metric), metric)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """`report.markdown_table` as the document's lines, with the blank line after it."""
    return [*markdown_table(header, rows).splitlines(), ""]


def _variant_table(
    runs: Mapping[str, list[Mapping]],
    names: Sequence[tuple[str, str]],
    metrics: Sequence[str],
    paper_table: str,
) -> list[str]:
    header = ["row", *(f"{METRIC_NAMES[m]} (ours)" for m in metrics)]
    header += [f"{METRIC_NAMES[m]} (paper {paper_table})" for m in metrics]
    header.append("command")
    rows = []
    for name, label in names:
        ours = [format_stat(stat(runs.get(name, []), m), m) for m in metrics]
        paper = [_paper(name, paper_table, m) for m in metrics]
        rows.append([label, *ours, *paper, f"`glissando reproduce --only {name}`"])
    return _table(header, rows)


def noise(runs: Mapping[str, list[Mapping]], names: Sequence[str], metric: str) -> float | None:
    """The seed spread a difference between ``names`` is judged against (module docstring)."""

    def spreads(candidates) -> list[float]:
        return [
            s.spread
            for name in candidates
            if (s := stat(runs.get(name, []), metric)) is not None and s.spread is not None
        ]

    own = spreads(names)
    if len(own) == len(names):
        return max(own)
    # A single-seed row has no spread of its own: the largest one measured on any variant.
    every = spreads(name for name in runs if name != BASELINE_ID)
    return max(every) if every else None


def verdict(difference: float, spread: float | None, same: bool = False) -> str:
    """``difference`` signed so that positive is the claimed direction (module docstring)."""
    if spread is None:
        return "no seed spread yet"
    if abs(difference) <= spread:
        return "holds (within seed spread)" if same else "within seed spread"
    if same:
        return "does not hold"
    return "holds" if difference > 0 else "does not hold"


#: The key of the budget curve's longest point among the seed runs that claims compare.
LONGEST_BUDGET = "budget (longest)"


@dataclasses.dataclass(frozen=True)
class Claim:
    """ "``better`` beats ``worse`` on ``metric``" (or, ``same``: they do not differ)."""

    text: str
    better: str
    worse: str
    metric: str
    same: bool = False


CLAIMS: tuple[Claim, ...] = (
    Claim("the point encoder (training only) helps shape", "full", "net_star", "chamfer_x1000"),
    Claim("the point encoder (training only) helps pose", "full", "net_star", "acc_10deg10cm"),
    Claim("DisDe hurts shape more than DisEn", "disen", "disde", "chamfer_x1000"),
    Claim("DisDe hurts pose more than DisEn", "disen", "disde", "acc_10deg10cm"),
    Claim("the encoder-side transform helps shape", "full", "disen", "chamfer_x1000"),
    Claim("the decoder-side transform helps shape", "full", "disde", "chamfer_x1000"),
    Claim(
        "pose after the shape decoder beats pose after the image encoder",
        "full",
        "pose_image",
        "acc_10deg10cm",
    ),
    Claim(
        "pose after the shape decoder beats a single pose network",
        "full",
        "pose_joint",
        "acc_10deg10cm",
    ),
    Claim("estimating pose helps shape", "full", "no_pose", "chamfer_x1000"),
    Claim("latent 256 beats latent 32 (shape)", "full", "latent_32", "chamfer_x1000"),
    Claim("latent 256 beats latent 32 (pose)", "full", "latent_32", "acc_10deg10cm"),
    Claim("latent 256 beats latent 128 (shape)", "full", "latent_128", "chamfer_x1000"),
    Claim(
        "beyond 256 the latent length changes little (shape)",
        "full",
        "latent_512",
        "chamfer_x1000",
        same=True,
    ),
    Claim("EMD beats Chamfer as the shape loss (shape)", "full", "chamfer", "chamfer_x1000"),
    Claim("EMD beats Chamfer as the shape loss (pose)", "full", "chamfer", "acc_10deg10cm"),
    Claim(
        "the paper's network beats the category-mean baseline (shape)",
        "full",
        BASELINE_ID,
        "chamfer_x1000",
    ),
    Claim(
        "the paper's network beats the category-mean baseline (pose)",
        "full",
        BASELINE_ID,
        "acc_10deg10cm",
    ),
    Claim(
        f"the paper's network beats the baseline after {max(BUDGET.steps):,} steps (shape)",
        LONGEST_BUDGET,
        BASELINE_ID,
        "chamfer_x1000",
    ),
    Claim(
        f"the paper's network beats the baseline after {max(BUDGET.steps):,} steps (pose)",
        LONGEST_BUDGET,
        BASELINE_ID,
        "acc_10deg10cm",
    ),
)


def _claim_row(claim: Claim, runs: Mapping[str, list[Mapping]]) -> list[str]:
    better, worse = (
        stat(runs.get(claim.better, []), claim.metric),
        stat(runs.get(claim.worse, []), claim.metric),
    )
    if better is None or worse is None:
        return [claim.text, METRIC_NAMES[claim.metric], "-", "-", "-", "not run yet"]
    sign = -1.0 if claim.metric in LOWER_IS_BETTER else 1.0
    difference = sign * (better.mean - worse.mean)
    spread = noise(runs, (claim.better, claim.worse), claim.metric)
    scale = 100 if claim.metric in PERCENT else 1
    unit = " pts" if claim.metric in PERCENT else ""
    return [
        claim.text,
        METRIC_NAMES[claim.metric],
        f"{format_stat(better, claim.metric)} vs {format_stat(worse, claim.metric)}",
        f"{scale * difference:+.2f}{unit}",
        "-" if spread is None else f"{scale * spread:.2f}{unit}",
        verdict(difference, spread, claim.same),
    ]


def _occlusion_claim(runs: Mapping[str, list[Mapping]]) -> list[str]:
    text = "occlusion from the top hurts most (shape)"
    full = [r for r in runs.get("full", []) if r.get("occlusion")]
    if not full:
        return [text, "Chamfer x1000", "-", "-", "-", "not run yet"]
    directions = ("bottom", "centre", "left", "right")
    top = Stat(tuple(r["occlusion"]["top"]["chamfer_x1000"] for r in full))
    others = {d: Stat(tuple(r["occlusion"][d]["chamfer_x1000"] for r in full)) for d in directions}
    worst = max(others, key=lambda d: others[d].mean)
    spread = top.spread if top.n >= 2 else None
    difference = top.mean - others[worst].mean
    return [
        text,
        "Chamfer x1000",
        f"top {format_stat(top, 'chamfer_x1000')} vs {worst} "
        f"{format_stat(others[worst], 'chamfer_x1000')}",
        f"{difference:+.2f}",
        "-" if spread is None else f"{spread:.2f}",
        verdict(difference, spread),
    ]


def render(records: Mapping[str, Mapping]) -> str:
    """The generated Markdown (tables, budget curve, runs, verdicts) of ``records``."""
    runs = seed_runs(records)
    baseline = records.get(BASELINE_ID)
    if baseline is not None:
        runs[BASELINE_ID] = [baseline]
    points = budget_points(records)
    if points:
        runs[LONGEST_BUDGET] = [points[-1]]
    lines: list[str] = []
    label = {v.name: v.label for v in VARIANTS}

    lines += ["#### Point encoder and feature transforms (paper Table 8, synthetic)", ""]
    lines += _variant_table(
        runs,
        [(n, label[n]) for n in ("full", "net_star", "kl_weak", "disen", "disde")],
        ("chamfer_x1000", "acc_10deg10cm"),
        "Table 8",
    )
    lines += ["#### Pose sub-network (paper Table 6)", ""]
    lines += _variant_table(
        runs,
        [
            ("full", "pose after the shape decoder"),
            ("pose_image", label["pose_image"]),
            ("no_pose", label["no_pose"]),
            ("pose_joint", label["pose_joint"]),
        ],
        ("chamfer_x1000", "app_0.5", "app_0.2", "acc_10deg10cm"),
        "Tables 5-6",
    )
    lines += ["#### Latent code length (paper Table 5)", ""]
    latents = [(f"latent_{n}", f"latent {n}") for n in (32, 64, 128)]
    latents += [("full", f"latent {BASE_LATENT} (full model)"), ("latent_512", "latent 512")]
    lines += _variant_table(
        runs, latents, ("chamfer_x1000", "app_0.5", "app_0.2", "acc_10deg10cm"), "Tables 5-6"
    )
    lines += ["#### Shape loss: EMD against Chamfer (paper Tables 1 and 3, synthetic)", ""]
    lines += _variant_table(
        runs,
        [("full", "EMD (full model)"), ("chamfer", label["chamfer"])],
        ("chamfer_x1000", "acc_10deg10cm", "app_0.2", "app_0.5"),
        "Table 3",
    )
    header = ["row", *(f"{c} (ours)" for c in ("mug", "bottle", "camera"))]
    header += [f"{c} (paper Table 1)" for c in ("cup", "bottle", "camera")]
    rows = []
    for name in ("full", "net_star", "chamfer"):
        ours = [
            format_stat(_category_stat(runs.get(name, []), c), "chamfer_x1000")
            for c in ("mug", "bottle", "camera")
        ]
        paper = [f"{PAPER_TABLE1_SYNTHETIC[name][c]:.2f}" for c in ("mug", "bottle", "camera")]
        rows.append([label[name], *ours, *paper])
    lines += ["Chamfer x1000 of the paper's three Table 1 categories:", ""]
    lines += _table(header, rows)

    lines += _occlusion_section(runs)
    lines += _baseline_section(runs, baseline)
    lines += _budget_section(points, baseline)

    lines += ["#### Claims", ""]
    claim_rows = [_claim_row(c, runs) for c in CLAIMS]
    first_baseline = next(i for i, c in enumerate(CLAIMS) if c.worse == BASELINE_ID)
    claim_rows.insert(first_baseline, _occlusion_claim(runs))
    lines += _table(
        ["claim", "metric", "ours (better vs worse)", "difference", "seed spread", "verdict"],
        claim_rows,
    )
    lines += _runs_section(records)
    return "\n".join(lines).rstrip() + "\n"


def _category_stat(runs: Sequence[Mapping], category: str) -> Stat | None:
    values = tuple(
        float(r["test"]["per_category"][category]["chamfer_x1000"])
        for r in runs
        if category in r["test"].get("per_category", {})
    )
    return Stat(values) if values else None


def _occlusion_section(runs: Mapping[str, list[Mapping]]) -> list[str]:
    from glissando.evaluation.report import OCCLUSION_COLUMNS, PAPER_OCCLUSION

    full = [r for r in runs.get("full", []) if r.get("occlusion")]
    lines = ["#### Occlusion study of the full model (paper Table 7)", ""]
    header = ["", *(label for _, label in OCCLUSION_COLUMNS)]
    rows = []
    for metric in ("chamfer_x1000", "acc_10deg10cm"):
        stats = [
            Stat(tuple(r["occlusion"][key][metric] for r in full)) if full else None
            for key, _ in OCCLUSION_COLUMNS
        ]
        rows.append([f"{METRIC_NAMES[metric]} (ours)", *(format_stat(s, metric) for s in stats)])
        rows.append(
            [
                f"{METRIC_NAMES[metric]} (paper)",
                *(_value(PAPER_OCCLUSION[metric].get(key), metric) for key, _ in OCCLUSION_COLUMNS),
            ]
        )
    lines += _table(header, rows)
    lines += ["Command: `glissando reproduce --only full` (the study runs in its evaluation).", ""]
    return lines


def _baseline_section(runs: Mapping[str, list[Mapping]], baseline: Mapping | None) -> list[str]:
    metrics = RECORD_METRICS
    lines = ["#### The paper's network in its own setting against the category-mean baseline", ""]
    rows = []
    for name in ("full", "net_star", "kl_weak", "paper_loss_weights"):
        rows.append(
            [
                VARIANTS_BY_NAME[name].label,
                *(format_stat(stat(runs.get(name, []), m), m) for m in metrics),
                f"`glissando reproduce --only {name}`",
            ]
        )
    base = [baseline] if baseline is not None else []
    rows.append(
        [
            "category mean (fitted on camera_train)",
            *(format_stat(stat(base, m), m) for m in metrics),
            "`glissando reproduce --only full-s0` (fitted in its evaluation)",
        ]
    )
    lines += _table(["row", *(METRIC_NAMES[m] for m in metrics), "command"], rows)
    return lines


def budget_points(records: Mapping[str, Mapping]) -> list[Mapping]:
    """The budget curve's records, by training steps."""
    return sorted(
        (r for r in records.values() if r["run"] == BUDGET.run_id), key=lambda r: r["steps"]
    )


def _budget_section(points: Sequence[Mapping], baseline: Mapping | None) -> list[str]:
    """The budget curve's table of ``points`` (`budget_points`) beside the baseline."""
    lines = [
        f"#### Budget curve: {VARIANTS_BY_NAME[BUDGET.variant].label}, seed {BUDGET.seed}, "
        "against the baseline",
        "",
    ]
    metrics = ("chamfer_x1000", "acc_10deg10cm")
    baseline_cells = [
        _value(baseline["test"]["overall"][m], m) if baseline else "-" for m in metrics
    ]
    rows = []
    for point in points:
        speed = point["train"].get("steps_per_second")
        minutes = f"{point['steps'] / speed / 60:.0f}" if speed else "-"
        ours = [_value(point["test"]["overall"][m], m) for m in metrics]
        rows.append([str(point["steps"]), minutes, *ours, *baseline_cells])
    if not rows:
        rows.append(["not run yet", "-", "-", "-", "-", "-"])
    lines += _table(
        [
            "steps",
            "minutes (at the run's rate)",
            "Chamfer x1000",
            "10deg10cm",
            "baseline Chamfer x1000",
            "baseline 10deg10cm",
        ],
        rows,
    )
    lines += ["Command: `glissando reproduce --only budget`.", ""]
    return lines


def _runs_section(records: Mapping[str, Mapping]) -> list[str]:
    lines = ["#### Runs", ""]
    rows = []
    for record in sorted(records.values(), key=lambda r: r["id"]):
        machine = record.get("machine", {})
        speed = record.get("train", {}).get("steps_per_second")
        rows.append(
            [
                record["id"],
                "-" if record.get("steps") is None else str(record["steps"]),
                "-" if speed is None else f"{speed:.2f}",
                record.get("date", "-"),
                str(record.get("commit")),
                f"{machine.get('matmul_gflops_1024', '-')} GFLOP/s, "
                f"{machine.get('torch_threads', '-')} threads",
                f"`{record['command']}`",
            ]
        )
    if not rows:
        rows.append(["no records yet", "-", "-", "-", "-", "-", "-"])
    lines += _table(
        ["record", "steps", "steps/s", "date", "commit", "machine (matmul, threads)", "command"],
        rows,
    )
    return lines


def update_document(doc: str | Path, results: str | Path) -> Path:
    """Rewrite the generated block of ``doc`` from the records in ``results``."""
    doc = Path(doc)
    if not doc.is_file():
        raise UserError(f"--doc {doc}: no such file")
    text = doc.read_text()
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise UserError(f"--doc {doc}: needs exactly one pair of markers {BEGIN!r} ... {END!r}")
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    body = render(load_records(results))
    atomic_write_text(doc, f"{head}{BEGIN}\n\n{body}\n{END}{tail}")
    return doc
