"""NOCS (CAMERA synthetic, REAL275) loader: index building, ground truth, object crops.

Layout and encodings: docs/formats.md 1. Splits and their folders under the dataset ``root``
(images; models; pose source; intrinsics):

- ``camera_train``: ``CAMERA/train``; ``obj_models/train``; Umeyama (exact); CAMERA K
- ``camera_val``: ``CAMERA/val``; ``obj_models/val``; Umeyama (exact); CAMERA K
- ``camera_test``: ``CAMERA/test``; ``obj_models/test``; Umeyama (exact); CAMERA K
- ``real_train``: ``Real/train``; ``obj_models/real_train``; PnP with s from ``_norm.txt``; Real K
- ``real_test``: ``Real/test``; ``obj_models/real_test``; ``gts/real_test`` pickles; Real K

(``camera_test`` is the synthetic generator's held-out split.) SPD ``<image>_label.pkl`` files,
when present beside an image, are used for its poses instead (``use_spd_labels=True``).

Ground truth, in the project's convention ``x_cam = s R x_nocs + t`` (OpenCV frame, metres,
``x_nocs = coord - 0.5``, s = metric bbox diagonal):

- CAMERA: back-project the instance's valid depth pixels with K and align ``coord - 0.5`` to them
  with Umeyama (reproduces the official ground truth exactly on CAMERA);
- Real train: PnP (:mod:`glissando.data.pnp`) of ``s (coord - 0.5)`` against the pixel positions
  with ``s = ||extents of <model>_norm.txt||``, started from the DLT and from a rigid RANSAC
  Umeyama on depth; the median reprojection error must stay under ``max_reprojection_px``;
- Real test: ``gts/real_test/results_real_test_<scene>_<image>.pkl``: ``gt_RTs`` in ascending
  mask instance id after dropping class-0 instances; ``s = cbrt(det(sR))``.

Filtering (``spd_filter=True``, the default, follows Object-DeformNet): drop distractors (class 0)
and instances absent from the mask silently (they are never targets), drop instances with fewer
than 64 valid-depth pixels, and drop an image any of whose instance boxes is wider than 600 or
taller than 440 px. The broken CAMERA val bottle mesh is always skipped. Every skipped instance or
image whose files are bad (missing, unreadable, empty mask, degenerate alignment, missing mesh
when points are needed) is counted with its reason in ``dataset.summary()``; ``strict=True``
raises :class:`SampleError` naming the file instead.

The index (one record per usable instance, with its pose) is built once, in parallel, and cached
as JSON in ``<cache_dir>/index/`` keyed by the split, the options and the names, sizes and
modification times of the split's files (see :func:`build_index`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from glissando import geometry
from glissando.categories import NOCS_CATEGORIES, NOCS_SYMMETRIC
from glissando.data.augment import (
    check_occlusion,
    check_occlusion_frame,
    jitter_box,
    jitter_colors,
    occlude,
    occlude_frame_block,
)
from glissando.data.crops import (
    color_window_to_crop,
    crop_and_pose_tensors,
    crop_window,
    pil_window,
    window_bounds,
)
from glissando.data.io import (
    MASK_BACKGROUND,
    open_image,
    parse_meta,
    read_coord,
    read_depth,
    read_mask,
    read_vector_file,
)
from glissando.data.meshes import cache_dir, cached_canonical_points, point_hierarchy
from glissando.data.options import DatasetOptions, unknown_split
from glissando.data.schema import SampleError, raise_first_problem
from glissando.errors import UserError
from glissando.io_pickle import restricted_load

CAMERA_K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
REAL_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
#: CAMERA val bottle whose mesh is broken (docs/formats.md 1.6): always skipped.
BROKEN_MODELS = frozenset({"02876657/d3b53f56b4a7b3b3c9f016d57db96408"})
#: CAMERA meshes are z-flipped relative to the NOCS frame (docs/formats.md 1.3).
CAMERA_MESH_FRAME = np.diag([1.0, 1.0, -1.0])
MIN_DEPTH_PIXELS = 64
MAX_BOX_WIDTH, MAX_BOX_HEIGHT = 600, 440
_INDEX_VERSION = 1


@dataclass(frozen=True)
class SplitLayout:
    """Where a split's files live, relative to the dataset root."""

    images: str
    models: str
    gts: str | None
    kind: str  # "camera" or "real"
    gts_prefix: str | None = None
    source: str = ""  # where the split's files come from (named in errors)


_NOCS_ARCHIVES = "the NOCS release (github.com/hughw19/NOCS_CVPR2019: {}, obj_models.zip)"
SPLITS: dict[str, SplitLayout] = {
    # NOCS has no gts/train; the synthetic generator writes one (handle visibility is read).
    "camera_train": SplitLayout(
        "CAMERA/train",
        "obj_models/train",
        "gts/train",
        "camera",
        "train",
        _NOCS_ARCHIVES.format("camera_train.zip") + " or `glissando generate`",
    ),
    "camera_val": SplitLayout(
        "CAMERA/val",
        "obj_models/val",
        "gts/val",
        "camera",
        "val",
        _NOCS_ARCHIVES.format("camera_val25K.zip, gts.zip") + " or `glissando generate`",
    ),
    "camera_test": SplitLayout(
        "CAMERA/test",
        "obj_models/test",
        "gts/test",
        "camera",
        "test",
        "`glissando generate` (the synthetic generator's held-out split)",
    ),
    "real_train": SplitLayout(
        "Real/train",
        "obj_models/real_train",
        None,
        "real",
        source=_NOCS_ARCHIVES.format("real_train.zip"),
    ),
    "real_test": SplitLayout(
        "Real/test",
        "obj_models/real_test",
        "gts/real_test",
        "real",
        "real_test",
        _NOCS_ARCHIVES.format("real_test.zip, gts.zip"),
    ),
}


def split_layout(split: str) -> SplitLayout:
    """The :class:`SplitLayout` of a split name (raises ``UserError`` listing the valid names)."""
    if split not in SPLITS:
        raise unknown_split("NOCS", split, SPLITS)
    return SPLITS[split]


@dataclass(frozen=True)
class IndexOptions:
    """Options that change the index (part of its cache key)."""

    spd_filter: bool = True
    use_spd_labels: bool = True
    max_reprojection_px: float = 3.0
    max_alignment_residual_m: float = 0.01
    check_color: bool = True  # open the colour PNG's header (exists, decodable, same size)


# --------------------------------------------------------------------------------------------------
# per-image ground truth


def _model_files(root: Path, layout: SplitLayout, model_key: str) -> tuple[str, str | None]:
    """(mesh path, size file path) relative to root for a meta model key."""
    if layout.kind == "camera":
        base = f"{layout.models}/{model_key}"
        return f"{base}/model.obj", f"{base}/bbox.txt"
    return f"{layout.models}/{model_key}.obj", f"{layout.models}/{model_key}.txt"


def _load_pickle(path: Path) -> Any:
    try:
        return restricted_load(path)
    except SampleError:
        raise
    except Exception as err:
        raise SampleError(f"{path}: cannot unpickle ({type(err).__name__}: {err})") from err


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
        problem(_file_of(err, base), _reason_of(err))
        return out
    if options.check_color:
        try:
            _check_color_header(Path(f"{base}_color.png"), mask.shape)
        except SampleError as err:
            problem(_file_of(err, base), _reason_of(err))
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
            spd = _spd_poses(_load_pickle(label_path), label_path)
        except SampleError as err:
            problem(label_path, _reason_of(err))
            spd = None

    gts = None
    if spd is None and split == "real_test":
        gts = _gts_poses(root_path, layout, image, targets, problem)
        if gts is None:
            return out
    handle_vis = _handle_visibility(root_path, layout, image, targets) if layout.gts else {}

    coord = depth = None
    if spd is None and gts is None:
        try:
            coord = read_coord(f"{base}_coord.png")
            depth = read_depth(_depth_path(root_path, image, base))
        except SampleError as err:
            problem(_file_of(err, base), _reason_of(err))
            return out
        if coord.shape[:2] != mask.shape or depth.shape != mask.shape:
            problem(
                f"{base}_coord.png",
                f"coord {coord.shape[:2]} / depth {depth.shape} / mask {mask.shape} sizes differ",
            )
            return out

    for inst_id, class_id, model_key in targets:
        category = NOCS_CATEGORIES[class_id - 1]
        mesh_rel, size_rel = _model_files(root_path, layout, model_key)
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
            problem(root_path / size_rel, f"instance {inst_id}: {_reason_of(err)}")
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
                s, R, t, fit_error = _camera_pose(coord, depth, inst_mask, K)
                source = "umeyama"
                if fit_error > options.max_alignment_residual_m:
                    problem(
                        f"{base}_coord.png",
                        f"instance {inst_id}: degenerate alignment "
                        f"(RMS residual {fit_error * 100:.2f} cm)",
                    )
                    continue
            else:
                R, t, fit_error = _real_train_pose(coord, depth, inst_mask, K, metric_scale)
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


def _file_of(err: SampleError, base: Path) -> str:
    text = str(err)
    return text.split(": ", 1)[0] if ": " in text else f"{base}"


def _reason_of(err: SampleError) -> str:
    text = str(err)
    return text.split(": ", 1)[1] if ": " in text else text


def _camera_pose(coord, depth, inst_mask, K) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Umeyama of ``coord - 0.5`` onto the back-projected depth: ``(s, R, t, RMS residual m)``."""
    points, pixels = geometry.backproject_depth(depth, K, inst_mask)
    if len(points) < 3:
        raise ValueError(f"only {len(points)} valid-depth pixels")
    nocs = coord[pixels[:, 1], pixels[:, 0]].astype(np.float64) - 0.5
    s, R, t = geometry.umeyama(nocs, points)
    residual = float(np.sqrt(np.mean(np.sum((s * nocs @ R.T + t - points) ** 2, axis=1))))
    return s, R, t, residual


def _real_train_pose(coord, depth, inst_mask, K, s) -> tuple[np.ndarray, np.ndarray, float]:
    """PnP of ``s (coord - 0.5)`` against pixel positions: ``(R, t, median reprojection px)``."""
    from glissando.data.pnp import solve_pnp

    rows, cols = np.nonzero(inst_mask)
    if len(rows) < 6:
        raise ValueError(f"only {len(rows)} mask pixels")
    X = s * (coord[rows, cols].astype(np.float64) - 0.5)
    uv = np.stack([cols, rows], 1).astype(np.float64)
    starts = []
    points, pixels = geometry.backproject_depth(depth, K, inst_mask)
    if len(points) >= 16:
        nocs = s * (coord[pixels[:, 1], pixels[:, 0]].astype(np.float64) - 0.5)
        try:
            _, R0, t0, _ = geometry.umeyama_ransac(
                nocs, points, threshold=0.01, iterations=200, seed=0, with_scale=False
            )
            starts.append((R0, t0))
        except ValueError:
            pass
    R, t, error = solve_pnp(X, uv, K, initial_poses=starts)
    return R, t, error


def _spd_poses(label: Any, path: Path) -> dict[int, tuple[float, np.ndarray, np.ndarray]]:
    try:
        ids = [int(i) for i in label["instance_ids"]]
        scales = np.asarray(label["scales"], dtype=np.float64).reshape(-1)
        rotations = np.asarray(label["rotations"], dtype=np.float64).reshape(-1, 3, 3)
        translations = np.asarray(label["translations"], dtype=np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError) as err:
        raise SampleError(f"{path}: malformed SPD label ({type(err).__name__}: {err})") from err
    if not len(ids) == len(scales) == len(rotations) == len(translations):
        raise SampleError(f"{path}: SPD label arrays have different lengths")
    return {i: (float(scales[k]), rotations[k], translations[k]) for k, i in enumerate(ids)}


def _gts_path(root: Path, layout: SplitLayout, image: str) -> Path:
    scene, name = image.split("/")[-2:]
    return root / layout.gts / f"results_{layout.gts_prefix}_{scene}_{name}.pkl"


def _gts_poses(root, layout, image, targets, problem) -> dict[int, np.ndarray] | None:
    path = _gts_path(root, layout, image)
    try:
        data = _load_pickle(path) if path.is_file() else None
        if data is None:
            raise SampleError(f"{path}: ground-truth pickle not found")
        rts = np.asarray(data["gt_RTs"], dtype=np.float64)
    except SampleError as err:
        problem(path, _reason_of(err))
        return None
    except (KeyError, TypeError, ValueError) as err:
        problem(path, f"malformed gts pickle ({type(err).__name__}: {err})")
        return None
    ids = sorted(inst_id for inst_id, _, _ in targets)
    if rts.shape != (len(ids), 4, 4):
        problem(
            path,
            f"gt_RTs has shape {rts.shape}, expected ({len(ids)}, 4, 4) for the "
            "non-distractor instances of the mask",
        )
        return None
    return dict(zip(ids, rts))


def _handle_visibility(root, layout, image, targets) -> dict[int, bool]:
    """Mug handle visibility from the gts pickle (missing file or field: visible)."""
    path = _gts_path(root, layout, image)
    if not path.is_file() or not any(c == 6 for _, c, _ in targets):
        return {}
    try:
        data = _load_pickle(path)
        flags = list(data.get("handle_visibility", []))
    except (SampleError, AttributeError, TypeError):
        return {}
    ids = sorted(inst_id for inst_id, _, _ in targets)
    if len(flags) != len(ids):
        return {}
    return {i: bool(f) for i, f in zip(ids, flags)}


# --------------------------------------------------------------------------------------------------
# index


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


# --------------------------------------------------------------------------------------------------
# dataset


class NOCSDataset(Dataset):
    """Per-object NOCS samples (a ``torch.utils.data.Dataset``; see :mod:`glissando.data.schema`).

    Args:
        root: dataset root (docs/formats.md 1.1 layout; the synthetic generator writes the same).
        split: one of :data:`SPLITS`.
        image_size: crop side in pixels (square crops, default 128).
        margin: relative margin of the square crop around the mask box (0.1 = 10% larger).
        n_points: canonical points per model (``None`` or 0: no ``points`` key, no mesh needed).
        hierarchy: ``dict(npoints=[...], radii=[...], nsamples=[...])`` to precompute the point
            hierarchy in the worker (:func:`glissando.ops.build_point_hierarchy`), or None.
        categories: keep only these category names (default all six).
        augment: training augmentation on (colour jitter and crop-box jitter; off by default).
        color_jitter: max relative brightness / contrast / saturation change when augmenting.
        box_jitter: max crop-centre shift and relative size change (fractions of the box side).
        mask_background: set every pixel outside the object's visible mask to 0 (black), after
            colour jitter: the paper's input, "images with foreground objects masked".
        occlusion: None or one of ``"top", "bottom", "left", "right", "centre"``: a black block of
            1/3 of the crop's width (left/right/centre) and/or height (top/bottom/centre) is
            blanked in the image and in the visible mask (evaluation's occlusion study).
        occlusion_on: ``"crop"`` (the block is 1/3 of the crop, as above) or ``"image"`` (1/3 of
            the full frame's width / height, drawn on the frame: the crop shows the part of the
            block that falls inside it, possibly nothing).
        spd_filter, use_spd_labels: see the module docstring.
        strict: raise :class:`SampleError` on the first bad file instead of skipping it.
        cache: cache folder override (default ``$GLISSANDO_CACHE`` or ``~/.cache/glissando``).
        num_workers: processes for building the index (default: all cores).
        seed: augmentation seed (combined with the sample index and the epoch counter).
        cache_windows: keep, per object, the decoded colour and instance-mask pixels that any
            (jittered) crop of it can touch, so that PNGs are decoded once per object and
            process instead of once per sample (decoding is most of a sample's cost: ~3.5 ms of
            640x480 PNGs per object). Samples are identical with and without it (tested). Memory
            grows to ~4 bytes per window pixel, about (1 + 3 * box_jitter)^2 crop boxes per
            object and DataLoader worker (the demo's 5,500 objects: ~0.5 GB); for small sets
            trained for many epochs, off by default.
    """

    #: The dataset's categories in id order (``category_id`` k names entry k - 1).
    categories = NOCS_CATEGORIES

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        *,
        image_size: int = 128,
        margin: float = 0.1,
        n_points: int | None = 2048,
        hierarchy: dict[str, list] | None = None,
        categories: list[str] | None = None,
        augment: bool = False,
        color_jitter: float = 0.2,
        box_jitter: float = 0.1,
        mask_background: bool = False,
        occlusion: str | None = None,
        occlusion_on: str = "crop",
        spd_filter: bool = True,
        use_spd_labels: bool = True,
        strict: bool = False,
        cache: str | os.PathLike | None = None,
        num_workers: int | None = None,
        progress: bool = True,
        seed: int = 0,
        cache_windows: bool = False,
    ):
        occlusion = check_occlusion(occlusion)
        self.occlusion_on = check_occlusion_frame(occlusion_on)
        if image_size < 8:
            raise UserError(f"image_size={image_size} must be at least 8 pixels")
        if categories is not None:
            unknown = set(categories) - set(NOCS_CATEGORIES)
            if unknown:
                raise UserError(
                    f"unknown NOCS categories {sorted(unknown)}; known: "
                    f"{', '.join(NOCS_CATEGORIES)}"
                )
        if hierarchy is not None:
            missing = {"npoints", "radii", "nsamples"} - set(hierarchy)
            if missing:
                raise UserError(
                    f"hierarchy needs keys npoints, radii, nsamples; missing {sorted(missing)}"
                )
        self.root = Path(root)
        self.split = split
        self.image_size = int(image_size)
        self.margin = float(margin)
        self.n_points = int(n_points) if n_points else 0
        self.hierarchy = hierarchy
        self.augment = augment
        self.color_jitter = float(color_jitter)
        self.box_jitter = float(box_jitter)
        self.mask_background = bool(mask_background)
        self.occlusion = occlusion
        self.strict = strict
        self.cache = cache
        self.seed = int(seed)
        self.epoch = 0
        self._points: dict[str, np.ndarray] = {}
        # The hierarchy depends only on the cloud, which is fixed per model: computed once per
        # model and worker, then reused (the dominant cost of a sample otherwise).
        self._hierarchies: dict[str, dict[str, list]] = {}
        self.cache_windows = bool(cache_windows)
        # index -> (colour window as decoded, instance mask window (bool), window origin (x, y),
        # frame size (W, H)).
        self._windows: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        index = build_index(
            root,
            split,
            IndexOptions(spd_filter=spd_filter, use_spd_labels=use_spd_labels),
            cache=cache,
            num_workers=num_workers,
            progress=progress,
            strict=strict,
        )
        self.problems = list(index["problems"])
        self.dropped = Counter(index["dropped"])
        records = []
        for record in index["instances"]:
            if categories is not None and record["category"] not in categories:
                continue
            if self.n_points and not record["model_exists"]:
                if strict:
                    raise SampleError(f"{self.root / record['model']}: mesh file not found")
                self.dropped["mesh missing (points requested)"] += 1
                continue
            records.append(record)
        self.records = records

    def __len__(self) -> int:
        return len(self.records)

    def summary(self) -> dict[str, Any]:
        """Counts: instances per category, dropped instances per reason, problems per reason."""
        return {
            "split": self.split,
            "instances": len(self.records),
            "per_category": dict(Counter(r["category"] for r in self.records)),
            "dropped": dict(self.dropped),
            "problems": dict(Counter(p["reason"].split(" (")[0] for p in self.problems)),
        }

    def sample_names(self) -> list[dict[str, Any]]:
        """One ``{"image", "object", "category"}`` per index: the sample's ``image_id``, its
        instance id in the image's mask and its category (:mod:`glissando.data.samples`)."""
        return [
            {"image": r["image"], "object": int(r["instance_id"]), "category": r["category"]}
            for r in self.records
        ]

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation stream (call once per epoch when augmenting)."""
        self.epoch = int(epoch)

    def points_of(self, record: dict[str, Any]) -> np.ndarray:
        """The canonical cloud ``(N, 3) float32`` of a record's model (memory + disk cache)."""
        key = record["model"]
        if key not in self._points:
            mesh = self.root / record["model"]
            if record["model"].endswith("_norm.obj"):
                extents = read_vector_file(mesh.with_suffix(".txt"), (3,))
                frame = np.eye(3) / np.linalg.norm(extents)
            else:
                frame = CAMERA_MESH_FRAME
            self._points[key] = cached_canonical_points(
                mesh, self.n_points, frame, cache=self.cache
            )
        return self._points[key]

    @staticmethod
    def _decode(base: Path):
        """The decoded colour and mask PNGs of a frame (PIL images), checked to agree."""
        color = open_image(f"{base}_color.png")
        if color.mode not in ("RGB", "RGBA", "L"):
            color = color.convert("RGB")
        mask = open_image(f"{base}_mask.png")
        if color.size != mask.size:
            raise SampleError(
                f"{base}_color.png: size {color.size} differs from the mask's {mask.size}"
            )
        return color, mask

    @staticmethod
    def _instance_pixels(mask_window: np.ndarray, record: dict[str, Any]) -> np.ndarray:
        if mask_window.ndim == 3:  # CAMERA: RGBA, the instance id is in R
            mask_window = mask_window[:, :, 0]
        return mask_window == record["instance_id"]

    def _cached_window(self, index: int, record: dict[str, Any], crop_box: np.ndarray):
        """(colour window, instance-mask window, ``crop_box`` in window coordinates) from the
        per-object cache, decoding the frame on first use. The cached window covers every box
        that `jitter_box` can make of the unjittered crop box (centre shift <= jitter x side,
        half side <= (1 + jitter) x side / 2), plus the 2-3 pixels `crop_window` adds; where it is
        clipped by the frame, the sampler's zero padding is the same as outside the frame."""
        if index not in self._windows:
            color, mask = self._decode(self.root / record["image"])
            reach = geometry.square_box(np.asarray(record["box"], np.float64), self.margin)
            grow = (1.5 * self.box_jitter if self.augment else 0.0) * (reach[2] - reach[0]) + 1.0
            reach = reach + np.array([-grow, -grow, grow, grow])
            (c0, r0, c1, r1), _ = window_bounds(color.width, color.height, reach)
            region = (c0, r0, max(c1, c0 + 1), max(r1, r0 + 1))
            color_window = np.asarray(color.crop(region))
            visible_window = self._instance_pixels(np.asarray(mask.crop(region)), record)
            origin = np.array([c0, r0, c0, r0], float)
            self._windows[index] = (color_window, visible_window, origin, color.size)
        color_window, visible_window, origin, frame_size = self._windows[index]
        window, shifted = crop_window(color_window, crop_box - origin)
        visible, _ = crop_window(visible_window, crop_box - origin)
        return window, visible, shifted, frame_size

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        record = self.records[index]
        base = self.root / record["image"]
        rng = np.random.default_rng((self.seed, self.epoch, index)) if self.augment else None
        box = np.asarray(record["box"], dtype=np.float64)
        crop_box = geometry.square_box(box, self.margin)
        if rng is not None and self.box_jitter > 0:
            crop_box = jitter_box(crop_box, rng, self.box_jitter)
        size = (self.image_size, self.image_size)
        if self.cache_windows:
            window, visible_window, shifted, frame_size = self._cached_window(
                index, record, crop_box
            )
        else:
            color, mask = self._decode(base)
            frame_size = color.size
            # Only the window around the crop box is converted from the decoded PNGs (fast
            # path); the result equals geometry.crop_and_resize on the full frame (tested).
            window, shifted = pil_window(color, crop_box)
            mask_window, _ = pil_window(mask, crop_box)
            visible_window = self._instance_pixels(mask_window, record)
        image = color_window_to_crop(window, shifted, size, f"{base}_color.png")
        visible = geometry.crop_and_resize(
            visible_window.astype(np.float32), shifted, size, order=0
        )
        if rng is not None and self.color_jitter > 0:
            image = jitter_colors(image, rng, self.color_jitter)
        if self.mask_background:
            image = image * visible[:, :, None]
        if self.occlusion is not None and self.occlusion_on == "image":
            occlude_frame_block(image, visible, crop_box, frame_size, self.occlusion)
        elif self.occlusion is not None:
            occlude(image, visible, self.occlusion)
        K_crop = geometry.crop_intrinsics(np.asarray(record["K"]), crop_box, size)
        sample: dict[str, Any] = {
            **crop_and_pose_tensors(image, K_crop, record),
            "category": record["category"],
            "category_id": int(record["class_id"]),
            "instance_id": record["model_key"],
            "symmetric": bool(record["symmetric"]),
            "handle_visible": bool(record["handle_visible"]),
            "image_id": record["image"],
            "crop_box": torch.from_numpy(np.asarray(crop_box, dtype=np.float32)),
            "mask": torch.from_numpy(visible),
        }
        if self.n_points:
            points = self.points_of(record)
            sample["points"] = torch.from_numpy(points)
            if self.hierarchy is not None:
                if record["model"] not in self._hierarchies:
                    self._hierarchies[record["model"]] = point_hierarchy(points, self.hierarchy)
                sample["hierarchy"] = self._hierarchies[record["model"]]
        return sample


def build_nocs_dataset(root: Path, split: str, options: DatasetOptions) -> NOCSDataset:
    """The registry's NOCS builder (:mod:`glissando.data.registry`): every option is honoured;
    crops are square (``image_size`` must be)."""
    split_layout(split)
    side = options.square_side("nocs", 128)
    return NOCSDataset(
        root,
        split,
        image_size=side,
        n_points=options.num_points,
        hierarchy=options.hierarchy,
        categories=None if options.categories is None else list(options.categories),
        augment=options.augment,
        mask_background=options.mask_background,
        occlusion=options.occlusion,
        occlusion_on=options.occlusion_on,
        cache_windows=options.cache_windows,
    )
