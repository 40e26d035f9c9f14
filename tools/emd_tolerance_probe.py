"""Diagnostic probe: auction EMD time and error against the exact solver for several `rel_tol`.

Usage: python tools/emd_tolerance_probe.py [N] [B] (default 512 8). Clouds as in
benchmarks/bench_ops.py (uniform cube, and two samplings of a sphere); auction on 1 torch thread,
exact on scipy's thread pool; best of 3 wall-clock times. Used to check whether loosening the
auction's guaranteed bound would make it faster than exact at N=512 (docs/results.md, ops).
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_ops import best_time, clouds, shape_like  # noqa: E402
from glissando.ops.emd import emd_assignment, matched_distance  # noqa: E402


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 512
    batch = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    torch.set_num_threads(1)
    cpu = torch.device("cpu")
    print(f"N={n} B={batch}")
    for kind in ("cube", "shape"):
        x, y = clouds(batch, n, n, 2, cpu) if kind == "cube" else shape_like(batch, n, 3, cpu)
        exact_perm = emd_assignment(x, y, method="exact")
        t_exact = best_time(lambda x=x, y=y: emd_assignment(x, y, method="exact"), 3, cpu)
        exact = matched_distance(x.double(), y.double(), exact_perm)
        for tol in (0.01, 0.02, 0.03, 0.05):
            perm = emd_assignment(x, y, rel_tol=tol)
            t_auction = best_time(
                lambda x=x, y=y, tol=tol: emd_assignment(x, y, rel_tol=tol), 3, cpu
            )
            approx = matched_distance(x.double(), y.double(), perm)
            error = float(((approx - exact) / exact).max())
            print(
                f"{kind:5s} rel_tol {tol:.2f}: auction {t_auction * 1e3:6.1f} ms, exact "
                f"{t_exact * 1e3:6.1f} ms, exact/auction {t_exact / t_auction:.2f}x, "
                f"max rel. error {error:.1e}"
            )


if __name__ == "__main__":
    main()
