"""``glissando app WEIGHTS``: the local web app (Gradio, ``pip install 'glissando[app]'``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    from glissando.app import (
        DEFAULT_HOST,
        DEFAULT_MAX_FILE_SIZE_MB,
        DEFAULT_MAX_SIDE,
        DEFAULT_PORT,
    )

    parser = subparsers.add_parser(
        "app",
        help="local web app: upload an image, see pose, size and 3-D shape, download the files",
        description=(
            "Serve a local page (Gradio) that takes the path of glissando predict for a photo: "
            "upload an image and give the objects by boxes (one x0 y0 x1 y1 per line, typed, or "
            "two clicks on the image for each) or by a mask image. The intrinsics are prefilled "
            "from the photo's EXIF, else a field-of-view guess, as predict without --intrinsics, "
            "and the page names their source (edit them to give your camera's); the category "
            "may be left to the model's category head (the table says predicted); a model "
            "trained on masked crops gets a GrabCut mask from each box (an option as "
            "--box-mask), shown as the masks used. Run shows the overlay, the masks, the 3-D "
            "result and the pose table, and offers the PLY clouds, pose.json and page.html. "
            "Binds 127.0.0.1 (this machine only) unless --host says otherwise. "
            "Needs the [app] extra. See docs/inference.md."
        ),
    )
    parser.add_argument(
        "model", metavar="MODEL", help="weights folder, training checkpoint (.ckpt) or .onnx"
    )
    parser.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"address to bind (default {DEFAULT_HOST}: this machine only; 0.0.0.0 serves the "
        "network, without authentication)",
    )
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (default %(default)s)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for the runs' files (default: a new temporary folder)",
    )
    parser.add_argument(
        "--max-file-size-mb",
        type=float,
        default=DEFAULT_MAX_FILE_SIZE_MB,
        help="largest upload accepted, megabytes (default %(default)s)",
    )
    parser.add_argument(
        "--max-side",
        type=int,
        default=DEFAULT_MAX_SIDE,
        help="largest image side accepted, pixels (default %(default)s)",
    )
    parser.add_argument(
        "--backend", choices=("torch", "onnxruntime"), default="torch", help="inference engine"
    )
    parser.add_argument("--device", default="cpu", help="torch device (torch backend)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import tempfile

    from glissando.app import serve
    from glissando.errors import UserError
    from glissando.predict import Predictor

    if not 0 < args.port < 65536:
        raise UserError(f"--port: must be in 1..65535, got {args.port}")
    out = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="glissando-app-"))
    out.mkdir(parents=True, exist_ok=True)
    predictor = Predictor.from_pretrained(args.model, backend=args.backend, device=args.device)
    print(f"glissando app: files of each run go to {out}")
    serve(
        predictor,
        out,
        host=args.host,
        port=args.port,
        max_file_size_mb=args.max_file_size_mb,
        max_side=args.max_side,
    )
    return 0
