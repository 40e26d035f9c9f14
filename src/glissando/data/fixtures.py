"""Tiny NOCS-format datasets with exactly known ground truth (tests and benchmarks).

Scenes of posed boxes rendered analytically (per-pixel ray / oriented-box intersection, no
renderer needed) and written in the exact NOCS on-disk format of FORMATS 1:

- CAMERA kind (``CAMERA/<split>/<scene>/<image>_*``): RGB colour; RGBA coord PNG storing
  ``(x, y, 1 - z)``; 8-bit RGB depth with ``depth_mm = G * 256 + R`` and 32001 on background;
  RGBA mask whose R channel holds the 1-based instance id (255 background, G = B = 0 on objects);
  meta lines ``inst_id class_id synset model_id``; ``obj_models/<split>/<synset>/<id>/model.obj``
  (diagonal 1, **z negated** as in ShapeNet/NOCS) and ``bbox.txt`` (max row, then min row);
  ``camera_full_depths/<split>/<scene>/<image>_composed.png`` (uint16 mm, background added).
- Real kind (``Real/<split>/scene_<k>/<image>_*``): greyscale mask, uint16 depth (0 invalid),
  RGB coord, meta ``inst_id class_id name``; ``obj_models/real_<split>/<name>.obj`` in metres and
  ``<name>.txt`` with the metric extents.

The true poses are returned (``x_cam = s R x_nocs + t``), so tests can compare what a loader
derives from the files with what was rendered. This is not the project's synthetic data generator
(``glissando.synth``): it exists so the data layer can be tested on its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from glissando.data.schema import NOCS_CATEGORIES, SYNSETS

#: The 12 triangles ``(12, 3)`` of a box over the corners of :func:`box_vertices`.
BOX_FACES = np.array(
    [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
)


def box_vertices(extents: np.ndarray) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of a centred box; index bits (x, y, z) = (4, 2, 1)."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return signs * np.asarray(extents, float) / 2


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray = BOX_FACES) -> None:
    """Write a triangle mesh as a Wavefront OBJ (1-based indices)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def render_boxes(objects: list[dict[str, Any]], K: np.ndarray, size: tuple[int, int]):
    """Ray-cast posed boxes: ``(depth_m (H, W), coord (H, W, 3) in [0, 1], ids (H, W))``.

    Each object is ``{"extents": (3,) canonical (diagonal 1), "R", "t", "s", "id"}``; the nearest
    hit wins; ``coord = x_nocs + 0.5``; ids are 0 where no box is hit.
    """
    width, height = size
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1 per ray
    depth = np.full((height, width), np.inf)
    coord = np.zeros((height, width, 3))
    ids = np.zeros((height, width), np.int64)
    for obj in objects:
        R, t, s = np.asarray(obj["R"]), np.asarray(obj["t"]), float(obj["s"])
        half = np.asarray(obj["extents"]) / 2
        origin = -(R.T @ t) / s
        direction = rays @ R / s  # R^T d / s for each ray
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - origin) / direction
            t2 = (half - origin) / direction
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (t_far >= np.maximum(t_near, 0)) & (t_near > 0) & (t_near < depth)
        depth[hit] = t_near[hit]
        coord[hit] = origin + t_near[hit][:, None] * direction[hit] + 0.5
        ids[hit] = obj["id"]
    depth[~np.isfinite(depth)] = 0.0
    return depth, np.clip(coord, 0.0, 1.0), ids


def _png(path: Path, array: np.ndarray, mode: str | None = None) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array, mode=mode).save(path) if mode else Image.fromarray(array).save(path)


def write_nocs_fixture(
    root: str | Path,
    kind: str = "camera",
    split: str = "train",
    n_images: int = 2,
    objects_per_image: int = 2,
    seed: int = 0,
    size: tuple[int, int] = (640, 480),
    categories: tuple[str, ...] = NOCS_CATEGORIES,
) -> list[dict[str, Any]]:
    """Write a small NOCS-format split under ``root``; returns the true instances.

    Returns a list of ``{"image", "instance_id", "category", "class_id", "R", "t", "s",
    "extents", "model"}`` (image relative to root without ``_color.png``).
    """
    from glissando.data.nocs import CAMERA_K, REAL_K

    if kind not in ("camera", "real"):
        raise ValueError(f"kind must be 'camera' or 'real', got {kind!r}")
    root = Path(root)
    rng = np.random.default_rng(seed)
    K = CAMERA_K if kind == "camera" else REAL_K
    width, height = size
    truth = []
    for image_number in range(n_images):
        if kind == "camera":
            scene, name = f"{image_number // 10:05d}", f"{image_number % 10:04d}"
            image = f"CAMERA/{split}/{scene}/{name}"
        else:
            scene, name = f"scene_{image_number // 10 + 1}", f"{image_number % 10:04d}"
            image = f"Real/{split}/{scene}/{name}"
        objects, meta_lines = [], []
        for k in range(objects_per_image):
            category = categories[int(rng.integers(len(categories)))]
            class_id = NOCS_CATEGORIES.index(category) + 1
            extents = rng.uniform(0.3, 1.0, size=3)
            extents /= np.linalg.norm(extents)
            s = float(rng.uniform(0.12, 0.3))
            # Spread the objects left to right so that they rarely overlap.
            x = (k - (objects_per_image - 1) / 2) * 0.32
            t = np.array([x, rng.uniform(-0.05, 0.05), rng.uniform(0.9, 1.2)])
            R = random_rotation(rng)
            inst_id = k + 1
            model_id = f"fixture{seed}_{image_number}_{k}"
            if kind == "camera":
                model_rel = f"obj_models/{split}/{SYNSETS[category]}/{model_id}"
                # Meshes are stored z-flipped relative to the NOCS frame (FORMATS 1.3).
                write_obj(root / model_rel / "model.obj", box_vertices(extents) * [1, 1, -1])
                (root / model_rel / "bbox.txt").write_text(
                    "\n".join(
                        " ".join(f"{v:.9e}" for v in row) for row in (extents / 2, -extents / 2)
                    )
                    + "\n"
                )
                meta_lines.append(f"{inst_id} {class_id} {SYNSETS[category]} {model_id}")
                model = f"{model_rel}/model.obj"
            else:
                model_name = f"{category}_{model_id}_norm"
                model_rel = f"obj_models/real_{split}/{model_name}"
                write_obj(root / f"{model_rel}.obj", box_vertices(extents) * s)
                (root / f"{model_rel}.txt").write_text(
                    "\n".join(f"{v:.18e}" for v in extents * s) + "\n"
                )
                meta_lines.append(f"{inst_id} {class_id} {model_name}")
                model = f"{model_rel}.obj"
            objects.append({"extents": extents, "R": R, "t": t, "s": s, "id": inst_id})
            truth.append(
                {
                    "image": image,
                    "instance_id": inst_id,
                    "category": category,
                    "class_id": class_id,
                    "R": R,
                    "t": t,
                    "s": s,
                    "extents": extents,
                    "model": model,
                }
            )
        depth, coord, ids = render_boxes(objects, K, size)
        base = root / image
        base.parent.mkdir(parents=True, exist_ok=True)
        (Path(f"{base}_meta.txt")).write_text("\n".join(meta_lines) + "\n")
        shade = np.zeros((height, width, 3))
        shade[:] = rng.uniform(0.2, 0.6, size=3)
        shade += rng.uniform(0, 0.1, size=(height, width, 1))
        hit = ids > 0
        shade[hit] = 0.25 + 0.7 * coord[hit]
        _png(Path(f"{base}_color.png"), np.round(shade * 255).clip(0, 255).astype(np.uint8))
        coord_png = np.round(
            np.stack([coord[..., 0], coord[..., 1], 1 - coord[..., 2]], -1) * 255
        ).astype(np.uint8)
        coord_png[~hit] = 0
        depth_mm = np.round(depth * 1000).astype(np.int64)
        if kind == "camera":
            _png(
                Path(f"{base}_coord.png"), np.dstack([coord_png, np.full_like(ids, 255, np.uint8)])
            )
            synthetic = np.where(hit, depth_mm, 32001)
            depth_png = np.stack(
                [synthetic % 256, synthetic // 256, np.zeros_like(synthetic)], -1
            ).astype(np.uint8)
            _png(Path(f"{base}_depth.png"), depth_png)
            mask = np.full((height, width, 4), 255, np.uint8)
            mask[hit, 0] = ids[hit]
            mask[hit, 1:3] = 0
            _png(Path(f"{base}_mask.png"), mask)
            composed = np.where(hit, depth_mm, 2500).astype(np.uint16)
            _png(root / "camera_full_depths" / split / scene / f"{name}_composed.png", composed)
        else:
            _png(Path(f"{base}_coord.png"), coord_png)
            _png(Path(f"{base}_depth.png"), np.where(hit, depth_mm, 0).astype(np.uint16))
            mask = np.full((height, width), 255, np.uint8)
            mask[hit] = ids[hit]
            _png(Path(f"{base}_mask.png"), mask)
    return truth
