"""Benchmark of glissando.ops: fast ops against their twins (time, peak memory, accuracy).

Usage: ``python benchmarks/bench_ops.py [--quick] [--device cpu|cuda]``

Prints a table ``measurement | value | anchor/target | ratio | pass``.

How things are measured (and why):
- Times are the **minimum** over repeats of wall-clock seconds (``time.perf_counter``, with
  ``torch.cuda.synchronize`` on GPU): on a shared machine the minimum is the least disturbed run.
  The load average is printed because the CPU machines here are shared.
- Chamfer peak memory on CPU: each measurement runs in a **fresh subprocess** that builds its
  inputs, resets the kernel's peak-RSS mark (``/proc/self/clear_refs``), runs forward + backward
  once and reports peak RSS (``VmHWM``) minus the RSS before the call. This sees every byte torch
  allocates (tracemalloc does not) and nothing of other measurements (``ru_maxrss`` would not do:
  Linux carries it over from the parent across fork + exec); it also counts allocator slack and
  page-granular touches, so small values are upper bounds. On CUDA it is
  ``torch.cuda.max_memory_allocated`` minus the memory allocated before the call.
- EMD error: relative excess of the auction's matched mean distance over the exact optimum
  (scipy ``linear_sum_assignment``), both evaluated in float64, max and mean over the batch.
- EMD time: the auction's value names the path that ran (``cpu, numba``: the compiled
  Gauss-Seidel auction, clouds on a thread pool; ``cpu, numpy``: the vectorised fallback
  without numba; ``cuda, torch``); exact runs scipy on a thread pool. The first auction call of
  the process (numba's cache load, or its compilation on a fresh machine) is reported on its
  own row and is not part of the timed repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from glissando.ops import (  # noqa: E402
    ball_query,
    ball_query_torch,
    chamfer_distance,
    chamfer_distance_naive,
    emd_assignment,
    farthest_point_sample,
    farthest_point_sample_torch,
    matched_distance,
)
from glissando.ops.emd import auction_cpu_path  # noqa: E402

ROWS: list[tuple[str, str, str, str, str]] = []


def row(measurement: str, value: str, anchor: str, ratio: str, ok: bool | None) -> None:
    verdict = "n/a" if ok is None else ("PASS" if ok else "FAIL")
    ROWS.append((measurement, value, anchor, ratio, verdict))
    print(f"  {measurement}: {value} ({anchor}; {ratio}; {verdict})", file=sys.stderr, flush=True)


def best_time(fn, repeats: int, device: torch.device) -> float:
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return min(times)


def clouds(batch: int, n: int, m: int, seed: int, device: torch.device):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, n, 3, generator=g).to(device)
    y = torch.rand(batch, m, 3, generator=g).to(device)
    return x, y


def shape_like(batch: int, n: int, seed: int, device: torch.device):
    """Two samplings of the same sphere surface, one jittered by 1% of the radius."""
    g = torch.Generator().manual_seed(seed)

    def sphere():
        v = torch.randn(batch, n, 3, generator=g)
        return 0.5 * v / v.norm(dim=-1, keepdim=True)

    x = sphere()
    y = sphere() + 0.005 * torch.randn(batch, n, 3, generator=g)
    return x.to(device), y.to(device)


# ---------------------------------------------------------------- Chamfer


def chamfer_step(name: str, x: torch.Tensor, y: torch.Tensor) -> None:
    fn = chamfer_distance if name == "fast" else chamfer_distance_naive
    xg, yg = x.clone().requires_grad_(), y.clone().requires_grad_()
    fn(xg, yg).sum().backward()


def proc_status_bytes(field: str) -> int:
    """A memory field of /proc/self/status (VmRSS: current, VmHWM: peak resident set)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0). ru_maxrss cannot be used: Linux keeps it
    across fork + exec, so a child would report its parent's peak."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def chamfer_memory_child(name: str, batch: int, n: int, device: str) -> None:
    """Runs in a subprocess: prints JSON {"peak_bytes": ...} for one forward+backward."""
    dev = torch.device(device)
    x, y = clouds(batch, n, n, 0, dev)
    chamfer_step(name, x[:, :8], y[:, :8])  # load kernels and lazy state outside the window
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        chamfer_step(name, x, y)
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - before
    else:
        if not reset_peak_rss():
            raise RuntimeError("cannot reset the peak RSS (/proc/self/clear_refs)")
        before = proc_status_bytes("VmRSS")
        chamfer_step(name, x, y)
        peak = proc_status_bytes("VmHWM") - before
    print(json.dumps({"peak_bytes": max(0, peak)}))


def chamfer_memory(name: str, batch: int, n: int, device: torch.device) -> float:
    out = subprocess.run(
        [sys.executable, __file__, "--_child-chamfer-mem", name, str(batch), str(n), device.type],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_bytes"] / 2**20


def bench_chamfer(device: torch.device, quick: bool) -> None:
    for batch, n in [(8, 2048), (1, 10_000)]:
        run_naive = not (quick and n > 5000)
        x, y = clouds(batch, n, n, 1, device)
        label = f"B={batch} N=M={n}"
        repeats = 2 if quick else 3
        t_fast = best_time(lambda x=x, y=y: chamfer_step("fast", x, y), repeats, device)
        m_fast = chamfer_memory("fast", batch, n, device)
        if run_naive:
            t_naive = best_time(
                lambda x=x, y=y: chamfer_step("naive", x, y), 1 if n > 5000 else 2, device
            )
            m_naive = chamfer_memory("naive", batch, n, device)
            with torch.no_grad():
                diff = (chamfer_distance(x, y) - chamfer_distance_naive(x, y)).abs().max().item()
            speedup = t_naive / t_fast
            row(
                f"chamfer fwd+bwd time {label}",
                f"{t_fast:.3f} s",
                f"naive {t_naive:.3f} s; target >= 2.5x faster",
                f"{speedup:.1f}x",
                speedup >= 2.5,
            )
            row(
                f"chamfer peak memory {label}",
                f"{m_fast:.1f} MiB",
                f"naive {m_naive:.0f} MiB; target <= 1/10",
                f"{m_fast / m_naive:.4f}",
                m_fast <= m_naive / 10,
            )
            row(f"chamfer |fast - naive| {label}", f"{diff:.1e}", "float32 rounding", "-", None)
        else:
            row(
                f"chamfer fwd+bwd time {label}",
                f"{t_fast:.3f} s",
                "naive skipped (--quick)",
                "-",
                None,
            )
            row(
                f"chamfer peak memory {label}",
                f"{m_fast:.1f} MiB",
                "naive skipped (--quick); target: tens of MB",
                "-",
                m_fast < 100,
            )


def bench_chamfer_single_thread(device: torch.device) -> None:
    """Same timing with one torch thread: on the shared 2-core machines, OpenMP regions wait
    for a descheduled worker, which slows the fast path's many ~10 ms ops 3x (measured per op)
    and the naive path's few huge memory-bound ops hardly at all."""
    if device.type != "cpu" or torch.get_num_threads() == 1:
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x, y = clouds(8, 2048, 2048, 1, device)
        t_fast = best_time(lambda: chamfer_step("fast", x, y), 3, device)
        t_naive = best_time(lambda: chamfer_step("naive", x, y), 2, device)
    finally:
        torch.set_num_threads(threads)
    row(
        "chamfer fwd+bwd time B=8 N=M=2048, 1 torch thread",
        f"{t_fast:.3f} s",
        f"naive {t_naive:.3f} s (1 thread); target >= 2.5x faster",
        f"{t_naive / t_fast:.1f}x",
        t_naive / t_fast >= 2.5,
    )


# ---------------------------------------------------------------- EMD


def bench_emd(device: torch.device, quick: bool) -> None:
    settings = [(512, 8), (2048, 8)] if not quick else [(512, 8), (2048, 2)]
    path = auction_cpu_path() if device.type == "cpu" else "torch"
    first_call = True
    for n, batch in settings:
        for kind in ("cube", "shape"):
            if kind == "cube":
                x, y = clouds(batch, n, n, 2, device)
            else:
                x, y = shape_like(batch, n, 3, device)
            xc, yc = x.cpu(), y.cpu()
            repeats = 1 if (quick or n > 1000) else 5
            perm_exact = emd_assignment(xc, yc, method="exact")
            t_exact = best_time(
                lambda xc=xc, yc=yc: emd_assignment(xc, yc, method="exact"), repeats, device
            )
            t_first = time.perf_counter()
            perm_auction = emd_assignment(x, y, method="auction")
            t_first = time.perf_counter() - t_first
            if first_call:
                first_call = False
                row(
                    f"EMD auction first call N={n} B={batch} {kind}",
                    f"{t_first:.3f} s ({device.type}, {path})",
                    "includes numba's cache load (or compilation on a fresh machine)",
                    "-",
                    None,
                )
            t_auction = best_time(
                lambda x=x, y=y: emd_assignment(x, y, method="auction"), repeats, device
            )
            exact = matched_distance(xc.double(), yc.double(), perm_exact)
            approx = matched_distance(xc.double(), yc.double(), perm_auction.cpu())
            rel = ((approx - exact) / exact).numpy()
            label = f"N={n} B={batch} {kind}"
            row(
                f"EMD auction rel. error {label}",
                f"max {rel.max():.1e} mean {rel.mean():.1e}",
                f"exact EMD {exact.mean():.4f}; target < 1e-2",
                "-",
                bool(rel.max() < 1e-2),
            )
            row(
                f"EMD assignment time {label}",
                f"auction {t_auction:.3f} s ({device.type}, {path})",
                f"exact {t_exact:.3f} s (scipy, {os.cpu_count()} threads); target faster",
                f"{t_exact / t_auction:.2f}x",
                t_auction < t_exact,
            )


# ---------------------------------------------------------------- FPS and ball query


def bench_sampling(device: torch.device, quick: bool) -> None:
    batch, n, m, k, radius = 8, 2048, 512, 32, 0.1
    x, _ = clouds(batch, n, 1, 4, torch.device("cpu"))
    xd = x.to(device)
    repeats = 2 if quick else 5
    t_cpu = best_time(lambda: farthest_point_sample(x, m), repeats, torch.device("cpu"))
    t_torch = best_time(lambda: farthest_point_sample_torch(xd, m), repeats, device)
    same = torch.equal(farthest_point_sample(x, m), farthest_point_sample_torch(xd, m).cpu())
    row(
        f"FPS B={batch} N={n} -> {m}: fpsample (CPU)",
        f"{t_cpu * 1e3:.1f} ms",
        f"torch twin ({device.type}) {t_torch * 1e3:.1f} ms; identical indices: {same}",
        f"{t_torch / t_cpu:.1f}x",
        same,
    )
    centers = torch.gather(x, 1, farthest_point_sample(x, m)[..., None].expand(-1, -1, 3))
    cd = centers.to(device)
    t_cpu = best_time(lambda: ball_query(x, centers, radius, k), repeats, torch.device("cpu"))
    t_torch = best_time(lambda: ball_query_torch(xd, cd, radius, k), repeats, device)
    same = torch.equal(ball_query(x, centers, radius, k), ball_query_torch(xd, cd, radius, k).cpu())
    row(
        f"ball query B={batch} N={n} M={m} k={k} r={radius}: cKDTree (CPU)",
        f"{t_cpu * 1e3:.1f} ms",
        f"torch twin ({device.type}) {t_torch * 1e3:.1f} ms; identical indices: {same}",
        f"{t_torch / t_cpu:.1f}x",
        same,
    )


def print_table() -> None:
    header = ("measurement", "value", "anchor/target", "ratio", "pass")
    widths = [max(len(r[i]) for r in [header, *ROWS]) for i in range(5)]
    line = " | ".join(h.ljust(w) for h, w in zip(header, widths))
    print(line)
    print("-|-".join("-" * w for w in widths))
    for r in ROWS:
        print(" | ".join(c.ljust(w) for c, w in zip(r, widths)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller sizes")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--only", choices=["chamfer", "emd", "sampling"], default=None)
    parser.add_argument("--_child-chamfer-mem", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    child = args._child_chamfer_mem
    if child:
        chamfer_memory_child(child[0], int(child[1]), int(child[2]), child[3])
        return 0
    device = torch.device(args.device)
    load = os.getloadavg()
    print(
        f"# glissando.ops benchmark: device={device}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} torch threads, {os.cpu_count()} CPUs, "
        f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}, quick={args.quick}"
    )
    if args.only in (None, "chamfer"):
        bench_chamfer(device, args.quick)
        bench_chamfer_single_thread(device)
    if args.only in (None, "sampling"):
        bench_sampling(device, args.quick)
    if args.only in (None, "emd"):
        bench_emd(device, args.quick)
    print_table()
    return 0


if __name__ == "__main__":
    sys.exit(main())
