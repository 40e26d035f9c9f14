"""One check for every ``--device`` / ``device=`` argument: a torch device that exists here; and
the description of this machine's CPU that benchmarks and reproduction records print.

``torch.device("cuda")`` is accepted by a CPU-only build and fails only at the first tensor move,
deep inside a run, with a message about the build; a typo fails with a parser error that names no
argument. `resolve_device` turns both into a `UserError` naming the argument, before any work.
"""

from __future__ import annotations

from pathlib import Path

from glissando.errors import UserError

#: Device types Glissando runs on (torch's names).
SUPPORTED_DEVICE_TYPES = ("cpu", "cuda", "mps")


def resolve_device(value, argument: str = "device"):
    """``value`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``, a ``torch.device`` or ``None`` for
    ``"cuda"`` when available, else ``"cpu"``) -> a ``torch.device`` that this machine has.

    Raises:
        UserError: naming ``argument``, for an unknown device string, a device type that
            Glissando does not run on, a device that this torch build or machine lacks, or a CUDA
            index beyond the visible GPUs.
    """
    import torch

    if value is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(value)
    except (RuntimeError, TypeError, ValueError):
        raise UserError(
            f"{argument}: {value!r} is not a device; expected one of "
            f"{', '.join(SUPPORTED_DEVICE_TYPES)} (cuda:N for the N-th GPU)"
        ) from None
    if device.type not in SUPPORTED_DEVICE_TYPES:
        raise UserError(
            f"{argument}: device type {device.type!r} is not supported; expected one of "
            f"{', '.join(SUPPORTED_DEVICE_TYPES)}"
        )
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch build has no CUDA" if torch.version.cuda is None else "no GPU found"
            raise UserError(f"{argument}: {value!r} is not available ({build}); use cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise UserError(
                f"{argument}: {value!r} does not exist; {count} GPU(s) visible "
                f"(cuda:0..{count - 1})"
            )
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"{argument}: 'mps' is not available on this machine; use cpu")
    return device


#: /proc/cpuinfo flags of x86 instructions that multiply-accumulate 8-bit integers in one step.
#: onnxruntime's integer kernels use them when present; without them (AVX2 alone) an int8
#: convolution is emulated with 16-bit products and gains far less over float32
#: (docs/results.md, "Floor ratios and the int8 bound of an AVX2 CPU").
INT8_DOT_PRODUCT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")


def cpu_description(cpuinfo: str | Path = "/proc/cpuinfo") -> dict[str, object]:
    """This machine's CPU: ``{"model", "capability", "int8_dot_product"}``.

    ``model`` is the first ``model name`` of ``cpuinfo`` (``platform.processor()`` where the file
    is absent, as on macOS and Windows); ``capability`` is the SIMD level torch dispatches its CPU
    kernels to (``torch.backends.cpu.get_cpu_capability()``: ``"AVX2"``, ``"AVX512"``, ...);
    ``int8_dot_product`` lists the `INT8_DOT_PRODUCT_FLAGS` the CPU reports (an empty list where
    it reports none, ``None`` where no flags could be read).
    """
    import platform

    import torch

    model, flags = None, None
    try:
        lines = Path(cpuinfo).read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:  # one block per logical CPU: the first block's fields describe them all
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model is None:
            model = value.strip()
        elif key.strip() == "flags" and flags is None:
            flags = set(value.split())
    return {
        "model": model or platform.processor() or platform.machine(),
        "capability": torch.backends.cpu.get_cpu_capability(),
        "int8_dot_product": None
        if flags is None
        else [f for f in INT8_DOT_PRODUCT_FLAGS if f in flags],
    }


def cpu_line(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """`cpu_description` as one line for a benchmark's header, for example
    ``"AMD EPYC, torch kernels AVX2, int8 dot product: none"``."""
    cpu = cpu_description(cpuinfo)
    dot = cpu["int8_dot_product"]
    dot_text = "unknown" if dot is None else (", ".join(dot) or "none")
    return f"{cpu['model']}, torch kernels {cpu['capability']}, int8 dot product: {dot_text}"
