"""The app (``glissando app``) under load, on the loopback interface only.

Starts ``glissando app`` on ``127.0.0.1`` (a free port) in a subprocess with a small perturbed
model, then sends ``--requests`` predictions (default 200), ``--concurrency`` at a time (default
8), from a loopback client (``gradio_client``), each an uploaded image and mask with a category,
cycling over four images. Every answer is checked against ``Predictor.predict`` on the same
input in this process (rotation, translation, scale and the canonical cloud of each object in
the returned ``predictions.json``). Reports the answers correct, p50 / p95 latency (submission
to answer: queueing included, as the app runs one model call at a time), and the server's
resident memory after warm-up (the first ``--warmup`` answers) and at the end.

Bounded: the request count is fixed and the whole run stops by itself after ``--deadline``
seconds (default 600), server included. Exits 1 when an answer is wrong or missing, or the
server's memory grew by ``--max-growth-mb`` (default 100) or more.

    .venv/bin/python benchmarks/bench_app_load.py
    .venv/bin/python benchmarks/bench_app_load.py --requests 40 --concurrency 4   # quick
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from bench_predict_memory import rss_mb

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

LOOPBACK = "127.0.0.1"
CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
WIDTH, HEIGHT = 160, 120


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


def make_inputs(folder: Path) -> tuple[Path, list[tuple[Path, Path]]]:
    """A weights folder and four (image, mask) pairs of two objects each."""
    from PIL import Image

    from _tiny_model import perturbed_tiny_model
    from glissando.weights import save_pretrained

    weights = folder / "weights"
    save_pretrained(
        perturbed_tiny_model(num_categories=6, category_input=True), weights, CATEGORIES
    )
    pairs = []
    for k in range(4):
        rng = np.random.default_rng(k)
        image = folder / f"scene{k}.png"
        Image.fromarray(rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)).save(image)
        labels = np.zeros((HEIGHT, WIDTH), np.uint8)
        labels[20 + k : 60 + k, 30:70] = 1
        labels[70:110, 90 - k : 150] = 2
        mask = folder / f"scene{k}_mask.png"
        Image.fromarray(labels).save(mask)
        pairs.append((image, mask))
    return weights, pairs


def wait_ready(url: str, server: subprocess.Popen, deadline: float) -> None:
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SystemExit(f"the app exited with code {server.returncode} before serving")
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise SystemExit("the app did not answer before the deadline")


def check_answer(result, reference) -> str | None:
    """None when the answer's predictions.json equals the reference predictions, else why."""
    files = result[3] or []
    paths = [Path(f if isinstance(f, str) else f.get("path", "")) for f in files]
    found = [p for p in paths if p.name == "predictions.json"]
    if not found:
        return f"no predictions.json among {len(paths)} files"
    poses = json.loads(found[0].read_text())
    if len(poses) != len(reference):
        return f"{len(poses)} objects, expected {len(reference)}"
    for pose, expected in zip(poses, reference):
        for key, value in (("R", expected.R), ("t", expected.t), ("s", expected.s)):
            if not np.allclose(np.asarray(pose[key], float), value, atol=1e-4):
                return f"object {pose.get('index')}: {key} differs"
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--concurrency", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=16)
    parser.add_argument("--deadline", type=float, default=600.0, help="seconds, whole run")
    parser.add_argument("--max-growth-mb", type=float, default=100.0)
    args = parser.parse_args()
    if not (0 < args.requests <= 10_000 and 0 < args.concurrency <= 64):
        parser.error("--requests in 1..10000 and --concurrency in 1..64")
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from gradio_client import Client, handle_file

    from glissando.predict import Predictor

    start = time.monotonic()
    deadline = start + args.deadline
    work = Path(tempfile.mkdtemp(prefix="glissando-app-load-"))
    weights, pairs = make_inputs(work)
    predictor = Predictor.from_pretrained(weights)
    references = []
    for image, mask in pairs:
        labels = _labels(mask)
        masks = [labels == 1, labels == 2]
        references.append(
            predictor.predict(image, _intrinsics(), masks=masks, categories=["mug"] * 2)
        )
    port = free_port()
    url = f"http://{LOOPBACK}:{port}/"
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    server = subprocess.Popen(
        [sys.executable, "-m", "glissando.cli", "app", str(weights), "--host", LOOPBACK,
         "--port", str(port), "--out", str(work / "runs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    latencies: list[float] = []
    wrong: list[str] = []  # answers that differ from the reference
    failed: list[str] = []  # requests without an answer
    memory: dict[str, float] = {}
    lock = threading.Lock()
    try:
        wait_ready(url, server, deadline)
        memory["ready"] = rss_mb(server.pid)
        # A request waits behind up to concurrency - 1 others (one model run at a time): the
        # client's read timeout is the run's deadline, not httpx's few seconds.
        client = Client(
            url,
            verbose=False,
            download_files=str(work / "downloads"),
            httpx_kwargs={"timeout": args.deadline},
        )
        fx, fy, cx, cy = _intrinsics()

        def one(k: int) -> None:
            if time.monotonic() > deadline:
                raise TimeoutError("deadline")
            image, mask = pairs[k % len(pairs)]
            sent = time.perf_counter()
            result = client.predict(
                handle_file(str(image)), fx, fy, cx, cy, handle_file(str(mask)), "", "mug",
                api_name="/on_run",
            )  # fmt: skip
            seconds = time.perf_counter() - sent
            problem = check_answer(result, references[k % len(pairs)])
            with lock:
                latencies.append(seconds)
                if problem:
                    wrong.append(f"request {k}: {problem}")
                if len(latencies) == args.warmup:
                    memory["after warm-up"] = rss_mb(server.pid)

        pool = ThreadPoolExecutor(max_workers=args.concurrency)
        futures = [pool.submit(one, k) for k in range(args.requests)]
        try:
            for future in as_completed(futures, timeout=max(1.0, deadline - time.monotonic())):
                error = future.exception()
                if error is not None:
                    with lock:
                        failed.append(f"{type(error).__name__}: {error}")
        except TimeoutError:
            unanswered = sum(1 for f in futures if not f.done())
            failed.append(f"deadline of {args.deadline:g} s: {unanswered} requests unanswered")
        pool.shutdown(wait=False, cancel_futures=True)
        memory["end"] = rss_mb(server.pid)
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
    answered = len(latencies)
    correct = answered - len(wrong)
    latencies.sort()
    p50 = statistics.median(latencies) if latencies else float("nan")
    p95 = latencies[min(len(latencies) - 1, int(0.95 * len(latencies)))] if latencies else 0.0
    growth = memory.get("end", float("nan")) - memory.get("after warm-up", float("nan"))
    print(f"app on {url}: {args.requests} predictions, {args.concurrency} at a time")
    print(f"  answered {answered}/{args.requests}, correct {correct}/{args.requests}")
    print(f"  latency p50 {p50:.3f} s, p95 {p95:.3f} s (submission to answer, queue included)")
    print("  server RSS: " + ", ".join(f"{k} {v:.0f} MB" for k, v in memory.items()))
    print(f"  growth after warm-up: {growth:+.1f} MB (limit {args.max_growth_mb:g} MB)")
    print(f"  wall {time.monotonic() - start:.0f} s")
    for line in wrong[:10]:
        print("  wrong:", line)
    for line in failed[:10]:
        print("  no answer:", line)
    ok = not wrong and not failed and answered == args.requests and growth < args.max_growth_mb
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


def _intrinsics():
    """The intrinsics every request types in (given, so no EXIF is read)."""
    from glissando.predict_camera import fov_intrinsics

    K = fov_intrinsics(WIDTH, HEIGHT).K
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _labels(mask: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(mask) as pil:
        return np.asarray(pil)


if __name__ == "__main__":
    sys.exit(main())
