"""Per-category pose tables from evaluation ``metrics.json`` files (docs/results.md, "Pose").

Usage: python tools/pose_tables.py LABEL=PATH/metrics.json [LABEL=PATH ...]

For every file, prints one Markdown row per method of its ``methods`` section (the model, and the
category-mean baseline where the evaluation fitted it): per category the mean / median rotation
error, then the overall rotation figures, 10deg10cm, the translation and scale errors and Chamfer
x1000; and the ``size_depth_bound`` row of generated data where present. The tables of
docs/results.md are this script's output, never typed by hand.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from glissando.categories import NOCS_CATEGORIES as CATEGORIES


def _value(entry: dict, key: str, scale: float = 1.0, digits: int = 1) -> str:
    value = entry.get(key)
    return "-" if value is None else f"{scale * value:.{digits}f}"


def rows(label: str, metrics: dict) -> list[str]:
    out = []
    sections = dict(metrics["methods"])
    if metrics.get("size_depth_bound"):
        sections["bound (masked crops)"] = metrics["size_depth_bound"]
    for method, per in sections.items():
        cells = [f"{label}: {method}"]
        for category in CATEGORIES:
            entry = per.get(category, {})
            cells.append(f"{_value(entry, 'rot_err_deg')} / {_value(entry, 'rot_err_median_deg')}")
        overall = per.get("overall", {})
        cells += [
            f"{_value(overall, 'rot_err_deg')} / {_value(overall, 'rot_err_median_deg')}",
            _value(overall, "rot_under_10deg", 100.0),
            _value(overall, "acc_10deg10cm", 100.0),
            _value(overall, "trans_err_cm"),
            _value(overall, "scale_err_pct"),
            _value(overall, "chamfer_x1000", digits=2),
        ]
        out.append("| " + " | ".join(cells) + " |")
    return out


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    header = (
        "| run: method | "
        + " | ".join(f"{c} rot. mean / median (deg)" for c in CATEGORIES)
        + " | overall rot. mean / median-of-categories | under 10 deg % | 10deg10cm % "
        "| trans. cm | scale % | Chamfer x1000 |"
    )
    print(header)
    print("|" + "---|" + "---:|" * (len(CATEGORIES) + 6))
    for item in argv:
        label, _, path = item.partition("=")
        if not path:
            raise SystemExit(f"pose_tables: expected LABEL=PATH, got {item!r}")
        file = Path(path)
        if not file.is_file():
            raise SystemExit(f"pose_tables: {file} not found")
        for row in rows(label, json.loads(file.read_text())):
            print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
