"""Memory of ``glissando predict --images`` over a folder of many images: flat, not growing.

Writes ``--images`` (default 1,000) 160x120 images, each with a ``<stem>_mask.png`` of one
object, and a small model; runs ``glissando predict MODEL --images DIR`` in a subprocess and
samples its resident memory (``/proc/PID/status``) every 0.1 s against the number of images
done (output folders, which appear whole). Prints the RSS after the first 10 images (start),
at the middle and at the last image (end), the peak, and the growth from start to end; exits 1
when the run fails or the memory grew by ``--max-growth-mb`` (default 50) or more.

    .venv/bin/python benchmarks/bench_predict_memory.py
    .venv/bin/python benchmarks/bench_predict_memory.py --images 200   # quick
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--max-growth-mb", type=float, default=50.0)
    parser.add_argument("--deadline", type=float, default=1800.0, help="seconds")
    args = parser.parse_args()
    if not 20 <= args.images <= 100_000:
        parser.error("--images: 20..100000")
    from PIL import Image

    from _tiny_model import perturbed_tiny_model
    from glissando.weights import save_pretrained

    work = Path(tempfile.mkdtemp(prefix="glissando-predict-memory-"))
    weights = work / "weights"
    save_pretrained(perturbed_tiny_model(), weights, ["bottle", "bowl", "camera", "can"])
    images = work / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for k in range(args.images):
        pixels = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(images / f"img{k:05d}.png")
        labels = np.zeros((120, 160), np.uint8)
        x, y = 10 + k % 60, 10 + k % 40
        labels[y : y + 50, x : x + 70] = 1
        Image.fromarray(labels).save(images / f"img{k:05d}_mask.png")
    out = work / "out"
    command = [
        sys.executable, "-m", "glissando.cli", "predict", str(weights), "--images", str(images),
        "--intrinsics", "150", "150", "79.5", "59.5", "--out", str(out), "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    start = time.monotonic()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    samples: list[tuple[int, float]] = []  # (images done, RSS MB)
    while process.poll() is None and time.monotonic() - start < args.deadline:
        memory = rss_mb(process.pid)
        done = sum(1 for _ in os.scandir(out)) if out.is_dir() else 0
        if memory is not None:
            samples.append((done, memory))
        time.sleep(0.1)
    if process.poll() is None:
        process.kill()
        print(f"FAIL: not finished after {args.deadline:g} s")
        return 1
    stdout, stderr = process.communicate()
    seconds = time.monotonic() - start

    def at(count: int) -> float:
        return next((m for done, m in samples if done >= count), samples[-1][1])

    first, middle = at(10), at(args.images // 2)
    last = max((s for s in samples if s[0] == max(d for d, _ in samples)), key=lambda s: s[0])
    end = last[1]
    peak = max(m for _, m in samples)
    print(f"glissando predict --images: {args.images} images, exit {process.returncode}, "
          f"{seconds:.0f} s, {len(samples)} RSS samples")  # fmt: skip
    print(stdout.decode().strip().splitlines()[-1] if stdout.strip() else "(no output)")
    print(f"  RSS after 10 images {first:.0f} MB, at {args.images // 2} images {middle:.0f} MB, "
          f"at {last[0]} images {end:.0f} MB; peak {peak:.0f} MB")  # fmt: skip
    growth = end - first
    print(f"  growth from 10 images to the end: {growth:+.1f} MB (limit {args.max_growth_mb:g} MB)")
    ok = process.returncode == 0 and growth < args.max_growth_mb
    if process.returncode != 0:
        print(stderr.decode()[-2000:])
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
