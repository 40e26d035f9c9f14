"""Interactive, self-contained HTML pages: a prediction page per image (the evaluation report's
page, built from the same blocks: :mod:`glissando.evaluation.pages`).

Every page inlines plotly's bundled JavaScript (``include_plotlyjs=True``) and its images as
``data:`` URIs, so it opens from disk in any browser with no network access and fetches nothing.

- :func:`prediction_page` / :func:`write_prediction_page` (``glissando predict --html``): the input
  image with each object's projected cloud, 3-D box and axes drawn over it (2-D, zoomable, legend
  toggles per object), a rotatable 3-D view of the posed clouds in the camera frame with the
  camera frustum, and a table per object (category, quaternion ``xyzw``, ``t`` in metres, scale
  and metric size).

The figure builders (:func:`overlay_figure`, :func:`camera_scene_figure`) are shared with the
local web app (:mod:`glissando.app`), and the page's building blocks (:func:`html_document`,
:func:`figure_div`, :func:`json_script`, :func:`png_data_uri`, :func:`rgb_strings`) with the
evaluation report page (:mod:`glissando.evaluation.pages`).

Conventions (``docs/conventions.md``): OpenCV camera frame in metres (x right, y down, z
forward), pixel centres at integer coordinates, pose ``x_cam = s * R @ x_can + t``, NOCS
canonical frame, quaternions ``xyzw``. The 3-D box of an object is the origin-centred canonical
box that just holds its points (extents ``2 max |x_can|`` per axis), as in
:func:`glissando.viz.draw_overlay`; segments with an end behind the camera (depth below 1 mm) are
left out of the 2-D overlay.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "overlay_figure",
    "camera_scene_figure",
    "object_table_html",
    "prediction_page",
    "write_prediction_page",
    "OVERLAY_DIV_ID",
    "SCENE_DIV_ID",
]

#: ``id`` of the 2-D overlay's and of the 3-D view's ``<div>`` in a prediction page.
OVERLAY_DIV_ID = "glissando-overlay"
SCENE_DIV_ID = "glissando-scene"
#: ``id`` of the ``<script type="application/json">`` holding every object's pose dict.
PREDICTIONS_JSON_ID = "glissando-predictions"

PLOTLY_CONFIG = {"displaylogo": False, "responsive": True, "scrollZoom": True}
_BOX_COLOR = "rgb(255,220,0)"
_AXIS_COLORS = ("rgb(230,30,30)", "rgb(30,200,30)", "rgb(40,90,255)")  # x, y, z as in viz
_NEAR_PLANE_M = 1e-3
# Figures are drawn as their <div> is parsed; once the layout is final, fit them to their boxes.
_RESIZE_SCRIPT = (
    "<script>window.addEventListener('load', function () {"
    " document.querySelectorAll('.js-plotly-plot').forEach(function (el) {"
    " Plotly.Plots.resize(el); }); });</script>"
)
_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.2em; color: #222; }
h1 { font-size: 1.35em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
.row { display: grid; grid-template-columns: 1fr 1fr; gap: 1em; }
@media (max-width: 900px) { .row { grid-template-columns: 1fr; } }
.panel { height: 560px; min-width: 0; border: 1px solid #ddd; overflow: hidden; }
table { border-collapse: collapse; margin: 0.6em 0 1.2em; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
thead th { background: #f3f3f3; }
code { background: #f6f6f6; padding: 0 0.2em; }
.note { color: #555; font-size: 0.9em; max-width: 60em; }
.sample { border: 1px solid #ddd; margin-bottom: 1em; height: 420px; }
img { max-width: 100%; }
"""


# ------------------------------------------------------------------------------------------------
# small helpers


def plotly_graph_objects():
    import plotly.graph_objects as go

    return go


def rgb_strings(colors: np.ndarray) -> list[str]:
    return [f"rgb({r},{g},{b})" for r, g, b in np.asarray(colors, dtype=np.uint8).tolist()]


def png_data_uri(image_u8: np.ndarray) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image_u8)).save(buffer, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _as_image_u8(image) -> np.ndarray:
    """Any image :func:`glissando.predict_inputs.load_image` reads (uint8 arrays kept) -> (H, W,
    3) u8."""
    array = image if isinstance(image, np.ndarray) else None
    if array is not None and array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3:
        return array
    from glissando.predict_inputs import load_image

    return np.round(load_image(image) * 255.0).astype(np.uint8)


def _box_extents(points_can: np.ndarray) -> np.ndarray:
    """Canonical box of the overlay: origin-centred, just holding the points (as draw_overlay)."""
    points_can = np.asarray(points_can, dtype=np.float64)
    return 2.0 * np.abs(points_can).max(axis=0) if len(points_can) else np.ones(3)


def _segments_camera(prediction) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """The object's 12 box edges and 3 axes as camera-frame segments with their colours."""
    from glissando.viz import BOX_EDGES, box_corners

    R = np.asarray(prediction.R, dtype=np.float64)
    t = np.asarray(prediction.t, dtype=np.float64)
    s = float(prediction.s)
    extents = _box_extents(prediction.points_canonical)
    corners = s * box_corners(extents) @ R.T + t
    segments = [(corners[i], corners[j], _BOX_COLOR) for i, j in BOX_EDGES]
    for axis in range(3):
        tip = np.zeros(3)
        tip[axis] = 0.5 * extents[axis]
        segments.append((t, s * R @ tip + t, _AXIS_COLORS[axis]))
    return segments


def _polyline(segments: Sequence[tuple[np.ndarray, np.ndarray]], dims: int) -> list[list]:
    """Coordinates of segments joined into one plotly line trace (None breaks the line)."""
    coords: list[list] = [[] for _ in range(dims)]
    for a, b in segments:
        for d in range(dims):
            coords[d] += [float(a[d]), float(b[d]), None]
    return coords


def _object_label(prediction) -> str:
    name = prediction.category if prediction.category is not None else "object"
    return f"{prediction.index}: {name}"


# ------------------------------------------------------------------------------------------------
# figures


def overlay_figure(image, K, predictions: Sequence) -> Any:
    """The image with every object's projected cloud, 3-D box and axes drawn over it.

    Args:
        image: the full image, (H, W, 3) uint8 or anything
            :func:`glissando.predict_inputs.load_image` reads.
        K: (3, 3) or (fx, fy, cx, cy) intrinsics of ``image`` (pixels, centres at integers).
        predictions: :class:`glissando.predict.ObjectPrediction` objects of this image.

    Returns:
        A ``plotly.graph_objects.Figure``: the image as a layout-free ``Image`` trace (pixel
        ``(u, v)`` centred on data coordinates ``(u, v)``, v down), then per object a marker
        trace of its visible projected points (NOCS colours) and a line trace of its box (yellow)
        and axes (x red, y green, z blue), grouped in the legend.
    """
    from glissando import geometry
    from glissando.predict_inputs import check_intrinsics
    from glissando.viz import nocs_colors

    go = plotly_graph_objects()
    image_u8 = _as_image_u8(image)
    K = check_intrinsics(K)
    height, width = image_u8.shape[:2]
    fig = go.Figure()
    fig.add_trace(go.Image(source=png_data_uri(image_u8), x0=0, dx=1, y0=0, dy=1, name="image"))
    for prediction in predictions:
        label = _object_label(prediction)
        points = np.asarray(prediction.points_camera, dtype=np.float64)
        in_front = points[:, 2] > _NEAR_PLANE_M
        uv = geometry.project_points(points[in_front], K)
        colors = nocs_colors(np.asarray(prediction.points_canonical)[in_front])
        fig.add_trace(
            go.Scatter(
                x=uv[:, 0],
                y=uv[:, 1],
                mode="markers",
                marker=dict(size=3, color=rgb_strings(colors)),
                name=label,
                legendgroup=str(prediction.index),
                hovertemplate="u %{x:.1f}, v %{y:.1f}<extra>" + html.escape(label) + "</extra>",
            )
        )
        for color in (_BOX_COLOR, *_AXIS_COLORS):
            pairs = [
                geometry.project_points(np.stack([a, b]), K)
                for a, b, c in _segments_camera(prediction)
                if c == color and a[2] > _NEAR_PLANE_M and b[2] > _NEAR_PLANE_M
            ]
            if not pairs:
                continue
            x, y = _polyline(pairs, 2)
            fig.add_trace(
                go.Scatter(
                    x=x,
                    y=y,
                    mode="lines",
                    line=dict(color=color, width=2),
                    legendgroup=str(prediction.index),
                    showlegend=False,
                    hoverinfo="skip",
                )
            )
    fig.update_xaxes(range=[-0.5, width - 0.5], showgrid=False, zeroline=False, title="u (px)")
    fig.update_yaxes(
        range=[height - 0.5, -0.5],
        showgrid=False,
        zeroline=False,
        scaleanchor="x",
        scaleratio=1,
        title="v (px)",
    )
    fig.update_layout(
        title="image, projected clouds and 3-D boxes",
        margin=dict(l=50, r=10, t=40, b=40),
        legend=dict(title="object"),
        plot_bgcolor="white",
    )
    return fig


def _frustum_segments(K: np.ndarray, image_hw: tuple[int, int], depth: float) -> list:
    """Camera frustum: apex at the origin to the image corners' rays at ``depth`` metres."""
    height, width = image_hw
    corners_px = np.array(
        [[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]]
    )
    rays = np.linalg.solve(K, np.concatenate([corners_px, np.ones((4, 1))], axis=1).T).T
    far = depth * rays / rays[:, 2:3]
    origin = np.zeros(3)
    return [(origin, c) for c in far] + [(far[i], far[(i + 1) % 4]) for i in range(4)]


def camera_scene_figure(K, image_hw: tuple[int, int], predictions: Sequence) -> Any:
    """A rotatable 3-D view of the posed clouds in the camera frame, with the camera frustum.

    Args:
        K: intrinsics of the image (pixels).
        image_hw: ``(H, W)`` of the image, for the frustum.
        predictions: :class:`glissando.predict.ObjectPrediction` objects.

    Returns:
        A ``plotly.graph_objects.Figure`` with one 3-D scene (metres, equal axis scales), viewed
        initially from behind the camera with y down, as the image shows it: per object its
        ``points_camera`` (NOCS colours) and box and axes lines; the frustum reaches the farthest
        object's depth (1 m without objects).
    """
    from glissando.predict_inputs import check_intrinsics
    from glissando.viz import nocs_colors

    go = plotly_graph_objects()
    K = check_intrinsics(K)
    fig = go.Figure()
    depths = [float(np.max(p.points_camera[:, 2])) for p in predictions if len(p.points_camera)]
    depth = max([d for d in depths if d > 0], default=1.0) * 1.05
    x, y, z = _polyline(_frustum_segments(K, image_hw, depth), 3)
    fig.add_trace(
        go.Scatter3d(
            x=x, y=y, z=z, mode="lines", line=dict(color="rgb(90,90,90)", width=2), name="camera"
        )
    )
    for prediction in predictions:
        label = _object_label(prediction)
        points = np.asarray(prediction.points_camera, dtype=np.float64)
        fig.add_trace(
            go.Scatter3d(
                x=points[:, 0],
                y=points[:, 1],
                z=points[:, 2],
                mode="markers",
                marker=dict(size=2, color=rgb_strings(nocs_colors(prediction.points_canonical))),
                name=label,
                legendgroup=str(prediction.index),
                hovertemplate="x %{x:.3f}, y %{y:.3f}, z %{z:.3f} m<extra>"
                + html.escape(label)
                + "</extra>",
            )
        )
        for color in (_BOX_COLOR, *_AXIS_COLORS):
            pairs = [(a, b) for a, b, c in _segments_camera(prediction) if c == color]
            x, y, z = _polyline(pairs, 3)
            fig.add_trace(
                go.Scatter3d(
                    x=x,
                    y=y,
                    z=z,
                    mode="lines",
                    line=dict(color=color, width=4),
                    legendgroup=str(prediction.index),
                    showlegend=False,
                    hoverinfo="skip",
                )
            )
    fig.update_layout(
        title="camera frame (m), camera frustum",
        margin=dict(l=0, r=0, t=40, b=0),
        legend=dict(title="object"),
        scene=dict(
            aspectmode="data",
            xaxis_title="x (m)",
            yaxis_title="y (m)",
            zaxis_title="z (m)",
            # From behind and beside the camera, y down: the frustum and the depths both show.
            camera=dict(up=dict(x=0, y=-1, z=0), eye=dict(x=1.2, y=-0.8, z=-1.0)),
        ),
    )
    return fig


# ------------------------------------------------------------------------------------------------
# prediction page


def _fmt(values, digits: int) -> str:
    return ", ".join(f"{float(v):.{digits}f}" for v in np.asarray(values).reshape(-1))


def object_table_html(predictions: Sequence) -> str:
    """An HTML table, one row per object: category (with ``predicted, p = ...`` where the model's
    category head named it), score, quaternion ``xyzw``, ``t`` (m), scale ``s`` (m, tight-box
    diagonal), metric size (m, ``s`` times the canonical cloud's extents)."""
    header = (
        "<tr><th>object</th><th>category</th><th>score</th><th>quaternion (x, y, z, w)</th>"
        "<th>t (m)</th><th>s: box diagonal (m)</th><th>size x &times; y &times; z (m)</th>"
        "<th>points</th></tr>"
    )
    rows = []
    for p in predictions:
        points = np.asarray(p.points_canonical, dtype=np.float64)
        size = float(p.s) * (points.max(axis=0) - points.min(axis=0))
        category = "-" if p.category is None else p.category
        if p.category_id is not None:
            category += f" (id {p.category_id})"
        if p.category_source == "predicted":
            category += f", predicted (p = {p.category_probability:.2f})"
        score = "-" if p.score is None else f"{p.score:.3f}"
        rows.append(
            f"<tr><td>{p.index}</td><td>{html.escape(category)}</td><td>{score}</td>"
            f"<td>{_fmt(p.quaternion, 4)}</td><td>{_fmt(p.t, 3)}</td><td>{float(p.s):.3f}</td>"
            f"<td>{' &times; '.join(f'{v:.3f}' for v in size)}</td><td>{len(points)}</td></tr>"
        )
    return (
        '<table class="objects"><thead>'
        + header
        + "</thead><tbody>"
        + "".join(rows)
        + "</tbody></table>"
    )


def figure_div(fig, div_id: str, include_js: bool) -> str:
    return fig.to_html(
        full_html=False,
        include_plotlyjs=include_js,
        div_id=div_id,
        config=PLOTLY_CONFIG,
        default_height="100%",
    )


def html_document(title: str, body: str) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title>"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<style>{_STYLE}</style></head><body>\n{body}\n{_RESIZE_SCRIPT}\n</body></html>\n"
    )


def json_script(element_id: str, payload: Any) -> str:
    text = json.dumps(payload).replace("</", "<\\/")  # cannot close the script element
    return f'<script type="application/json" id="{element_id}">{text}</script>'


def prediction_page(
    image,
    K,
    predictions: Sequence,
    title: str = "Glissando prediction",
    intrinsics_source: str | None = None,
) -> str:
    """One self-contained HTML page for one image's predictions (see the module docstring).

    Args:
        image: the full image (what :func:`glissando.predict_inputs.load_image` reads, or (H, W, 3)
            uint8).
        K: its intrinsics, (3, 3) or (fx, fy, cx, cy) in pixels.
        predictions: the image's :class:`glissando.predict.ObjectPrediction` objects (from
            :meth:`glissando.Predictor.predict`).
        title: page title.
        intrinsics_source: where ``K`` came from, shown beside it (``"given"``, ``"exif: ..."``,
            ``"guess: ..."``; :class:`glissando.predict_camera.CameraIntrinsics`), or None.

    Returns:
        The HTML text. The page embeds plotly's JavaScript and the image, fetches nothing, and
        holds every object's ``pose_dict()`` in ``<script id="glissando-predictions">``.
    """
    from glissando.predict_inputs import check_intrinsics

    image_u8 = _as_image_u8(image)
    K = check_intrinsics(K)
    height, width = image_u8.shape[:2]
    overlay = figure_div(overlay_figure(image_u8, K, predictions), OVERLAY_DIV_ID, True)
    scene = figure_div(
        camera_scene_figure(K, (height, width), predictions), SCENE_DIV_ID, include_js=False
    )
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    source = "" if intrinsics_source is None else f" ({html.escape(intrinsics_source)})"
    body = (
        f"<h1>{html.escape(title)}</h1>"
        f'<p class="note">{width} &times; {height} image, intrinsics fx {fx:.2f}, fy {fy:.2f}, '
        f"cx {cx:.2f}, cy {cy:.2f} px{source}; {len(predictions)} object(s). Pose "
        "<code>x_cam = s R x_can + t</code>, OpenCV camera frame (x right, y down, z forward), "
        "metres; canonical frame NOCS (box centred, diagonal 1). Points are coloured by their "
        "canonical coordinates (x red, y green, z blue); the box is yellow, the object axes "
        "red / green / blue. Drag to rotate the 3-D view, scroll to zoom; click a legend entry to "
        "hide an object.</p>"
        f'<div class="row"><div class="panel">{overlay}</div>'
        f'<div class="panel">{scene}</div></div>'
        "<h2>Objects</h2>"
        + object_table_html(predictions)
        + json_script(PREDICTIONS_JSON_ID, [p.pose_dict() for p in predictions])
    )
    return html_document(title, body)


def write_prediction_page(
    path: str | Path,
    image,
    K,
    predictions: Sequence,
    title: str = "Glissando prediction",
    intrinsics_source: str | None = None,
) -> Path:
    """Write :func:`prediction_page` to ``path`` (folders created); returns the path.

    The file is written under a temporary name and renamed, so a page is complete or absent.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = prediction_page(image, K, predictions, title=title, intrinsics_source=intrinsics_source)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text, encoding="utf-8")
    partial.replace(path)
    return path
