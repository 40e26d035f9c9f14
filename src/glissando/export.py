"""ONNX export of Glissando-Net's inference graph.

The exported graph is the network at inference (``z = 0``, decoder-side feature transforms only,
no point encoder), with

======================  ====================  ===============================================
name                    shape / dtype         meaning
======================  ====================  ===============================================
input ``image``         (B, 3, H, W) float32  RGB crop in [0, 1]; normalisation is inside
input ``K_crop``        (B, 3, 3) float32     the crop's intrinsics (pixel centres at integers)
input ``category_id``   (B,) int64            1-based category; only for a model that takes the
                                              category as input (``config.category_input``)
output ``points``       (B, N, 3) float32     canonical cloud (NOCS frame)
output ``quaternion``   (B, 4) float32        rotation canonical -> camera, unit, **xyzw**
output ``translation``  (B, 3) float32        object centre in the camera frame, metres
output ``scale``        (B,) float32          metric tight-bbox diagonal, metres
output                  (B, C) float32        the auxiliary category head's logits (class ``k``
``category_logits``                           is ``category_id = k + 1``); only for a model
                                              with the head (``config.num_categories > 0``)
======================  ====================  ===============================================

``B`` is a dynamic axis; ``(H, W)`` is the config's ``image_size``. The pose convention is
``x_cam = scale * R(quaternion) @ x_can + translation``. The weights folder's ``config.json`` is
stored in the model's metadata under :data:`ONNX_METADATA_KEY`, so
``Predictor.from_pretrained("model.onnx", backend="onnxruntime")`` needs no other file.

``quantize="int8"`` (``glissando export --quantize int8``) then applies onnxruntime's dynamic
quantization to the fully connected layers (every ``MatMul`` with a constant weight: the point
decoder, the feature transforms' and the pose heads' FC layers, ~88% of the paper config's
inference weights): weights stored as int8 per output channel, activations quantized per call;
convolutions stay float32. At batch 1 those layers are bound by the speed weights stream from
memory, which int8 cuts by 4x. With ``calibration`` crops (``--calibration ROOT
--calibration-split SPLIT``) it applies static quantization to the convolutions too, whose
float32 time caps what FC-only quantization can gain (:func:`quantize_onnx_int8`). The metadata
then also holds :data:`ONNX_QUANTIZATION_KEY`; the inputs and outputs are unchanged, so the
Predictor loads the file like any other. Speed and accuracy cost: docs/results.md.

Two exporters exist in torch: the TorchScript-based one (``dynamo=False``, deprecated but
complete) and the ``torch.export``-based one (``dynamo=True``, needs the ``onnxscript`` package).
:func:`export_onnx` uses the TorchScript path by default and offers the other.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Any

import torch

from glissando.errors import UserError

ONNX_INPUTS = ("image", "K_crop")
CATEGORY_INPUT = "category_id"
ONNX_OUTPUTS = ("points", "quaternion", "translation", "scale")
#: The category head's output, after `ONNX_OUTPUTS`, for a model with the head (graphs exported
#: before it existed lack it: the Predictor then cannot predict the category).
CATEGORY_LOGITS_OUTPUT = "category_logits"
ONNX_METADATA_KEY = "glissando_config"
#: Metadata key naming the weight quantization of an exported model (absent: float32).
ONNX_QUANTIZATION_KEY = "glissando_quantization"
#: ``quantize`` values of :func:`export_onnx` (None: float32).
QUANTIZATIONS = ("int8",)
DEFAULT_OPSET = 17

__all__ = [
    "export_onnx",
    "quantize_onnx_int8",
    "calibration_inputs",
    "onnx_quantization",
    "InferenceGraph",
    "example_inputs",
    "read_onnx_config",
    "verify_onnx",
    "onnx_inputs",
    "onnx_outputs",
    "ONNX_INPUTS",
    "ONNX_OUTPUTS",
]


def onnx_inputs(config) -> tuple[str, ...]:
    """The graph's input names for a model config: `ONNX_INPUTS`, plus ``category_id`` for a
    model that takes the category (``config.category_input``)."""
    extra = (CATEGORY_INPUT,) if config.category_input else ()
    return ONNX_INPUTS + extra


class InferenceGraph(torch.nn.Module):
    """``GlissandoNet`` at inference as a tuple-returning module (what ONNX exports).

    ``forward(image (B, 3, H, W), K_crop (B, 3, 3)) -> (points (B, N, 3), quaternion (B, 4) xyzw,
    translation (B, 3) m, scale (B,) m)``.
    """

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(
        self, image: torch.Tensor, K_crop: torch.Tensor, category_id: torch.Tensor | None = None
    ):
        out = self.model(image, K_crop, category_id=category_id)
        pose = (out.points, out.quaternion, out.translation, out.scale)
        return pose if out.category_logits is None else (*pose, out.category_logits)


def onnx_outputs(config) -> tuple[str, ...]:
    """The graph's output names for a model config: `ONNX_OUTPUTS`, plus ``category_logits`` for
    a model with the category head (``config.num_categories > 0``)."""
    extra = (CATEGORY_LOGITS_OUTPUT,) if config.num_categories > 0 else ()
    return ONNX_OUTPUTS + extra


def example_inputs(config, batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Inputs of the exported graph for ``batch`` crops, in `onnx_inputs` order: random crops
    (seeded), a plausible ``K_crop`` and, for ``config.category_input``, cycling category ids."""
    height, width = config.image_size
    generator = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, height, width, generator=generator)
    focal = 1.2 * max(height, width)
    K_crop = torch.tensor(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]]
    ).expand(batch, 3, 3)
    if config.category_input:
        category_id = torch.arange(batch, dtype=torch.int64) % config.num_categories + 1
        return image, K_crop.contiguous(), category_id
    return image, K_crop.contiguous()


def export_onnx(
    model,
    out: str | Path | None = None,
    *,
    meta: dict | None = None,
    opset: int = DEFAULT_OPSET,
    dynamo: bool = False,
    categories: list[str] | None = None,
    quantize: str | None = None,
    calibration=None,
) -> bytes:
    """Export a ``GlissandoNet``'s inference graph to ONNX.

    Args:
        model: a ``GlissandoNet`` (put in eval mode; parameters are not changed).
        out: file to write (``.onnx``); ``None`` only returns the bytes.
        meta: the weights ``config.json`` content to embed (default: built from the model's config
            and ``categories``).
        opset: ONNX opset, ``>= 17``.
        dynamo: use the ``torch.export``-based exporter (needs ``onnxscript``) instead of the
            TorchScript-based one.
        categories: category names, used when ``meta`` is None.
        quantize: None (float32) or ``"int8"`` (:func:`quantize_onnx_int8` of the exported
            graph).
        calibration: with ``quantize="int8"``, the calibration inputs of static quantization
            (:func:`quantize_onnx_int8`); None: dynamic quantization of the FC layers.

    Returns:
        The serialised ONNX model (also written to ``out`` when given).
    """
    import onnx

    from glissando.weights import weights_config

    if opset < 17:
        raise UserError(f"--opset: ONNX export needs opset >= 17, got {opset}")
    if quantize is not None and quantize not in QUANTIZATIONS:
        raise UserError(f"--quantize: must be one of {', '.join(QUANTIZATIONS)}, got {quantize!r}")
    if calibration is not None and quantize is None:
        raise UserError("calibration: only for quantize='int8' (--quantize int8)")
    config = model.config
    if meta is None:
        meta = weights_config(config, categories or [])
    model.eval()
    graph = InferenceGraph(model).eval()
    # Batch 2 at trace time, so that nothing specialises on a batch of 1.
    example = example_inputs(config, batch=2)
    inputs = onnx_inputs(config)
    outputs = onnx_outputs(config)
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter warns that it is deprecated; the choice is documented above.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=".*will be removed.*")
        # Shape checks in forward() are constant for the traced (fixed) crop size: harmless.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        if dynamo:
            try:
                import onnxscript  # noqa: F401
            except ImportError as err:
                raise UserError(
                    "--dynamo: the torch.export-based ONNX exporter needs the 'onnxscript' "
                    "package, which is not installed; use the default TorchScript exporter"
                ) from err
            batch = torch.export.Dim("batch", min=1)
            program = torch.onnx.export(
                graph,
                example,
                dynamo=True,
                input_names=list(inputs),
                output_names=list(outputs),
                dynamic_shapes=tuple({0: batch} for _ in inputs),
                opset_version=opset,
            )
            program.save(buffer)
        else:
            dynamic = {name: {0: "batch"} for name in inputs + outputs}
            torch.onnx.export(
                graph,
                example,
                buffer,
                dynamo=False,
                input_names=list(inputs),
                output_names=list(outputs),
                dynamic_axes=dynamic,
                opset_version=opset,
                do_constant_folding=True,
            )
    proto = onnx.load_from_string(buffer.getvalue())
    entry = proto.metadata_props.add()
    entry.key = ONNX_METADATA_KEY
    entry.value = json.dumps(meta)
    proto.producer_name = "glissando"
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()
    if quantize == "int8":
        data = quantize_onnx_int8(data, calibration)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(data)
    return data


def verify_onnx(model, model_bytes, batch_sizes=(1, 4), seed: int = 0) -> float:
    """Largest absolute difference between onnxruntime and PyTorch outputs of ``model`` on random
    crops (`example_inputs`, one draw per batch size), every graph input fed (the category too)."""
    import numpy as np

    session = onnx_session(model_bytes)
    names = onnx_inputs(model.config)
    worst = 0.0
    for offset, batch in enumerate(batch_sizes):
        inputs = example_inputs(model.config, batch, seed=seed + offset)
        with torch.inference_mode():
            expected = InferenceGraph(model)(*inputs)
        got = session.run(None, {name: x.numpy() for name, x in zip(names, inputs)})
        for name, e, g in zip(onnx_outputs(model.config), expected, got):
            if g.shape != tuple(e.shape):
                raise UserError(
                    f"ONNX output {name} has shape {g.shape}, expected {tuple(e.shape)}"
                )
            worst = max(worst, float(np.abs(e.numpy() - g).max()))
    return worst


def quantize_onnx_int8(model_bytes: bytes, calibration=None) -> bytes:
    """int8 quantization (onnxruntime) of an exported graph.

    Without ``calibration``: **dynamic** quantization of the fully connected layers. Every
    ``MatMul`` whose weight is a constant becomes a dynamically quantized product: int8 weights
    with one scale per output channel, the activation quantized to uint8 per call (one scale per
    call, over the whole batch: ``DynamicQuantizeLinear``). Everything else (convolutions,
    normalisation, the pose decoding) stays float32.

    With ``calibration``: **static** quantization of the convolutions and the fully connected
    layers (QDQ format; ``QLinearConv`` / ``QLinearMatMul`` once onnxruntime fuses it): int8
    weights per output channel, uint8 activations with fixed scales set by the min / max that
    each layer's input takes over the calibration crops (``CalibrationMethod.MinMax``).
    Normalisation, transposed convolutions, convolutions of fewer than 8 input channels (the
    stem: no faster as int8) and the pose decoding stay float32.

    The metadata is kept and :data:`ONNX_QUANTIZATION_KEY` set to ``"int8"`` (dynamic) or
    ``"int8-static"``.

    Args:
        model_bytes: a serialised model from :func:`export_onnx` (float32).
        calibration: None, or a non-empty sequence of input tuples in `onnx_inputs` order
            (numpy ``image (B, 3, H, W)`` float32, ``K_crop (B, 3, 3)`` float32 [, ``category_id
            (B,)`` int64]): crops like those the model will see (:func:`calibration_inputs`).

    Returns:
        The serialised quantized model.
    """
    import logging
    import tempfile

    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )

    proto = onnx.load_from_string(model_bytes)
    _gemm_as_matmul(proto)
    constants = {init.name for init in proto.graph.initializer}
    fc_layers = [n for n in proto.graph.node if n.op_type == "MatMul" and n.input[1] in constants]
    if not fc_layers:
        raise UserError("int8 quantization: the graph has no fully connected layer to quantize")
    names = [i.name for i in proto.graph.input]
    # The stem's convolution (3 input channels) runs slower as int8 than in float32 (0.6 vs
    # 0.4 ms for the paper config): too few channels for the integer kernels' blocking.
    weights = {init.name: init for init in proto.graph.initializer}
    narrow_convs = [
        n.name
        for n in proto.graph.node
        if n.op_type == "Conv" and n.input[1] in weights and weights[n.input[1]].dims[1] < 8
    ]
    if calibration is not None:
        calibration = list(calibration)
        if not calibration:
            raise UserError("int8 quantization: the calibration set is empty")
        for index, inputs in enumerate(calibration):
            if len(inputs) != len(names):
                raise UserError(
                    f"int8 calibration input {index}: expected {len(names)} arrays "
                    f"({', '.join(names)}), got {len(inputs)}"
                )

    class Crops(CalibrationDataReader):
        def __init__(self):
            self.items = iter(calibration or [])

        def get_next(self):
            inputs = next(self.items, None)
            return None if inputs is None else dict(zip(names, inputs))

    root = logging.getLogger()
    level = root.level
    with tempfile.TemporaryDirectory(prefix="glissando-int8-") as folder:
        source, target = Path(folder) / "float32.onnx", Path(folder) / "int8.onnx"
        onnx.save(proto, source)
        # The quantizer logs a pre-processing hint through the root logger on every call; its
        # shape inference is not needed here (the exported graph carries the shapes it uses).
        root.setLevel(max(level, logging.ERROR))
        try:
            if calibration is None:
                quantize_dynamic(
                    source,
                    target,
                    op_types_to_quantize=["MatMul"],
                    per_channel=True,
                    weight_type=QuantType.QInt8,
                    extra_options={"MatMulConstBOnly": True},
                )
            else:
                quantize_static(
                    source,
                    target,
                    Crops(),
                    quant_format=QuantFormat.QDQ,
                    op_types_to_quantize=["Conv", "MatMul"],
                    per_channel=True,
                    activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                    nodes_to_exclude=narrow_convs,
                    extra_options={"MatMulConstBOnly": True},
                )
        finally:
            root.setLevel(level)
        quantized = onnx.load(target)
    metadata = {entry.key: entry.value for entry in quantized.metadata_props}
    if metadata.get(ONNX_METADATA_KEY) is None:  # keep the config whatever the tool copies
        entry = quantized.metadata_props.add()
        entry.key, entry.value = ONNX_METADATA_KEY, _metadata(proto)[ONNX_METADATA_KEY]
    entry = quantized.metadata_props.add()
    entry.key = ONNX_QUANTIZATION_KEY
    entry.value = "int8" if calibration is None else "int8-static"
    quantized.producer_name = "glissando"
    onnx.checker.check_model(quantized)
    return quantized.SerializeToString()


def calibration_inputs(config, dataset, count: int, seed: int = 0) -> list[tuple]:
    """Inputs for static int8 calibration: ``count`` samples (or all, if fewer) drawn without
    replacement (seeded) from ``dataset`` (samples in the schema of docs/internals.md: crops as
    the model sees them), one crop per tuple, in `onnx_inputs` order."""
    import numpy as np

    if count < 1:
        raise UserError(f"calibration samples: expected at least 1, got {count}")
    if len(dataset) == 0:
        raise UserError("calibration: the dataset has no samples")
    order = np.random.default_rng(seed).permutation(len(dataset))[:count]
    inputs = []
    for index in order:
        sample = dataset[int(index)]
        crop = (
            sample["image"][None].float().numpy(),
            sample["K_crop"][None].float().numpy(),
        )
        if config.category_input:
            crop += (np.array([int(sample["category_id"])], dtype=np.int64),)
        inputs.append(crop)
    return inputs


def _gemm_as_matmul(proto) -> None:
    """Rewrite, in place, every ``Gemm(A, W, bias)`` with a constant ``W`` (the exporter's
    ``nn.Linear`` without a following reshape) as ``MatMul(A, W^T) + bias``: the same values,
    in the form onnxruntime's dynamic quantization handles (it skips ``Gemm``)."""
    from onnx import helper, numpy_helper

    weights = {init.name: init for init in proto.graph.initializer}
    nodes = []
    for node in proto.graph.node:
        attributes = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        plain = (
            node.op_type == "Gemm"
            and node.input[1] in weights
            and attributes.get("alpha", 1.0) == 1.0
            and attributes.get("beta", 1.0) == 1.0
            and not attributes.get("transA", 0)
        )
        if not plain:
            nodes.append(node)
            continue
        weight = numpy_helper.to_array(weights[node.input[1]])
        if attributes.get("transB", 0):
            weight = weight.T
        weight_name = f"{node.input[1]}_in_out"
        proto.graph.initializer.append(numpy_helper.from_array(weight.copy(), weight_name))
        has_bias = len(node.input) > 2 and node.input[2]
        product = f"{node.output[0]}_matmul" if has_bias else node.output[0]
        nodes.append(helper.make_node("MatMul", [node.input[0], weight_name], [product]))
        if has_bias:
            nodes.append(helper.make_node("Add", [product, node.input[2]], [node.output[0]]))
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)
    used = {name for node in proto.graph.node for name in node.input}
    kept = [init for init in proto.graph.initializer if init.name in used]
    del proto.graph.initializer[:]
    proto.graph.initializer.extend(kept)


def _metadata(proto) -> dict[str, str]:
    return {entry.key: entry.value for entry in proto.metadata_props}


def onnx_quantization(session) -> str | None:
    """The quantization of a loaded model (``"int8"``: dynamic, FC layers; ``"int8-static"``:
    convolutions and FC layers), or None for float32."""
    return session.get_modelmeta().custom_metadata_map.get(ONNX_QUANTIZATION_KEY)


def read_onnx_config(session, source: str = "<onnx>") -> tuple[Any, dict]:
    """The ``(GlissandoConfig, meta)`` embedded in an exported model's metadata.

    Args:
        session: an ``onnxruntime.InferenceSession``.
        source: file name for error messages.
    """
    from glissando.model import GlissandoConfig

    metadata = session.get_modelmeta().custom_metadata_map
    if ONNX_METADATA_KEY not in metadata:
        raise UserError(
            f"{source}: ONNX model has no '{ONNX_METADATA_KEY}' metadata; export it with "
            f"`glissando export MODEL --format onnx`"
        )
    try:
        meta = json.loads(metadata[ONNX_METADATA_KEY])
        config = GlissandoConfig.from_dict(meta["model"])
    except (json.JSONDecodeError, KeyError, TypeError, UserError) as err:
        raise UserError(f"{source}: invalid '{ONNX_METADATA_KEY}' metadata ({err})") from err
    inputs = [i.name for i in session.get_inputs()]
    outputs = [o.name for o in session.get_outputs()]
    expected = list(onnx_inputs(config))
    # A model with the category head may lack its output (exported before it was added).
    known_outputs = (list(ONNX_OUTPUTS), list(onnx_outputs(config)))
    if inputs != expected or outputs not in known_outputs:
        raise UserError(
            f"{source}: expected inputs {expected} and outputs {list(onnx_outputs(config))}, "
            f"got {inputs} and {outputs}"
        )
    # The graph's static sizes must be the ones its metadata describes (an edited or mismatched
    # file would otherwise crop at one size and feed another, or decode the wrong cloud).
    height, width = config.image_size
    declared = {
        "input image": (session.get_inputs()[0].shape, [None, 3, height, width]),
        "input K_crop": (session.get_inputs()[1].shape, [None, 3, 3]),
        "output points": (session.get_outputs()[0].shape, [None, config.num_points, 3]),
        "output quaternion": (session.get_outputs()[1].shape, [None, 4]),
    }
    for what, (got, want) in declared.items():
        static = [d if isinstance(d, int) else None for d in got]
        if len(static) != len(want) or any(
            g is not None and w is not None and g != w for g, w in zip(static, want)
        ):
            raise UserError(
                f"{source}: the graph's {what} has shape {list(got)} but its metadata's model "
                f"config implies {['batch' if w is None else w for w in want]}: the file's "
                "metadata does not describe its graph (re-export it with `glissando export`)"
            )
    categories = meta.get("categories") or []
    if config.category_input and len(categories) != config.num_categories:
        raise UserError(
            f"{source}: metadata lists {len(categories)} categories for a model of "
            f"{config.num_categories} (model.num_categories)"
        )
    return config, meta


def onnx_session(model_bytes_or_path, threads: int | None = None):
    """An ``onnxruntime.InferenceSession`` on the CPU, with clear errors naming the file."""
    try:
        import onnxruntime as ort
    except ImportError as err:
        raise UserError(
            "backend 'onnxruntime' needs the onnxruntime package: pip install 'glissando[export]'"
        ) from err
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads is not None:
        options.intra_op_num_threads = threads
    source = model_bytes_or_path
    if isinstance(source, str | Path):
        path = Path(source)
        if not path.is_file():
            raise UserError(f"{path}: ONNX file not found")
        source = str(path)
    try:
        return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own exception types
        name = source if isinstance(source, str) else "<exported model>"
        raise UserError(f"{name}: not a loadable ONNX model ({err})") from err
