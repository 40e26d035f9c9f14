"""``glissando reproduce``: the paper's ablations and claims on the synthetic benchmark."""

from __future__ import annotations


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "reproduce",
        help="train and evaluate every ablation of the paper on the synthetic benchmark",
        description=(
            "Run the reproduction plan (docs/reproduction.md): every variant of "
            "configs/reproduce/base.yaml for the same number of steps, evaluated on the held-out "
            "camera_test split, each in its own run folder under --out; finished runs are "
            "skipped, interrupted ones resume. Each evaluated checkpoint writes a small metrics "
            "record into --results, and the tables of --doc are regenerated from those records."
        ),
    )
    parser.add_argument(
        "--out", default="runs/reproduce", help="run folders (default runs/reproduce)"
    )
    parser.add_argument(
        "--data",
        default=None,
        help="benchmark dataset (default OUT/data, generated when missing; runs/demo/data of "
        "`glissando demo` is the same dataset)",
    )
    parser.add_argument(
        "--results",
        default="docs/reproduction",
        help="folder of the metrics records (default docs/reproduction)",
    )
    parser.add_argument(
        "--doc",
        default=None,
        help="Markdown file whose generated block is rewritten from the records (e.g. "
        "docs/results.md)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="RUN",
        help="run ids (full-s0), variant names (full: all its seeds) or 'budget'",
    )
    parser.add_argument("--rerun", action="store_true", help="redo the selected runs from scratch")
    parser.add_argument("--list", action="store_true", help="print the plan and exit")
    parser.add_argument(
        "--tables", action="store_true", help="only regenerate --doc from the records"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from glissando.errors import UserError
    from glissando.reproduce.runner import finished, run_reproduction, select_runs
    from glissando.reproduce.tables import update_document

    if args.threads is not None:
        if args.threads < 1:
            raise UserError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    if args.list:
        for spec in select_runs(args.only):
            state = "finished" if finished(spec, Path(args.results)) else "to run"
            print(f"{spec.run_id:24s} {state:9s} {' '.join(spec.overrides)}")
        return 0
    if args.tables:
        if args.doc is None:
            raise UserError("--tables needs --doc FILE")
        print(f"reproduce: wrote {update_document(args.doc, args.results)}")
        return 0
    outcome = run_reproduction(
        args.out,
        data=args.data,
        results=args.results,
        doc=args.doc,
        only=args.only,
        rerun=args.rerun,
    )
    print(
        "reproduce: "
        + ", ".join(f"{len(v)} {k}" for k, v in outcome.items())
        + (f" (failed: {', '.join(outcome['failed'])})" if outcome["failed"] else "")
    )
    return 1 if outcome["failed"] else 0
