"""Markdown tables and the evaluation's ``report.md`` (its figures:
:mod:`glissando.evaluation.figures`).

Tables follow the paper's layout (Glissando-Net, Tables 1-4 and 7): one row per method, one column
per category plus ``overall``; percentages with two decimals; Chamfer x1000 (squared distances,
two directions summed, NOCS-normalised shapes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

# --------------------------------------------------------------------------------------------------
# Tables


def format_value(value: Any, kind: str = "num", digits: int = 2) -> str:
    """A table cell: ``kind="pct"`` shows a fraction as a percentage; None / NaN -> ``-``."""
    if value is None:
        return "-"
    if isinstance(value, str):
        return value
    value = float(value)
    if not math.isfinite(value):
        return "-"
    if kind == "pct":
        return f"{100.0 * value:.{digits}f}%"
    return f"{value:.{digits}f}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table; the first column is left-aligned, the others right."""
    if any(len(row) != len(headers) for row in rows):
        raise ValueError(
            f"markdown_table: every row needs {len(headers)} cells, got "
            f"{sorted({len(r) for r in rows})}"
        )
    cells = [[str(c) for c in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]

    def line(row):
        parts = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:])]
        return "| " + " | ".join(parts) + " |"

    rule = (
        "|"
        + "|".join([":" + "-" * (widths[0] + 1)] + ["-" * (w + 1) + ":" for w in widths[1:]])
        + "|"
    )
    return "\n".join([line(cells[0]), rule] + [line(r) for r in cells[1:]]) + "\n"


def category_table(
    methods: Mapping[str, Mapping[str, Mapping[str, float]]],
    categories: Sequence[str],
    metric: str,
    kind: str = "num",
    second_metric: str | None = None,
    more_metrics: Sequence[str] = (),
) -> str:
    """Rows = methods, columns = categories + overall, cells = ``metric`` (``a/b`` with a second,
    ``a/b/c...`` with ``more_metrics``).

    ``methods[name][category or "overall"][metric]`` holds the values.
    """
    headers = ["method", *categories, "overall"]
    rows = []
    for name, per_category in methods.items():
        row = [name]
        for column in [*categories, "overall"]:
            values = per_category.get(column, {})
            cell = format_value(values.get(metric), kind)
            for other in ([second_metric] if second_metric else []) + list(more_metrics):
                cell += "/" + format_value(values.get(other), kind)
            row.append(cell)
        rows.append(row)
    return markdown_table(headers, rows)


# --------------------------------------------------------------------------------------------------
# The evaluation report (report.md)

#: NOCS mAP columns of the report (legacy IoU; exact IoU25/50 are added beside them).
MAP_COLUMNS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")


def _map_table(maps: Mapping[str, Mapping | None]) -> str:
    rows = []
    columns: list[str] = []
    for result in maps.values():
        if result:
            columns = [k for k in _map_columns(result)]
            break
    if not columns:
        return "(the NOCS mAP was not computed)\n"
    for name, result in maps.items():
        if not result:
            continue
        flat = _map_columns(result)
        rows.append([name] + [format_value(flat.get(k), "pct", 1) for k in columns])
    return markdown_table(["method", *columns], rows)


def _map_columns(result: Mapping) -> dict[str, float]:
    """The reported NOCS columns (docs/formats.md 1.7) of a :func:`nocs_map_metrics` result."""
    flat: dict[str, float] = {}
    legacy = (result.get("legacy") or {}).get("mAP", {})
    exact = (result.get("exact") or {}).get("mAP", {})
    for key in MAP_COLUMNS:
        if key in legacy and legacy[key] is not None:
            flat[key] = float(legacy[key])
    for key in ("IoU25", "IoU50"):
        if key in exact and exact[key] is not None:
            flat[f"{key} (exact)"] = float(exact[key])
    return flat


def model_variant(config) -> str:
    """What the evaluated "Glissando-Net" is, in words: the paper's network or which of the
    documented switches differ (``GlissandoConfig`` fields; docs/model.md)."""
    if config is None:
        return "unknown"
    parts = []
    if not config.point_encoder:
        parts.append("Glissando-Net* (no point-cloud encoder)")
    if not config.encoder_transform:
        parts.append("DisEn")
    if not config.decoder_transform:
        parts.append("DisDe")
    if config.pose_head != "decoder":
        parts.append(f"pose head {config.pose_head}")
    if config.num_categories:
        to_decoder = " feeding the point decoder" if config.category_to_decoder else ""
        parts.append(f"auxiliary category head{to_decoder} (not in the paper)")
    if config.category_templates:
        parts.append("learned per-category point templates (not in the paper)")
    if config.category_input:
        parts.append("the object's category given as input, as to the category-mean baseline")
    if config.image_norm != "group":
        parts.append(f"{config.image_norm} norm in the U-Net (not in the paper)")
    parts.append("masked input crops" if config.input_masked else "unmasked crops")
    if len(parts) == 1:
        return f"Glissando-Net as in the paper, {parts[0]}"
    return ", ".join(parts)


#: The row of the size and translation tables for `glissando.evaluation.records.size_depth_bound`.
BOUND_LABEL = "bound: best predictor that cannot see the size (masked crops, generated data)"


def _method_tables(
    methods: Mapping[str, Mapping],
    categories: Sequence[str],
    bound: Mapping[str, Mapping] | None = None,
) -> str:
    with_bound = {**methods, BOUND_LABEL: bound} if bound else methods
    text = (
        "### Shape: Chamfer x1000 (squared distances, two directions summed; lower is better)\n\n"
    )
    text += category_table(methods, categories, "chamfer_x1000")
    text += "\n### Pose: APP (alpha = 0.2 / 0.5; higher is better), predicted scale\n\n"
    text += category_table(methods, categories, "app_0.2", "pct", second_metric="app_0.5")
    text += "\n### Pose: APP (alpha = 0.2 / 0.5), ground-truth scale (GT scale)\n\n"
    text += category_table(
        methods, categories, "app_0.2_gt_scale", "pct", second_metric="app_0.5_gt_scale"
    )
    text += "\n### Pose: 10deg10cm accuracy (higher is better)\n\n"
    text += category_table(with_bound, categories, "acc_10deg10cm", "pct")
    text += "\n### Pose errors: mean rotation error (deg) / mean translation error (cm)\n\n"
    text += category_table(with_bound, categories, "rot_err_deg", second_metric="trans_err_cm")
    text += "\n### Rotation: median error (deg)\n\n"
    text += category_table(methods, categories, "rot_err_median_deg")
    text += "\n### Rotation: share of objects under 10 / 20 / 30 deg\n\n"
    text += category_table(
        methods,
        categories,
        "rot_under_10deg",
        "pct",
        second_metric="rot_under_20deg",
        more_metrics=("rot_under_30deg",),
    )
    text += (
        "\n### Scale-agnostic pose (LaPose): translation error in box diagonals "
        "`||t_hat/s_hat - t/s||` / 10deg & 0.2 diagonals\n\n"
    )
    text += category_table(methods, categories, "trans_err_diag", second_metric="acc_10deg_0.2d")
    text += "\n### Size: mean relative scale error (%)\n\n"
    text += category_table(with_bound, categories, "scale_err_pct")
    return text


def _overall_table(methods: Mapping[str, Mapping]) -> str:
    rows = []
    for name, per_category in methods.items():
        overall = per_category.get("overall", {})
        rows.append(
            [
                name,
                format_value(overall.get("chamfer_x1000")),
                format_value(overall.get("acc_10deg10cm"), "pct"),
                format_value(overall.get("app_0.2"), "pct")
                + "/"
                + format_value(overall.get("app_0.5"), "pct"),
                format_value(overall.get("app_0.2_gt_scale"), "pct")
                + "/"
                + format_value(overall.get("app_0.5_gt_scale"), "pct"),
            ]
        )
    return markdown_table(
        ["method", "Chamfer x1000", "10deg10cm", "APP 0.2/0.5", "APP 0.2/0.5 (GT scale)"], rows
    )


def pix3d_table(table: Mapping[str, Any]) -> str:
    """The paper's Table 4 layout (:func:`glissando.evaluation.pix3d.table4`): one row per
    method (ours, then the paper's for the split's protocol), the nine categories in the
    paper's order, the mean over the nine and over the seven without tool and wardrobe (Chamfer
    x1000 of the Total3D-comparable protocol; lower is better)."""
    categories = list(table["categories"])
    headers = ["method", *categories, "mean (9)", "mean (7)"]
    rows = []
    for source in ("ours", "paper"):
        for name, row in table[source].items():
            cells = [name] + [format_value(row.get(c)) for c in categories]
            for key in ("mean_9", "mean_7"):
                cell = format_value(row.get(key))
                expected = 9 if key == "mean_9" else 7
                count = row.get(f"{key}_categories", expected)
                if row.get(key) is not None and count != expected:
                    cell += f" ({count})"
                cells.append(cell)
            rows.append(cells)
    return markdown_table(headers, rows)


def _pix3d_section(table: Mapping[str, Any]) -> list[str]:
    points = table["points"]
    lines = [
        f"\n## Pix3D shape, {table['protocol'] or table['split']} (paper Table 4 layout)\n",
        f"Split `{table['split']}`: {table['protocol_name']}. Chamfer x1000 with the "
        "Total3D-comparable protocol (docs/formats.md, Pix3D): each cloud centred on its box "
        "centre, longest box side 2, squared distances, mean per direction, two directions "
        f"summed; {points['predicted']} predicted and {points['ground_truth']} ground-truth "
        f"points (the protocol: {points['protocol']} per surface). Per category the mean over "
        "its objects; mean (9) over the nine categories, mean (7) without tool and wardrobe; "
        "a number in brackets is how many categories a mean covers when the split lacks some. "
        "The category-mean baseline is fitted on "
        f"{', '.join(table['train_splits']) or 'no split'} only. The paper's rows are its "
        "Table 4 (their means recomputed from its per-category values).\n\n",
        pix3d_table(table),
    ]
    return lines


#: At most this many not-predicted detections and bad files are listed in report.md (all of
#: them are in metrics.json).
LISTED_IN_REPORT = 50


def _listed(entries: Sequence[Mapping[str, Any]], describe, where: str) -> list[str]:
    """Markdown bullets for the first :data:`LISTED_IN_REPORT` entries, and where the rest are."""
    lines = [f"- {describe(entry)}\n" for entry in entries[:LISTED_IN_REPORT]]
    if len(entries) > LISTED_IN_REPORT:
        lines.append(
            f"- ... and {len(entries) - LISTED_IN_REPORT} more in metrics.json ({where})\n"
        )
    return lines


def _detections_section(section: Mapping[str, Any]) -> list[str]:
    left_out = "; ".join(f"{n} {reason}" for reason, n in section["left_out"].items())
    not_evaluated = section.get("files_not_evaluated", [])
    files = f"{section['files']} detection files" if "files" in section else "detection files"
    if not_evaluated:
        files += (
            f" ({len(not_evaluated)} of them for images not evaluated, not read: "
            "metrics.json detections.files_not_evaluated)"
        )
    lines = [
        "\n## NOCS mAP, detections (the peers' protocol)\n",
        f"Crops from the masks of the detections in `{section['source']}` "
        f"({section['format']}), each with the detector's class and score; false positives, "
        "missed objects and wrong classes count (matching by 3D IoU as the official code). "
        f"{files}; {section['images']} images evaluated, with {section['detections']} "
        f"detections in their files, {section['predicted']} predicted"
        + (f"; left out: {left_out}" if left_out else "")
        + f". Per-image results pickles: `{section['results']}/`.\n\n",
    ]
    not_predicted = section.get("not_predicted", [])
    if not_predicted:
        lines.append(
            "Detections not predicted (file, image, detection index in the file: why):\n\n"
        )
        lines.extend(
            _listed(
                not_predicted,
                lambda e: f"`{e['file']}`, {e['image']}, detection {e['detection']}: {e['reason']}",
                "detections.not_predicted",
            )
        )
        lines.append("\n")
    if section.get("bad_files"):
        lines.append("Detection files that could not be read (their objects count as missed):\n\n")
        lines.extend(_listed(section["bad_files"], lambda e: e["reason"], "detections.bad_files"))
        lines.append("\n")
    lines.append(_map_table(section["nocs_map"]))
    return lines


#: The paper's occlusion results (its Table 7 and the text beside it): Chamfer ("mm" in the
#: paper, the same scale as Chamfer x1000 here, docs/formats.md 4) and 10deg10cm accuracy.
PAPER_OCCLUSION = {
    "chamfer_x1000": {
        "none": 0.56,
        "bottom": 0.85,
        "centre": 0.74,
        "left": 1.13,
        "right": 0.89,
        "top": 2.23,
        "average over occlusions": 1.17,
    },
    "acc_10deg10cm": {
        "none": 0.3426,
        "bottom": 0.2236,
        "centre": 0.2677,
        "left": 0.2196,
        "right": 0.2207,
        "top": 0.0956,
        "average over occlusions": 0.2054,
    },
}
#: Columns of the occlusion table: the paper's order, with the unoccluded case first.
OCCLUSION_COLUMNS = (
    ("none", "no occlusion"),
    ("bottom", "bottom"),
    ("centre", "centre"),
    ("left", "left"),
    ("right", "right"),
    ("top", "top"),
    ("average over occlusions", "overall (occluded)"),
)


def occlusion_section(
    occlusion: Mapping[str, Mapping], protocol: Mapping[str, Any] | None = None
) -> str:
    """The occlusion study in the paper's Table 7 layout (cases as columns, the paper's rows
    beside ours) with a sentence on what was evaluated (``protocol``: ``images``,
    ``images_drawn``, ``objects``, ``block_on``, ``seed``, ``sample_list``)."""
    text = []
    if protocol:
        block = (
            "1/3 of the object's crop"
            if protocol.get("block_on") == "crop"
            else "1/3 of the full image, as the crop sees it"
        )
        drawn = protocol.get("images_drawn")
        what = (
            f"{drawn} images (of {protocol['images']} asked for, seed {protocol['seed']}; list in "
            f"`{protocol['sample_list']}`), {protocol['objects']} objects"
            if drawn is not None
            else f"{protocol['objects']} samples (one object per image, seed {protocol['seed']})"
        )
        text.append(
            f"Evaluated on {what}: a black block of {block} (the bottom or top third of the "
            "rows, the left or right third of the columns, or the central third of both) "
            "blanks the input; no occlusion in training. Overall = mean over the five "
            "occlusions (equal-size cases, as the paper's). Paper: NOCS synthetic test data, "
            "2K images.\n"
        )
    header = ["", *(label for _, label in OCCLUSION_COLUMNS)]
    rows = []
    for metric, label, kind in (
        ("chamfer_x1000", "Chamfer x1000", "num"),
        ("acc_10deg10cm", "10deg10cm", "pct"),
    ):
        rows.append(
            [
                f"{label} (ours)",
                *(
                    format_value(occlusion.get(k, {}).get(metric), kind)
                    for k, _ in OCCLUSION_COLUMNS
                ),
            ]
        )
        rows.append(
            [
                f"{label} (paper)",
                *(format_value(PAPER_OCCLUSION[metric][k], kind) for k, _ in OCCLUSION_COLUMNS),
            ]
        )
    text.append(markdown_table(header, rows))
    return "\n".join(text)


def write_report(
    out_dir: Path,
    summary: Mapping[str, Any],
    methods: Mapping[str, Mapping],
    categories: Sequence[str],
    maps: Mapping[str, Mapping | None],
    occlusion: Mapping[str, Mapping] | None,
    figures: Mapping[str, str],
    *,
    pix3d: Mapping[str, Any] | None = None,
    detections: Mapping[str, Any] | None = None,
    occlusion_protocol: Mapping[str, Any] | None = None,
    bound: Mapping[str, Any] | None = None,
) -> Path:
    """``report.md`` in the paper's table layout with the figures embedded: the per-method
    aggregates of ``methods`` (:func:`glissando.evaluation.records.aggregate`), the NOCS mAP
    results of ``maps``, the occlusion rows and the figure paths (relative to ``out_dir``);
    ``pix3d`` is the paper's Table 4 section (:func:`glissando.evaluation.pix3d.table4`) for a
    Pix3D split; ``detections`` the detection protocol's section of metrics.json
    (:func:`glissando.evaluation.detections.detection_section`); ``bound`` the size and depth
    bound of generated data (:func:`glissando.evaluation.records.size_depth_bound`), a row of
    the translation and size tables."""
    lines = [f"# Glissando evaluation: {summary['split']}\n"]
    lines.append(
        f"Checkpoint `{summary['checkpoint']}`, data `{summary['data']}`, split "
        f"`{summary['split']}`: {summary['objects']} objects ({summary['skipped']} bad samples "
        f"skipped), {summary['seconds']:.1f} s. Inference with z = 0 (no point cloud, no pose "
        "input). Per-category values are means over objects; **overall = mean over "
        "categories**. Chamfer x1000 is squared-distance, two directions summed, on "
        "NOCS-normalised canonical shapes.\n"
    )
    if summary.get("model_variant"):
        lines.append(f"Model: {summary['model_variant']}.\n")
    if summary.get("dropped"):
        dropped = ", ".join(f"{n} {reason}" for reason, n in summary["dropped"].items())
        lines.append(f"Left out by the loader before evaluation: {dropped}.\n")
    if summary.get("problems"):
        lines.append(
            f"Bad files the loader reported ({len(summary['problems'])}; an object whose files "
            "are bad is not evaluated):\n\n"
        )
        lines.extend(
            _listed(
                summary["problems"], lambda e: f"`{e['file']}`: {e['reason']}", "summary.problems"
            )
        )
        lines.append("\n")
    if pix3d:
        lines.extend(_pix3d_section(pix3d))
    lines.append("## Overall (paper Table 3 layout)\n")
    lines.append(_overall_table(methods))
    heads = {
        name: per_category["overall"]["category_acc"]
        for name, per_category in methods.items()
        if "category_acc" in per_category.get("overall", {})
    }
    for name, accuracy in heads.items():
        lines.append(
            f"\nCategory accuracy of {name}'s auxiliary category head (not in the paper; mean "
            f"over categories): {format_value(accuracy, 'pct')}.\n"
        )
    lines.append("\n## Per category (paper Tables 1-2 layout)\n")
    lines.append(_method_tables(methods, categories, bound))
    lines.append(
        "\n## NOCS mAP, ground-truth masks (the paper's protocol)\n\nEvery object cropped with "
        "its ground-truth mask, one prediction per object with its true class and score 1. "
        "3D IoU and degree-cm AP; IoU columns use the official code's legacy IoU unless marked "
        "exact.\n\n"
    )
    lines.append(_map_table(maps))
    if detections:
        lines.extend(_detections_section(detections))
    if occlusion:
        lines.append("\n## Occlusion study (paper Table 7 layout)\n")
        lines.append(occlusion_section(occlusion, occlusion_protocol))
    if figures:
        lines.append("\n## Figures\n")
        captions = {
            "qualitative": "Input crop | ground-truth shape, ground-truth rotation | predicted "
            "shape, predicted rotation (viewed along the optical axis; NOCS colours)",
            "overlays": "Predicted posed cloud, its 3-D box and axes projected on the input crop",
            "curves": "Training curves (from the run's metrics.csv)",
        }
        for key, rel in figures.items():
            lines.append(f"\n**{captions.get(key, key)}**\n\n![{key}]({rel})\n")
    path = out_dir / "report.md"
    path.write_text("\n".join(lines))
    return path
