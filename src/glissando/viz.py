"""Visualisation: pose overlays on images and 3-D scatter plots of point clouds.

Conventions (``docs/internals.md``): OpenCV camera frame in metres, pixel centres at integer
coordinates (the top-left pixel's centre is ``(0, 0)``), NOCS canonical frame (object centred at the
origin, tight-bbox diagonal 1), pose ``x_cam = s * R @ x_can + t``.

- :func:`draw_overlay` draws a posed canonical cloud, the object's 3-D box and its axes on an image
  (numpy + Pillow only, no matplotlib: usable in DataLoader workers and the CLI).
- :func:`draw_masks` tints each object's mask on an image and outlines its box, to show which
  pixels each crop kept (the app's "masks used").
- :func:`plot_points` draws a cloud into a matplotlib 3-D axes, for figure grids.

Point splatting has a slow, obviously-correct twin (:func:`_splat_points_naive`) that the tests
compare against.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "draw_overlay",
    "draw_masks",
    "plot_points",
    "nocs_colors",
    "box_corners",
    "BOX_EDGES",
    "OBJECT_COLORS",
]

# The 12 edges of a box whose 8 corners are ordered as in :func:`box_corners` (corner index bits
# are (x, y, z) sign bits: bit 2 -> x, bit 1 -> y, bit 0 -> z).
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (2, 3), (4, 5), (6, 7),  # along z
    (0, 2), (1, 3), (4, 6), (5, 7),  # along y
    (0, 4), (1, 5), (2, 6), (3, 7),  # along x
)  # fmt: skip

_AXIS_COLORS = ((230, 30, 30), (30, 200, 30), (40, 90, 255))  # x red, y green, z blue
_BOX_COLOR = (255, 220, 0)
#: One colour per object, in order (repeating after ten): matplotlib's "tab10" palette.
OBJECT_COLORS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
# Line segments are clipped to this depth (metres) before projection, so that a box partly behind
# the camera still draws its visible part instead of wrapping through infinity.
_NEAR_PLANE_M = 1e-3


def _as_matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return array


def _as_points(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {array.shape}")
    return array


def nocs_colors(points_can: np.ndarray) -> np.ndarray:
    """NOCS-map colours of canonical points.

    Args:
        points_can: (N, 3) canonical coordinates, nominally in [-0.5, 0.5]^3.

    Returns:
        (N, 3) uint8 colours ``round(255 * clip(x + 0.5, 0, 1))`` (x -> red, y -> green, z -> blue),
        the colouring of NOCS coordinate maps.
    """
    points_can = _as_points("points_can", points_can)
    return np.round(255.0 * np.clip(points_can + 0.5, 0.0, 1.0)).astype(np.uint8)


def box_corners(extents: np.ndarray) -> np.ndarray:
    """Corners of the origin-centred box with the given side lengths.

    Args:
        extents: (3,) side lengths along x, y, z (any unit).

    Returns:
        (8, 3) corners; corner ``i`` has coordinate ``+e/2`` on x if bit 2 of ``i`` is set (else
        ``-e/2``), on y if bit 1 is set, on z if bit 0 is set. :data:`BOX_EDGES` lists its edges.
    """
    extents = _as_matrix("extents", extents, (3,))
    bits = (np.arange(8)[:, None] >> np.array([2, 1, 0])[None, :]) & 1
    return (bits - 0.5) * extents[None, :]


def _project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) camera-frame points with positive depth to (N, 2) pixels."""
    homogeneous = points_cam @ K.T
    return homogeneous[:, :2] / homogeneous[:, 2:3]


def _disc_offsets(radius: int) -> np.ndarray:
    """(M, 2) integer (du, dv) offsets of the pixels within ``radius`` of a pixel centre."""
    r = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(r, r, indexing="xy")
    inside = du**2 + dv**2 <= radius**2 + 0.5  # +0.5: a radius-1 disc is the 3x3 cross
    return np.stack([du[inside], dv[inside]], axis=1)


def _splat_points(
    canvas: np.ndarray, uv: np.ndarray, depth: np.ndarray, colors: np.ndarray, radius: int
) -> np.ndarray:
    """Paint points as discs, the nearest point winning each pixel (vectorised).

    Args:
        canvas: (H, W, 3) uint8, painted in place and returned.
        uv: (N, 2) pixel coordinates (u right, v down; pixel centres at integers).
        depth: (N,) positive depths; smaller is nearer.
        colors: (N, 3) uint8.
        radius: disc radius in pixels (0 paints one pixel per point).
    """
    height, width = canvas.shape[:2]
    offsets = _disc_offsets(radius)
    centres = np.round(uv).astype(np.int64)  # the pixel whose centre is nearest
    pixels = (centres[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
    owner = np.repeat(np.arange(len(uv)), len(offsets))
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0)
    inside &= pixels[:, 1] < height
    pixels, owner = pixels[inside], owner[inside]
    if len(owner) == 0:
        return canvas
    linear = pixels[:, 1] * width + pixels[:, 0]
    # Sort by pixel, then depth, then point index (ties: the first point wins, as in the naive
    # loop); the first entry of each pixel's run is the winner.
    order = np.lexsort((owner, depth[owner], linear))
    linear, owner = linear[order], owner[order]
    first = np.ones(len(linear), dtype=bool)
    first[1:] = linear[1:] != linear[:-1]
    flat = canvas.reshape(-1, 3)
    flat[linear[first]] = colors[owner[first]]
    return canvas


def _splat_points_naive(
    canvas: np.ndarray, uv: np.ndarray, depth: np.ndarray, colors: np.ndarray, radius: int
) -> np.ndarray:
    """Slow twin of :func:`_splat_points`: a per-pixel z-buffer filled point by point."""
    height, width = canvas.shape[:2]
    zbuffer = np.full((height, width), np.inf)
    for i in range(len(uv)):
        cu, cv = int(np.round(uv[i, 0])), int(np.round(uv[i, 1]))
        for dv in range(-radius, radius + 1):
            for du in range(-radius, radius + 1):
                if du * du + dv * dv > radius * radius + 0.5:
                    continue
                u, v = cu + du, cv + dv
                if 0 <= u < width and 0 <= v < height and depth[i] < zbuffer[v, u]:
                    zbuffer[v, u] = depth[i]
                    canvas[v, u] = colors[i]
    return canvas


def _clip_segment_to_near_plane(
    a: np.ndarray, b: np.ndarray, near: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of the 3-D segment a-b with depth z >= near, or None if there is none."""
    if a[2] < near and b[2] < near:
        return None
    if a[2] >= near and b[2] >= near:
        return a, b
    fraction = (near - a[2]) / (b[2] - a[2])  # b[2] != a[2] here: one is in front, one behind
    crossing = a + fraction * (b - a)
    return (crossing, b) if a[2] < near else (a, crossing)


def _clip_segment_to_rectangle(
    p: np.ndarray, q: np.ndarray, bounds: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray] | None:
    """Liang-Barsky clipping of the 2-D segment p-q to ``bounds = (x0, y0, x1, y1)``."""
    direction = q - p
    t_enter, t_exit = 0.0, 1.0
    for delta, start, low, high in (
        (direction[0], p[0], bounds[0], bounds[2]),
        (direction[1], p[1], bounds[1], bounds[3]),
    ):
        if delta == 0.0:
            if start < low or start > high:
                return None
            continue
        t_low, t_high = (low - start) / delta, (high - start) / delta
        if t_low > t_high:
            t_low, t_high = t_high, t_low
        t_enter, t_exit = max(t_enter, t_low), min(t_exit, t_high)
        if t_enter > t_exit:
            return None
    return p + t_enter * direction, p + t_exit * direction


def draw_overlay(
    image: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    s: float,
    points_can: np.ndarray,
    extents: np.ndarray | None = None,
    *,
    point_radius: int | None = None,
    line_width: int | None = None,
    colors: np.ndarray | None = None,
) -> np.ndarray:
    """Draw a posed canonical point cloud, its 3-D box and its axes on an image.

    Args:
        image: (H, W, 3) uint8 RGB image; not modified.
        K: (3, 3) camera intrinsics of ``image`` (pixels; pixel centres at integers).
        R: (3, 3) rotation canonical -> camera.
        t: (3,) object centre in the camera frame, metres.
        s: object scale, metres (the tight-bbox diagonal): ``x_cam = s * R @ x_can + t``.
        points_can: (N, 3) canonical points (NOCS frame, N may be 0).
        extents: (3,) canonical box side lengths (diagonal 1 for a tight NOCS box). ``None``: the
            origin-centred box that just holds the points, ``2 * max |x_can|`` per axis.
        point_radius: disc radius of each point in pixels; default ``max(H, W) // 320``.
        line_width: box and axis line width in pixels; default ``max(1, max(H, W) // 320)``.
        colors: (N, 3) uint8 point colours; default NOCS colours (:func:`nocs_colors`).

    Returns:
        (H, W, 3) uint8: a copy of ``image`` with the points (nearest on top; points behind the
        camera skipped), the box edges (yellow) and the object's x/y/z axes (red/green/blue, from
        the centre to the box faces) drawn on it. Geometry behind the camera is clipped.
    """
    from PIL import Image, ImageDraw

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"image: expected an (H, W, 3) uint8 array, got {image.shape} {image.dtype}"
        )
    K = _as_matrix("K", K, (3, 3))
    R = _as_matrix("R", R, (3, 3))
    t = _as_matrix("t", t, (3,))
    s = float(s)
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"s: expected a positive finite scale in metres, got {s}")
    points_can = _as_points("points_can", points_can)
    if extents is None:
        extents = 2.0 * np.abs(points_can).max(axis=0) if len(points_can) else np.ones(3)
    extents = _as_matrix("extents", extents, (3,))
    if colors is None:
        colors = nocs_colors(points_can)
    colors = np.asarray(colors, dtype=np.uint8)
    if colors.shape != (len(points_can), 3):
        raise ValueError(f"colors: expected shape ({len(points_can)}, 3), got {colors.shape}")
    height, width = image.shape[:2]
    if point_radius is None:
        point_radius = max(height, width) // 320
    if line_width is None:
        line_width = max(1, max(height, width) // 320)

    canvas = image.copy()
    points_cam = s * points_can @ R.T + t
    in_front = points_cam[:, 2] > _NEAR_PLANE_M
    if np.any(in_front):
        uv = _project(points_cam[in_front], K)
        _splat_points(canvas, uv, points_cam[in_front, 2], colors[in_front], int(point_radius))

    def to_camera(x_can: np.ndarray) -> np.ndarray:
        return s * x_can @ R.T + t

    segments: list[tuple[np.ndarray, np.ndarray, tuple[int, int, int]]] = []
    corners_cam = to_camera(box_corners(extents))
    for i, j in BOX_EDGES:
        segments.append((corners_cam[i], corners_cam[j], _BOX_COLOR))
    centre_cam = to_camera(np.zeros((1, 3)))[0]
    for axis in range(3):
        tip = np.zeros((1, 3))
        tip[0, axis] = 0.5 * extents[axis]
        segments.append((centre_cam, to_camera(tip)[0], _AXIS_COLORS[axis]))

    pil_image = Image.fromarray(canvas)
    draw = ImageDraw.Draw(pil_image)
    # Pillow rasterises huge coordinates poorly, so segments are clipped to the image (plus the
    # line width) first; the visible part is unchanged.
    pad = float(line_width) + 1.0
    bounds = (-0.5 - pad, -0.5 - pad, width - 0.5 + pad, height - 0.5 + pad)
    for a, b, color in segments:
        clipped = _clip_segment_to_near_plane(a, b, _NEAR_PLANE_M)
        if clipped is None:
            continue
        uv = _project(np.stack(clipped), K)
        if not np.all(np.isfinite(uv)):
            continue
        visible = _clip_segment_to_rectangle(uv[0], uv[1], bounds)
        if visible is None:
            continue
        draw.line([tuple(visible[0]), tuple(visible[1])], fill=color, width=int(line_width))
    return np.asarray(pil_image).copy()


def draw_masks(
    image: np.ndarray,
    masks,
    boxes=None,
    *,
    alpha: float = 0.55,
    line_width: int | None = None,
) -> np.ndarray:
    """Each object's mask tinted over a copy of ``image`` in its :data:`OBJECT_COLORS` colour,
    and its box outlined in the same colour.

    Args:
        image: (H, W, 3) uint8 RGB image; not modified.
        masks: per object an (H, W) bool mask (a box without a mask: pass the box's pixels,
            :func:`glissando.predict_masks.filled_box_mask`).
        boxes: per object a pixel-edge ``(x0, y0, x1, y1)`` box to outline, or None (no outline).
        alpha: the tint's opacity over the mask's pixels.
        line_width: outline width in pixels; default about 0.4% of the image diagonal, at least 1.

    Returns:
        (H, W, 3) uint8 RGB image.
    """
    from PIL import Image, ImageDraw

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    height, width = image.shape[:2]
    out = image.astype(np.float32)
    for k, mask in enumerate(masks):
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (height, width):
            raise ValueError(f"masks[{k}]: shape {mask.shape} is not the image's {(height, width)}")
        color = np.array(OBJECT_COLORS[k % len(OBJECT_COLORS)], np.float32)
        out[mask] = (1.0 - alpha) * out[mask] + alpha * color
    pil_image = Image.fromarray(np.round(out).astype(np.uint8))
    if boxes is not None:
        if line_width is None:
            line_width = max(1, round(0.004 * float(np.hypot(width, height))))
        draw = ImageDraw.Draw(pil_image)
        for k, box in enumerate(boxes):
            if box is None:
                continue
            x0, y0, x1, y1 = (float(v) for v in box)
            # Pixel edges -> the centres of the box's outermost pixels (PIL draws on centres).
            corners = [x0 + 0.5, y0 + 0.5, max(x0 + 0.5, x1 - 0.5), max(y0 + 0.5, y1 - 0.5)]
            color = OBJECT_COLORS[k % len(OBJECT_COLORS)]
            draw.rectangle(corners, outline=color, width=int(line_width))
    return np.asarray(pil_image).copy()


def plot_points(
    ax,
    points: np.ndarray,
    R: np.ndarray | None = None,
    title: str | None = None,
    *,
    colors: np.ndarray | None = None,
    size: float = 2.0,
):
    """Scatter a point cloud into a matplotlib 3-D axes with equal axis scales.

    Args:
        ax: a matplotlib ``Axes3D`` (e.g. ``fig.add_subplot(projection="3d")``).
        points: (N, 3) points, typically canonical (NOCS frame).
        R: optional (3, 3) rotation applied before plotting (``points @ R.T``), e.g. to show a
            predicted shape in the camera's orientation.
        title: optional axes title.
        colors: (N, 3) uint8 or float colours; default NOCS colours of the *unrotated* points, so a
            point keeps its colour across rotations.
        size: marker size in points^2.

    Returns:
        The axes, for chaining.
    """
    if not hasattr(ax, "zaxis"):
        raise ValueError("ax: expected a 3-D axes, e.g. fig.add_subplot(projection='3d')")
    points = _as_points("points", points)
    if colors is None:
        colors = nocs_colors(points)
    colors = np.asarray(colors)
    if colors.dtype == np.uint8:
        colors = colors.astype(np.float64) / 255.0
    if R is not None:
        points = points @ _as_matrix("R", R, (3, 3)).T
    ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=colors, s=size, depthshade=False)
    if len(points):
        centre = 0.5 * (points.max(axis=0) + points.min(axis=0))
        half = 0.5 * float((points.max(axis=0) - points.min(axis=0)).max()) or 0.5
    else:
        centre, half = np.zeros(3), 0.5
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if title is not None:
        ax.set_title(title)
    return ax
