"""Data-loading throughput: samples per second through a DataLoader with 2 workers.

Synthetic NOCS-format data (the project's generator, ``glissando.synth.generate``), 128x128
crops, 2048 cached canonical points, and the point hierarchy precomputed in the workers with
``npoints=[1024, 512, 256, 128, 64]``, ``radii=[0.05, 0.1, 0.2, 0.3, 0.4]``,
``nsamples=[32, 32, 32, 32, 32]`` (PointNet++-like values chosen here; the model's defaults come
from GlissandoConfig). The first pass (index build, mesh sampling into the cache) is excluded.

Run: ``.venv/bin/python benchmarks/bench_data.py [--batches 40] [--workers 2]``.
Prints a table: figure, the anchor it is compared with (the issue's 200 samples/s target),
ratio.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

HIERARCHY = dict(
    npoints=[1024, 512, 256, 128, 64],
    radii=[0.05, 0.1, 0.2, 0.3, 0.4],
    nsamples=[32, 32, 32, 32, 32],
)
TARGET = 200.0


def _make_data(root: Path) -> str:
    from glissando.synth.generate import generate_dataset

    generate_dataset(
        root,
        scenes_train=4,
        scenes_val=0,
        scenes_test=0,
        images_per_scene=4,
        instances_per_category=(4, 1, 1),
        seed=0,
    )
    return "glissando.synth generator, 16 frames"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=40)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-hierarchy", action="store_true")
    args = parser.parse_args()

    import torch

    from glissando.data import nocs_index
    from glissando.data.nocs import NOCSDataset
    from glissando.data.schema import SkipBadSamples, skip_bad_collate

    hierarchy_note = "ops.build_point_hierarchy"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        source = _make_data(root)
        index_start = time.perf_counter()
        index = nocs_index.build_index(
            root, "camera_train", use_cache=False, num_workers=1, progress=False
        )
        index_ms = (time.perf_counter() - index_start) / max(index["num_images"], 1) * 1000
        options = dict(
            cache=Path(tmp) / "cache",
            n_points=2048,
            hierarchy=None if args.no_hierarchy else HIERARCHY,
            progress=False,
        )
        dataset = NOCSDataset(root, "camera_train", **options)
        cpu_ms = _cpu_ms_per_sample(dataset)
        # data.cache_windows: the decoded pixels of each object kept after the first pass.
        cached = NOCSDataset(root, "camera_train", cache_windows=True, **options)
        cached_ms = _cpu_ms_per_sample(cached)
        loader = torch.utils.data.DataLoader(
            SkipBadSamples(dataset),
            batch_size=args.batch_size,
            shuffle=True,
            num_workers=args.workers,
            collate_fn=skip_bad_collate,
            persistent_workers=True,
            drop_last=False,
        )
        iterator = iter(loader)
        next(iterator)  # worker start-up excluded
        count, start = 0, time.perf_counter()
        while count < args.batches * args.batch_size:
            try:
                batch = next(iterator)
            except StopIteration:
                iterator = iter(loader)
                continue
            count += batch["image"].shape[0]
        elapsed = time.perf_counter() - start
    rate = count / elapsed
    print(
        f"data: {source}; {len(dataset)} instances; hierarchy: "
        f"{'off' if args.no_hierarchy else hierarchy_note}"
    )
    print(
        f"| figure | value | anchor | ratio |\n|---|---|---|---|\n"
        f"| samples/s, {args.workers} workers, 128x128, 2048 pts | {rate:.0f} | "
        f"{TARGET:.0f} (issue target) | {rate / TARGET:.2f} |\n"
        f"| CPU ms per sample (__getitem__, 1 process) | {cpu_ms:.2f} | "
        f"{1000 * args.workers / TARGET:.1f} (target at {args.workers} free cores) | "
        f"{1000 * args.workers / TARGET / cpu_ms:.2f} |\n"
        f"| CPU ms per sample, `cache_windows` (decoded pixels kept) | {cached_ms:.2f} | "
        f"{cpu_ms:.2f} (without) | {cpu_ms / cached_ms:.2f}x faster |\n"
        f"| index build, ms per image (1 process, wall) | {index_ms:.0f} | - | - |"
    )
    import os

    print(
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores during the run: the "
        "wall-clock rate is shared with other processes"
    )
    return 0


def _cpu_ms_per_sample(dataset, samples: int = 200) -> float:
    """CPU time of ``__getitem__`` in this process (insensitive to other load on the machine),
    after one warm-up pass (point and hierarchy caches, once per model; not measured)."""
    for i in range(len(dataset)):
        dataset[i]
    cpu_start, count = time.process_time(), 0
    while count < samples:
        for i in range(len(dataset)):
            dataset[i]
        count += len(dataset)
    return (time.process_time() - cpu_start) / count * 1000


if __name__ == "__main__":
    raise SystemExit(main())
