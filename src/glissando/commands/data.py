"""``glissando data check {nocs,pix3d,objectron} ROOT``: the dataset doctor (and ``data subset``,
the protocol sample lists of :mod:`glissando.data.samples`).

Walks a dataset folder in its standard layout, derives the ground truth of every instance the
way the loaders do (in parallel), and reports counts per split and category plus every problem
found (file, reason). It never stops at a bad file. With ``--json OUT`` it writes::

    {"dataset": ..., "root": ...,
     "instances": [{"image": <image path relative to ROOT without _color.png>, "instance_id": int,
                    "category": str, "model": <model path relative to ROOT>, "R": 3x3, "t": [3],
                    "s": float, "K": 3x3 (full image)}, ...],
     "problems": [{"file": ..., "reason": ...}, ...],
     "counts": {split: {category: n}}, "dropped": {split: {reason: n}}}

where ``x_cam = s R x_can + t`` maps canonical coordinates into the OpenCV camera frame (metres).
Exit code 0 when no problem was found, 1 otherwise (2 for a bad argument).
"""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "data",
        help="dataset tools (data download / add / check)",
        description=(
            "Dataset tools. `glissando data download DATASET ROOT` fetches a dataset, "
            "`glissando data add ROOT ARCHIVE` unpacks a downloaded archive into its place, "
            "`glissando data check DATASET ROOT` checks a dataset folder."
        ),
    )
    actions = parser.add_subparsers(dest="data_command", metavar="ACTION")
    check = actions.add_parser(
        "check",
        help="check a dataset folder and derive its ground truth",
        description=(
            "Walk a dataset folder in its standard layout, report counts per split and category "
            "and every problem found (file, reason); with --json write the derived ground truth."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    check.add_argument("dataset", choices=("nocs", "pix3d", "objectron"))
    check.add_argument("root", help="dataset root folder")
    check.add_argument(
        "--split",
        help="NOCS: camera_train, camera_val, camera_test, real_train, real_test (default: every "
        "split present); Pix3D: s1_train, s1_test, s2_train, s2_test (the Mesh R-CNN split files "
        "in ROOT) or all (default); Objectron: train, test or all (default)",
    )
    check.add_argument("--json", dest="json_out", help="write the report as JSON to this file")
    check.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    check.add_argument(
        "--no-cache",
        action="store_true",
        help="do not read or write the index cache (re-derive everything)",
    )
    check.add_argument("--quiet", action="store_true", help="no progress bar")
    check.set_defaults(func=run)
    _register_download(actions)
    _register_subset(actions)
    parser.set_defaults(func=lambda args: _no_action(parser))


def _no_action(parser) -> int:
    parser.print_help()
    return 2


def _check_nocs(args) -> dict:
    from glissando.data.nocs_index import build_index
    from glissando.data.nocs_layout import SPLITS, split_layout
    from glissando.errors import UserError

    root = args.root
    from pathlib import Path

    root_path = Path(root)
    if args.split:
        split_layout(args.split)  # UserError for an unknown name
        splits = [args.split]
    else:
        splits = [s for s in SPLITS if (root_path / SPLITS[s].images).is_dir()]
        if not splits:
            raise UserError(
                f"{root}: no NOCS split folder found (expected CAMERA/train, "
                "CAMERA/val, Real/train or Real/test)"
            )
    report = {"instances": [], "problems": [], "counts": {}, "dropped": {}}
    for split in splits:
        index = build_index(
            root,
            split,
            cache=None,
            use_cache=not args.no_cache,
            num_workers=args.workers,
            progress=not args.quiet,
        )
        counts: dict[str, int] = {}
        missing_models = set()
        for record in index["instances"]:
            counts[record["category"]] = counts.get(record["category"], 0) + 1
            if not record["model_exists"]:
                missing_models.add(record["model"])
            report["instances"].append(
                _instance_entry(record, record["image"], record["instance_id"], record["model"])
            )
        report["problems"].extend(index["problems"])
        report["problems"].extend(
            {"file": m, "reason": "mesh file not found"} for m in sorted(missing_models)
        )
        report["counts"][split] = {"images": index["num_images"], **counts}
        report["dropped"][split] = index["dropped"]
    return report


def _check_pix3d(args) -> dict:
    from glissando.data.pix3d import index_pix3d

    index = index_pix3d(args.root, args.split or "all")
    return _single_split_report(args, index, lambda record: (record["image"], 0, record["model"]))


def _check_objectron(args) -> dict:
    from glissando.data.objectron import index_objectron

    index = index_objectron(args.root, args.split or "all")
    return _single_split_report(
        args,
        index,
        lambda record: (f"{record['file']}@{record['offset']}", record["instance"], None),
    )


def _instance_entry(record: dict, image: str, instance_id, model: str | None) -> dict:
    """One entry of the report's ``instances``: the given identification, then the category and
    the pose of the index ``record``."""
    return {
        "image": image,
        "instance_id": instance_id,
        "category": record["category"],
        "model": model,
        "R": record["R"],
        "t": record["t"],
        "s": record["s"],
        "K": record["K"],
    }


def _single_split_report(args, index: dict, identify) -> dict:
    """The report of a dataset indexed as one split (Pix3D, Objectron), named ``args.split`` or
    ``"all"``; ``identify(record)`` gives the ``(image, instance_id, model)`` of a record."""
    counts: dict[str, int] = {}
    instances = []
    for record in index["instances"]:
        counts[record["category"]] = counts.get(record["category"], 0) + 1
        instances.append(_instance_entry(record, *identify(record)))
    split = args.split or "all"
    return {
        "instances": instances,
        "problems": index["problems"],
        "counts": {split: counts},
        "dropped": {split: index["dropped"]},
    }


def run(args) -> int:
    import json
    from pathlib import Path

    from glissando.errors import UserError

    if not Path(args.root).is_dir() and not (
        args.dataset == "objectron" and Path(args.root).is_file()
    ):
        raise UserError(f"{args.root}: dataset root folder not found")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be at least 1")
    check = {"nocs": _check_nocs, "pix3d": _check_pix3d, "objectron": _check_objectron}
    report = check[args.dataset](args)
    report = {"dataset": args.dataset, "root": str(args.root), **report}

    for split, counts in report["counts"].items():
        counts = dict(counts)
        images = counts.pop("images", None)
        parts = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        head = f"{images} images; " if images is not None else ""
        print(f"{args.dataset} {split}: {head}{parts or 'no instances'}")
        dropped = report["dropped"].get(split) or {}
        for reason, n in sorted(dropped.items()):
            print(f"  skipped by rule: {n} x {reason}")
    print(f"{len(report['instances'])} instances, {len(report['problems'])} problems")
    for problem in report["problems"]:
        print(f"  PROBLEM {problem['file']}: {problem['reason']}")
    if args.json_out:
        out = Path(args.json_out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(report, indent=1))
        except OSError as err:
            raise UserError(f"--json {out}: cannot write ({err})") from err
        print(f"wrote {out}")
    return 0 if not report["problems"] else 1


# --------------------------------------------------------------------------------------------------
# data download / data add (glissando.data.download)


def _register_download(actions) -> None:
    # The part tables live in glissando.data.download.catalogue; importing it here would pull
    # numpy into every `glissando --help`, so the help points to --dry-run and docs/data.md.
    download = actions.add_parser(
        "download",
        help="fetch a dataset's public archives and lay them out for the loaders",
        description=(
            "Fetch the public archives of NOCS (CAMERA + REAL275) or Pix3D (with the Mesh R-CNN "
            "split files), resumably, check them, unpack them exactly as the loaders read them "
            "and run `glissando data check` on the result. Re-running skips what is complete "
            "(recorded in ROOT/glissando_download.json). Parts (docs/data.md): nocs: "
            "camera_train camera_val camera_composed_depth real_train real_test gts obj_models "
            "(the default) and ikea_data; pix3d: pix3d and the split files pix3d_s1_train "
            "pix3d_s1_test pix3d_s2_train pix3d_s2_test (group: splits). --dry-run lists the "
            "chosen parts with their sizes on the server."
        ),
    )
    download.add_argument("dataset", choices=("nocs", "pix3d"))
    download.add_argument("root", help="dataset root folder (created if needed)")
    download.add_argument("--parts", nargs="+", metavar="PART", help="parts to fetch (see above)")
    download.add_argument(
        "--base-url",
        help="fetch every file from BASE_URL/<published file name> (a mirror) instead of the "
        "publishers' servers",
    )
    download.add_argument(
        "--keep-archives",
        action="store_true",
        help="keep the archives in ROOT/.download after unpacking (default: delete them); "
        "kept archives are re-hashed against the manifest on every run",
    )
    download.add_argument(
        "--retries", type=int, default=3, help="automatic resumptions of a broken transfer"
    )
    download.add_argument(
        "--dry-run",
        action="store_true",
        help="print the parts, their sizes on the server and the disk space needed; fetch nothing",
    )
    download.add_argument(
        "--no-check", action="store_true", help="do not run `glissando data check` afterwards"
    )
    download.add_argument(
        "--workers", type=int, default=None, help="processes for the check (default: all cores)"
    )
    download.add_argument("--quiet", action="store_true", help="no progress bars")
    download.set_defaults(func=run_download)

    add = actions.add_parser(
        "add",
        help="unpack an archive you downloaded into its place under a dataset root",
        description=(
            "Unpack a downloaded archive of a known kind into its place under ROOT, recognised by "
            "what it holds: any NOCS part, Pix3D, or Object-DeformNet's evaluation archive with "
            "the Mask R-CNN detections (-> ROOT/mrcnn_results, ROOT/nocs_results). The archive "
            "is checked (paths that would leave ROOT are refused, CRCs verified) and left in "
            "place."
        ),
    )
    add.add_argument("root", help="dataset root folder (created if needed)")
    add.add_argument("archive", help="the downloaded .zip archive")
    add.add_argument(
        "--kind",
        help="the archive's kind where its contents do not tell: a NOCS part name (e.g. "
        "camera_val, ikea_data), pix3d or mrcnn_results",
    )
    add.add_argument("--quiet", action="store_true", help="no progress bars")
    add.set_defaults(func=run_add)


def run_download(args) -> int:
    from glissando.data.download import DownloadOptions, download_dataset
    from glissando.errors import UserError

    if args.retries < 0:
        raise UserError(f"--retries {args.retries}: must be at least 0")
    options = DownloadOptions(
        base_url=args.base_url,
        keep_archives=args.keep_archives,
        retries=args.retries,
        progress=not args.quiet,
        dry_run=args.dry_run,
    )
    download_dataset(args.dataset, args.root, args.parts, options)
    if args.dry_run or args.no_check:
        return 0
    return _check_after_download(args)


def _check_after_download(args) -> int:
    """Run `glissando data check` on the downloaded root (through the parser, so the check
    runs with exactly the command's own defaults)."""
    from pathlib import Path

    from glissando.cli import build_parser
    from glissando.data.nocs_layout import SPLITS

    if args.dataset == "nocs" and not any(
        (Path(args.root) / layout.images).is_dir() for layout in SPLITS.values()
    ):
        print("no image split in place yet: nothing for `glissando data check` to check")
        return 0
    argv = ["data", "check", args.dataset, str(args.root)]
    if args.workers is not None:
        argv += ["--workers", str(args.workers)]
    if args.quiet:
        argv.append("--quiet")
    print(f"running glissando {' '.join(argv)}")
    check_args = build_parser().parse_args(argv)
    return int(check_args.func(check_args) or 0)


def run_add(args) -> int:
    from glissando.data.download import add_archive

    add_archive(args.root, args.archive, kind=args.kind, progress=not args.quiet)
    return 0


# --------------------------------------------------------------------------------------------------
# data subset (glissando.data.samples)


def _register_subset(actions) -> None:
    subset = actions.add_parser(
        "subset",
        help="write a seeded protocol subset (a sample list naming its images and objects)",
        description=(
            "Draw a reproducible subset of a NOCS split and write it as a sample list "
            "(docs/evaluation.md, 'Protocol subsets'): --per-category N objects of each of "
            "--categories (the ablation protocol: 200 of bottle, camera, mug), or every object "
            "of --images N images (the occlusion protocol: 2000). The same seed gives the same "
            "file. Use it as data.val_samples (training) or glissando evaluate --samples."
        ),
    )
    subset.add_argument("root", help="NOCS dataset root")
    subset.add_argument("--split", required=True, help="split to draw from (e.g. camera_val)")
    subset.add_argument("--out", required=True, help="sample-list JSON file to write")
    rule = subset.add_mutually_exclusive_group(required=True)
    rule.add_argument("--per-category", type=int, help="objects per category")
    rule.add_argument("--images", type=int, help="images (each with all its objects)")
    subset.add_argument(
        "--categories",
        nargs="+",
        default=None,
        help="with --per-category (default: bottle camera mug, the ablation protocol's)",
    )
    subset.add_argument("--seed", type=int, default=0)
    subset.set_defaults(func=run_subset)


def run_subset(args) -> int:
    from pathlib import Path

    from glissando.data import samples
    from glissando.data.options import DatasetOptions
    from glissando.data.registry import build_dataset
    from glissando.errors import UserError

    if args.categories is not None and args.per_category is None:
        raise UserError("--categories goes with --per-category")
    dataset = build_dataset("nocs", Path(args.root), args.split, DatasetOptions())
    if args.per_category is not None:
        categories = args.categories or list(samples.ABLATION_CATEGORIES)
        listed = samples.per_category_list(
            dataset, args.split, categories, args.per_category, args.seed
        )
        counts = ", ".join(
            f"{c} {min(n, args.per_category)}/{n}" for c, n in listed["available"].items()
        )
    else:
        listed = samples.image_list(dataset, args.split, args.images, args.seed)
        images = len({e["image"] for e in listed["samples"]})
        counts = f"{images}/{listed['available']['images']} images"
    path = samples.write_sample_list(args.out, listed)
    print(f"wrote {path}: {len(listed['samples'])} objects of {args.split} ({counts})")
    return 0
