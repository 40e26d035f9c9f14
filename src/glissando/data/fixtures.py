"""Tiny datasets with exactly known ground truth (tests and benchmarks): NOCS, Pix3D, Objectron.

Scenes of posed boxes rendered analytically (per-pixel ray / oriented-box intersection, no
renderer needed) and written in the exact NOCS on-disk format of docs/formats.md 1:

- CAMERA kind (``CAMERA/<split>/<scene>/<image>_*``): RGB colour; RGBA coord PNG storing
  ``(x, y, 1 - z)``; 8-bit RGB depth with ``depth_mm = G * 256 + R`` and 32001 on background;
  RGBA mask whose R channel holds the 1-based instance id (255 background, G = B = 0 on objects);
  meta lines ``inst_id class_id synset model_id``; ``obj_models/<split>/<synset>/<id>/model.obj``
  (diagonal 1, **z negated** as in ShapeNet/NOCS) and ``bbox.txt`` (max row, then min row);
  ``camera_full_depths/<split>/<scene>/<image>_composed.png`` (uint16 mm, background added).
- Real kind (``Real/<split>/scene_<k>/<image>_*``): greyscale mask, uint16 depth (0 invalid),
  RGB coord, meta ``inst_id class_id name``; ``obj_models/real_<split>/<name>.obj`` in metres and
  ``<name>.txt`` with the metric extents.

Pix3D (:func:`write_pix3d_fixture`): ``pix3d.json`` entries with Pix3D's own camera and model
frames (docs/formats.md, "Pix3D"), mask PNGs drawn from the projected model, and the four Mesh
R-CNN split files, S1 splitting the images and S2 the models. Objectron
(:func:`write_objectron_fixture`): TFRecord files of tf.Example frames in Objectron's layout.

The true poses are returned (``x_cam = s R x_nocs + t``), so tests can compare what a loader
derives from the files with what was rendered. This is not the project's synthetic data generator
(``glissando.synth``): it exists so the data layer can be tested on its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from glissando.categories import NOCS_CATEGORIES, NOCS_SYNSETS, PIX3D_CATEGORIES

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
    from glissando.data.nocs_layout import CAMERA_K, REAL_K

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
                model_rel = f"obj_models/{split}/{NOCS_SYNSETS[category]}/{model_id}"
                # Meshes are stored z-flipped relative to the NOCS frame (docs/formats.md 1.3).
                write_obj(root / model_rel / "model.obj", box_vertices(extents) * [1, 1, -1])
                (root / model_rel / "bbox.txt").write_text(
                    "\n".join(
                        " ".join(f"{v:.9e}" for v in row) for row in (extents / 2, -extents / 2)
                    )
                    + "\n"
                )
                meta_lines.append(f"{inst_id} {class_id} {NOCS_SYNSETS[category]} {model_id}")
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


# --------------------------------------------------------------------------------------------------
# Pix3D


def pix3d_project(X: np.ndarray, rot: np.ndarray, trans: np.ndarray, f: float, size) -> np.ndarray:
    """Pix3D's projection, literally: ``Xc = rot X + trans``; ``u = -f x/z + W/2``,
    ``v = -f y/z + H/2`` (pixel-edge image coordinates), for ``X (N, 3)`` in the model frame."""
    width, height = size
    Xc = X @ rot.T + trans
    return np.stack(
        [-f * Xc[:, 0] / Xc[:, 2] + width / 2, -f * Xc[:, 1] / Xc[:, 2] + height / 2], 1
    )


def write_pix3d_fixture(
    root: str | Path,
    models: dict[str, tuple[str, np.ndarray, np.ndarray]] | None = None,
    images_per_model: int = 3,
    seed: int = 0,
    size: tuple[int, int] = (480, 360),
    focal_mm: float = 35.0,
    known_bad: bool = False,
) -> dict[str, list[str]]:
    """Write a small Pix3D dataset under ``root``; returns ``{split: [img paths]}`` for ``all``
    and the four Mesh R-CNN splits.

    Args:
        models: ``{model path: (category, vertices (V, 3), faces (F, 3))}`` in Pix3D's model
            frame; default four boxes (two chairs, two tables).
        images_per_model: images (one object each) per model, at random rotations, 2.2 m away.
        known_bad: also write Pix3D's known bad sample ``img/table/1749.jpg`` (a mask of another
            size than its image, as in Pix3D), listed in ``pix3d.json`` and in both test split
            files but not in the returned splits (a loader must skip it); its path is returned
            under ``"known_bad"``.
    Split files: S1 tests every third image (train and test share models, as Mesh R-CNN's S1
    does); S2 tests every image of every second model (train and test models disjoint).
    """
    import json

    from PIL import Image, ImageDraw

    root = Path(root)
    rng = np.random.default_rng(seed)
    if models is None:
        models = {}
        for number, category in enumerate(("chair", "chair", "table", "table")):
            extents = rng.uniform(0.3, 1.0, 3)
            name = f"model/{category}/BOX{number}/model.obj"
            models[name] = (category, box_vertices(extents / np.linalg.norm(extents)), BOX_FACES)
    width, height = size
    f = focal_mm / 32 * width
    entries, images = [], []
    for model_number, (model, (category, vertices, faces)) in enumerate(models.items()):
        write_obj(root / model, vertices, faces)
        for _ in range(images_per_model):
            number = len(entries)
            rot = random_rotation(rng)
            trans = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), 2.2])
            uv = pix3d_project(vertices, rot, trans, f, size)
            mask = Image.new("L", size, 0)
            draw = ImageDraw.Draw(mask)
            for face in faces:
                draw.polygon([tuple(p) for p in uv[face].tolist()], fill=255)
            img, mask_path = f"img/{category}/{number:04d}.jpg", f"mask/{category}/{number:04d}.png"
            (root / mask_path).parent.mkdir(parents=True, exist_ok=True)
            (root / img).parent.mkdir(parents=True, exist_ok=True)
            mask.save(root / mask_path)
            color = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
            Image.fromarray(color).save(root / img)
            ys, xs = np.nonzero(np.asarray(mask) > 0)
            entries.append(
                {
                    "img": img,
                    "category": category,
                    "img_size": [width, height],
                    "2d_keypoints": [],
                    "mask": mask_path,
                    "img_source": "fixture",
                    "model": model,
                    "model_raw": "",
                    "model_source": "fixture",
                    "3d_keypoints": "",
                    "voxel": "",
                    "rot_mat": rot.tolist(),
                    "trans_mat": trans.tolist(),
                    "focal_length": focal_mm,
                    "cam_position": [0, 0, 0],
                    "inplane_rotation": 0.0,
                    "truncated": False,
                    "occluded": False,
                    "slightly_occluded": False,
                    "bbox": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())],
                }
            )
            images.append((img, model_number))
    bad_entries = []
    if known_bad:
        bad = dict(entries[0], img="img/table/1749.jpg", mask="mask/table/1749.png")
        bad["category"] = "table"
        (root / bad["img"]).parent.mkdir(parents=True, exist_ok=True)
        (root / bad["mask"]).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8)).save(
            root / bad["img"]
        )
        Image.new("L", (width // 2, height // 2), 255).save(root / bad["mask"])
        bad_entries.append(bad)
    (root / "pix3d.json").write_text(json.dumps(entries + bad_entries))
    splits = {
        "all": [img for img, _ in images],
        "s1_train": [img for i, (img, _) in enumerate(images) if i % 3 != 1],
        "s1_test": [img for i, (img, _) in enumerate(images) if i % 3 == 1],
        "s2_train": [img for img, m in images if m % 2 == 0],
        "s2_test": [img for img, m in images if m % 2 == 1],
    }
    by_image = {entry["img"]: entry for entry in entries}
    for split, chosen in splits.items():
        if split != "all":
            listed = [by_image[i] for i in chosen]
            if split.endswith("_test"):
                listed += bad_entries
            _write_coco_split(root / f"pix3d_{split}.json", listed)
    if known_bad:
        splits["known_bad"] = [bad["img"] for bad in bad_entries]
    return splits


def _write_coco_split(path: Path, entries: list[dict[str, Any]]) -> None:
    """A Mesh R-CNN style (COCO) split file for ``entries`` of pix3d.json."""
    import json

    width_height = [entry["img_size"] for entry in entries]
    split = {
        "images": [
            {"id": i + 1, "file_name": e["img"], "width": wh[0], "height": wh[1]}
            for i, (e, wh) in enumerate(zip(entries, width_height))
        ],
        "categories": [{"id": i + 1, "name": c} for i, c in enumerate(PIX3D_CATEGORIES)],
        "annotations": [
            {
                "id": i + 1,
                "image_id": i + 1,
                "category_id": PIX3D_CATEGORIES.index(e["category"]) + 1,
                "bbox": [
                    e["bbox"][0],
                    e["bbox"][1],
                    e["bbox"][2] - e["bbox"][0],
                    e["bbox"][3] - e["bbox"][1],
                ],
                "segmentation": e["mask"],
                "model": e["model"],
                "rot_mat": e["rot_mat"],
                "trans_mat": e["trans_mat"],
            }
            for i, e in enumerate(entries)
        ],
    }
    path.write_text(json.dumps(split))


# --------------------------------------------------------------------------------------------------
# Objectron

#: Raw landscape-sensor (1920 x 1440) intrinsics of the Objectron fixture's frames.
OBJECTRON_RAW_K = np.array([[1500.0, 0, 955.0], [0, 1490.0, 725.0], [0, 0, 1]])
#: Portrait record image size (W, H), as Objectron's.
OBJECTRON_IMAGE_SIZE = (480, 640)


def objectron_gl_pixels(points_gl: np.ndarray) -> np.ndarray:
    """OpenGL camera points (looking down -z) -> portrait pixels, written out by hand: the
    portrait image swaps the sensor axes and is 1/3 of its size."""
    raw = OBJECTRON_RAW_K
    fx, fy, cx, cy = raw[1, 1] / 3, raw[0, 0] / 3, raw[1, 2] / 3, raw[0, 2] / 3
    depth = -points_gl[:, 2]
    return np.stack([fx * points_gl[:, 0] / depth + cx, fy * -points_gl[:, 1] / depth + cy], 1)


def objectron_frame(
    rng: np.random.Generator, n_instances: int, category: str = "cup", corrupt_2d: bool = False
):
    """One Objectron frame record with ``n_instances`` boxes drawn as bright hulls:
    ``(record bytes, rotations_gl, translations_gl, sizes)``; ``corrupt_2d`` shifts point_2d
    off the pose (a record whose conventions disagree)."""
    import io

    from PIL import Image, ImageDraw
    from scipy.spatial import ConvexHull

    from glissando.data.objectron import UNIT_BOX, make_frame_example

    width, height = OBJECTRON_IMAGE_SIZE
    rotations, translations, scales, p2d, p3d = [], [], [], [], []
    canvas = Image.new("RGB", (width, height), (20, 20, 20))
    draw = ImageDraw.Draw(canvas)
    for k in range(n_instances):
        R = random_rotation(rng)
        t = np.array([(k - 0.5) * 0.25, rng.uniform(-0.1, 0.1), -rng.uniform(0.9, 1.3)])
        S = rng.uniform(0.08, 0.2, 3)
        corners = (UNIT_BOX * S) @ R.T + t
        uv = objectron_gl_pixels(corners)
        hull = uv[1:][ConvexHull(uv[1:]).vertices]
        draw.polygon([tuple(p) for p in hull.tolist()], fill=(250, 250, 250))
        normalised = (uv + 0.5) / [width, height]
        if corrupt_2d:
            normalised = normalised + 0.1
        p2d.append(np.concatenate([normalised, -corners[:, 2:3]], 1))
        p3d.append(corners)
        rotations.append(R)
        translations.append(t)
        scales.append(S)
    buffer = io.BytesIO()
    canvas.save(buffer, format="PNG")
    data = make_frame_example(
        buffer.getvalue(),
        width,
        height,
        OBJECTRON_RAW_K,
        np.array(rotations),
        np.array(translations),
        np.array(scales),
        np.array(p2d),
        np.array(p3d),
        [category] * n_instances,
    )
    return data, rotations, translations, scales


def write_objectron_fixture(
    root: str | Path,
    categories: tuple[str, ...] = ("cup",),
    splits: tuple[str, ...] = ("train", "test"),
    frames_per_file: int = 2,
    instances_per_frame: int = 2,
    seed: int = 0,
) -> dict[str, list]:
    """Write ``<category>/<category>_<split>-00000-of-00001`` record files under ``root``;
    returns ``{split: [frame tuples of objectron_frame]}``."""
    from glissando.data.tfrecord import write_tfrecord

    root = Path(root)
    rng = np.random.default_rng(seed)
    written: dict[str, list] = {split: [] for split in splits}
    for category in categories:
        (root / category).mkdir(parents=True, exist_ok=True)
        for split in splits:
            frames = [
                objectron_frame(rng, instances_per_frame, category) for _ in range(frames_per_file)
            ]
            write_tfrecord(
                root / category / f"{category}_{split}-00000-of-00001", [f[0] for f in frames]
            )
            written[split].extend(frames)
    return written
