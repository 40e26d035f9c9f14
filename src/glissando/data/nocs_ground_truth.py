"""NOCS ground-truth poses of one image's instances, from each split's source
(:mod:`glissando.data.nocs`'s module docstring): Umeyama on depth (CAMERA), PnP (Real train),
the ``gts`` results pickles (Real test), SPD ``_label.pkl`` files, and the handle visibility of
the ``gts`` pickles.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from glissando import geometry
from glissando.data.nocs_layout import SplitLayout
from glissando.data.schema import SampleError
from glissando.io_pickle import restricted_load


def sample_error_file(err: SampleError, base: Path) -> str:
    """The file a ``SampleError`` names (the text before its first ``": "``), else ``base``."""
    text = str(err)
    return text.split(": ", 1)[0] if ": " in text else f"{base}"


def sample_error_reason(err: SampleError) -> str:
    """The reason of a ``SampleError`` (its text after the file it names)."""
    text = str(err)
    return text.split(": ", 1)[1] if ": " in text else text


def load_pickle(path: Path) -> Any:
    """A pickle of the dataset read with the restricted unpickler (``SampleError`` naming the file
    when it cannot be read)."""
    try:
        return restricted_load(path)
    except SampleError:
        raise
    except Exception as err:
        raise SampleError(f"{path}: cannot unpickle ({type(err).__name__}: {err})") from err


def camera_pose(coord, depth, inst_mask, K) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Umeyama of ``coord - 0.5`` onto the back-projected depth: ``(s, R, t, RMS residual m)``."""
    points, pixels = geometry.backproject_depth(depth, K, inst_mask)
    if len(points) < 3:
        raise ValueError(f"only {len(points)} valid-depth pixels")
    nocs = coord[pixels[:, 1], pixels[:, 0]].astype(np.float64) - 0.5
    s, R, t = geometry.umeyama(nocs, points)
    residual = float(np.sqrt(np.mean(np.sum((s * nocs @ R.T + t - points) ** 2, axis=1))))
    return s, R, t, residual


def real_train_pose(coord, depth, inst_mask, K, s) -> tuple[np.ndarray, np.ndarray, float]:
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


def spd_poses(label: Any, path: Path) -> dict[int, tuple[float, np.ndarray, np.ndarray]]:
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


def gts_path(root: Path, layout: SplitLayout, image: str) -> Path:
    scene, name = image.split("/")[-2:]
    return root / layout.gts / f"results_{layout.gts_prefix}_{scene}_{name}.pkl"


def gts_poses(root, layout, image, targets, problem) -> dict[int, np.ndarray] | None:
    path = gts_path(root, layout, image)
    try:
        data = load_pickle(path) if path.is_file() else None
        if data is None:
            raise SampleError(f"{path}: ground-truth pickle not found")
        rts = np.asarray(data["gt_RTs"], dtype=np.float64)
    except SampleError as err:
        problem(path, sample_error_reason(err))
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


def handle_visibility(root, layout, image, targets) -> dict[int, bool]:
    """Mug handle visibility from the gts pickle (missing file or field: visible)."""
    path = gts_path(root, layout, image)
    if not path.is_file() or not any(c == 6 for _, c, _ in targets):
        return {}
    try:
        data = load_pickle(path)
        flags = list(data.get("handle_visibility", []))
    except (SampleError, AttributeError, TypeError):
        return {}
    ids = sorted(inst_id for inst_id, _, _ in targets)
    if len(flags) != len(ids):
        return {}
    return {i: bool(f) for i, f in zip(ids, flags)}
