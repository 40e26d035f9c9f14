"""Benchmark of `glissando.model` on this machine's CPU, printed as a table.

Measured in one run:

- the machine's float32 matrix-multiply rate (2048 x 2048 matmul), its memory read bandwidth
  (summing a 256 MiB tensor) and the bandwidth of a batch-1 fully connected layer (a
  matrix-vector product over 256 MB of weights, what the point decoder does per frame);
- inference latency of the paper config at batch 1 (eager `torch.no_grad`,
  `glissando.model.fast_inference` without and with its frozen TorchScript graph (the default)
  and, with onnxruntime installed, the exported graph in
  onnxruntime with `glissando.export.onnx_session`'s options), each engine's ratio to the
  sequential floor (target: within 1.3x), its FLOP count (`FlopCounterMode`), the compute floor
  FLOPs / matmul rate, the weight-streaming floor (weight bytes / bandwidth) and the sequential
  floor (convolution FLOPs / matmul rate + FC weight bytes / matrix-vector bandwidth: layers run
  one after another, and at batch 1 an FC layer can go no faster than its weights stream in);
  anchor: the paper's 0.314 s per frame (GPU);
- the paper config's parameter count (training, point encoder included) against the paper's
  67 M (the project keeps it within 10%);
- training steps (forward + backward + Adam; MSE on points + translation + scale + KL, hierarchy
  precomputed as a DataLoader would) of the paper config at batch 8, of the same config with the
  legacy encoder-side transform (`GlissandoConfig.legacy_roi`: four levels, one sample per point;
  the ratio of the two is measured in the same run) and of the demo config at batch 16, in
  samples per second.

Usage: ``.venv/bin/python benchmarks/bench_model.py [--threads 2] [--repeats 15] [--quick]``.
The machine may be shared: every latency is reported as median and best of the repeats.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from glissando.devices import cpu_line
from glissando.model import GlissandoConfig, GlissandoNet, fast_inference

PAPER_SECONDS_PER_FRAME = 0.314
PAPER_PARAMETERS = 67e6
#: Target of every engine's batch-1 latency: within this factor of the sequential floor.
FLOOR_TARGET = 1.3


def timed(fn, repeats: int, warmup: int = 2) -> tuple[float, float]:
    """(median, best) wall seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def matmul_rate(repeats: int) -> float:
    """Best float32 FLOP/s of a 2048 x 2048 x 2048 matmul."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    _, best = timed(lambda: a @ b, repeats)
    return 2 * 2048**3 / best


def read_bandwidth(repeats: int) -> float:
    """Best bytes/s of reading a 256 MiB float32 tensor (a sum)."""
    x = torch.ones(64 * 1024 * 1024)
    _, best = timed(lambda: x.sum(), repeats)
    return x.numel() * 4 / best


def matvec_bandwidth(repeats: int) -> float:
    """Best weight bytes/s of a float32 (16384 x 4096) @ (4096,) product (256 MB of weights)."""
    w, v = torch.randn(16384, 4096), torch.randn(4096, 1)
    _, best = timed(lambda: w @ v, repeats)
    return w.numel() * 4 / best


def make_batch(config: GlissandoConfig, b: int) -> dict:
    from glissando.geometry import quaternion_to_matrix

    g = torch.Generator().manual_seed(0)
    h, w = config.image_size
    K = torch.tensor([[1.2 * w, 0.0, (w - 1) / 2], [0.0, 1.2 * w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    q = torch.randn(b, 4, generator=g)
    return {
        "image": torch.rand(b, 3, h, w, generator=g),
        "K_crop": K.expand(b, 3, 3).contiguous(),
        "points": torch.rand(b, config.num_points, 3, generator=g) - 0.5,
        "rotation": quaternion_to_matrix(q),
        "translation": torch.tensor([0.0, 0.0, 0.6]).expand(b, 3).contiguous(),
        "scale": torch.full((b,), 0.2),
    }


def train_rate(config: GlissandoConfig, batch_size: int, steps: int) -> tuple[float, float]:
    """(median, best) samples/s of forward + backward + Adam steps."""
    from glissando.ops import build_point_hierarchy

    torch.manual_seed(0)
    model = GlissandoNet(config).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = make_batch(config, batch_size)
    hierarchy = build_point_hierarchy(batch["points"], **config.hierarchy_spec())

    def step() -> None:
        out = model(**batch, hierarchy=hierarchy)
        kl = -0.5 * torch.mean(1 + out.logvar - out.mu**2 - out.logvar.exp())
        loss = (
            torch.nn.functional.mse_loss(out.points, batch["points"])
            + torch.nn.functional.mse_loss(out.translation, batch["translation"])
            + torch.nn.functional.mse_loss(out.scale, batch["scale"])
            + 0.01 * kl
        )
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    median, best = timed(step, steps, warmup=1)
    return batch_size / median, batch_size / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--train-steps", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="inference only, fewer repeats")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows: list[tuple[str, str, str, str]] = []
    load_at_start = os.getloadavg()[0]
    rate = matmul_rate(5)
    bandwidth = read_bandwidth(5)
    rows.append(("fp32 matmul rate (2048^3)", f"{rate / 1e9:.1f} GFLOP/s", "", ""))
    rows.append(("memory read bandwidth", f"{bandwidth / 1e9:.1f} GB/s", "", ""))
    fc_bandwidth = matvec_bandwidth(5)
    rows.append(("FC batch-1 bandwidth (256 MB matvec)", f"{fc_bandwidth / 1e9:.1f} GB/s", "", ""))

    config = GlissandoConfig.paper()
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()
    for label, cfg in (("paper", config), ("paper, legacy RoI", config.legacy_roi())):
        total = sum(p.numel() for p in GlissandoNet(cfg).parameters())
        rows.append(
            (
                f"parameters, {label} config (training)",
                f"{total / 1e6:.2f} M",
                f"{PAPER_PARAMETERS / 1e6:.0f} M (paper)",
                f"{100 * (total / PAPER_PARAMETERS - 1):+.1f}% (limit +-10%)",
            )
        )
    batch = make_batch(config, 1)
    image, K = batch["image"], batch["K_crop"]
    with torch.no_grad():
        counter = FlopCounterMode(display=False)
        with counter:
            reference = model(image, K)
    flops = counter.get_total_flops()
    n_params = sum(p.numel() for n, p in model.named_parameters() if "point_encoder" not in n)
    compute_floor = flops / rate
    memory_floor = 4 * n_params / bandwidth
    rows.append(("paper inference FLOPs (batch 1)", f"{flops / 1e9:.2f} GFLOP", "", ""))
    rows.append(("compute floor FLOPs / matmul rate", f"{compute_floor * 1e3:.1f} ms", "", ""))
    rows.append(
        (
            "weight-streaming floor (inference weights / bandwidth)",
            f"{memory_floor * 1e3:.1f} ms ({4 * n_params / 1e6:.0f} MB)",
            "",
            "",
        )
    )
    floor = max(compute_floor, memory_floor)
    linear_ops = {"mm", "addmm", "bmm", "baddbmm"}
    op_flops = counter.get_flop_counts().get("Global", {})
    linear_flops = sum(v for op, v in op_flops.items() if str(op).split(".")[1] in linear_ops)
    linear_bytes = 4 * sum(
        m.weight.numel()
        for n, m in model.named_modules()
        if isinstance(m, torch.nn.Linear) and "point_encoder" not in n
    )
    sequential_floor = (flops - linear_flops) / rate + linear_bytes / fc_bandwidth
    rows.append(
        (
            "sequential floor (conv FLOPs / rate + FC bytes / FC bandwidth)",
            f"{sequential_floor * 1e3:.1f} ms",
            f"1.5x compute floor = {1.5 * compute_floor * 1e3:.1f} ms",
            f"{sequential_floor / compute_floor:.1f}x compute floor",
        )
    )

    def eager() -> None:
        with torch.no_grad():
            model(image, K)

    fast = fast_inference(model)
    got = fast(image, K)
    max_diff = max((a - b).abs().max().item() for a, b in zip(reference, got) if a is not None)
    repeats = max(3, args.repeats // 3) if args.quick else args.repeats
    plain = fast_inference(model, frozen=False)
    engines = [
        ("eager no_grad", eager),
        ("fast_inference(frozen=False)", lambda: plain(image, K)),
        ("fast_inference", lambda: fast(image, K)),
    ]
    ort_diff = None
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        rows.append(("onnxruntime", "not installed: no onnxruntime row", "", ""))
    else:
        from glissando.export import export_onnx, onnx_session

        session = onnx_session(export_onnx(model.without_encoder()), threads=args.threads)
        feeds = {"image": image.numpy(), "K_crop": K.numpy()}
        ort_points = session.run(None, feeds)[0]
        ort_diff = float((torch.from_numpy(ort_points) - reference.points).abs().max())
        engines.append(("onnxruntime", lambda: session.run(None, feeds)))
    latencies = {}
    for name, fn in engines:
        median, best = timed(fn, repeats)
        latencies[name] = (median, best)
        rows.append(
            (
                f"paper inference latency, {name} (median / best)",
                f"{median * 1e3:.1f} / {best * 1e3:.1f} ms",
                f"{PAPER_SECONDS_PER_FRAME * 1e3:.0f} ms (paper, GPU)",
                f"{median / PAPER_SECONDS_PER_FRAME:.2f}x paper; {median / compute_floor:.1f}x "
                f"compute floor, {median / floor:.1f}x max(floors); best {best / floor:.1f}x",
            )
        )
    for name, (median, best) in latencies.items():
        ratio = median / sequential_floor
        met = "met" if ratio <= FLOOR_TARGET else "NOT met"
        rows.append(
            (
                f"ratio to the floor, {name} (median / best)",
                f"{ratio:.2f}x / {best / sequential_floor:.2f}x",
                f"<= {FLOOR_TARGET}x sequential floor ({sequential_floor * 1e3:.1f} ms)",
                f"{met} (median)",
            )
        )
    rows.append(("fast_inference max |difference|", f"{max_diff:.2e}", "1e-5", ""))
    if ort_diff is not None:
        rows.append(("onnxruntime points max |difference|", f"{ort_diff:.2e}", "1e-4", ""))

    if not args.quick:
        rates = {}
        for name, cfg, b in (
            ("paper", GlissandoConfig.paper(), 8),
            ("paper legacy RoI", GlissandoConfig.paper().legacy_roi(), 8),
            ("demo", GlissandoConfig.demo(), 16),
        ):
            median, best = train_rate(cfg, b, args.train_steps)
            rates[name] = median
            ratio = ""
            if name == "paper legacy RoI":
                ratio = f"paper / legacy RoI median: {rates['paper'] / median:.2f}x"
            rows.append(
                (
                    f"train step {name} config, batch {b} (median / best)",
                    f"{median:.2f} / {best:.2f} samples/s",
                    "",
                    ratio,
                )
            )

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
        f"{os.getloadavg()[0]:.2f} (start of the table's run: {load_at_start:.2f})"
    )
    print(f"CPU: {cpu_line()}")
    widths = [
        max(len(r[i]) for r in rows + [("figure", "measured", "anchor", "ratio")]) for i in range(4)
    ]
    header = ("figure", "measured", "anchor", "ratio")
    print(" | ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("-|-".join("-" * w for w in widths))
    for row in rows:
        print(" | ".join(c.ljust(w) for c, w in zip(row, widths)))


if __name__ == "__main__":
    main()
