"""The demo's training step over its real DataLoader, with samples loaded in the training
process (``data.num_workers=0``) or in loader processes (1, 2, ...), steady state.

On a 2-core CPU a loader process competes with the training's two threads; loading in the
training process serialises the two instead. Which is faster is measured here: for each worker
count, the current tree's demo step (``benchmarks/bench_train_step.py``'s ``Step``: forward,
loss, backward, optimizer, next batch) on a subset of the demo data (``--samples`` objects, so
that one warm-up pass fills the decoded-window cache of ``data.cache_windows``), then
``--steps`` timed steps. The first epoch of a real run also decodes every object's PNGs; that
cost is the same whatever the worker count, only where it runs differs.

``--per-sample``: instead, the loader's own cost, milliseconds per ``camera_train`` sample of
``NOCSDataset`` as the demo builds it (64 x 64 masked crops, augmentation, the window cache
warm, one thread), without and with the NOCS maps of ``model.nocs_head``.

Usage (about 2 minutes on a 2-core CPU; the demo data from ``make demo``)::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_demo_loader.py --data runs/demo/data
        [--workers 0 1] [--samples 1200] [--steps 60] [--per-sample]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="NOCS-format root (the demo's data)")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--samples", type=int, default=1200)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--per-sample", action="store_true", help="the loader's ms per sample")
    args = parser.parse_args()
    if not (Path(args.data) / "CAMERA").is_dir():
        print(f"bench_demo_loader: {args.data}: no CAMERA folder (run make demo)", file=sys.stderr)
        return 2
    import torch

    from bench_train_step import Step
    from glissando.devices import cpu_line

    print(f"CPU: {cpu_line()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"load average at start {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if args.per_sample:
        return per_sample(args.data, args.samples)
    rows = []
    for workers in args.workers:
        overrides = [f"data.num_workers={workers}", f"data.max_train_samples={args.samples}"]
        step = Step(ROOT, overrides, args.data)
        batch = int(step.config["trainer"]["batch_size"])
        step.run(math.ceil(args.samples / batch) + 5)  # one pass: every window decoded
        start = time.perf_counter()
        times = step.run(args.steps)
        seconds = time.perf_counter() - start
        rows.append((workers, args.steps / seconds, 1000 * statistics.median(times["data"])))
        del step
    print("| data.num_workers | steps/s | next batch, median ms |")
    print("|---:|---:|---:|")
    for workers, rate, data_ms in rows:
        print(f"| {workers} | {rate:.2f} | {data_ms:.1f} |")
    return 0


def per_sample(root: str, count: int) -> int:
    import torch

    from glissando.data.nocs import NOCSDataset

    torch.set_num_threads(1)
    print("| NOCS maps | ms per sample |")
    print("|---|---:|")
    for nocs_maps in (False, True):
        dataset = NOCSDataset(
            root,
            "camera_train",
            image_size=64,
            n_points=512,
            augment=True,
            cache_windows=True,
            mask_background=True,
            nocs_maps=nocs_maps,
            progress=False,
        )
        indices = range(min(count, len(dataset)))
        for i in indices:  # fills the window cache
            dataset[i]
        dataset.set_epoch(1)
        start = time.perf_counter()
        for i in indices:
            dataset[i]
        seconds = (time.perf_counter() - start) / len(indices)
        print(f"| {'with' if nocs_maps else 'without'} | {1000 * seconds:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
