"""Diagnostic probe: where the paper config's batch-1 inference time goes on this CPU.

Usage: python tools/latency_profile.py [THREADS] (default 2). Builds `GlissandoConfig.paper()`
with random weights, wraps it with `glissando.model.fast_inference`, prints the median latency
of 20 calls and a `torch.profiler` table of 5 calls (divide the times by 5 for one frame). Used
for the latency analysis in docs/results.md (Model).

``python tools/latency_profile.py THREADS --onnx`` instead exports the same network to ONNX in
float32, dynamic int8 and static int8 (`glissando export --quantize int8 [--calibration]`; here
calibrated on 8 random crops) and prints, for each, onnxruntime's own profile of 10 batch-1 runs
(`SessionOptions.enable_profiling`) as milliseconds per frame by operator type.
"""

import collections
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from glissando.model import GlissandoConfig, GlissandoNet, fast_inference


def conv_layouts() -> None:
    """Time the model's small-map 3x3 convolutions in NCHW and in channels_last."""

    def timed(fn, repeats: int = 50) -> float:
        for _ in range(5):
            fn()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - start) / repeats

    for c_in, c_out, hw in [(512, 512, 4), (256, 256, 8), (256, 512, 8), (16, 16, 128)]:
        conv = torch.nn.Conv2d(c_in, c_out, 3, padding=1, bias=False).eval()
        x = torch.rand(1, c_in, hw, hw)
        with torch.inference_mode():
            nchw = timed(lambda conv=conv, x=x: conv(x))
            conv_cl = conv.to(memory_format=torch.channels_last)
            x_cl = x.contiguous(memory_format=torch.channels_last)
            cl = timed(lambda conv=conv_cl, x=x_cl: conv(x))
        print(
            f"conv {c_in}->{c_out} at {hw}x{hw}: NCHW {nchw * 1e3:.2f} ms, "
            f"channels_last {cl * 1e3:.2f} ms"
        )


def onnx_profiles(threads: int, runs: int = 10) -> None:
    """Per operator type milliseconds per frame of the float32 and int8 ONNX exports."""
    import onnxruntime as ort

    from glissando.export import example_inputs, export_onnx

    torch.manual_seed(0)
    model = GlissandoNet(GlissandoConfig.paper()).eval().without_encoder()
    calibration = [
        tuple(x.numpy() for x in example_inputs(model.config, 1, seed=100 + k)) for k in range(8)
    ]
    feeds = dict(zip(("image", "K_crop"), (x.numpy() for x in example_inputs(model.config, 1))))
    variants = {
        "float32": {},
        "int8 dynamic (FC)": {"quantize": "int8"},
        "int8 static (conv + FC)": {"quantize": "int8", "calibration": calibration},
    }
    with tempfile.TemporaryDirectory(prefix="glissando-profile-") as folder:
        for name, options in variants.items():
            options = dict(options)
            model_bytes = export_onnx(model, **options)
            session_options = ort.SessionOptions()
            session_options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            session_options.intra_op_num_threads = threads
            session_options.enable_profiling = True
            session_options.profile_file_prefix = str(Path(folder) / "profile")
            session = ort.InferenceSession(
                model_bytes, session_options, providers=["CPUExecutionProvider"]
            )
            for _ in range(runs + 3):  # the first 3 runs warm up; all are in the profile
                session.run(None, feeds)
            events = json.loads(Path(session.end_profiling()).read_text())
            per_op: collections.Counter = collections.Counter()
            frames = [e["dur"] for e in events if e.get("name") == "model_run"][-runs:]
            for event in events:
                if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
                    per_op[event["args"]["op_name"]] += event["dur"]
            total = sum(per_op.values()) / (runs + 3) / 1e3
            print(
                f"{name}: {sum(frames) / len(frames) / 1e3:.1f} ms per frame (profiled runs), "
                f"kernels {total:.1f} ms"
            )
            for op, micros in per_op.most_common(10):
                share = micros / (runs + 3) / 1e3
                print(f"    {op:28s} {share:6.2f} ms  {100 * share / total:4.1f}%")


def main() -> None:
    if "--onnx" in sys.argv:
        sys.argv.remove("--onnx")
        onnx_profiles(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
        return
    torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
    torch.manual_seed(0)
    model = fast_inference(GlissandoNet(GlissandoConfig.paper()).eval())
    image = torch.rand(1, 3, 128, 128)
    K = torch.tensor([[[300.0, 0.0, 63.5], [0.0, 300.0, 63.5], [0.0, 0.0, 1.0]]])
    for _ in range(5):
        model(image, K)
    times = []
    for _ in range(20):
        start = time.perf_counter()
        model(image, K)
        times.append(time.perf_counter() - start)
    times.sort()
    print(f"median {times[10] * 1e3:.1f} ms, best {times[0] * 1e3:.1f} ms per frame")
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(5):
            model(image, K)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=14))
    print(
        prof.key_averages(group_by_input_shape=True).table(
            sort_by="self_cpu_time_total", row_limit=12
        )
    )


if __name__ == "__main__":
    main()
