"""Headless rendering of synthetic scenes: colour, float NOCS, depth and instance id in one pass.

Two renderers sit behind one interface (:class:`Renderer.render` ``(SceneSpec) -> RenderOutput``,
:mod:`glissando.synth.scene`), each in its own module (:mod:`~glissando.synth.render_gl`,
:mod:`~glissando.synth.render_embree`); :func:`create_renderer` picks one:

- :class:`GLRenderer`: ``moderngl`` with a standalone EGL context (Mesa llvmpipe on CPU machines,
  the vendor driver on GPU machines). One draw pass into three colour attachments (8-bit colour
  with the instance id in alpha, float32 NOCS with the triangle index in alpha, float32
  camera-space z); anti-aliasing off.
- :class:`EmbreeRenderer`: ``embreex`` ray casting, one ray per pixel through the pixel centre,
  attributes interpolated barycentrically at the hit. It is the fallback where EGL is missing and
  the oracle of the tests.

Both produce the same masks (up to a handful of silhouette pixels where depth-buffer and ray
ties break differently) and the same depth and NOCS to float32 precision, because both compute
the *same quantities*: depth is the camera-space z of the surface point (interpolated from the
vertices' camera z, never read from the GL depth buffer), NOCS is the interpolated per-vertex
canonical coordinate. Colour uses one shading model written twice (GLSL and numpy).

Projection convention (docs/conventions.md): OpenCV camera (x right, y down, z forward), pixel
(u, v) with the centre of the top-left pixel at (0, 0), ``u = fx X/Z + cx``. The GL path maps
that to clip space so that rasterisation samples exactly at those centres, and stores image row
``v`` in framebuffer row ``v`` (no flip).
"""

from __future__ import annotations

import sys

from glissando.synth.render_embree import EmbreeRenderer, shade_numpy
from glissando.synth.render_gl import GLRenderer, egl_available
from glissando.synth.scene import (
    Material,
    PlaneSpec,
    Renderer,
    RenderMesh,
    RenderObject,
    RenderOutput,
    SceneSpec,
)

__all__ = [
    "EmbreeRenderer",
    "GLRenderer",
    "Material",
    "PlaneSpec",
    "RenderMesh",
    "RenderObject",
    "RenderOutput",
    "Renderer",
    "SceneSpec",
    "create_renderer",
    "egl_available",
    "shade_numpy",
]


def create_renderer(kind: str = "auto", quiet: bool = False) -> Renderer:
    """Make a renderer: ``"gl"``, ``"embree"`` or ``"auto"`` (GL where EGL works, else embree).

    With ``"auto"`` a failed EGL start prints a one-line notice to stderr (unless ``quiet``) and
    falls back to embree; ``"gl"`` raises instead.
    """
    if kind not in ("auto", "gl", "embree"):
        raise ValueError(f"renderer must be 'auto', 'gl' or 'embree', got {kind!r}")
    if kind == "embree":
        return EmbreeRenderer()
    try:
        return GLRenderer()
    except Exception as err:
        if kind == "gl":
            raise RuntimeError(f"cannot create the EGL OpenGL renderer: {err}") from err
        if not quiet:
            msg = str(err).splitlines()[0] if str(err) else type(err).__name__
            print(f"glissando: EGL unavailable ({msg}); rendering with embree", file=sys.stderr)
        return EmbreeRenderer()
