"""``glissando demo --out runs/demo``: synthetic data, train demo.yaml, evaluate, report."""

from __future__ import annotations

from glissando.commands import add_set_argument


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="end-to-end demo: synthetic data -> training -> evaluation report",
        description=(
            "Generate a small synthetic NOCS-format dataset, train configs/demo.yaml on it, "
            "evaluate on the held-out instances (camera_test) and write OUT/report.md. Rerunning "
            "skips finished stages (and resumes an interrupted training)."
        ),
    )
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    parser.add_argument(
        "--config", default=None, help="training config (default configs/demo.yaml)"
    )
    add_set_argument(parser, help="override training config values")
    parser.add_argument("--force", action="store_true", help="redo every stage")
    parser.set_defaults(func=run)


def run(args) -> int:
    from glissando.demo import run_demo

    run_demo(args.out, config=args.config, overrides=args.overrides, force=args.force)
    return 0
