"""The two renderers (moderngl/EGL and embree) against each other and against geometry."""

from __future__ import annotations

import numpy as np
import pytest

from glissando.synth import render as rd
from glissando.synth.frames import GenerateConfig, ShapeLibrary, sample_frame
from glissando.synth.generate import render_frame

HAS_EGL = rd.egl_available()


@pytest.fixture(scope="module")
def renderers():
    """``{"embree": ..., "gl": ...}`` (gl only where a headless EGL context works)."""
    out = {"embree": rd.EmbreeRenderer()}
    if HAS_EGL:
        out["gl"] = rd.GLRenderer()
    yield out
    for r in out.values():
        r.close()


def _get(renderers, kind):
    if kind not in renderers:
        pytest.skip("no headless EGL context here")
    return renderers[kind]


def _square_scene(z, x0, x1, y0, y1, width=64, height=48):
    """A fronto-parallel square at depth z spanning [x0, x1] x [y0, y1] metres (camera frame)."""
    verts = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]], np.float32)
    normals = np.tile(np.float32([[0, 0, -1]]), (4, 1))
    mesh = rd.RenderMesh(verts, normals, np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    obj = rd.RenderObject("sq", mesh, np.eye(3), np.array([0.0, 0.0, z]), 1.0, 7)
    return rd.SceneSpec(width, height, K, [obj]), K


@pytest.mark.parametrize("kind", ["gl", "embree"])
def test_pixel_centre_convention(renderers, kind):
    """Pixel (u, v) is covered iff its centre ray hits; depth and NOCS are exact there."""
    renderer = _get(renderers, kind)
    z = 2.0
    # Edges a quarter pixel from the centres (u = 10.25 .. 40.75, v = 5.75 .. 30.25): no ties,
    # and a half-pixel error in the convention would add or drop a row or column.
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    x0, x1 = (10.25 - K[0, 2]) / K[0, 0] * z, (40.75 - K[0, 2]) / K[0, 0] * z
    y0, y1 = (5.75 - K[1, 2]) / K[1, 1] * z, (30.25 - K[1, 2]) / K[1, 1] * z
    scene, _ = _square_scene(z, x0, x1, y0, y1)
    out = renderer.render(scene)
    expect = np.zeros((48, 64), bool)
    expect[6:31, 11:41] = True  # rows v = 6..30, columns u = 11..40
    np.testing.assert_array_equal(out.instance == 7, expect)
    assert (out.instance[~expect] == 0).all()
    np.testing.assert_allclose(out.depth[expect], z, atol=1e-6)
    assert (out.depth[~expect] == 0).all()
    v, u = np.nonzero(expect)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    np.testing.assert_allclose(out.nocs[expect][:, 0], x, atol=1e-6)
    np.testing.assert_allclose(out.nocs[expect][:, 1], y, atol=1e-6)


def _frames(n, seed=11):
    config = GenerateConfig(seed=seed, max_objects=5, max_distractors=2)
    library = ShapeLibrary(seed)
    return [(sample_frame(config, "train", i, i % 3, library), library) for i in range(n)]


def test_gl_and_embree_agree(renderers):
    gl = _get(renderers, "gl")
    emb = renderers["embree"]
    total_obj = 0
    for frame, library in _frames(3):
        a = render_frame(frame, gl, library)
        b = render_frame(frame, emb, library)
        obj = (a.instance > 0) | (b.instance > 0)
        total_obj += int(obj.sum())
        # Masks: equal up to a handful of silhouette / contact pixels where ties break differently.
        assert (a.instance != b.instance).sum() <= max(5, 0.002 * obj.sum())
        same = (a.instance == b.instance) & (a.instance > 0)
        same_tri = same & (a.triangle == b.triangle)
        assert same_tri.sum() >= 0.99 * same.sum()
        # Same triangle: the same float64 ray/triangle intersection of the same float32 vertices.
        assert np.abs(a.depth - b.depth)[same_tri].max() <= 1e-5
        assert np.abs(a.nocs - b.nocs)[same_tri].max() <= 1e-5
        # Same object, maybe a neighbouring triangle (pixel centre on a shared edge).
        depth_err = np.abs(a.depth - b.depth)[same]
        nocs_err = np.abs(a.nocs - b.nocs).max(-1)[same]
        assert (depth_err <= 1e-5).mean() >= 0.999 and (nocs_err <= 1e-5).mean() >= 0.999
        # Colour: one shading model written twice (GLSL, numpy); checker edges may differ.
        col_err = np.abs(a.color.astype(int) - b.color.astype(int)).max(-1)
        assert (col_err[same_tri] <= 1).mean() >= 0.99
        assert (col_err <= 1).mean() >= 0.98
    assert total_obj > 2000  # the scenes really show objects


@pytest.mark.parametrize("kind", ["gl", "embree"])
def test_render_output_contract(renderers, kind):
    renderer = _get(renderers, kind)
    frame, library = _frames(1, seed=5)[0]
    out = render_frame(frame, renderer, library)
    assert out.color.shape == (480, 640, 3) and out.color.dtype == np.uint8
    assert out.nocs.shape == (480, 640, 3) and out.depth.shape == (480, 640)
    assert out.instance.dtype == np.int32 and out.triangle.dtype == np.int32
    assert out.color.std() > 5  # not a blank image
    on = out.instance > 0
    assert on.any()
    assert (np.abs(out.nocs[on]) <= 0.5 + 1e-5).all()
    assert (out.depth[on] > 0).all() and (out.depth[~on] == 0).all()
    assert (out.nocs[~on] == 0).all()
    assert set(np.unique(out.instance[on])) <= {o.inst_id for o in frame.objects}


def test_auto_falls_back_to_embree(monkeypatch, capsys):
    import moderngl

    def broken(*args, **kwargs):
        raise RuntimeError("no EGL display\nsecond line")

    monkeypatch.setattr(moderngl, "create_standalone_context", broken)
    renderer = rd.create_renderer("auto")
    assert renderer.name == "embree"
    err = capsys.readouterr().err
    assert "EGL unavailable (no EGL display)" in err and err.count("\n") == 1
    with pytest.raises(RuntimeError, match="EGL"):
        rd.create_renderer("gl")
    with pytest.raises(ValueError, match="renderer"):
        rd.create_renderer("vulkan")


def test_scene_checks():
    scene, _ = _square_scene(1.0, -0.1, 0.1, -0.1, 0.1)
    scene.objects[0].inst_id = 0
    with pytest.raises(ValueError, match="instance ids"):
        rd.EmbreeRenderer().render(scene)
