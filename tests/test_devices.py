"""`glissando.devices.resolve_device`: every device argument is checked before any work."""

from __future__ import annotations

import pytest
import torch

from glissando.devices import cpu_description, cpu_line, resolve_device
from glissando.errors import UserError


def test_cpu_and_default():
    assert resolve_device("cpu", "--device") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device(None).type == expected


@pytest.mark.parametrize(
    "value,message",
    [
        ("gpu", "is not a device"),
        ("cuda:x", "is not a device"),
        ("", "is not a device"),
        ("meta", "not supported"),
        ("cpu:-1", "is not a device"),
    ],
)
def test_bad_device_strings_name_the_argument(value, message):
    with pytest.raises(UserError, match=message) as info:
        resolve_device(value, "--device")
    assert str(info.value).startswith("--device:")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without GPU")
@pytest.mark.parametrize("value", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_gpu_is_refused_with_the_reason(value):
    with pytest.raises(
        UserError, match=r"--device: .* is not available \(this torch build has no CUDA\)"
    ):
        resolve_device(value, "--device")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_index_beyond_the_visible_gpus():
    with pytest.raises(UserError, match="does not exist"):
        resolve_device(f"cuda:{torch.cuda.device_count()}", "--device")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without GPU")
def test_predictor_checks_its_device():
    from _tiny_model import perturbed_tiny_model
    from glissando.predict import Predictor

    with pytest.raises(UserError, match="device: 'cuda' is not available"):
        Predictor(perturbed_tiny_model(), device="cuda")


def _cpuinfo(tmp_path, flags: str):
    path = tmp_path / "cpuinfo"
    block = f"processor\t: {{n}}\nmodel name\t: Test CPU 9000\nflags\t\t: {flags}\n\n"
    path.write_text(block.format(n=0) + block.format(n=1).replace("Test CPU 9000", "Other"))
    return path


def test_cpu_description_reads_the_model_and_the_int8_dot_product_flags(tmp_path):
    cpu = cpu_description(_cpuinfo(tmp_path, "fpu sse2 avx2 fma avx512f avx512_vnni"))
    assert cpu["model"] == "Test CPU 9000"  # the first block's
    assert cpu["int8_dot_product"] == ["avx512_vnni"]
    assert cpu["capability"] == torch.backends.cpu.get_cpu_capability()
    line = cpu_line(_cpuinfo(tmp_path, "sse2 avx2 avx_vnni amx_int8"))
    assert line.endswith("int8 dot product: avx_vnni, amx_int8")


def test_cpu_description_without_flags(tmp_path):
    assert cpu_description(_cpuinfo(tmp_path, "sse2 avx avx2 fma"))["int8_dot_product"] == []
    assert cpu_line(_cpuinfo(tmp_path, "sse2 avx2")).endswith("int8 dot product: none")
    missing = cpu_description(tmp_path / "absent")
    assert missing["int8_dot_product"] is None and missing["model"]
    assert cpu_line(tmp_path / "absent").endswith("int8 dot product: unknown")
