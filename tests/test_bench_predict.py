"""The int8 accuracy rows of benchmarks/bench_predict.py on a tiny checkpoint and dataset.

The rows must come from the int8 file (not the float32 one), through the Predictor, with the
metric definitions `glissando evaluate` uses. Here they are recomputed independently: the raw
onnxruntime session of each written file, run on every crop of the split, scored with
`glissando.metrics` and averaged per category, then over categories.
"""

from __future__ import annotations

import importlib.util
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from _synth_fixture import tiny_data_root, tiny_overrides
from _tiny_model import write_untrained_checkpoint

REPO = Path(__file__).resolve().parents[1]
tiny_data = pytest.fixture(scope="module")(tiny_data_root)

pytest.importorskip("onnxruntime")


def _bench_predict():
    spec = importlib.util.spec_from_file_location(
        "bench_predict", REPO / "benchmarks" / "bench_predict.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _independent_overall(path: Path, dataset) -> dict[str, float]:
    """Chamfer x1000 and 10deg10cm of the ONNX file at ``path`` over ``dataset``, from its raw
    onnxruntime session: per-object metrics, mean per category, mean over categories."""
    import torch

    from glissando import metrics
    from glissando.categories import rotation_symmetric
    from glissando.export import onnx_session
    from glissando.geometry import quaternion_to_matrix

    session = onnx_session(path, threads=1)
    per_category: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for index in range(len(dataset)):
        sample = dataset[index]
        points, quaternion, translation, _ = session.run(
            None,
            {
                "image": sample["image"][None].float().numpy(),
                "K_crop": sample["K_crop"][None].float().numpy(),
            },
        )
        R = quaternion_to_matrix(torch.from_numpy(quaternion))[0].numpy()
        symmetric = bool(
            rotation_symmetric(sample["symmetric"], sample["category"], sample["handle_visible"])
        )
        rot = float(metrics.rotation_error_deg(R, sample["R"].numpy(), symmetric=symmetric))
        trans = float(metrics.translation_error_cm(translation[0], sample["t"].numpy()))
        entry = per_category[sample["category"]]
        entry["chamfer_x1000"].append(float(metrics.chamfer_x1000(points[0], sample["points"])))
        entry["acc_10deg10cm"].append(float(rot < 10 and trans < 10))
    return {
        key: float(np.mean([np.mean(entry[key]) for entry in per_category.values()]))
        for key in ("chamfer_x1000", "acc_10deg10cm")
    }


@pytest.mark.slow
def test_int8_accuracy_rows_come_from_the_int8_file(tiny_data, tmp_path, capsys):
    import onnx

    from glissando.evaluation.run import evaluation_data_config
    from glissando.train import load_config
    from glissando.train.data import build_dataset
    from glissando.weights import load_training_checkpoint

    config = load_config(REPO / "configs" / "demo.yaml", tiny_overrides(tiny_data))
    checkpoint = write_untrained_checkpoint(
        tmp_path / "untrained.ckpt", config, ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    )
    bench = _bench_predict()
    folder = tmp_path / "onnx"
    folder.mkdir()
    # Batch 1, as recomputed below (int8 quantizes each batch's activations with one scale).
    result = bench.engine_accuracy(
        checkpoint, tiny_data, "camera_test", folder, threads=1, batch_size=1
    )
    engines = result["engines"]

    model, hparams = load_training_checkpoint(checkpoint)
    dataset = build_dataset(
        evaluation_data_config(hparams, tiny_data), "camera_test", model.config, training=False
    )
    assert result["objects"] == len(dataset) > 0 and result["skipped"] == 0

    # The int8 file is int8 for real: quantized FC products, and smaller.
    int8_file, float_file = engines["int8"]["file"], engines["float32"]["file"]
    ops = {node.op_type for node in onnx.load(int8_file).graph.node}
    assert "DynamicQuantizeLinear" in ops or "DynamicQuantizeMatMul" in ops
    assert ops & {"MatMulInteger", "DynamicQuantizeMatMul"}
    assert "MatMulInteger" not in {n.op_type for n in onnx.load(float_file).graph.node}
    assert engines["int8"]["bytes"] < 0.8 * engines["float32"]["bytes"]
    # The static file quantizes the convolutions too (QDQ: int8 weights behind DequantizeLinear).
    static = onnx.load(engines["int8-static"]["file"]).graph
    int8_weights = {i.name for i in static.initializer if i.data_type == onnx.TensorProto.INT8}
    dequantized = {n.output[0] for n in static.node
                   if n.op_type == "DequantizeLinear" and n.input[0] in int8_weights}  # fmt: skip
    assert any(n.op_type == "Conv" and n.input[1] in dequantized for n in static.node)
    assert engines["int8-static"]["bytes"] < engines["int8"]["bytes"]

    # Each row is its own file's accuracy, computed independently here.
    for name in ("float32", "int8", "int8-static"):
        expected = _independent_overall(engines[name]["file"], dataset)
        overall = engines[name]["overall"]
        assert overall["count"] == len(dataset)
        assert overall["chamfer_x1000"] == pytest.approx(expected["chamfer_x1000"], rel=1e-6)
        assert overall["acc_10deg10cm"] == pytest.approx(expected["acc_10deg10cm"], abs=1e-9)
    # float32 onnxruntime is the checkpoint (eager torch) and int8 measurably is not.
    torch_chamfer = engines["torch"]["overall"]["chamfer_x1000"]
    assert engines["float32"]["overall"]["chamfer_x1000"] == pytest.approx(torch_chamfer, rel=1e-4)
    int8_chamfer = engines["int8"]["overall"]["chamfer_x1000"]
    static_chamfer = engines["int8-static"]["overall"]["chamfer_x1000"]
    for chamfer in (int8_chamfer, static_chamfer):
        assert abs(chamfer - torch_chamfer) > 1e-5 * torch_chamfer

    bench.print_accuracy(result)
    printed = capsys.readouterr().out.splitlines()
    rows = {line.split(" | ")[0].strip("| "): line for line in printed if line.startswith("| ")}
    assert f"| {int8_chamfer:.3f} |" in rows["onnxruntime int8 (dynamic, FC)"]
    assert f"| {static_chamfer:.3f} |" in rows["onnxruntime int8 static (conv + FC)"]
    delta = (
        engines["int8"]["overall"]["chamfer_x1000"] - engines["float32"]["overall"]["chamfer_x1000"]
    )
    assert f"| {delta:+.3f} |" in rows["int8 - float32"]
    assert "int8-static - float32" in rows
