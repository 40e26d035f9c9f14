"""End-to-end latency of `Predictor.predict`: PyTorch eager against onnxruntime.

One 640x480 image, 1 or 16 objects (boxes), crop + network + outputs, for the paper config
(`GlissandoConfig.paper()`, ~67 M parameters) and the demo config, random weights (latency does
not depend on them). Rows: eager `GlissandoNet`, eager `fast_inference(model)` (the model
package's inference copy), onnxruntime (the exported graph; CPU execution provider) and
onnxruntime on the int8 exports (`glissando export --quantize int8`: dynamic int8 FC weights;
with `--calibration`: static int8 convolutions and FC layers, calibrated here on 8 random crops,
as latency does not depend on the calibrated ranges). Each cell is the median of repeated calls
after warm-up, the five engines measured interleaved. Targets: onnxruntime >= 1.3x faster than
plain eager, and int8 >= 1.8x faster than float32 onnxruntime, at 1 object.

The int8 accuracy cost needs trained weights: with ``--checkpoint CKPT --data ROOT`` (a training
checkpoint and its dataset; ``--split``, default the checkpoint's validation split) the
checkpoint is exported to float32 and to int8 ONNX files, each file is loaded with
`Predictor.from_pretrained` (backend onnxruntime) and evaluated over the split by
`glissando.evaluation` (`predict_dataset`, `object_metrics`, `aggregate`: the definitions
`glissando evaluate` uses; overall = mean over categories), next to the checkpoint in eager
PyTorch. Rows: Chamfer x1000, 10deg10cm, rotation / translation / scale errors, file sizes and
the int8 - float32 differences.

    .venv/bin/python benchmarks/bench_predict.py            # full table (~1-3 min on 2 cores)
    .venv/bin/python benchmarks/bench_predict.py --quick    # demo config only, fewer repeats
    .venv/bin/python benchmarks/bench_predict.py --threads 1  # on a loaded machine
    .venv/bin/python benchmarks/bench_predict.py --threads 1 --skip-latency \
        --checkpoint runs/demo/train/checkpoints/last.ckpt --data runs/demo/data --split camera_test

Run it on a quiet machine (check the load average it prints): both engines use every CPU.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from glissando.devices import cpu_line
from glissando.export import calibration_inputs, example_inputs, export_onnx, onnx_session
from glissando.model import GlissandoConfig, GlissandoNet
from glissando.predict import Predictor

TARGET_SPEEDUP = 1.3
INT8_TARGET_SPEEDUP = 1.8
#: Crops of the training split that calibrate the static int8 model of the accuracy rows.
CALIBRATION_SAMPLES = 128
#: Metrics of the accuracy table: (key of `glissando.evaluation.records.aggregate`, label, factor).
ACCURACY_METRICS = (
    ("chamfer_x1000", "Chamfer x1000", 1.0),
    ("acc_10deg10cm", "10deg10cm %", 100.0),
    ("rot_err_deg", "rot err deg", 1.0),
    ("trans_err_cm", "trans err cm", 1.0),
    ("scale_err_pct", "scale err %", 1.0),
)


def engine_accuracy(
    checkpoint,
    data_root,
    split: str | None,
    folder,
    threads: int | None = None,
    batch_size: int = 1,
    calibration_samples: int = CALIBRATION_SAMPLES,
) -> dict:
    """Accuracy of one training checkpoint in eager PyTorch, float32 ONNX and int8 ONNX.

    Exports ``checkpoint`` into ``folder`` (``model.float32.onnx``, ``model.int8.onnx``: dynamic
    int8 FC layers, ``model.int8-static.onnx``: static int8 convolutions and FC layers calibrated
    on ``calibration_samples`` crops of the checkpoint's first training split), loads
    each file with `Predictor.from_pretrained` (backend onnxruntime, ``threads`` intra-op
    threads) and evaluates it over ``split`` of ``data_root`` (default: the checkpoint's
    validation split) with the checkpoint's data settings, as `glissando evaluate` does.
    ``batch_size`` crops per call (default 1, the deployment case measured for latency: the
    int8 model quantizes each call's activations with one scale, so a crop's int8 output also
    depends on the other crops of its batch).

    Returns:
        ``{"split", "objects", "skipped", "engines": {"torch" | "float32" | "int8" |
        "int8-static":
        {"overall": aggregate()["overall"], "file": Path | None, "bytes": int | None}}}``.
    """
    from glissando.evaluation.inference import predict_dataset
    from glissando.evaluation.records import aggregate, object_metrics
    from glissando.evaluation.run import evaluation_data_config
    from glissando.train.data import build_dataset, validation_samples
    from glissando.weights import load_training_checkpoint, weights_config

    model, hparams = load_training_checkpoint(checkpoint)
    categories = list(hparams["categories"])
    data_cfg = evaluation_data_config(hparams, data_root)
    split = split or data_cfg["val_split"]
    dataset = build_dataset(data_cfg, split, model.config, training=False)
    if split == data_cfg.get("val_split"):
        dataset = validation_samples(dataset, data_cfg)
    meta = weights_config(model.config, categories)
    folder = Path(folder)
    engines: dict[str, dict] = {}
    skipped = 0
    calibration_set = build_dataset(
        data_cfg, data_cfg["train_splits"][0], model.config, training=False
    )
    for name in ("torch", "float32", "int8", "int8-static"):
        path = None
        if name == "torch":
            engine = model
        else:
            path = folder / f"model.{name}.onnx"
            calibration = None
            if name == "int8-static":
                calibration = calibration_inputs(model.config, calibration_set, calibration_samples)
            quantize = None if name == "float32" else "int8"
            export_onnx(model, path, meta=meta, quantize=quantize, calibration=calibration)
            engine = Predictor.from_pretrained(path, threads=threads, batch_size=batch_size)
        records, skipped = predict_dataset(engine, dataset, batch_size)
        object_metrics(records)
        present = [c for c in categories if any(r["category"] == c for r in records)]
        engines[name] = {
            "overall": aggregate(records, present)["overall"],
            "file": path,
            "bytes": None if path is None else path.stat().st_size,
        }
    return {"split": split, "objects": len(dataset), "skipped": skipped, "engines": engines}


def print_accuracy(result: dict) -> None:
    """The accuracy table of :func:`engine_accuracy` (markdown)."""
    engines = result["engines"]
    print(
        f"# accuracy over {result['split']}: {result['objects']} objects "
        f"({result['skipped']} skipped); overall = mean over categories"
    )
    print()
    labels = [label for _, label, _ in ACCURACY_METRICS]
    print("| engine | file MB | " + " | ".join(labels) + " |")
    print("|---|---:|" + "---:|" * len(labels))
    rows = [("torch eager (checkpoint)", "torch"), ("onnxruntime float32", "float32"),
            ("onnxruntime int8 (dynamic, FC)", "int8"),
            ("onnxruntime int8 static (conv + FC)", "int8-static")]  # fmt: skip
    for label, name in rows:
        entry = engines[name]
        size = "-" if entry["bytes"] is None else f"{entry['bytes'] / 1e6:.1f}"
        cells = [f"{factor * entry['overall'][key]:.3f}" for key, _, factor in ACCURACY_METRICS]
        print(f"| {label} | {size} | " + " | ".join(cells) + " |")
    reference = engines["float32"]
    for name in ("int8", "int8-static"):
        deltas = [
            f"{factor * (engines[name]['overall'][key] - reference['overall'][key]):+.3f}"
            for key, _, factor in ACCURACY_METRICS
        ]
        ratio = engines[name]["bytes"] / reference["bytes"]
        print(f"| {name} - float32 | x{ratio:.2f} | " + " | ".join(deltas) + " |")
    print()


def _boxes(count: int, rng: np.random.Generator) -> np.ndarray:
    corners = rng.uniform([0, 0], [500, 340], size=(count, 2))
    sizes = rng.uniform(60, 140, size=(count, 1))
    return np.concatenate([corners, corners + sizes], axis=1)


def _median_latencies(fns, min_repeats: int, budget_s: float) -> list[float]:
    """Median seconds per call of each function, measured interleaved (one call of each per round,
    in rotating order) so that load changes on a shared machine hit every engine alike."""
    for fn in fns:  # warm-up: allocations, oneDNN primitive cache, onnxruntime arena
        fn()
        fn()
    times: list[list[float]] = [[] for _ in fns]
    start = time.perf_counter()
    rounds = 0
    while rounds < min_repeats or (time.perf_counter() - start < budget_s and rounds < 200):
        for k in range(len(fns)):
            i = (k + rounds) % len(fns)
            t0 = time.perf_counter()
            fns[i]()
            times[i].append(time.perf_counter() - t0)
        rounds += 1
    return [statistics.median(t) for t in times]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="demo config only, fewer repeats")
    parser.add_argument("--budget", type=float, default=None, help="seconds per cell (min 3 runs)")
    parser.add_argument(
        "--threads",
        type=int,
        default=os.cpu_count() or 1,
        help="intra-op threads of both engines (default: every CPU, as a deployment would use; "
        "pass 1 on a shared, loaded machine, where spinning OpenMP threads that lose their core "
        "make eager PyTorch 10-100x slower and the figures meaningless)",
    )
    parser.add_argument("--checkpoint", help="training checkpoint for the accuracy rows")
    parser.add_argument("--data", help="dataset root of --checkpoint's data")
    parser.add_argument("--split", help="split for the accuracy rows (default: validation)")
    parser.add_argument(
        "--skip-latency", action="store_true", help="only the accuracy rows (needs --checkpoint)"
    )
    args = parser.parse_args(argv)
    if (args.checkpoint is None) != (args.data is None):
        parser.error("--checkpoint and --data go together")
    if args.skip_latency and args.checkpoint is None:
        parser.error("--skip-latency: needs --checkpoint and --data")
    from bench_model import matmul_rate  # the machine's anchor, one definition for the benches

    torch.set_num_threads(args.threads)
    print(
        f"# machine: fp32 matmul rate {matmul_rate(5) / 1e9:.1f} GFLOP/s (2048^3, "
        f"{args.threads} thread(s)), load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs"
    )
    # The int8 rows depend on the CPU's integer instructions more than on its float32 rate.
    print(f"# CPU: {cpu_line()}")
    if args.checkpoint is None:
        print(
            "# int8 accuracy rows: need a trained checkpoint and its data "
            "(--checkpoint CKPT --data ROOT [--split SPLIT]); not measured in this run"
        )
    else:
        with tempfile.TemporaryDirectory(prefix="glissando-bench-") as folder:
            result = engine_accuracy(
                args.checkpoint, args.data, args.split, folder, threads=args.threads
            )
        print_accuracy(result)
    if args.skip_latency:
        return 0
    configs = [("demo", GlissandoConfig.demo())]
    if not args.quick:
        configs.insert(0, ("paper", GlissandoConfig.paper()))
    budget = args.budget if args.budget is not None else (2.0 if args.quick else 8.0)
    repeats = 3 if args.quick else 5

    from glissando.model import fast_inference

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    K = np.array([[591.0, 0.0, 322.0], [0.0, 590.0, 244.0], [0.0, 0.0, 1.0]])
    print(
        f"# Predictor.predict latency, 640x480 image; torch {torch.__version__} "
        f"and onnxruntime with {args.threads} intra-op thread(s), {os.cpu_count()} CPUs, load "
        f"average {os.getloadavg()[0]:.1f}; median ms per call"
    )
    print()
    print("| config | objects | eager ms | eager fast_inference ms | onnxruntime ms "
          "| ORT vs eager | target | ORT int8 ms | int8 vs ORT float32 | ORT int8 static ms "
          "| static vs ORT float32 | target (faster int8) |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---|")
    results = []
    for name, config in configs:
        torch.manual_seed(0)
        model = GlissandoNet(config).eval().without_encoder()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            eager = Predictor(model, batch_size=16)
            fast = Predictor(fast_inference(model), batch_size=16)
            ort = Predictor(model, backend="onnxruntime", batch_size=16, threads=args.threads)
            int8_session = onnx_session(
                export_onnx(model, meta=ort.meta, quantize="int8"), threads=args.threads
            )
            int8 = Predictor(
                model, ort.meta, backend="onnxruntime", batch_size=16, session=int8_session
            )
            calibration = [
                tuple(x.numpy() for x in example_inputs(config, 1, seed=100 + k)) for k in range(8)
            ]
            static_bytes = export_onnx(
                model, meta=ort.meta, quantize="int8", calibration=calibration
            )
            static = Predictor(
                model,
                ort.meta,
                backend="onnxruntime",
                batch_size=16,
                session=onnx_session(static_bytes, threads=args.threads),
            )
        for count in (1, 16):
            boxes = _boxes(count, rng)
            calls = [
                lambda p=predictor, b=boxes: p.predict(image, K, boxes=b)
                for predictor in (eager, fast, ort, int8, static)
            ]
            cells = _median_latencies(calls, repeats, budget)
            speedup = cells[0] / cells[2]
            target = f">= {TARGET_SPEEDUP}x: {'met' if speedup >= TARGET_SPEEDUP else 'NOT met'}"
            target = target if count == 1 else "-"
            int8_speedup, static_speedup = cells[2] / cells[3], cells[2] / cells[4]
            met = "met" if max(int8_speedup, static_speedup) >= INT8_TARGET_SPEEDUP else "NOT met"
            int8_target = f">= {INT8_TARGET_SPEEDUP}x: {met}" if count == 1 else "-"
            results.append((name, count, speedup))
            print(
                f"| {name} | {count} | {1e3 * cells[0]:.1f} | {1e3 * cells[1]:.1f} | "
                f"{1e3 * cells[2]:.1f} | {speedup:.2f}x | {target} | {1e3 * cells[3]:.1f} | "
                f"{int8_speedup:.2f}x | {1e3 * cells[4]:.1f} | {static_speedup:.2f}x | "
                f"{int8_target} |",
                flush=True,
            )
    print()
    print("The machine is shared: repeat for stable figures. Random weights; CPU only.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
