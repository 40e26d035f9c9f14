"""Overlays and point plots (glissando.viz)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from glissando import viz  # noqa: E402

K_640 = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _blank(height: int = 480, width: int = 640, value: int = 40) -> np.ndarray:
    return np.full((height, width, 3), value, dtype=np.uint8)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("n_points", [1, 7, 200, 3000])
@pytest.mark.parametrize("radius", [0, 1, 2])
def test_splat_matches_naive_zbuffer(n_points, radius):
    rng = np.random.default_rng(n_points * 10 + radius)
    height, width = 23, 31
    # Points spill over the borders and collide on pixels (few pixels, many points).
    uv = rng.uniform(-3, [width + 3, height + 3], size=(n_points, 2))
    uv[0] = (width / 2, height / 2)  # at least one point lands inside
    depth = rng.choice(rng.uniform(0.5, 3.0, size=max(1, n_points // 3)), size=n_points)  # ties
    colors = rng.integers(0, 256, size=(n_points, 3), dtype=np.uint8)
    canvas = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    fast = viz._splat_points(canvas.copy(), uv, depth, colors, radius)
    slow = viz._splat_points_naive(canvas.copy(), uv, depth, colors, radius)
    np.testing.assert_array_equal(fast, slow)
    assert not np.array_equal(fast, canvas)


def test_clip_segment_to_rectangle_keeps_exactly_the_inside_part():
    rng = np.random.default_rng(0)
    bounds = (0.0, 0.0, 10.0, 5.0)
    for _ in range(300):
        p, q = rng.uniform(-20, 25, size=(2, 2))
        clipped = viz._clip_segment_to_rectangle(p, q, bounds)
        ts = np.linspace(0, 1, 2001)
        samples = p[None] + ts[:, None] * (q - p)[None]
        inside = (
            (samples[:, 0] >= 0) & (samples[:, 0] <= 10) & (samples[:, 1] >= 0)
            & (samples[:, 1] <= 5)
        )  # fmt: skip
        if clipped is None:
            assert not inside.any()
            continue
        a, b = clipped
        for end in (a, b):  # both ends lie on the segment and within bounds
            assert -1e-9 <= end[0] <= 10 + 1e-9 and -1e-9 <= end[1] <= 5 + 1e-9
            d, e = q - p, end - p
            assert abs(d[0] * e[1] - d[1] * e[0]) < 1e-6 * (1 + np.linalg.norm(d) ** 2)
        if inside.any():  # the sampled inside run lies within the clipped part
            ends = samples[inside][[0, -1]]
            length = np.linalg.norm(b - a)
            for end in ends:
                assert np.linalg.norm(end - a) + np.linalg.norm(end - b) <= length + 0.05


def test_overlay_paints_the_projected_point_with_its_nocs_colour():
    image = _blank()
    point = np.array([[0.3, 0.3, 0.3]])
    t = np.array([0.0, 0.0, 2.0])
    out = viz.draw_overlay(image, K_640, np.eye(3), t, 1.0, point, extents=np.full(3, 0.2))
    x_cam = point[0] + t
    u, v = K_640[0, 0] * x_cam[0] / x_cam[2] + 320, K_640[1, 1] * x_cam[1] / x_cam[2] + 240
    expected = np.round(255 * (point[0] + 0.5)).astype(np.uint8)
    np.testing.assert_array_equal(out[int(round(v)), int(round(u))], expected)
    np.testing.assert_array_equal(image, _blank())  # input untouched
    # Far from the object nothing changes.
    np.testing.assert_array_equal(out[:100, :100], image[:100, :100])
    np.testing.assert_array_equal(out[400:, 500:], image[400:, 500:])


def test_overlay_draws_box_edges_and_axes_where_they_project():
    rng = np.random.default_rng(1)
    R = _random_rotation(rng)
    t = np.array([0.05, -0.02, 1.5])
    s = 0.4
    extents = np.array([0.5, 0.7, 0.5])
    out = viz.draw_overlay(_blank(), K_640, R, t, s, np.zeros((0, 3)), extents=extents)
    corners = viz.box_corners(extents)
    for i, j in viz.BOX_EDGES:
        mid = s * 0.5 * (corners[i] + corners[j]) @ R.T + t
        u, v = (K_640 @ mid)[:2] / mid[2]
        patch = out[int(round(v)) - 1 : int(round(v)) + 2, int(round(u)) - 1 : int(round(u)) + 2]
        # The edge's colour (yellow) or an axis crossing it appears around its midpoint.
        assert (patch != 40).any(), f"edge {i}-{j} not drawn near ({u:.1f}, {v:.1f})"
    for axis, color in enumerate(viz._AXIS_COLORS):
        tip = np.zeros(3)
        tip[axis] = 0.25 * extents[axis]  # halfway along the axis segment
        x = s * R @ tip + t
        u, v = (K_640 @ x)[:2] / x[2]
        patch = out[int(round(v)) - 1 : int(round(v)) + 2, int(round(u)) - 1 : int(round(u)) + 2]
        assert (patch.reshape(-1, 3) == np.array(color)).all(axis=1).any(), f"axis {axis}"


def test_overlay_nearest_point_wins_along_a_ray():
    t = np.array([0.0, 0.0, 1.0])
    offset = np.array([0.2, 0.15, 0.0])  # away from the (tiny) box and axes at the centre
    direction = (t + offset) / np.linalg.norm(t + offset)
    # Both points lie on the camera ray through t + offset; the first is nearer the camera.
    points = np.stack([offset - 0.2 * direction, offset + 0.2 * direction])
    colors = np.array([[255, 0, 0], [0, 0, 255]], dtype=np.uint8)
    x = offset + t
    u, v = (K_640 @ x)[:2] / x[2]
    for order in ([0, 1], [1, 0]):
        out = viz.draw_overlay(
            _blank(), K_640, np.eye(3), t, 1.0, points[order], extents=np.full(3, 0.01),
            colors=colors[order], point_radius=0,
        )  # fmt: skip
        np.testing.assert_array_equal(out[int(round(v)), int(round(u))], [255, 0, 0])


def test_overlay_clips_geometry_behind_the_camera():
    points = np.random.default_rng(2).uniform(-0.5, 0.5, size=(500, 3))
    behind = viz.draw_overlay(_blank(), K_640, np.eye(3), np.array([0, 0, -3.0]), 1.0, points)
    np.testing.assert_array_equal(behind, _blank())  # all behind: nothing drawn
    straddling = viz.draw_overlay(_blank(), K_640, np.eye(3), np.array([0, 0, 0.2]), 1.0, points)
    assert straddling.shape == (480, 640, 3) and (straddling != 40).any()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"image": np.zeros((4, 4), np.uint8)}, "image"),
        ({"image": np.zeros((4, 4, 3), np.float32)}, "image"),
        ({"K": np.eye(2)}, "K"),
        ({"R": np.full((3, 3), np.nan)}, "R"),
        ({"t": np.zeros(2)}, "t"),
        ({"s": -1.0}, "s"),
        ({"points_can": np.zeros((5, 2))}, "points_can"),
        ({"colors": np.zeros((3, 3), np.uint8)}, "colors"),
    ],
)
def test_overlay_rejects_bad_arguments(kwargs, message):
    args = {
        "image": _blank(8, 8),
        "K": K_640,
        "R": np.eye(3),
        "t": np.array([0, 0, 1.0]),
        "s": 1.0,
        "points_can": np.zeros((5, 3)),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        viz.draw_overlay(**args)


def test_plot_points_rotates_and_equalises_axes():
    rng = np.random.default_rng(3)
    points = rng.uniform(-0.5, 0.5, size=(100, 3)) * np.array([1.0, 0.2, 0.5])
    R = _random_rotation(rng)
    fig = plt.figure()
    try:
        ax = fig.add_subplot(projection="3d")
        assert viz.plot_points(ax, points, R=R, title="shape") is ax
        xs, ys, zs = ax.collections[0]._offsets3d
        np.testing.assert_allclose(np.stack([xs, ys, zs], axis=1), points @ R.T)
        spans = [np.diff(lim)[0] for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())]
        np.testing.assert_allclose(spans, spans[0])
        assert ax.get_title() == "shape"
        with pytest.raises(ValueError, match="3-D axes"):
            viz.plot_points(fig.add_subplot(2, 2, 1), points)
    finally:
        plt.close(fig)


def test_nocs_colors_map_the_unit_cube_to_rgb():
    corners = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], [0.0, 0.5, -0.5], [2.0, -2.0, 0.0]])
    np.testing.assert_array_equal(
        viz.nocs_colors(corners), [[0, 0, 0], [255, 255, 255], [128, 255, 0], [255, 0, 128]]
    )
