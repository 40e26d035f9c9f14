"""``glissando evaluate CHECKPOINT --data ROOT --split SPLIT --out DIR``: metrics and report."""

from __future__ import annotations

import sys


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="evaluate a checkpoint: metrics.json, report.md, report.html, figures",
        description=(
            "Run inference (z = 0, no point cloud) over a split and write DIR/metrics.json, "
            "DIR/report.html (interactive: the tables, 3-D samples, error plots), "
            "DIR/report.md (the paper's table layout), DIR/figures/*.png and official-style "
            "per-image results pickles in DIR/results/. See docs/evaluation.md."
        ),
    )
    parser.add_argument("checkpoint", help="training checkpoint (.ckpt)")
    parser.add_argument(
        "--data", required=True, help="dataset root (of the checkpoint's dataset, data.dataset)"
    )
    parser.add_argument(
        "--split",
        default=None,
        help="split to evaluate (default: the checkpoint's data.val_split; e.g. camera_val, "
        "real_test, s1_test, s2_test)",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--baseline",
        default=None,
        metavar="CKPT",
        help="second checkpoint reported beside the first (e.g. the no-point-encoder ablation)",
    )
    parser.add_argument(
        "--train-split",
        default=None,
        help="split the category-mean baseline is fitted on (default: the checkpoint's "
        "data.train_splits; 'none' to skip)",
    )
    parser.add_argument(
        "--detections",
        nargs="?",
        const=True,
        default=None,
        metavar="PATH",
        help="NOCS splits: also evaluate on detections (the peers' REAL275 protocol), a folder of "
        "Mask R-CNN results_*.pkl or <scene>_<image>.json detection files; without PATH, "
        "ROOT/mrcnn_results/real_test (real_test) or ROOT/mrcnn_results/val (camera_val), "
        "where `glissando data add ROOT deformnet_eval.zip` puts them",
    )
    parser.add_argument("--no-occlusion", action="store_true", help="skip the occlusion study")
    parser.add_argument(
        "--occlusion-images",
        type=int,
        default=2000,
        metavar="N",
        help="images of the split the occlusion study draws (seeded; every object of a drawn "
        "image is evaluated; default 2000, the paper's)",
    )
    parser.add_argument(
        "--occlusion-on",
        choices=("crop", "image"),
        default="crop",
        help="the occlusion block covers 1/3 of the object's crop (default) or of the full "
        "image (docs/evaluation.md, 'Occlusion study')",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    parser.add_argument("--max-samples", type=int, default=None, help="evaluate at most N objects")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an earlier evaluation in --out"
    )
    parser.set_defaults(func=run)


def _train_split(value: str | None) -> str | None:
    """``--train-split``: None (not given) -> the checkpoint's training splits; 'none' -> no
    category-mean baseline."""
    from glissando.evaluation.run import TRAINING_SPLITS

    if value is None:
        return TRAINING_SPLITS
    return None if value.lower() == "none" else value


def run(args) -> int:
    from pathlib import Path

    from glissando.devices import resolve_device
    from glissando.errors import UserError
    from glissando.evaluation.run import evaluate
    from glissando.outputs import check_fresh, staged_dir

    if args.batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.num_workers < 0:
        raise UserError(
            f"--num-workers must be >= 0 (0: load in this process), got {args.num_workers}"
        )
    if args.occlusion_images < 1:
        raise UserError(f"--occlusion-images must be >= 1, got {args.occlusion_images}")
    if args.max_samples is not None and args.max_samples < 1:
        raise UserError(f"--max-samples must be >= 1, got {args.max_samples}")
    if not Path(args.data).is_dir():
        raise UserError(f"--data {args.data}: folder not found")
    device = resolve_device(args.device, "--device")
    check_fresh(Path(args.out), "--out", args.overwrite)
    # Every file appears at once: an interrupted or failed evaluation (a bad checkpoint too)
    # leaves no report behind, and an earlier one in --out is replaced only as a whole.
    with staged_dir(args.out, "--out", args.overwrite) as staging:
        metrics = evaluate(
            args.checkpoint,
            args.data,
            args.split,
            staging,
            shown_out_dir=args.out,
            baseline_checkpoint=args.baseline,
            train_split=_train_split(args.train_split),
            occlusion=not args.no_occlusion,
            occlusion_images=args.occlusion_images,
            occlusion_on=args.occlusion_on,
            max_samples=args.max_samples,
            batch_size=args.batch_size,
            num_workers=args.num_workers,
            device=device,
            figures=not args.no_figures,
            detections=args.detections,
        )
    skipped = int(metrics["summary"].get("skipped") or 0)
    if skipped:
        # The report is complete for what could be read; the exit code says something was not.
        print(
            f"glissando evaluate: {skipped} sample(s) could not be read and were skipped "
            f"(summary.skipped in {Path(args.out) / 'metrics.json'}); the metrics cover the "
            f"{metrics['summary']['objects']} evaluated",
            file=sys.stderr,
        )
        return 2
    return 0
