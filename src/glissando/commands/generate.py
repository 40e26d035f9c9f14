"""``glissando generate``: write a synthetic dataset in the NOCS CAMERA format."""

from __future__ import annotations

import argparse

from glissando.errors import UserError

HELP = "generate a synthetic dataset in the NOCS CAMERA on-disk format"


def _instances(text: str) -> tuple[int, int, int]:
    parts = text.split(",")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected N or TRAIN,VAL,TEST integers, got {text!r}"
        ) from None
    if len(values) == 1:
        values = values * 3
    if len(values) != 3 or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(
            f"expected N or TRAIN,VAL,TEST integers >= 1, got {text!r}"
        )
    return tuple(values)


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "generate",
        help=HELP,
        description=(
            "Render procedural bottles, bowls, cameras, cans, laptops and mugs (plus distractors) "
            "on textured planes and write them exactly in the NOCS CAMERA format: "
            "OUT/CAMERA/<split>/<scene>/<image>_{color,coord,depth,mask}.png + _meta.txt, "
            "OUT/gts/<split>/results_<split>_<scene>_<image>.pkl and "
            "OUT/obj_models/<split>/<synset>/<model_id>/{model.obj,bbox.txt}, for the splits "
            "train, val and test (read by the NOCS loader as camera_train, camera_val, "
            "camera_test). The same arguments give byte-identical files; rerunning an "
            "interrupted run with the same arguments resumes it. See docs/synthetic-data.md."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="output folder (new, empty, or a run to resume)")
    p.add_argument(
        "--scenes-train", type=_count, metavar="N", default=8, help="scenes in the train split"
    )
    p.add_argument(
        "--scenes-val", type=_count, metavar="N", default=2, help="scenes in the val split"
    )
    p.add_argument(
        "--scenes-test", type=_count, metavar="N", default=2, help="scenes in the test split"
    )
    p.add_argument(
        "--images-per-scene",
        type=_count,
        default=4,
        help="views rendered of each scene (camera, lighting and exposure vary per view)",
    )
    p.add_argument(
        "--instances-per-category",
        type=_instances,
        default="16,4,4",
        metavar="N|TR,VA,TE",
        help="procedural shape instances per category in each split's model set: one count for "
        "all splits or TRAIN,VAL,TEST; the splits' instances are disjoint",
    )
    p.add_argument("--seed", type=_count, default=0, help="dataset seed")
    p.add_argument(
        "--workers",
        type=_count,
        default=2,
        help="worker processes (each owns a renderer); 0 or 1 renders in this process; the "
        "output does not depend on it",
    )
    p.add_argument(
        "--renderer",
        choices=("auto", "gl", "embree"),
        default="auto",
        help="gl: moderngl + headless EGL; embree: ray casting; auto: gl where EGL works, else "
        "embree (with a notice)",
    )
    p.add_argument("--min-objects", type=_count, default=1, help="category objects per scene, min")
    p.add_argument("--max-objects", type=_count, default=5, help="category objects per scene, max")
    p.add_argument(
        "--max-distractors",
        type=_count,
        default=2,
        help="class-0 distractors (boxes, spheres, cylinders, tori) per scene, 0..max",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from glissando.synth.generate import generate_dataset

    if args.images_per_scene < 1:
        raise UserError("--images-per-scene must be >= 1")
    summary = generate_dataset(
        args.out,
        scenes_train=args.scenes_train,
        scenes_val=args.scenes_val,
        scenes_test=args.scenes_test,
        images_per_scene=args.images_per_scene,
        instances_per_category=args.instances_per_category,
        seed=args.seed,
        workers=args.workers,
        renderer=args.renderer,
        min_objects=args.min_objects,
        max_objects=args.max_objects,
        max_distractors=args.max_distractors,
        progress=not args.no_progress,
    )
    rate = summary["generated"] / summary["seconds"] if summary["seconds"] > 0 else 0.0
    print(
        f"{summary['out']}: {summary['frames']} frames ({summary['generated']} generated, "
        f"{summary['already_complete']} already complete, {summary['failed']} failed), "
        f"{summary['models_written']} models written, renderer {summary['renderer']}, "
        f"{summary['seconds']:.1f} s ({rate:.1f} frames/s)"
    )
    for line in summary["failures"]:
        print(f"  failed: {line}")
    return 1 if summary["failed"] else 0
