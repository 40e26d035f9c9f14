"""The evaluation report as one interactive, self-contained HTML page (``report.html`` of
``glissando evaluate``), built from the per-object records: ``report.md``'s tables and figures,
the qualitative samples' prediction and ground truth side by side in 3-D (canonical frame and
camera frame), and per-category error distributions.

Like the prediction pages of :mod:`glissando.pages` (whose building blocks it uses), the page
inlines plotly's JavaScript and its images, so it opens from disk with no network access.
"""

from __future__ import annotations

import base64
import html
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glissando.pages import (
    PLOTLY_CONFIG,
    figure_div,
    html_document,
    json_script,
    plotly_graph_objects,
    png_data_uri,
    rgb_strings,
)

_GT_COLOR = "rgb(120,120,120)"
# Each 3-D sample of the page is drawn when it nears the viewport: a page of a dozen WebGL
# scenes would otherwise take many seconds to open on a CPU-only browser.
_LAZY_SCRIPT = """<script>(function () {
  var config = %s;
  function draw(el) {
    var spec = JSON.parse(document.getElementById(el.dataset.figure).textContent);
    Plotly.newPlot(el, spec.data, spec.layout, config);
  }
  var boxes = document.querySelectorAll("[data-figure]");
  if (!("IntersectionObserver" in window)) { boxes.forEach(draw); return; }
  var observer = new IntersectionObserver(function (entries) {
    entries.forEach(function (entry) {
      if (entry.isIntersecting) { observer.unobserve(entry.target); draw(entry.target); }
    });
  }, {rootMargin: "200px"});
  boxes.forEach(function (el) { observer.observe(el); });
})();</script>"""

#: Per-object errors plotted per category: (record key, axis title).
ERROR_PLOTS = (
    ("chamfer_x1000", "Chamfer x1000"),
    ("rot_err_deg", "rotation error (deg)"),
    ("trans_err_cm", "translation error (cm)"),
    ("scale_err_pct", "scale error (%)"),
)


def _markdown_html(markdown_text: str, base: Path) -> str:
    """``report.md`` as HTML, its local figure files inlined as ``data:`` URIs."""
    import markdown

    text = markdown.markdown(markdown_text, extensions=["tables"])

    def inline(match: re.Match) -> str:
        source = match.group(1)
        file = base / source
        if source.startswith("data:") or not file.is_file():
            return match.group(0)
        kind = "png" if file.suffix.lower() == ".png" else file.suffix.lower().lstrip(".")
        data = base64.b64encode(file.read_bytes()).decode("ascii")
        return f'src="data:image/{kind};base64,{data}"'

    return re.sub(r'src="([^"]+)"', inline, text)


def error_figure(records: Sequence[Mapping[str, Any]], categories: Sequence[str]) -> Any | None:
    """Per-category box plots (every object shown as a point) of the per-object errors in
    :data:`ERROR_PLOTS` that the records have; None when they have none."""
    from plotly.colors import qualitative
    from plotly.subplots import make_subplots

    go = plotly_graph_objects()
    palette = qualitative.Plotly
    present = [(k, t) for k, t in ERROR_PLOTS if any(k in r for r in records)]
    if not present:
        return None
    columns = 2
    rows = (len(present) + 1) // columns
    fig = make_subplots(rows=rows, cols=columns, subplot_titles=[t for _, t in present])
    for i, (key, axis_title) in enumerate(present):
        row, col = i // columns + 1, i % columns + 1
        for index, category in enumerate(categories):
            color = palette[index % len(palette)]  # one colour per category in every panel
            values = [
                float(r[key])
                for r in records
                if r["category"] == category and key in r and np.isfinite(r[key])
            ]
            if not values:
                continue
            fig.add_trace(
                go.Box(
                    y=values,
                    name=category,
                    boxpoints="all",
                    jitter=0.4,
                    pointpos=0,
                    marker=dict(size=3, color=color),
                    line=dict(color=color),
                    showlegend=False,
                    hovertemplate=f"{category}: %{{y:.2f}}<extra>{axis_title}</extra>",
                ),
                row=row,
                col=col,
            )
        fig.update_yaxes(title_text=axis_title, row=row, col=col)
    fig.update_layout(height=380 * rows, margin=dict(l=60, r=20, t=50, b=40))
    return fig


def _sample_figure(record: Mapping[str, Any]) -> Any:
    """One qualitative sample: its input crop, ground truth and prediction side by side in the
    canonical frame, and both posed in the camera frame (ground truth grey)."""
    from plotly.subplots import make_subplots

    from glissando.evaluation.figures import to_uint8_image
    from glissando.viz import nocs_colors

    go = plotly_graph_objects()
    fig = make_subplots(
        rows=1,
        cols=3,
        column_widths=[0.22, 0.39, 0.39],
        specs=[[{"type": "xy"}, {"type": "scene"}, {"type": "scene"}]],
        subplot_titles=[
            "input crop",
            "canonical frame: ground truth | prediction",
            "camera frame (m): ground truth (grey), prediction",
        ],
    )
    crop = to_uint8_image(record["image"])
    fig.add_trace(go.Image(source=png_data_uri(crop), name="crop"), row=1, col=1)
    gt = np.asarray(record["points"], dtype=np.float64)
    pred = np.asarray(record["pred_points"], dtype=np.float64)
    # Side by side: the ground truth 0.6 left of the origin, the prediction 0.6 right (the
    # canonical clouds fit in [-0.5, 0.5]^3).
    offset = np.array([0.6, 0.0, 0.0])
    for points, shift, name in ((gt, -offset, "ground truth"), (pred, offset, "prediction")):
        moved = points + shift
        fig.add_trace(
            go.Scatter3d(
                x=moved[:, 0],
                y=moved[:, 1],
                z=moved[:, 2],
                mode="markers",
                marker=dict(size=2, color=rgb_strings(nocs_colors(points))),
                name=f"{name} (canonical)",
                showlegend=False,
                hovertemplate=f"{name}<extra></extra>",
            ),
            row=1,
            col=2,
        )
    posed = (
        ("ground truth", gt, record["R"], record["t"], record["s"], _GT_COLOR),
        ("prediction", pred, record["R_pred"], record["t_pred"], record["s_pred"], None),
    )
    for name, points, R, t, s, color in posed:
        camera = float(s) * points @ np.asarray(R, dtype=np.float64).T + np.asarray(t)
        colors = color if color is not None else rgb_strings(nocs_colors(points))
        fig.add_trace(
            go.Scatter3d(
                x=camera[:, 0],
                y=camera[:, 1],
                z=camera[:, 2],
                mode="markers",
                marker=dict(size=2, color=colors),
                name=name,
                showlegend=False,
                hovertemplate=f"{name}: x %{{x:.3f}}, y %{{y:.3f}}, z %{{z:.3f}} m<extra></extra>",
            ),
            row=1,
            col=3,
        )
    view = dict(up=dict(x=0, y=-1, z=0), eye=dict(x=0.3, y=-0.5, z=-1.7))
    fig.update_layout(
        scene=dict(aspectmode="data", camera=view),
        scene2=dict(aspectmode="data", camera=view),
        margin=dict(l=10, r=10, t=40, b=10),
        title=None,
    )
    fig.update_xaxes(visible=False, row=1, col=1)
    fig.update_yaxes(visible=False, scaleanchor="x", row=1, col=1)
    return fig


def _sample_caption(record: Mapping[str, Any]) -> str:
    parts = [str(record["category"])]
    for key, text, digits in (
        ("chamfer_x1000", "Chamfer x1000", 2),
        ("rot_err_deg", "rotation error (deg)", 1),
        ("trans_err_cm", "translation error (cm)", 1),
        ("scale_err_pct", "scale error (%)", 1),
    ):
        if key in record:
            parts.append(f"{text} {float(record[key]):.{digits}f}")
    return ", ".join(parts)


def report_page(
    report_md: str | Path,
    records: Sequence[Mapping[str, Any]],
    categories: Sequence[str],
    samples: Sequence[Mapping[str, Any]] = (),
    title: str = "Glissando evaluation",
) -> str:
    """The evaluation report as one self-contained HTML page.

    Args:
        report_md: ``report.md`` (its tables and figures, which are inlined).
        records: per-object evaluation records (:func:`glissando.evaluation.records.
            object_metrics` adds the errors): ``category`` and any of :data:`ERROR_PLOTS`.
        categories: the categories in table order.
        samples: qualitative records, each with ``image (3, h, w)`` float, ground truth
            ``points``, ``R``, ``t``, ``s`` and prediction ``pred_points``, ``R_pred``,
            ``t_pred``, ``s_pred``; those without points are skipped.
        title: page title.
    """
    from plotly.offline import get_plotlyjs

    report_md = Path(report_md)
    parts = [_markdown_html(report_md.read_text(encoding="utf-8"), report_md.parent)]
    drawn = [r for r in samples if "points" in r and "pred_points" in r and "image" in r]
    errors = error_figure(records, categories)
    if errors is not None or drawn:
        parts.insert(0, f"<script>{get_plotlyjs()}</script>")
    if errors is not None:
        parts.append(
            '<h2>Per-category errors (interactive)</h2><p class="note">Every evaluated object '
            "is a point; boxes show the quartiles per category.</p>"
            f'<div style="height:{errors.layout.height}px">'
            f"{figure_div(errors, 'glissando-errors', include_js=False)}</div>"
        )
    if drawn:
        parts.append(
            '<h2>Qualitative samples in 3-D (interactive)</h2><p class="note">Ground truth and '
            "prediction side by side in the canonical frame (NOCS colours; ground truth left), "
            "and both posed in the camera frame (ground truth grey, prediction in NOCS colours). "
            "Drag to rotate, scroll to zoom. Each sample is drawn when it scrolls into view.</p>"
        )
        for i, record in enumerate(drawn):
            key = f"glissando-sample-{i}"
            parts.append(
                f"<h3>{i + 1}. {html.escape(_sample_caption(record))}</h3>"
                f'<div class="sample" id="{key}" data-figure="{key}-figure"></div>'
                + json_script(f"{key}-figure", json.loads(_sample_figure(record).to_json()))
            )
        parts.append(_LAZY_SCRIPT % json.dumps(PLOTLY_CONFIG))
    return html_document(title, "\n".join(parts))


def write_report_page(
    path: str | Path,
    report_md: str | Path,
    records: Sequence[Mapping[str, Any]],
    categories: Sequence[str],
    samples: Sequence[Mapping[str, Any]] = (),
) -> Path:
    """Write :func:`report_page` to ``path`` (complete or absent: temporary name, then rename)."""
    path = Path(path)
    text = report_page(report_md, records, categories, samples)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text, encoding="utf-8")
    partial.replace(path)
    return path
