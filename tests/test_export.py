"""ONNX export of the inference graph (glissando.export) and the onnxruntime backend."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

pytest.importorskip("onnx", reason="ONNX export needs the [export] extra (onnx)")
pytest.importorskip("onnxruntime", reason="ONNX tests need the [export] extra (onnxruntime)")

from _synth_fixture import tiny_data_root
from _tiny_model import POSE_OPTIONS, perturbed_tiny_model
from glissando.errors import UserError  # noqa: E402
from glissando.export import ONNX_INPUTS, ONNX_OUTPUTS, export_onnx, onnx_session  # noqa: E402
from glissando.model import GlissandoNet  # noqa: E402
from glissando.predict import Predictor  # noqa: E402
from glissando.weights import save_pretrained, weights_config  # noqa: E402

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]


@pytest.fixture(scope="module")
def model() -> GlissandoNet:
    return perturbed_tiny_model()


@pytest.fixture(scope="module")
def onnx_bytes(model) -> bytes:
    return export_onnx(model, meta=weights_config(model.config, CATEGORIES))


def _random_inputs(config, batch: int, seed: int):
    generator = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    image = torch.rand(batch, 3, h, w, generator=generator)
    focal = 30 + 40 * torch.rand(batch, 1, generator=generator)
    centre = torch.rand(batch, 2, generator=generator) * torch.tensor([w, h])
    K = torch.zeros(batch, 3, 3)
    K[:, 0, 0] = focal[:, 0]
    K[:, 1, 1] = focal[:, 0] * 1.05
    K[:, 0, 2], K[:, 1, 2] = centre[:, 0], centre[:, 1]
    K[:, 2, 2] = 1
    return image, K


@pytest.mark.parametrize("batch", [1, 4])
def test_onnx_outputs_equal_pytorch(model, onnx_bytes, batch):
    session = onnx_session(onnx_bytes)
    assert [i.name for i in session.get_inputs()] == list(ONNX_INPUTS)
    assert [o.name for o in session.get_outputs()] == list(ONNX_OUTPUTS)
    for seed in range(3):
        image, K = _random_inputs(model.config, batch, seed)
        with torch.inference_mode():
            out = model(image, K)
        got = session.run(None, {"image": image.numpy(), "K_crop": K.numpy()})
        expected = [out.points, out.quaternion, out.translation, out.scale]
        for name, e, g in zip(ONNX_OUTPUTS, expected, got):
            assert g.shape == tuple(e.shape), name
            np.testing.assert_allclose(g, e.numpy(), atol=1e-4, rtol=0, err_msg=name)
    # Different inputs give different outputs (the comparison is not vacuous).
    other = session.run(
        None, dict(zip(ONNX_INPUTS, (x.numpy() for x in _random_inputs(model.config, batch, 9))))
    )
    assert np.abs(other[0] - got[0]).max() > 1e-3


def test_the_batch_axis_is_dynamic(onnx_bytes):
    session = onnx_session(onnx_bytes)
    assert session.get_inputs()[0].shape[0] == "batch"
    assert all(o.shape[0] == "batch" for o in session.get_outputs())


def test_onnxruntime_predictor_equals_torch_predictor(model, onnx_bytes, tmp_path):
    from scipy.ndimage import gaussian_filter

    noise = np.random.default_rng(0).uniform(0, 255, size=(120, 160, 3))
    image = np.clip(gaussian_filter(noise, (4, 4, 0)) * 3 - 255, 0, 255).astype(np.uint8)
    K = [150.0, 150.0, 80.0, 60.0]
    boxes = [[20, 20, 70, 90], [90, 30, 150, 110], [5, 60, 40, 115]]
    reference = Predictor(model, batch_size=2).predict(image, K, boxes=boxes)
    in_memory = Predictor(model, backend="onnxruntime", batch_size=2).predict(image, K, boxes=boxes)
    path = tmp_path / "model.onnx"
    path.write_bytes(onnx_bytes)
    from_file = Predictor.from_pretrained(path, batch_size=4)
    assert from_file.backend == "onnxruntime" and from_file.categories == CATEGORIES
    loaded = from_file.predict(image, K, boxes=boxes, categories=[6, None, "can"])
    assert loaded[0].category == "mug" and loaded[2].category_id == 4
    for results in (in_memory, loaded):
        for a, b in zip(reference, results):
            for field in ("points_canonical", "quaternion", "R", "t", "points_camera"):
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-4)
            assert a.s == pytest.approx(b.s, abs=1e-4)


def test_export_writes_a_file_and_embeds_the_config(model, tmp_path):
    path = tmp_path / "sub" / "model.onnx"
    data = export_onnx(model, path, categories=["mug"])
    assert path.read_bytes() == data
    from glissando.export import read_onnx_config

    config, meta = read_onnx_config(onnx_session(path), str(path))
    assert config == model.config and meta["categories"] == ["mug"]


def test_bad_onnx_files_are_reported(tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00\x01 not a protobuf" * 10)
    with pytest.raises(UserError, match=r"junk\.onnx"):
        Predictor.from_pretrained(junk)
    with pytest.raises(UserError, match="not found"):
        Predictor.from_pretrained(tmp_path / "missing.onnx")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_foreign_onnx_model_without_metadata_is_rejected(tmp_path):
    class Tiny(torch.nn.Module):
        def forward(self, x):
            return x * 2

    path = tmp_path / "foreign.onnx"
    torch.onnx.export(Tiny(), (torch.rand(1, 3),), str(path), dynamo=False, opset_version=17)
    with pytest.raises(UserError, match=r"foreign\.onnx.*metadata"):
        Predictor.from_pretrained(path)


def test_opset_below_17_is_refused(model):
    with pytest.raises(UserError, match="opset"):
        export_onnx(model, opset=13)


@pytest.mark.skipif(
    importlib.util.find_spec("onnxscript") is not None, reason="onnxscript installed"
)
def test_dynamo_exporter_explains_the_missing_dependency(model):
    with pytest.raises(UserError, match="onnxscript"):
        export_onnx(model, dynamo=True)


@pytest.mark.skipif(importlib.util.find_spec("onnxscript") is None, reason="needs onnxscript")
def test_dynamo_exporter_matches_pytorch(model):
    session = onnx_session(export_onnx(model, dynamo=True, opset=18))
    for batch in (1, 4):
        image, K = _random_inputs(model.config, batch, 0)
        with torch.inference_mode():
            out = model(image, K)
        got = session.run(None, {"image": image.numpy(), "K_crop": K.numpy()})
        np.testing.assert_allclose(got[0], out.points.numpy(), atol=1e-4)


@pytest.mark.slow
def test_cli_export_onnx_and_safetensors(model, tmp_path, capsys):
    from glissando import cli

    save_pretrained(model, tmp_path / "w", CATEGORIES)
    assert (
        cli.main(
            ["export", str(tmp_path / "w"), "--format", "onnx", "--out", str(tmp_path / "m.onnx")]
        )
        == 0
    )
    assert "max |onnxruntime - pytorch|" in capsys.readouterr().out
    predictor = Predictor.from_pretrained(tmp_path / "m.onnx")
    assert predictor.config == model.config
    assert (
        cli.main(
            [
                "export",
                str(tmp_path / "w"),
                "--format",
                "safetensors",
                "--out",
                str(tmp_path / "copy"),
            ]
        )
        == 0
    )
    assert (tmp_path / "copy" / "model.safetensors").is_file()
    assert (
        cli.main(
            ["export", str(tmp_path / "w"), "--format", "onnx", "--out", str(tmp_path / "m.txt")]
        )
        == 2
    )
    assert ".onnx" in capsys.readouterr().err


def test_models_that_take_the_category_export_a_category_input(tmp_path):
    from _tiny_model import perturbed_tiny_model
    from glissando.export import onnx_inputs

    model = perturbed_tiny_model(num_categories=6, category_templates=True, category_input=True)
    with torch.no_grad():
        model.category_templates.normal_(0.0, 0.1)
    session = onnx_session(export_onnx(model, meta=weights_config(model.config, CATEGORIES)))
    names = [i.name for i in session.get_inputs()]
    assert names == list(onnx_inputs(model.config)) == [*ONNX_INPUTS, "category_id"]
    image, K = _random_inputs(model.config, 3, 4)
    for ids in ([1, 6, 3], [2, 2, 5]):
        category_id = torch.tensor(ids)
        with torch.inference_mode():
            out = model(image, K, category_id=category_id)
        got = session.run(
            None, {"image": image.numpy(), "K_crop": K.numpy(), "category_id": category_id.numpy()}
        )
        np.testing.assert_allclose(got[0], out.points.numpy(), rtol=1e-4, atol=1e-4)
    # The onnxruntime predictor feeds the categories.
    path = tmp_path / "model.onnx"
    export_onnx(model, path, meta=weights_config(model.config, CATEGORIES))
    onnx_predictor = Predictor.from_pretrained(path)
    torch_predictor = Predictor(model, weights_config(model.config, CATEGORIES))
    frame = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    K_full = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    box = [[30.5, 20.5, 90.5, 100.5]]
    a = onnx_predictor.predict(frame, K_full, boxes=box, categories=["laptop"])[0]
    b = torch_predictor.predict(frame, K_full, boxes=box, categories=["laptop"])[0]
    np.testing.assert_allclose(a.points_canonical, b.points_canonical, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "rotation_repr, axis_bins, nocs",
    [
        ("6d", 0, False),
        ("axis_twist", 0, False),
        ("axis_twist", 32, False),
        ("axis_twist", 0, True),
    ],
)
def test_pose_options_export_camera_frame_poses_equal_to_pytorch(rotation_repr, axis_bins, nocs):
    """The allocentric frame, the 6D / axis-twist heads (with a regressed or a classified axis),
    the category-mean prior and the NOCS map read by the pose head are part of the exported
    graph: onnxruntime returns the same camera-frame pose as the network."""
    model = perturbed_tiny_model(
        rotation_repr=rotation_repr,
        axis_bins=axis_bins,
        nocs_head=nocs,
        nocs_to_pose=nocs,
        **POSE_OPTIONS,
    )
    if nocs:  # the map reaches the pose: another map, another pose
        image, K = _random_inputs(model.config, 2, 3)
        category_id = torch.tensor([1, 4])
        with torch.inference_mode():
            before = model(image, K, category_id=category_id).rotation
            model.nocs_head.out.bias += 0.3
            after = model(image, K, category_id=category_id).rotation
        assert (before - after).abs().max() > 1e-4
    model.set_pose_prior(
        torch.log(torch.linspace(0.1, 0.4, 6)), torch.tensor([[0.02, -0.01, -1.2]]).repeat(6, 1)
    )
    session = onnx_session(export_onnx(model, meta=weights_config(model.config, CATEGORIES)))
    image, K = _random_inputs(model.config, 4, 7)
    category_id = torch.tensor([1, 4, 6, 2])
    with torch.inference_mode():
        out = model(image, K, category_id=category_id)
    points, quaternion, translation, scale, category_logits = session.run(
        None, {"image": image.numpy(), "K_crop": K.numpy(), "category_id": category_id.numpy()}
    )
    # The category head's logits are an output too (the Predictor names categories from them).
    np.testing.assert_allclose(category_logits, out.category_logits.numpy(), atol=1e-4)
    # The sign of a quaternion is free; compare the rotations they give.
    from glissando.geometry import quaternion_to_matrix

    rotation = quaternion_to_matrix(torch.from_numpy(quaternion)).numpy()
    np.testing.assert_allclose(rotation, out.rotation.numpy(), atol=2e-4)
    np.testing.assert_allclose(translation, out.translation.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(scale, out.scale.numpy(), rtol=1e-4)


def _shipped_model_config(name: str):
    """``GlissandoConfig`` of a shipped config file's ``model`` section (preset + overrides)."""
    from pathlib import Path

    import yaml

    from glissando.model import GlissandoConfig

    path = Path(__file__).resolve().parents[1] / "configs" / f"{name}.yaml"
    section = dict(yaml.safe_load(path.read_text())["model"])
    preset = section.pop("preset", "paper")
    return getattr(GlissandoConfig, preset)().replace(**section)


@pytest.mark.slow
def test_the_demo_model_exports_and_runs_under_onnxruntime(tmp_path, capsys):
    """The model `make demo` trains (pose from a 2x2 bottleneck pooled to 4x4, the category as an
    input) exports, and onnxruntime gives PyTorch's outputs; so does the CLI with its check."""
    from glissando import cli
    from glissando.export import example_inputs, onnx_inputs, verify_onnx

    config = _shipped_model_config("demo")
    assert config.pose_head == "image" and config.category_input
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()
    data = export_onnx(model, meta=weights_config(config, CATEGORIES))
    session = onnx_session(data)
    for batch in (1, 3):
        inputs = example_inputs(config, batch, seed=batch)
        with torch.inference_mode():
            out = model(*inputs[:2], category_id=inputs[2])
        got = session.run(None, dict(zip(onnx_inputs(config), (x.numpy() for x in inputs))))
        expected = [out.points, out.quaternion, out.translation, out.scale]
        for name, e, g in zip(ONNX_OUTPUTS, expected, got):
            np.testing.assert_allclose(g, e.numpy(), atol=1e-4, rtol=0, err_msg=name)
    assert verify_onnx(model, data) < 1e-4
    # The CLI's post-export check feeds the category input too.
    save_pretrained(model, tmp_path / "w", CATEGORIES)
    out_file = tmp_path / "demo.onnx"
    argv = ["export", str(tmp_path / "w"), "--format", "onnx", "--out", str(out_file)]
    assert cli.main(argv) == 0
    assert "max |onnxruntime - pytorch|" in capsys.readouterr().out
    predictor = Predictor.from_pretrained(out_file)
    frame = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    K_full = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    mask = np.zeros((120, 160), dtype=bool)
    mask[20:100, 30:90] = True  # the demo model takes masked crops
    a = predictor.predict(frame, K_full, masks=[mask], categories=["mug"])[0]
    b = Predictor(model, weights_config(config, CATEGORIES)).predict(
        frame, K_full, masks=[mask], categories=["mug"]
    )[0]
    np.testing.assert_allclose(a.points_canonical, b.points_canonical, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "change,message",
    [
        ({"image_size": [64, 64]}, "input image has shape"),
        ({"num_points": 99}, "output points has shape"),
    ],
)
def test_metadata_that_disagrees_with_the_graph_is_refused(model, tmp_path, change, message):
    """A file whose embedded config was edited (or copied from another export) is refused
    instead of cropping at one size and feeding another."""
    import json as json_module

    import onnx

    from glissando.export import ONNX_METADATA_KEY

    proto = onnx.load_from_string(export_onnx(model, categories=CATEGORIES))
    for entry in proto.metadata_props:
        if entry.key == ONNX_METADATA_KEY:
            meta = json_module.loads(entry.value)
            meta["model"].update(change)
            entry.value = json_module.dumps(meta)
    path = tmp_path / "edited.onnx"
    onnx.save(proto, str(path))
    with pytest.raises(UserError, match=rf"edited\.onnx: the graph's {message}"):
        Predictor.from_pretrained(path)


# ------------------------------------------------------------------------------------------------
# int8 quantization


@pytest.fixture(scope="module")
def int8_bytes(model, onnx_bytes) -> bytes:
    from glissando.export import quantize_onnx_int8

    return quantize_onnx_int8(onnx_bytes)


def test_int8_export_quantizes_every_fc_layer_and_keeps_the_interface(onnx_bytes, int8_bytes):
    import onnx

    from glissando.export import onnx_quantization

    float_graph, int8_graph = onnx.load_from_string(onnx_bytes), onnx.load_from_string(int8_bytes)
    constants = {i.name for i in float_graph.graph.initializer}
    fc_layers = [
        n
        for n in float_graph.graph.node
        if n.op_type in ("MatMul", "Gemm") and n.input[1] in constants
    ]
    assert "Gemm" in {n.op_type for n in fc_layers}  # the exporter writes both forms
    ops = [n.op_type for n in int8_graph.graph.node]
    int8_constants = {i.name for i in int8_graph.graph.initializer}
    # Every constant-weight MatMul became an integer product; none is left in float32.
    assert not [
        n for n in int8_graph.graph.node if n.op_type == "MatMul" and n.input[1] in int8_constants
    ]
    assert ops.count("MatMulInteger") + ops.count("DynamicQuantizeMatMul") == len(fc_layers)
    assert ops.count("Conv") == [n.op_type for n in float_graph.graph.node].count("Conv")
    # The FC weights shrink (int8 instead of float32; the tiny layers pay for their per-channel
    # scales and zero points: 0.5 of their bytes saved here, 0.75 for the paper config).
    weights = {i.name: i for i in float_graph.graph.initializer}
    fc_bytes = sum(4 * int(np.prod(weights[n.input[1]].dims)) for n in fc_layers)
    assert len(int8_bytes) < len(onnx_bytes) - 0.4 * fc_bytes
    session, float_session = onnx_session(int8_bytes), onnx_session(onnx_bytes)
    assert onnx_quantization(session) == "int8" and onnx_quantization(float_session) is None
    assert [i.name for i in session.get_inputs()] == list(ONNX_INPUTS)
    assert [o.name for o in session.get_outputs()] == list(ONNX_OUTPUTS)


def test_int8_outputs_follow_the_float32_model(model, onnx_bytes, int8_bytes):
    # The tiny random network is ill-conditioned (tests/_tiny_model.py), so its int8 error is
    # large in absolute terms (the accuracy cost on a trained model: benchmarks/bench_predict.py);
    # still, int8 outputs must be far nearer the float32 outputs for the same crops than the
    # float32 outputs of other crops are, and differ from them (quantized for real).
    _assert_quantized_outputs_follow(model, onnx_bytes, int8_bytes)


def _assert_quantized_outputs_follow(model, onnx_bytes, quantized_bytes):
    """The quantized model's outputs against the float32 model's on the same random crops."""
    float_session, session = onnx_session(onnx_bytes), onnx_session(quantized_bytes)
    image, K = _random_inputs(model.config, 4, seed=3)
    other_image, _ = _random_inputs(model.config, 4, seed=4)
    expected = float_session.run(None, {"image": image.numpy(), "K_crop": K.numpy()})
    got = session.run(None, {"image": image.numpy(), "K_crop": K.numpy()})
    other = float_session.run(None, {"image": other_image.numpy(), "K_crop": K.numpy()})
    for name, e, g in zip(ONNX_OUTPUTS, expected, got):
        assert g.shape == e.shape and np.isfinite(g).all(), name
    # The error is small against the outputs' own scale (canonical points span ~1, translations
    # are ~0.5 m: int8 weights cost about 1-3% here), not zero (quantized for real), and for the
    # points below the difference the input makes (0.63 of it for this draw of the network).
    for index, scale in ((0, np.ptp(expected[0])), (2, np.abs(expected[2]).mean())):
        error = np.abs(expected[index] - got[index]).mean()
        assert 0 < error < 0.05 * scale, (ONNX_OUTPUTS[index], error, scale)
    assert np.abs(expected[0] - got[0]).mean() < np.abs(expected[0] - other[0]).mean()
    return image, K, got


def test_predictor_loads_the_int8_model_like_any_other(model, int8_bytes, tmp_path):
    path = tmp_path / "model.int8.onnx"
    path.write_bytes(int8_bytes)
    predictor = Predictor.from_pretrained(path)
    assert predictor.backend == "onnxruntime" and predictor.config == model.config
    assert predictor.categories == CATEGORIES
    image = (np.random.default_rng(1).uniform(0, 255, size=(120, 160, 3))).astype(np.uint8)
    K = [150.0, 150.0, 80.0, 60.0]
    results = predictor.predict(image, K, boxes=[[20, 20, 70, 90], [90, 30, 150, 110]])
    assert len(results) == 2
    for result in results:
        assert result.points_canonical.shape == (model.config.num_points, 3)
        assert np.isfinite(result.points_canonical).all() and np.isfinite(result.t).all()


@pytest.mark.slow
def test_cli_export_quantize_int8(model, tmp_path, capsys):
    from glissando import cli

    save_pretrained(model, tmp_path / "w", CATEGORIES)
    out = tmp_path / "m.int8.onnx"
    args = ["export", str(tmp_path / "w"), "--format", "onnx", "--quantize", "int8"]
    assert cli.main([*args, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "max |onnxruntime - pytorch|" in printed and "int8: max |int8 - pytorch|" in printed
    assert "int8 FC weights" in printed
    from glissando.export import onnx_quantization

    assert onnx_quantization(onnx_session(out)) == "int8"
    assert not list(tmp_path.glob("*.partial"))
    bad = ["export", str(tmp_path / "w"), "--format", "safetensors", "--quantize", "int8"]
    assert cli.main([*bad, "--out", str(tmp_path / "copy")]) == 2
    assert "--quantize: only for --format onnx" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# static int8 (convolutions too)


@pytest.fixture(scope="module")
def static_int8_bytes(model, onnx_bytes) -> bytes:
    from glissando.export import example_inputs, quantize_onnx_int8

    calibration = [
        tuple(x.numpy() for x in example_inputs(model.config, 1, seed=10 + k)) for k in range(8)
    ]
    return quantize_onnx_int8(onnx_bytes, calibration)


def test_static_int8_quantizes_the_convolutions_and_fc_layers(model, onnx_bytes, static_int8_bytes):
    import onnx
    from onnx import TensorProto

    from glissando.export import onnx_quantization

    float_graph = onnx.load_from_string(onnx_bytes).graph
    graph = onnx.load_from_string(static_int8_bytes).graph
    int8_weights = {i.name for i in graph.initializer if i.data_type == TensorProto.INT8}
    dequantized = {n.output[0] for n in graph.node if n.op_type == "DequantizeLinear"
                   and n.input[0] in int8_weights}  # fmt: skip
    convs = [n for n in graph.node if n.op_type == "Conv"]
    assert len(convs) == [n.op_type for n in float_graph.node].count("Conv") > 0
    # Every convolution of >= 8 input channels reads int8 weights and a quantized activation
    # (narrower ones, the stem's 3 channels for the paper config, stay float32) ...
    producers = {out: n for n in graph.node for out in n.output}
    float_weights = {i.name: i for i in graph.initializer if i.data_type == TensorProto.FLOAT}
    narrow = [n for n in convs if n.input[1] in float_weights]
    assert all(float_weights[n.input[1]].dims[1] < 8 for n in narrow)
    assert 0 < len(narrow) < len(convs)
    for conv in convs:
        if conv in narrow:
            continue
        assert conv.input[1] in dequantized, conv.name
        assert producers[conv.input[0]].op_type == "DequantizeLinear", conv.name
    # ... and so does every FC layer; no float32 weight matrix is left.
    constants = {i.name for i in graph.initializer}
    float_matmuls = [n for n in graph.node if n.op_type == "MatMul" and n.input[1] in constants]
    assert not float_matmuls
    assert sum(n.op_type == "MatMul" and n.input[1] in dequantized for n in graph.node) > 0
    assert len(static_int8_bytes) < 0.5 * len(onnx_bytes)
    session = onnx_session(static_int8_bytes)
    assert onnx_quantization(session) == "int8-static"
    assert [i.name for i in session.get_inputs()] == list(ONNX_INPUTS)
    assert [o.name for o in session.get_outputs()] == list(ONNX_OUTPUTS)


def test_static_int8_outputs_follow_the_float32_model(model, onnx_bytes, static_int8_bytes):
    # As test_int8_outputs_follow_the_float32_model; the activations of these crops lie within
    # the calibrated ranges (same distribution), so the error stays a few per cent.
    image, K, got = _assert_quantized_outputs_follow(model, onnx_bytes, static_int8_bytes)
    path_bytes = static_int8_bytes
    predictor = Predictor(None, session=onnx_session(path_bytes), backend="onnxruntime",
                          config=model.config)  # fmt: skip
    crops = predictor.run_crops(image.numpy(), K.numpy())
    np.testing.assert_allclose(crops["points"], got[0], rtol=0, atol=1e-6)


def test_static_int8_rejects_bad_calibration(onnx_bytes):
    from glissando.export import quantize_onnx_int8

    with pytest.raises(UserError, match="calibration set is empty"):
        quantize_onnx_int8(onnx_bytes, [])
    with pytest.raises(UserError, match="expected 2 arrays"):
        quantize_onnx_int8(onnx_bytes, [(np.zeros((1, 3, 8, 8), np.float32),)])
    with pytest.raises(UserError, match="only for quantize='int8'"):
        export_onnx(perturbed_tiny_model(), None, calibration=[()])


tiny_data = pytest.fixture(scope="module")(tiny_data_root)


@pytest.mark.slow
def test_cli_export_static_int8(model, tiny_data, tmp_path, capsys):
    from glissando import cli
    from glissando.export import onnx_quantization

    save_pretrained(model, tmp_path / "w", CATEGORIES)
    out = tmp_path / "m.int8.onnx"
    args = ["export", str(tmp_path / "w"), "--format", "onnx", "--quantize", "int8"]
    calibration = ["--calibration", str(tiny_data), "--calibration-split", "camera_train"]
    assert cli.main([*args, *calibration, "--calibration-samples", "5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "calibration: 5 crops of" in printed and "static int8 conv + FC" in printed
    assert onnx_quantization(onnx_session(out)) == "int8-static"
    predictor = Predictor.from_pretrained(out)
    image = (np.random.default_rng(1).uniform(0, 255, size=(120, 160, 3))).astype(np.uint8)
    (result,) = predictor.predict(image, [150.0, 150.0, 80.0, 60.0], boxes=[[20, 20, 70, 90]])
    assert np.isfinite(result.points_canonical).all()
    for bad, message in (
        (["--calibration", str(tiny_data)], "go together"),
        (["--calibration-split", "camera_train"], "go together"),
        ([*calibration, "--calibration-samples", "0"], "--calibration-samples: expected >= 1"),
        (["--calibration", str(tmp_path / "absent"), "--calibration-split", "x"], "not found"),
    ):
        assert cli.main([*args, *bad, "--out", str(tmp_path / "bad.onnx")]) == 2, bad
        assert message in capsys.readouterr().err, bad
    plain = ["export", str(tmp_path / "w"), "--format", "onnx", *calibration]
    assert cli.main([*plain, "--out", str(tmp_path / "bad.onnx")]) == 2
    assert "--calibration: only with --quantize int8" in capsys.readouterr().err
    assert not (tmp_path / "bad.onnx").exists()
