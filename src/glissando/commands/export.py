"""``glissando export``: training checkpoint -> safetensors weights folder, or -> ONNX.

- ``--format safetensors --out DIR``: ``DIR/model.safetensors`` + ``DIR/config.json`` (no pickle).
- ``--format onnx --out model.onnx``: the inference graph (crop + ``K_crop`` -> points, quaternion
  xyzw, translation m, scale m) with a dynamic batch axis, checked against PyTorch after export;
  ``--quantize int8`` stores its fully connected layers as int8 (onnxruntime dynamic quantization);
  with ``--calibration ROOT --calibration-split SPLIT`` also its convolutions (static
  quantization, activation ranges from crops of that dataset split: faster on CPU).
See docs/inference.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from glissando.errors import UserError

#: The post-export check warns above the first and fails above the second |ONNX - PyTorch|
#: difference (an export bug gives errors of order 1; float32 rounding of a poorly conditioned
#: network, e.g. GroupNorm over 2 channels, can reach 1e-4 on random inputs).
VERIFY_WARN = 1e-4
VERIFY_TOLERANCE = 1e-3


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "export",
        help="convert a checkpoint to safetensors weights or export ONNX",
        description=(
            "Convert a training checkpoint (or a weights folder) into a safetensors weights "
            "folder, or export the inference graph to ONNX for onnxruntime."
        ),
    )
    parser.add_argument(
        "model", metavar="MODEL", help="training checkpoint (.ckpt) or weights folder"
    )
    parser.add_argument("--format", choices=("safetensors", "onnx"), required=True)
    parser.add_argument(
        "--out", type=Path, required=True, help="output folder (safetensors) or .onnx file"
    )
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17)")
    parser.add_argument(
        "--dynamo",
        action="store_true",
        help="use the torch.export-based ONNX exporter (needs onnxscript) instead of TorchScript",
    )
    parser.add_argument(
        "--quantize",
        choices=("int8",),
        default=None,
        help="ONNX only: int8 dynamic quantization of the fully connected layers (onnxruntime; "
        "faster on CPU at batch 1, slightly less accurate: docs/inference.md); with "
        "--calibration also the convolutions (static quantization, faster still)",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        metavar="ROOT",
        help="with --quantize int8: static int8 quantization of the convolutions and the FC "
        "layers, activation ranges calibrated on crops of this dataset root (faster than the "
        "dynamic default; needs --calibration-split)",
    )
    parser.add_argument(
        "--calibration-split", metavar="SPLIT", help="split of --calibration (e.g. camera_train)"
    )
    parser.add_argument(
        "--calibration-dataset",
        default="nocs",
        metavar="NAME",
        help="dataset format of --calibration: nocs (default), pix3d or objectron",
    )
    parser.add_argument(
        "--calibration-samples",
        type=int,
        default=128,
        metavar="N",
        help="crops drawn (seeded) from the calibration split (default 128)",
    )
    parser.add_argument(
        "--no-verify", action="store_true", help="skip the ONNX vs PyTorch check after export"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from glissando.weights import load_model, save_pretrained

    model, meta = load_model(args.model)
    if args.quantize is not None and args.format != "onnx":
        raise UserError("--quantize: only for --format onnx")
    if args.calibration is not None and args.quantize is None:
        raise UserError("--calibration: only with --quantize int8")
    if (args.calibration is None) != (args.calibration_split is None):
        raise UserError("--calibration and --calibration-split go together")
    if args.calibration_samples < 1:
        raise UserError(f"--calibration-samples: expected >= 1, got {args.calibration_samples}")
    if args.format == "safetensors":
        if args.out.suffix == ".onnx" or args.out.is_file():
            raise UserError(f"--out: {args.out} must be a folder for --format safetensors")
        save_pretrained(model, args.out, meta["categories"])
        print(f"wrote {args.out}/model.safetensors and {args.out}/config.json")
        return 0
    from glissando.export import export_onnx, verify_onnx
    from glissando.outputs import atomic_write_bytes, output_file

    if args.out.suffix != ".onnx":
        raise UserError(f"--out: {args.out} must be a .onnx file for --format onnx")
    output_file(args.out, "--out")
    calibration = None
    if args.calibration is not None:
        calibration = _calibration_inputs(model.config, args)
    data = export_onnx(model, None, meta=meta, opset=args.opset, dynamo=args.dynamo)
    quantized = None
    if args.quantize == "int8":
        from glissando.export import quantize_onnx_int8

        quantized = quantize_onnx_int8(data, calibration)
    if not args.no_verify:
        # The float32 graph against PyTorch (an export bug gives errors of order 1) ...
        worst = verify_onnx(model, data)
        print(f"check: max |onnxruntime - pytorch| = {worst:.2e} on random crops (batch 1 and 4)")
        if worst > VERIFY_WARN:
            print(f"warning: difference above {VERIFY_WARN:g} (float32 rounding?)", file=sys.stderr)
        if worst > VERIFY_TOLERANCE:
            raise UserError(
                f"{args.out}: ONNX outputs differ from PyTorch by {worst:.2e} "
                f"(> {VERIFY_TOLERANCE:g})"
            )
        if quantized is not None:
            # ... and the int8 graph's deviation from it (the quantization's own cost).
            deviation = verify_onnx(model, quantized)
            print(
                f"int8: max |int8 - pytorch| = {deviation:.2e} on the same crops (the "
                "quantization's cost; accuracy on test data: benchmarks/bench_predict.py)"
            )
    final = quantized if quantized is not None else data
    atomic_write_bytes(args.out, final)  # never a half-written model under the final name
    label = ""
    if quantized is not None:
        label = ", int8 FC weights" if calibration is None else ", static int8 conv + FC"
    print(f"wrote {args.out} ({len(final) / 1e6:.1f} MB, opset {args.opset}{label})")
    return 0


def _calibration_inputs(config, args: argparse.Namespace) -> list[tuple]:
    """The static int8 calibration crops of ``--calibration`` (the model's crop size and input
    convention; no shapes read)."""
    from glissando.data.options import DatasetOptions
    from glissando.data.registry import build_dataset
    from glissando.export import calibration_inputs

    options = DatasetOptions(
        image_size=tuple(config.image_size),
        num_points=0,
        mask_background=bool(config.input_masked),
    )
    dataset = build_dataset(
        args.calibration_dataset, args.calibration, args.calibration_split, options
    )
    inputs = calibration_inputs(config, dataset, args.calibration_samples)
    print(
        f"calibration: {len(inputs)} crops of {args.calibration} ({args.calibration_dataset}, "
        f"{args.calibration_split})"
    )
    return inputs
