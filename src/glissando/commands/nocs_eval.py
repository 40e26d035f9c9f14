"""``glissando nocs-eval DIR [--iou legacy|exact] [--json OUT]``: NOCS mAP of results pickles.

Scores a folder of per-image results pickles in the official NOCS layout (``results_*.pkl``, from
any method) with :func:`glissando.evaluation.nocs_map.nocs_map` and prints the table. Pickles
are read only through :func:`glissando.io_pickle.restricted_load` (numpy arrays and builtins,
nothing else).
"""

from __future__ import annotations

import sys

#: Columns of the printed table (the NOCS paper's headline metrics).
TABLE_COLUMNS = (
    "IoU25",
    "IoU50",
    "IoU75",
    "5deg2cm",
    "5deg5cm",
    "10deg2cm",
    "10deg5cm",
    "10deg10cm",
)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "nocs-eval",
        help="NOCS 3D IoU and degree-cm mAP of a folder of results_*.pkl",
        description=(
            "Score per-image results pickles in the official NOCS layout (gt_class_ids, gt_RTs, "
            "gt_scales, gt_handle_visibility, pred_class_ids, pred_RTs, pred_scales, "
            "pred_scores) and print AP per class and mean, in percent. See docs/metrics.md."
        ),
    )
    parser.add_argument("dir", metavar="DIR", help="folder holding results_*.pkl")
    parser.add_argument(
        "--iou",
        choices=("legacy", "exact"),
        default="legacy",
        help="3D IoU: 'legacy' reproduces the official code (published numbers), 'exact' is the "
        "true oriented-box IoU (default legacy)",
    )
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the result as JSON")
    parser.add_argument(
        "--legacy-nan-match",
        action="store_true",
        help="reproduce the official rotation error exactly (no cosine clipping; NaN = match)",
    )
    parser.set_defaults(func=run)


def load_results(folder) -> tuple[list[dict], list[str]]:
    """All per-image dicts of ``folder/results_*.pkl`` (sorted by name; a file may hold one dict or
    a list of dicts), and one message per file that could not be used (it is skipped)."""
    from pathlib import Path

    from glissando.errors import UserError
    from glissando.evaluation.nocs_map import check_results_entry
    from glissando.io_pickle import restricted_load

    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: folder not found")
    files = sorted(folder.glob("results_*.pkl"))
    if not files:
        raise UserError(f"{folder}: no results_*.pkl files")
    results, skipped = [], []
    for path in files:
        try:
            data = restricted_load(path)
            items = data if isinstance(data, list) else [data]
            for k, item in enumerate(items):
                check_results_entry(item, f"{path}[{k}]" if isinstance(data, list) else str(path))
        except (UserError, ValueError) as err:
            skipped.append(str(err))
            continue
        results.extend(items)
    return results, skipped


def format_table(result: dict) -> str:
    """The per-class and mean APs in percent as a Markdown table."""
    columns = [c for c in TABLE_COLUMNS if c in result["mAP"]]
    header = "| class | n_gt | " + " | ".join(columns) + " |"
    lines = [header, "|" + "---|" * (len(columns) + 2)]

    def cell(v: float) -> str:
        return "n/a" if v != v else f"{100 * v:.1f}"

    for name in result["classes"]:
        row = result["per_class"][name]
        cells = " | ".join(cell(row[c]) for c in columns)
        lines.append(f"| {name} | {result['num_gt'][name]} | {cells} |")
    total = sum(result["num_gt"].values())
    lines.append(
        f"| **mean** | {total} | " + " | ".join(cell(result["mAP"][c]) for c in columns) + " |"
    )
    return "\n".join(lines)


def run(args) -> int:
    import json
    import math

    from glissando.errors import UserError
    from glissando.evaluation.nocs_map import nocs_map
    from glissando.outputs import atomic_write_text, output_file

    if args.json:
        output_file(args.json, "--json")  # before the work: a folder or a path under a file
    results, skipped = load_results(args.dir)
    for message in skipped:
        print(f"skipped: {message}", file=sys.stderr)
    if not results:
        raise UserError(f"{args.dir}: none of the {len(skipped)} results file(s) could be used")
    try:
        out = nocs_map(results, iou=args.iou, legacy_nan_match=args.legacy_nan_match)
    except UserError:
        raise
    except ValueError as err:
        raise UserError(f"{args.dir}: {err}") from err
    print(
        f"NOCS mAP of {len(results)} images in {args.dir} (3D IoU: {args.iou}; pose pairs "
        f"pre-matched at IoU > {out['pose_iou_threshold']}; AP in %)"
    )
    print(format_table(out))
    for side, counts in out["unscored_class_ids"].items():
        if counts:
            listed = ", ".join(f"id {k}: {v}" for k, v in counts.items())
            print(
                f"warning: {sum(counts.values())} {side} object(s) with class ids outside "
                f"1..{len(out['classes'])} were not scored ({listed})",
                file=sys.stderr,
            )
    if args.json:

        def plain(v):
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if isinstance(v, float) and math.isnan(v):
                return None
            return v

        path = output_file(args.json, "--json")
        atomic_write_text(path, json.dumps(plain(out), indent=2) + "\n")
        print(f"wrote {path}")
    if skipped:
        print(
            f"{len(skipped)} results file(s) skipped (see above): the mAP covers the "
            f"{len(results)} image(s) read",
            file=sys.stderr,
        )
        return 2
    return 0
