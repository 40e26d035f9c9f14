"""Synthetic NOCS-format dataset generation (``glissando generate``).

Writes scenes of procedural objects (:mod:`glissando.synth.shapes`), sampled as frames by
:mod:`glissando.synth.frames` and rendered by
:mod:`glissando.synth.render` in exactly the NOCS CAMERA on-disk format (docs/formats.md 1)::

    OUT/glissando_synth.json                     generator version + arguments (resume / refuse)
    OUT/CAMERA/<split>/<scene:05d>/<image:04d>_{color,coord,depth,mask}.png, _meta.txt
    OUT/gts/<split>/results_<split>_<scene:05d>_<image:04d>.pkl
    OUT/obj_models/<split>/<synset>/<model_id>/{model.obj, bbox.txt}

for the splits ``train``, ``val`` and ``test`` (read by the NOCS loader as ``camera_train``,
``camera_val``, ``camera_test``).

A *scene* is a set of objects resting on a textured plane (layout, sizes, materials and the
plane's texture); its *images* are views of it (camera elevation, azimuth, distance, roll,
lighting, exposure). Seeds: scene content from ``SeedSequence([seed, 1, split, scene])``, the view
from ``SeedSequence([seed, 2, split, scene, image])``, instance shapes from their own seeds
(:func:`glissando.synth.shapes.instance_shape`); so every frame is a pure function of
(arguments, split, scene, image): the same arguments give byte-identical files whatever the worker
count or order, and an interrupted run resumes frame by frame.

Each frame's files are written to temporary names and renamed; ``_meta.txt`` is written last, so
a frame whose ``_meta.txt`` exists is complete, and any other frame is (re)generated.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from glissando.categories import NOCS_CATEGORIES, NOCS_SYNSETS
from glissando.errors import UserError
from glissando.synth.frames import (
    CAMERA_K,
    IMAGE_SIZE,
    METRIC_DIAGONAL_RANGE,
    FrameSpec,
    GenerateConfig,
    ObjectSpec,
    ShapeLibrary,
    sample_frame,
)
from glissando.synth.shapes import (
    SPLITS,
    ShapeMesh,
    instance_model_id,
    write_camera_obj,
)

__all__ = [
    "CAMERA_K",
    "GENERATOR_VERSION",
    "IMAGE_SIZE",
    "METRIC_DIAGONAL_RANGE",
    "FrameSpec",
    "GenerateConfig",
    "generate_dataset",
    "render_frame",
    "sample_frame",
]

#: Bumped whenever the output for the same arguments changes.
GENERATOR_VERSION = 1
# Pixels of a mug's handle (canonical x beyond the body) needed to call the handle visible.
_HANDLE_VISIBLE_MIN_PIXELS = 10
#: The manifest a generated dataset root holds (generator version and arguments).
MANIFEST = "glissando_synth.json"

# --------------------------------------------------------------------------------------------
# rendering and writing


def render_frame(frame: FrameSpec, renderer, library: ShapeLibrary):
    """Render a sampled frame: returns the renderer's :class:`RenderOutput`."""
    from glissando.synth.scene import RenderObject, SceneSpec

    objs = [
        RenderObject(str(o.key), library.render_mesh(o.key), o.R, o.t, o.s, o.inst_id, o.material)
        for o in frame.objects
    ]
    width, height = IMAGE_SIZE
    scene = SceneSpec(width, height, CAMERA_K, objs, frame.plane, **frame.scene_spec_kwargs)
    return renderer.render(scene)


def _frame_paths(out: Path, split: str, scene: int, image: int) -> dict[str, Path]:
    folder = out / "CAMERA" / split / f"{scene:05d}"
    stem = f"{image:04d}"
    paths = {kind: folder / f"{stem}_{kind}.png" for kind in ("color", "coord", "depth", "mask")}
    paths["meta"] = folder / f"{stem}_meta.txt"
    paths["gts"] = out / "gts" / split / f"results_{split}_{scene:05d}_{stem}.pkl"
    return paths


def _handle_visible(obj: ObjectSpec, shape: ShapeMesh, nocs: np.ndarray, pixels: np.ndarray) -> int:
    if obj.category != "mug":
        return 1
    handle_x = shape.info["handle_min_x"] + 0.01
    return int(int((nocs[pixels][:, 0] > handle_x).sum()) >= _HANDLE_VISIBLE_MIN_PIXELS)


def _write_frame(out: Path, frame: FrameSpec, result, library: ShapeLibrary) -> None:
    from glissando.synth.encode import (
        encode_color,
        encode_coord,
        encode_depth,
        encode_mask,
        write_png,
    )

    paths = _frame_paths(out, frame.split, frame.scene, frame.image)
    paths["meta"].parent.mkdir(parents=True, exist_ok=True)
    paths["gts"].parent.mkdir(parents=True, exist_ok=True)
    # A frame is complete once its meta exists: remove a stale one before rewriting the rest.
    paths["meta"].unlink(missing_ok=True)
    on = result.instance > 0
    write_png(paths["color"], encode_color(result.color))
    write_png(paths["coord"], encode_coord(result.nocs, on))
    write_png(paths["depth"], encode_depth(result.depth, on))
    write_png(paths["mask"], encode_mask(result.instance))

    # Ground truth of the category instances visible in the mask, ascending instance id.
    class_ids, boxes, rts, scales, handles, obj_list = [], [], [], [], [], []
    for obj in sorted(frame.objects, key=lambda o: o.inst_id):
        if obj.class_id == 0:
            continue
        ys, xs = np.nonzero(result.instance == obj.inst_id)
        if len(ys) == 0:
            continue
        shape = library.shape(obj.key)
        rt = np.eye(4)
        rt[:3, :3] = obj.s * obj.R
        rt[:3, 3] = obj.t
        class_ids.append(obj.class_id)
        # Mask R-CNN convention: [y1, x1, y2, x2] with y2, x2 one past the last pixel.
        boxes.append([int(ys.min()), int(xs.min()), int(ys.max()) + 1, int(xs.max()) + 1])
        rts.append(rt)
        scales.append(shape.extents)
        handles.append(_handle_visible(obj, shape, result.nocs, (ys, xs)))
        obj_list.append(f"{obj.synset}/{obj.model_id}")
    handle_vis = np.array(handles, dtype=np.int64)
    gts = {
        "image_id": int(frame.scene * 10000 + frame.image),
        "image_path": f"CAMERA/{frame.split}/{frame.scene:05d}/{frame.image:04d}",
        "gt_class_ids": np.array(class_ids, dtype=np.int64),
        "gt_bboxes": np.array(boxes, dtype=np.int64).reshape(-1, 4),
        "gt_RTs": np.array(rts, dtype=np.float64).reshape(-1, 4, 4),
        "gt_scales": np.array(scales, dtype=np.float64).reshape(-1, 3),
        "gt_handle_visibility": handle_vis,
        "handle_visibility": handle_vis.copy(),
        "obj_list": obj_list,
    }
    tmp = paths["gts"].with_name(paths["gts"].name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        pickle.dump(gts, fh, protocol=4)
    os.replace(tmp, paths["gts"])

    lines = [f"{o.inst_id} {o.class_id} {o.synset} {o.model_id}" for o in frame.objects]
    tmp = paths["meta"].with_name(paths["meta"].name + f".tmp{os.getpid()}")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, paths["meta"])  # last: marks the frame complete


# --------------------------------------------------------------------------------------------
# workers

_WORKER: dict = {}


def _worker_init(config_dict: dict, out: str, renderer_kind: str) -> None:
    # Never raise here: a failing Pool initializer makes the pool respawn workers forever.
    try:
        from glissando.synth.render import create_renderer

        config = GenerateConfig(**config_dict)
        _WORKER["config"] = config
        _WORKER["out"] = Path(out)
        _WORKER["library"] = ShapeLibrary(config.seed)
        _WORKER["renderer"] = create_renderer(renderer_kind, quiet=True)
    except Exception as err:
        _WORKER["init_error"] = f"worker start failed: {type(err).__name__}: {err}"


def _worker_frame(task: tuple) -> tuple:
    split, scene, image = task
    if "init_error" in _WORKER:
        return task, _WORKER["init_error"]
    try:
        config, library = _WORKER["config"], _WORKER["library"]
        frame = sample_frame(config, split, scene, image, library)
        result = render_frame(frame, _WORKER["renderer"], library)
        _write_frame(_WORKER["out"], frame, result, library)
        return task, None
    except Exception as err:  # skip-and-count: one bad frame must not stop a long run
        return task, f"{type(err).__name__}: {err}"


def _frame_complete(out: Path, split: str, scene: int, image: int) -> bool:
    paths = _frame_paths(out, split, scene, image)
    return all(p.exists() for p in paths.values())


def _check_out(out: Path, config: GenerateConfig) -> bool:
    """Create or validate OUT; returns True when resuming an earlier run with the same arguments."""
    manifest = out / MANIFEST
    wanted = {
        "generator": "glissando.synth",
        "version": GENERATOR_VERSION,
        "arguments": config.identity(),
    }
    if out.exists() and not out.is_dir():
        raise UserError(f"OUT {out} exists and is not a folder")
    if manifest.exists():
        try:
            found = json.loads(manifest.read_text())
        except (OSError, ValueError) as err:
            raise UserError(
                f"{manifest} is not readable JSON ({err}); remove OUT or pick another"
            ) from err
        if (
            found.get("generator") != wanted["generator"]
            or found.get("version") != GENERATOR_VERSION
        ):
            raise UserError(
                f"{out} was written by generator {found.get('generator')!r} version "
                f"{found.get('version')!r}, this is version {GENERATOR_VERSION}: use an empty OUT"
            )
        if found.get("arguments") != wanted["arguments"]:
            diff = sorted(
                k
                for k in wanted["arguments"]
                if found.get("arguments", {}).get(k) != wanted["arguments"][k]
            )
            raise UserError(
                f"{out} holds a dataset generated with different arguments ({', '.join(diff)} "
                f"differ; see {manifest}): rerun with the same arguments to resume, or use an "
                "empty OUT"
            )
        return True
    if out.exists() and any(out.iterdir()):
        raise UserError(f"OUT {out} is not empty and has no {MANIFEST}: use an empty or new folder")
    out.mkdir(parents=True, exist_ok=True)
    tmp = manifest.with_name(manifest.name + ".tmp")
    tmp.write_text(json.dumps(wanted, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, manifest)
    return False


def _remove_stale_temporaries(out: Path) -> None:
    """Delete ``*.tmp<pid>`` files an interrupted run left behind (never complete files)."""
    for sub in ("CAMERA", "gts", "obj_models"):
        for path in (out / sub).rglob("*.tmp*"):
            if path.is_file() and path.suffix[4:].isdigit():
                path.unlink(missing_ok=True)


def _write_models(out: Path, config: GenerateConfig, library: ShapeLibrary) -> int:
    written = 0
    for split in SPLITS:
        if config.scenes[split] == 0:
            continue
        for category in NOCS_CATEGORIES:
            for index in range(config.instances_per_category[split]):
                model_id = instance_model_id(category, split, index, config.seed)
                folder = out / "obj_models" / split / NOCS_SYNSETS[category] / model_id
                if (folder / "model.obj").exists() and (folder / "bbox.txt").exists():
                    continue
                write_camera_obj(library.shape(("instance", category, split, index)), folder)
                written += 1
    return written


def is_generated_dataset(root) -> bool:
    """Whether ``root`` is a dataset this generator wrote (it holds the :data:`MANIFEST`)."""
    return (Path(root) / MANIFEST).is_file()


def generate_dataset(
    out: str | os.PathLike,
    scenes_train: int = 8,
    scenes_val: int = 2,
    scenes_test: int = 2,
    images_per_scene: int = 4,
    instances_per_category: int | tuple[int, int, int] = (16, 4, 4),
    seed: int = 0,
    workers: int = 1,
    renderer: str = "auto",
    min_objects: int = 1,
    max_objects: int = 5,
    max_distractors: int = 2,
    progress: bool = False,
) -> dict:
    """Generate (or resume) a synthetic dataset in the NOCS CAMERA format under ``out``.

    Args:
        out: output folder: new, empty, or an earlier run of the same arguments (resumed).
        scenes_train, scenes_val, scenes_test: scenes per split.
        images_per_scene: views per scene.
        instances_per_category: shape instances per category, one count for every split or
            ``(train, val, test)``; the splits' instance sets are disjoint.
        seed: dataset seed (same arguments -> byte-identical files).
        workers: processes; 0 or 1 renders in this process. Output does not depend on it.
            Workers are started with ``multiprocessing``'s ``spawn`` (no GL or torch state is
            inherited), so a script that calls this with ``workers > 1`` needs the usual
            ``if __name__ == "__main__":`` guard.
        renderer: ``"auto"`` (GL via EGL, else embree with a notice), ``"gl"`` or ``"embree"``.
        min_objects, max_objects: category objects per scene.
        max_distractors: class-0 distractors per scene (0..max).
        progress: show a tqdm progress bar.

    Returns:
        Summary dict: ``out``, ``frames`` (total), ``generated``, ``already_complete``,
        ``failed`` (count) and ``failures`` (first few messages), ``models_written``,
        ``renderer``, ``seconds`` (all), ``frames_seconds`` (the frame loop, workers' start
        included), ``resumed``, ``splits`` (per split: scenes, images, instances).

    Raises:
        UserError: bad arguments, or ``out`` holds other data / another version's output.
    """
    if isinstance(instances_per_category, (int, np.integer)):
        inst = (int(instances_per_category),) * 3
    else:
        inst = tuple(int(x) for x in instances_per_category)
        if len(inst) != 3:
            raise UserError(
                f"instances_per_category must be one count or three (train, val, test), got {inst}"
            )
    config = GenerateConfig(
        scenes={"train": scenes_train, "val": scenes_val, "test": scenes_test},
        images_per_scene=images_per_scene,
        instances_per_category=dict(zip(SPLITS, inst)),
        seed=seed,
        min_objects=min_objects,
        max_objects=max_objects,
        max_distractors=max_distractors,
        renderer=renderer,
    )
    config.validate()
    if not isinstance(workers, (int, np.integer)) or workers < 0:
        raise UserError(f"workers must be an integer >= 0, got {workers!r}")
    start = time.perf_counter()
    out = Path(out)
    resumed = _check_out(out, config)
    if resumed:
        _remove_stale_temporaries(out)
    library = ShapeLibrary(config.seed)
    models_written = _write_models(out, config, library)

    all_tasks = [
        (split, scene, image)
        for split in SPLITS
        for scene in range(config.scenes[split])
        for image in range(config.images_per_scene)
    ]
    tasks = [t for t in all_tasks if not _frame_complete(out, *t)]

    from glissando.synth.render import create_renderer

    # Resolve the renderer once here, so that a missing EGL is reported once (auto: a notice and
    # embree; gl: an error) and every worker uses the same kind.
    try:
        probe = create_renderer(config.renderer)
    except RuntimeError as err:
        raise UserError(f"--renderer {config.renderer}: {err}") from err
    renderer_kind = probe.name
    if workers > 1 or not tasks:
        probe.close()
        probe = None

    failures: list[str] = []
    frames_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="frame", desc="glissando generate", file=sys.stderr)
    if tasks and workers > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # each worker owns its GL context; no state inherited
        with ctx.Pool(
            workers, initializer=_worker_init, initargs=(asdict(config), str(out), renderer_kind)
        ) as pool:
            for task, err in pool.imap_unordered(_worker_frame, tasks, chunksize=4):
                if err is not None:
                    failures.append(f"{task}: {err}")
                if bar is not None:
                    bar.update(1)
    elif tasks:
        _WORKER.clear()
        _WORKER.update(config=config, out=out, library=library)
        _WORKER["renderer"] = probe if probe is not None else create_renderer(renderer_kind)
        try:
            for task in tasks:
                task, err = _worker_frame(task)
                if err is not None:
                    failures.append(f"{task}: {err}")
                if bar is not None:
                    bar.update(1)
        finally:
            _WORKER["renderer"].close()
            _WORKER.clear()
    if bar is not None:
        bar.close()
    frames_seconds = time.perf_counter() - frames_start
    return {
        "out": str(out),
        "frames": len(all_tasks),
        "generated": len(tasks) - len(failures),
        "already_complete": len(all_tasks) - len(tasks),
        "failed": len(failures),
        "failures": failures[:10],
        "models_written": models_written,
        "renderer": renderer_kind,
        "resumed": resumed,
        "seconds": time.perf_counter() - start,
        "frames_seconds": frames_seconds,
        "splits": {
            s: {
                "scenes": config.scenes[s],
                "images": config.scenes[s] * config.images_per_scene,
                "instances_per_category": config.instances_per_category[s],
            }
            for s in SPLITS
        },
    }
