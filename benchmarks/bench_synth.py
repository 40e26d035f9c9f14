"""Synthetic data generation speed: end-to-end frames/s and render-only time per frame.

End to end = ``generate_dataset`` with 2 workers (shapes, scene sampling, rendering, encoding,
PNG + pickle writing, model files, worker start-up), timed on a fresh folder. Render only =
``render_frame`` on sampled 640x480 frames (1-5 objects, 0-2 distractors, textured plane) for
the GL (moderngl + EGL, llvmpipe here) and embree renderers in this process, after a warm-up
frame; wall time and the process's CPU time (all its threads) per frame. Because the machine
may be shared, the end-to-end CPU time per frame (all processes) is reported too, with the
frames/s it implies on as many idle cores as workers.

Run: ``.venv/bin/python benchmarks/bench_synth.py [--scenes 30] [--images 4] [--workers 2]``.
Prints a table: figure, the anchor it is compared with (the issue's 20 frames/s end-to-end
target; no anchor for render times), ratio. The machine may be shared: also printed is the load
average before the run.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

TARGET_FPS = 20.0


def _cpu_seconds() -> float:
    """CPU time of this process and its reaped children (the pool's workers), all threads."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _render_only(kind: str, n: int) -> tuple[float, float]:
    from glissando.synth.frames import GenerateConfig, ShapeLibrary, sample_frame
    from glissando.synth.generate import render_frame
    from glissando.synth.render import create_renderer

    config = GenerateConfig(seed=1)
    library = ShapeLibrary(1)
    frames = [sample_frame(config, "train", i, i % 4, library) for i in range(n + 1)]
    renderer = create_renderer(kind)
    render_frame(frames[0], renderer, library)  # warm-up: shader compile, mesh building
    for f in frames[1:]:
        for o in f.objects:
            library.render_mesh(o.key)
    wall, cpu = time.perf_counter(), time.process_time()
    for f in frames[1:]:
        render_frame(f, renderer, library)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    renderer.close()
    return 1000.0 * wall / n, 1000.0 * cpu / n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=30, help="train scenes end to end")
    parser.add_argument("--images", type=int, default=4, help="images per scene")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--render-frames", type=int, default=20)
    args = parser.parse_args()

    from glissando.synth.generate import generate_dataset

    load = os.getloadavg()[0]
    rows = []
    cpu0 = _cpu_seconds()
    with tempfile.TemporaryDirectory() as tmp:
        summary = generate_dataset(
            Path(tmp) / "synth",
            scenes_train=args.scenes,
            scenes_val=0,
            scenes_test=0,
            images_per_scene=args.images,
            instances_per_category=(8, 1, 1),
            seed=0,
            workers=args.workers,
        )
    cpu_ms = 1000.0 * (_cpu_seconds() - cpu0) / max(summary["generated"], 1)
    fps_all = summary["generated"] / summary["seconds"]
    fps_frames = summary["generated"] / summary["frames_seconds"]
    rows.append(
        (
            f"end to end, {args.workers} workers, {summary['generated']} frames "
            f"({summary['renderer']}): frames/s incl. models + start-up",
            fps_all,
            TARGET_FPS,
        )
    )
    rows.append(
        ("  frame loop only (workers' start-up included): frames/s", fps_frames, TARGET_FPS)
    )
    rows.append(("  CPU ms per frame, all processes (main + workers, all threads)", cpu_ms, None))
    rows.append(
        (
            f"  projected frames/s on {args.workers} idle cores (= {args.workers} x 1000 / CPU ms)",
            args.workers * 1000.0 / cpu_ms,
            TARGET_FPS,
        )
    )
    for kind in ("gl", "embree"):
        try:
            wall_ms, cpu_ms = _render_only(kind, args.render_frames)
        except Exception as err:  # e.g. no EGL here
            print(f"render-only {kind}: unavailable ({err})")
            continue
        rows.append((f"render only, {kind}: ms/frame wall", wall_ms, None))
        rows.append((f"render only, {kind}: ms/frame CPU (all threads)", cpu_ms, None))

    print(f"load average before the run: {load:.2f} on {os.cpu_count()} CPUs")
    width = max(len(r[0]) for r in rows)
    print(f"{'figure'.ljust(width)}  {'value':>8}  {'anchor':>7}  {'ratio':>6}")
    for name, value, anchor in rows:
        a = f"{anchor:7.1f}" if anchor else "      -"
        r = f"{value / anchor:6.2f}" if anchor else "     -"
        print(f"{name.ljust(width)}  {value:8.1f}  {a}  {r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
