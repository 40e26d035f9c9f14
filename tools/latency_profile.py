"""Diagnostic probe: where the paper config's batch-1 inference time goes on this CPU.

Usage: python tools/latency_profile.py [THREADS] (default 2). Builds `GlissandoConfig.paper()`
with random weights, wraps it with `glissando.model.fast_inference`, prints the median latency
of 20 calls and a `torch.profiler` table of 5 calls (divide the times by 5 for one frame). Used
for the latency analysis in docs/results.md (Model).
"""

import sys
import time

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


def main() -> None:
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
