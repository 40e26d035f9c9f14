"""The NOCS index: one record per usable instance of a split (its files, pose and box), built
per frame in parallel and cached as JSON keyed by the split's files and the options
(:func:`build_index`; filtering and skip reasons in :mod:`glissando.data.nocs`'s module
docstring).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from glissando import geometry
from glissando.categories import NOCS_CATEGORIES, NOCS_SYMMETRIC
from glissando.data.io import (
    MASK_BACKGROUND,
    parse_meta,
    read_coord,
    read_depth,
    read_mask,
    read_vector_file,
)
from glissando.data.meshes import cache_dir
from glissando.data.nocs_ground_truth import (
    camera_pose,
    gts_poses,
    handle_visibility,
    load_pickle,
    real_train_pose,
    sample_error_file,
    sample_error_reason,
    spd_poses,
)
from glissando.data.nocs_layout import (
    BROKEN_MODELS,
    CAMERA_K,
    MAX_BOX_HEIGHT,
    MAX_BOX_WIDTH,
    MIN_DEPTH_PIXELS,
    REAL_K,
    SPLITS,
    IndexOptions,
    model_files,
    split_layout,
)
from glissando.data.schema import SampleError, raise_first_problem
from glissando.errors import UserError

#: Bumped when the index records change (part of the cache key).
_INDEX_VERSION = 1


def index_image(root: str, split: str, image: str, options: IndexOptions) -> dict[str, Any]:
    """Ground-truth records of one image (never raises on bad files).

    Args:
        root: dataset root; split: a :data:`SPLITS` name; image: the image path relative to root
        without the ``_color.png`` suffix (for example ``"CAMERA/train/00000/0000"``).
    Returns:
        ``{"instances": [record, ...], "problems": [{"file", "reason"}, ...], "dropped":
        {reason: count}}``. A record holds ``image, instance_id, class_id, category, model_key,
        model, model_exists, R, t, s, K, box, mask_pixels, extents, handle_visible, symmetric,
        pose_source, fit_error``.
    """
    root_path = Path(root)
    layout = SPLITS[split]
    base = root_path / image
    K = CAMERA_K if layout.kind == "camera" else REAL_K
    problems: list[dict[str, str]] = []
    dropped: Counter = Counter()
    out = {"instances": [], "problems": problems, "dropped": dropped}

    def problem(file: Path | str, reason: str) -> None:
        # Files are reported relative to the root (portable JSON reports).
        try:
            file = Path(file).relative_to(root_path)
        except ValueError:
            pass
        problems.append({"file": str(file), "reason": reason})

    try:
        meta = parse_meta(f"{base}_meta.txt")
        mask = read_mask(f"{base}_mask.png")
    except SampleError as err:
        problem(sample_error_file(err, base), sample_error_reason(err))
        return out
    if options.check_color:
        try:
            _check_color_header(Path(f"{base}_color.png"), mask.shape)
        except SampleError as err:
            problem(sample_error_file(err, base), sample_error_reason(err))
            return out
    present = set(np.unique(mask).tolist()) - {MASK_BACKGROUND}
    unlisted = sorted(present - {inst_id for inst_id, _, _ in meta})
    if unlisted:
        # Pixels of an instance with no meta line: the mask and _meta.txt do not belong together
        # (or the meta file is cut short). The listed instances are still used.
        problem(
            f"{base}_mask.png",
            f"mask id(s) {unlisted} have no line in {Path(f'{base}_meta.txt').name}",
        )
    targets = []
    for inst_id, class_id, model_key in meta:
        if class_id == 0:
            dropped["distractor (class 0)"] += 1
            continue
        if not 1 <= class_id <= len(NOCS_CATEGORIES):
            problem(f"{base}_meta.txt", f"instance {inst_id}: class id {class_id} not in 0..6")
            continue
        if inst_id not in present:
            dropped["instance not visible in the mask"] += 1
            continue
        if model_key in BROKEN_MODELS:
            dropped["known broken mesh"] += 1
            continue
        targets.append((inst_id, class_id, model_key))
    if not targets:
        if not any(c != 0 for _, c, _ in meta):
            return out
        if not present:
            problem(f"{base}_mask.png", "empty mask (no instance pixels)")
        return out

    boxes = {}
    for inst_id, _, _ in targets:
        inst_mask = mask == inst_id
        boxes[inst_id] = (geometry.mask_box(inst_mask), int(inst_mask.sum()))
    if options.spd_filter:
        for box, _ in boxes.values():
            if box[2] - box[0] > MAX_BOX_WIDTH or box[3] - box[1] > MAX_BOX_HEIGHT:
                dropped["image with a box wider than 600 or taller than 440 px"] += len(targets)
                return out

    # Poses from the SPD label file when present.
    spd = None
    label_path = Path(f"{base}_label.pkl")
    if options.use_spd_labels and label_path.is_file():
        try:
            spd = spd_poses(load_pickle(label_path), label_path)
        except SampleError as err:
            problem(label_path, sample_error_reason(err))
            spd = None

    gts = None
    if spd is None and split == "real_test":
        gts = gts_poses(root_path, layout, image, targets, problem)
        if gts is None:
            return out
    handle_vis = handle_visibility(root_path, layout, image, targets) if layout.gts else {}

    coord = depth = None
    if spd is None and gts is None:
        try:
            coord = read_coord(f"{base}_coord.png")
            depth = read_depth(_depth_path(root_path, image, base))
        except SampleError as err:
            problem(sample_error_file(err, base), sample_error_reason(err))
            return out
        if coord.shape[:2] != mask.shape or depth.shape != mask.shape:
            problem(
                f"{base}_coord.png",
                f"coord {coord.shape[:2]} / depth {depth.shape} / mask {mask.shape} sizes differ",
            )
            return out

    for inst_id, class_id, model_key in targets:
        category = NOCS_CATEGORIES[class_id - 1]
        mesh_rel, size_rel = model_files(root_path, layout, model_key)
        inst_mask = mask == inst_id
        box, n_pixels = boxes[inst_id]
        if options.spd_filter and depth is not None:
            n_depth = int((inst_mask & (depth > 0)).sum())
            if n_depth < MIN_DEPTH_PIXELS:
                dropped["fewer than 64 valid-depth pixels"] += 1
                continue
        # Normalised extents (diagonal 1) and, for Real, the metric scale.
        metric_scale = None
        try:
            if layout.kind == "camera":
                corners = read_vector_file(root_path / size_rel, (2, 3))
                extents = np.abs(corners[0] - corners[1])
            else:
                metric_extents = read_vector_file(root_path / size_rel, (3,))
                metric_scale = float(np.linalg.norm(metric_extents))
                extents = metric_extents / metric_scale
        except SampleError as err:
            problem(root_path / size_rel, f"instance {inst_id}: {sample_error_reason(err)}")
            continue
        try:
            if spd is not None:
                if inst_id not in spd:
                    dropped["instance missing from the SPD label file"] += 1
                    continue
                s, R, t = spd[inst_id]
                source, fit_error = "spd_label", 0.0
            elif gts is not None:
                s, R, t = geometry.decompose_srt(gts[inst_id], orthonormalize=True)
                s = float(s)
                source, fit_error = "gts", 0.0
            elif layout.kind == "camera":
                s, R, t, fit_error = camera_pose(coord, depth, inst_mask, K)
                source = "umeyama"
                if fit_error > options.max_alignment_residual_m:
                    problem(
                        f"{base}_coord.png",
                        f"instance {inst_id}: degenerate alignment "
                        f"(RMS residual {fit_error * 100:.2f} cm)",
                    )
                    continue
            else:
                R, t, fit_error = real_train_pose(coord, depth, inst_mask, K, metric_scale)
                s, source = metric_scale, "pnp"
                if fit_error > options.max_reprojection_px:
                    problem(
                        f"{base}_coord.png",
                        f"instance {inst_id}: degenerate alignment "
                        f"(median reprojection {fit_error:.2f} px)",
                    )
                    continue
        except (ValueError, np.linalg.LinAlgError) as err:
            problem(f"{base}_coord.png", f"instance {inst_id}: degenerate alignment ({err})")
            continue
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(s) and s > 0):
            problem(f"{base}_coord.png", f"instance {inst_id}: degenerate alignment (non-finite)")
            continue
        out["instances"].append(
            {
                "image": image,
                "instance_id": int(inst_id),
                "class_id": int(class_id),
                "category": category,
                "model_key": model_key,
                "model": mesh_rel,
                "model_exists": (root_path / mesh_rel).is_file(),
                "R": np.asarray(R, float).tolist(),
                "t": np.asarray(t, float).tolist(),
                "s": float(s),
                "K": K.tolist(),
                "box": [float(v) for v in box],
                "mask_pixels": n_pixels,
                "extents": [float(v) for v in extents],
                "handle_visible": bool(handle_vis.get(inst_id, True)),
                "symmetric": category in NOCS_SYMMETRIC,
                "pose_source": source,
                "fit_error": float(fit_error),
            }
        )
    return out


def _depth_path(root: Path, image: str, base: Path) -> str:
    """``<image>_depth.png``, or for CAMERA images without one the composed depth of
    ``camera_full_depths`` (equal to the synthetic depth on object pixels, docs/formats.md 1.2)."""
    own = f"{base}_depth.png"
    parts = image.split("/")
    if not Path(own).is_file() and parts[0] == "CAMERA" and len(parts) == 4:
        composed = root / "camera_full_depths" / parts[1] / parts[2] / f"{parts[3]}_composed.png"
        if composed.is_file():
            return str(composed)
    return own


def _check_color_header(path: Path, shape: tuple[int, int]) -> None:
    from PIL import Image

    try:
        with Image.open(path) as image:
            size = image.size
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, ValueError, SyntaxError) as err:
        raise SampleError(f"{path}: cannot decode image ({err})") from err
    if (size[1], size[0]) != tuple(shape):
        raise SampleError(
            f"{path}: colour image is {size[0]}x{size[1]}, mask is {shape[1]}x{shape[0]}"
        )


def list_images(root: str | os.PathLike, split: str) -> list[str]:
    """Image ids (relative paths without ``_color.png``) of a split, sorted."""
    layout = split_layout(split)
    folder = Path(root) / layout.images
    if not folder.is_dir():
        return []
    images = []
    for scene in sorted(os.scandir(folder), key=lambda e: e.name):
        if not scene.is_dir():
            continue
        for entry in sorted(os.scandir(scene.path), key=lambda e: e.name):
            if entry.name.endswith("_meta.txt"):
                images.append(f"{layout.images}/{scene.name}/{entry.name[: -len('_meta.txt')]}")
    return images


def _fingerprint(root: Path, split: str, options: IndexOptions) -> str:
    """Hash of the split's file names, sizes and mtimes plus the options (the cache key)."""
    layout = SPLITS[split]
    digest = hashlib.sha1(
        json.dumps([_INDEX_VERSION, str(root.resolve()), split, asdict(options)]).encode()
    )
    for rel in (layout.images, layout.models, layout.gts):
        if rel is None:
            continue
        for dirpath, dirnames, filenames in os.walk(root / rel):
            dirnames.sort()
            for name in sorted(filenames):
                try:
                    st = os.stat(os.path.join(dirpath, name))
                except OSError:
                    continue
                digest.update(f"{dirpath}/{name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def _index_worker(job: tuple[str, str, list[str], IndexOptions]) -> list[dict[str, Any]]:
    root, split, images, options = job
    return [index_image(root, split, image, options) for image in images]


def build_index(
    root: str | os.PathLike,
    split: str,
    options: IndexOptions | None = None,
    *,
    cache: str | os.PathLike | None = None,
    use_cache: bool = True,
    num_workers: int | None = None,
    progress: bool = True,
    strict: bool = False,
) -> dict[str, Any]:
    """Scan a split once and return its index (cached on disk).

    Returns:
        ``{"root", "split", "instances": [record], "problems": [{"file", "reason"}],
        "dropped": {reason: count}, "num_images": int}`` with records as in :func:`index_image`.
    Raises:
        SampleError: with ``strict=True``, at the first problem (naming the file).
        glissando.errors.UserError: unknown split or a root without the split's image folder.
    """
    options = options or IndexOptions()
    root = Path(root)
    layout = split_layout(split)
    if not (root / layout.images).is_dir():
        raise UserError(
            f"{root / layout.images}: image folder of NOCS split {split!r} not found (it comes "
            f"from {layout.source})"
        )
    key = _fingerprint(root, split, options)
    path = cache_dir(cache) / "index" / f"nocs_{split}_{key}.json"
    index = None
    if use_cache and path.is_file():
        try:
            index = json.loads(path.read_text())
        except (OSError, ValueError):
            index = None
    if index is None:
        images = list_images(root, split)
        index = _scan(root, split, images, options, num_workers, progress)
        if use_cache:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(index))
            os.replace(tmp, path)
    if strict:
        raise_first_problem(root, index["problems"])
    return index


def _scan(root, split, images, options, num_workers, progress) -> dict[str, Any]:
    from tqdm.auto import tqdm

    workers = (os.cpu_count() or 1) if num_workers is None else max(1, int(num_workers))
    chunk = 16
    jobs = [
        (str(root), split, images[i : i + chunk], options) for i in range(0, len(images), chunk)
    ]
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(images), desc=f"indexing {split}", unit="img", disable=not progress)
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            results.extend(_index_worker(job))
            bar.update(len(job[2]))
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            for job, part in zip(jobs, pool.map(_index_worker, jobs)):
                results.extend(part)
                bar.update(len(job[2]))
    bar.close()
    dropped: Counter = Counter()
    instances, problems = [], []
    for result in results:
        instances.extend(result["instances"])
        problems.extend(result["problems"])
        dropped.update(result["dropped"])
    return {
        "root": str(root),
        "split": split,
        "num_images": len(images),
        "instances": instances,
        "problems": problems,
        "dropped": dict(dropped),
    }
