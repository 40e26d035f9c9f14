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
- EMD solvers (``--only emd-solvers``): one call each of the compiled auction, exact and the
  device (torch) auction on the price-war case (``price_war_clouds``) and a trained-like case
  (``shape_like``), B=2, N=512/1024/2048; the device auction's row gives its bidding rounds and
  host synchronisations (``auction_assignment(stats=...)``).
- Sinkhorn (``--only sinkhorn``): geomloss's divergence with the module defaults against exact
  EMD (relative value error, cosine between its gradient and the exact assignment's) at B=4, and
  its forward + backward time and peak memory (measured as for Chamfer) at B=32, N=2048.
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
    auction_assignment,
    ball_query,
    ball_query_torch,
    chamfer_distance,
    chamfer_distance_naive,
    emd_assignment,
    farthest_point_sample,
    farthest_point_sample_torch,
    matched_distance,
    sinkhorn_divergence,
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


def price_war_clouds(batch: int, n: int, seed: int):
    """An untrained network's output against its target: a random two-layer ReLU map of
    Gaussian samples (a smooth, lopsided blob) with half the spread of a uniform cube of side 1
    centred at 0. The device auction's price-war case (docs/ops.md, "Device auction")."""
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(batch, n, 3, generator=g) - 0.5
    z = torch.randn(batch, n, 3, generator=g)
    w1 = torch.randn(batch, 3, 64, generator=g) / 3**0.5
    w2 = torch.randn(batch, 64, 3, generator=g) / 8
    x = torch.relu(z @ w1) @ w2
    x = x - x.mean(dim=1, keepdim=True)
    x = x * (0.5 * y.std(dim=1, keepdim=True).mean() / x.std(dim=1, keepdim=True))
    return x, y


def emd_case(kind: str, batch: int, n: int, device: torch.device):
    """The EMD solver benchmark's clouds: ``price_war`` or ``trained`` (``shape_like``)."""
    if kind == "price_war":
        x, y = price_war_clouds(batch, n, 0)
        return x.to(device), y.to(device)
    return shape_like(batch, n, 3, device)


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


def print_peak_memory(step, dev: torch.device) -> None:
    """In a subprocess: prints JSON {"peak_bytes": ...}, the peak memory growth of ``step()``
    (CUDA: max allocated; CPU: peak RSS after resetting the mark)."""
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        step()
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - before
    else:
        if not reset_peak_rss():
            raise RuntimeError("cannot reset the peak RSS (/proc/self/clear_refs)")
        before = proc_status_bytes("VmRSS")
        step()
        peak = proc_status_bytes("VmHWM") - before
    print(json.dumps({"peak_bytes": max(0, peak)}))


def chamfer_memory_child(name: str, batch: int, n: int, device: str) -> None:
    """Runs in a subprocess: prints JSON {"peak_bytes": ...} for one forward+backward."""
    dev = torch.device(device)
    x, y = clouds(batch, n, n, 0, dev)
    chamfer_step(name, x[:, :8], y[:, :8])  # load kernels and lazy state outside the window
    print_peak_memory(lambda: chamfer_step(name, x, y), dev)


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


def bench_chamfer_searches(device: torch.device) -> None:
    """The nearest-neighbour search of the Chamfer term on CPU tensors, both directions: the
    compiled loop (``search="numba"``, what ``auto`` runs there) against the top-4 search of
    the distance expansion, the same clouds, indices compared."""
    if device.type != "cpu":
        return
    from glissando.ops import nearest_neighbor_indices

    for batch, n in [(32, 512), (8, 2048)]:
        x, y = clouds(batch, n, n, 1, device)
        x, y = x.detach(), y.detach()

        def both(search, x=x, y=y):
            return (
                nearest_neighbor_indices(x, y, search=search),
                nearest_neighbor_indices(y, x, search=search),
            )

        t_numba = best_time(lambda: both("numba"), 3, device)
        t_topk = best_time(lambda: both("topk"), 3, device)
        same = all(torch.equal(a, b) for a, b in zip(both("numba"), both("topk")))
        row(
            f"chamfer NN search both ways B={batch} N=M={n}, {torch.get_num_threads()} threads",
            f"{1000 * t_numba:.1f} ms",
            f"top-4 search {1000 * t_topk:.1f} ms; indices equal: {same}",
            f"{t_topk / t_numba:.1f}x",
            None,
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


def bench_emd_solvers(device: torch.device, quick: bool) -> None:
    """The device (torch) auction next to the compiled one and exact, B=2: rounds, host
    synchronisations and time per call (one call each: the price war takes seconds)."""
    sizes = (512, 1024) if quick else (512, 1024, 2048)
    for kind in ("price_war", "trained"):
        for n in sizes:
            x, y = emd_case(kind, 2, n, device)
            xc, yc = x.cpu().double(), y.cpu().double()
            t0 = time.perf_counter()
            exact = matched_distance(xc, yc, emd_assignment(xc, yc, method="exact"))
            t_exact = time.perf_counter() - t0
            parts = [f"exact {t_exact:.2f} s"]
            if device.type == "cpu":
                t0 = time.perf_counter()
                perm = emd_assignment(x, y, cpu_path="numba")
                t_numba = time.perf_counter() - t0
                rel = ((matched_distance(xc, yc, perm) - exact) / exact).max().item()
                parts.insert(0, f"numba {t_numba:.2f} s (rel {rel:.1e})")
            centroid = y.mean(dim=1, keepdim=True)
            cost = torch.cdist(
                x - centroid, y - centroid, compute_mode="donot_use_mm_for_euclid_dist"
            )
            stats: dict = {}
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            perm = auction_assignment(cost, cpu_path="torch", stats=stats)
            if device.type == "cuda":
                torch.cuda.synchronize()
            t_torch = time.perf_counter() - t0
            rel = ((matched_distance(xc, yc, perm.cpu()) - exact) / exact).max().item()
            target = kind == "price_war" and n == 2048
            ok = rel < 1e-2 and (not target or (t_torch <= 5.0 and stats["rounds"] <= 300))
            row(
                f"EMD device auction N={n} B=2 {kind}",
                f"{t_torch:.2f} s, {stats['rounds']} rounds, {stats['syncs']} syncs, "
                f"rel {rel:.1e} ({device.type}, torch)",
                "; ".join(parts)
                + ("; target <= 5 s, <= 300 rounds, < 1e-2" if target else "; target < 1e-2"),
                f"{t_exact / t_torch:.2f}x",
                ok,
            )


def sinkhorn_memory_child(batch: int, n: int, device: str) -> None:
    """Runs in a subprocess: prints JSON {"peak_bytes": ...} of one Sinkhorn forward+backward."""
    dev = torch.device(device)
    x, y = shape_like(batch, n, 5, dev)
    sinkhorn_step(x[:1, :64], y[:1, :64])  # load lazy state outside the window
    print_peak_memory(lambda: sinkhorn_step(x, y), dev)


def sinkhorn_step(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One forward + backward of the divergence (module defaults): (value (B,), grad of x)."""
    xg = x.clone().requires_grad_()
    value = sinkhorn_divergence(xg, y)
    (grad,) = torch.autograd.grad(value.sum(), xg)
    return value.detach(), grad


def bench_sinkhorn(device: torch.device, quick: bool) -> None:
    """geomloss's Sinkhorn divergence (the module defaults) against exact EMD: relative value
    error and the cosine between its gradient and the exact assignment's (B=4), then time and
    peak memory of forward + backward at B=32 (B=8 with --quick), N=2048."""
    n = 1024 if quick else 2048
    for kind in ("trained", "price_war"):
        x, y = emd_case(kind, 4, n, device)
        t0 = time.perf_counter()
        value, grad = sinkhorn_step(x, y)
        t_sinkhorn = time.perf_counter() - t0
        value = value.double().cpu()
        xc, yc = x.cpu().double(), y.cpu().double()
        perm = emd_assignment(xc, yc, method="exact")
        exact = matched_distance(xc, yc, perm)
        diff = xc - torch.gather(yc, 1, perm[..., None].expand(-1, -1, 3))
        exact_grad = diff / torch.sqrt((diff**2).sum(-1, keepdim=True) + 1e-12) / n
        cosine = torch.nn.functional.cosine_similarity(
            grad.double().cpu().flatten(1), exact_grad.flatten(1)
        )
        rel = (value - exact) / exact
        row(
            f"Sinkhorn vs exact EMD N={n} B=4 {kind}",
            f"rel {rel.min():+.3f}..{rel.max():+.3f}, "
            f"grad cos {cosine.min():.3f}-{cosine.max():.3f}",
            f"exact EMD {exact.mean():.4f}; sinkhorn fwd+bwd {t_sinkhorn:.2f} s ({device.type})",
            "-",
            None,
        )
    batch = 8 if quick else 32
    x, y = shape_like(batch, n, 5, device)
    t_run = best_time(lambda: sinkhorn_step(x, y), 1, device)
    out = subprocess.run(
        [sys.executable, __file__, "--_child-sinkhorn-mem", str(batch), str(n), device.type],
        capture_output=True,
        text=True,
        check=True,
    )
    peak = json.loads(out.stdout.strip().splitlines()[-1])["peak_bytes"] / 2**20
    row(
        f"Sinkhorn fwd+bwd B={batch} N=M={n}",
        f"{t_run:.2f} s, peak {peak:.0f} MiB ({device.type})",
        f"one (B, N, N) float32 matrix = {batch * n * n * 4 / 2**20:.0f} MiB",
        "-",
        None,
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
    parser.add_argument(
        "--only", choices=["chamfer", "emd", "emd-solvers", "sinkhorn", "sampling"], default=None
    )
    parser.add_argument("--_child-chamfer-mem", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--_child-sinkhorn-mem", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    child = args._child_chamfer_mem
    if child:
        chamfer_memory_child(child[0], int(child[1]), int(child[2]), child[3])
        return 0
    if args._child_sinkhorn_mem:
        batch, n, dev = args._child_sinkhorn_mem
        sinkhorn_memory_child(int(batch), int(n), dev)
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
        bench_chamfer_searches(device)
    if args.only in (None, "sampling"):
        bench_sampling(device, args.quick)
    if args.only in (None, "emd"):
        bench_emd(device, args.quick)
    if args.only in (None, "emd-solvers"):
        bench_emd_solvers(device, args.quick)
    if args.only in (None, "sinkhorn"):
        bench_sinkhorn(device, args.quick)
    print_table()
    return 0


if __name__ == "__main__":
    sys.exit(main())
