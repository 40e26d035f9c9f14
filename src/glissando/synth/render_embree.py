"""The embree renderer (``embreex`` ray casting, one ray per pixel centre): the fallback where
EGL is missing and the tests' oracle, with the numpy twin of the GLSL shading that both
renderers use (:mod:`glissando.synth.render`).
"""

from __future__ import annotations

import numpy as np

from glissando.synth.scene import (
    PATTERN_BAND,
    PATTERN_CHECKER,
    PATTERN_STRIPES,
    PATTERN_SWIRL,
    Material,
    Renderer,
    RenderOutput,
    SceneSpec,
    camera_vertices,
    check_scene,
    plane_vertices,
)

# --------------------------------------------------------------------------------------------
# shading (numpy twin of the GLSL below; keep the two in step)


def _pattern_numpy(p: np.ndarray, mat: Material) -> np.ndarray:
    """(N, 3) pattern coordinates -> (N,) mix weight in [0, 1]."""
    f = np.float32(mat.frequency)
    ph = np.asarray(mat.phase, np.float32)
    if mat.pattern == PATTERN_STRIPES:
        return 0.5 + 0.5 * np.sin(6.2831853 * f * p[:, 1] + ph[0])
    if mat.pattern == PATTERN_CHECKER:
        c = np.floor(f * p + ph).sum(axis=1)
        return c - 2.0 * np.floor(c * 0.5)
    if mat.pattern == PATTERN_SWIRL:
        w = np.sin(f * (p[:, 0] + 0.5 * np.sin(1.3 * f * p[:, 1] + ph[1])) + ph[0])
        return 0.5 + 0.5 * w * np.cos(f * p[:, 2] + ph[2])
    if mat.pattern == PATTERN_BAND:
        return (np.abs(p[:, 1] - 0.3 * ph[0]) < 0.12 + 0.08 * ph[1]).astype(np.float32)
    return np.zeros(len(p), np.float32)


def shade_numpy(
    scene: SceneSpec,
    mat: Material,
    pattern_coords: np.ndarray,
    normals_cam: np.ndarray,
    points_cam: np.ndarray,
) -> np.ndarray:
    """Blinn-Phong shading of surface points (the numpy twin of the GLSL fragment shader).

    Args:
        scene: light, ambient and exposure.
        mat: the surface material.
        pattern_coords: (N, 3) coordinates the procedural pattern is evaluated at.
        normals_cam: (N, 3) surface normals in the camera frame (need not be unit).
        points_cam: (N, 3) surface points in the camera frame (metres).

    Returns:
        (N, 3) float32 RGB in [0, 1].
    """
    t = _pattern_numpy(pattern_coords.astype(np.float32), mat)[:, None]
    albedo = (1.0 - t) * np.asarray(mat.color_a, np.float32) + t * np.asarray(
        mat.color_b, np.float32
    )
    n = normals_cam / np.maximum(np.linalg.norm(normals_cam, axis=1, keepdims=True), 1e-12)
    v = -points_cam / np.maximum(np.linalg.norm(points_cam, axis=1, keepdims=True), 1e-12)
    n = np.where((n * v).sum(1, keepdims=True) < 0, -n, n)  # two-sided
    light = np.asarray(scene.light_dir, np.float32)
    light = light / np.linalg.norm(light)
    diffuse = np.maximum(n @ light, 0.0)[:, None]
    h = v + light
    h = h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    spec = mat.specular * np.maximum((n * h).sum(1), 0.0)[:, None] ** mat.shininess
    lc = np.asarray(scene.light_color, np.float32)
    rgb = scene.exposure * (albedo * (scene.ambient + scene.light_intensity * diffuse) + spec) * lc
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


def _background_numpy(scene: SceneSpec) -> np.ndarray:
    """(H, W, 3) vertical gradient: top colour at row 0, bottom colour at row H-1."""
    a = (np.arange(scene.height, dtype=np.float32) / max(scene.height - 1, 1))[:, None, None]
    top = np.asarray(scene.background_top, np.float32)
    bottom = np.asarray(scene.background_bottom, np.float32)
    row = (1.0 - a) * top + a * bottom
    return np.broadcast_to(row, (scene.height, scene.width, 3)).copy()


def _intersect_numpy(d: np.ndarray, p0: np.ndarray, p1: np.ndarray, p2: np.ndarray):
    """Moller-Trumbore for rays from the origin, float64 (twin of the GLSL fragment shader).

    Args:
        d: (N, 3) ray directions with d_z = 1 (so the ray parameter is the camera z).
        p0, p1, p2: (N, 3) triangle corners.

    Returns:
        ``(b1, b2, z)`` each (N,): the hit is ``(1-b1-b2) p0 + b1 p1 + b2 p2 = z d``.
    """
    e1, e2 = p1 - p0, p2 - p0
    pv = np.cross(d, e2)
    inv_det = 1.0 / (e1 * pv).sum(1)
    tv = -p0
    b1 = (tv * pv).sum(1) * inv_det
    qv = np.cross(tv, e1)
    b2 = (d * qv).sum(1) * inv_det
    z = (e2 * qv).sum(1) * inv_det
    return b1, b2, z


# --------------------------------------------------------------------------------------------
# embree


class EmbreeRenderer(Renderer):
    """Ray casting with embreex: one ray per pixel centre, barycentric attribute interpolation.

    For a hit on triangle (v0, v1, v2) with embree's barycentrics (u, v) the surface point is
    ``(1-u-v) v0 + u v1 + v v2``; depth, NOCS and normals are interpolated with the same weights.
    """

    name = "embree"

    def __init__(self) -> None:
        from embreex import mesh_construction, rtcore_scene  # noqa: F401  (fail early if absent)

        self._rays: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def _pixel_rays(self, scene: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
        K = np.asarray(scene.K, np.float64)
        key = (scene.width, scene.height, *K.ravel().tolist())
        if key not in self._rays:
            v, u = np.mgrid[0 : scene.height, 0 : scene.width].astype(np.float64)
            dirs = np.stack(
                [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1
            ).reshape(-1, 3)
            origins = np.zeros_like(dirs, dtype=np.float32)
            self._rays = {key: (origins, dirs.astype(np.float32))}
            self._dirs64 = dirs
        return self._rays[key]

    def render(self, scene: SceneSpec) -> RenderOutput:
        from embreex import mesh_construction, rtcore_scene

        check_scene(scene)
        H, W = scene.height, scene.width
        emb = rtcore_scene.EmbreeScene()
        # Per geometry id: (material, object or None, cam, pattern coords, normals, faces).
        geoms = []
        for obj in scene.objects:
            cam, nrm = camera_vertices(obj)
            mesh_construction.TriangleMesh(emb, cam, obj.mesh.faces)
            geoms.append((obj.material, obj, cam, obj.mesh.positions, nrm, obj.mesh.faces))
        if scene.plane is not None:
            cam, local, nrm, faces = plane_vertices(scene.plane)
            mesh_construction.TriangleMesh(emb, cam, faces)
            geoms.append((scene.plane.material, None, cam, local, nrm, faces))
        origins, dirs = self._pixel_rays(scene)
        hit = emb.run(origins, dirs, output=1)
        geom_id = hit["geomID"].astype(np.int64)
        prim_id = hit["primID"].astype(np.int64)
        dirs64 = self._dirs64

        color = _background_numpy(scene).reshape(-1, 3)
        nocs = np.zeros((H * W, 3), np.float32)
        depth = np.zeros(H * W, np.float32)
        instance = np.zeros(H * W, np.int32)
        triangle = np.full(H * W, -1, np.int32)
        for gi, (mat, obj, cam, attr, nrm, faces) in enumerate(geoms):
            sel = np.nonzero(geom_id == gi)[0]
            if len(sel) == 0:
                continue
            tri = faces[prim_id[sel]]
            cam64 = cam.astype(np.float64)
            d = dirs64[sel]
            # Re-intersect the hit triangle in float64 (embree's own u, v are float32), with the
            # same formula as the GL fragment shader.
            b1, b2, z = _intersect_numpy(d, cam64[tri[:, 0]], cam64[tri[:, 1]], cam64[tri[:, 2]])
            w0, w1, w2 = (1.0 - b1 - b2)[:, None], b1[:, None], b2[:, None]
            a64 = attr.astype(np.float64)
            pat = w0 * a64[tri[:, 0]] + w1 * a64[tri[:, 1]] + w2 * a64[tri[:, 2]]
            n64 = nrm.astype(np.float64)
            n_cam = w0 * n64[tri[:, 0]] + w1 * n64[tri[:, 1]] + w2 * n64[tri[:, 2]]
            point = z[:, None] * d
            color[sel] = shade_numpy(scene, mat, pat, n_cam, point)
            if obj is not None:
                nocs[sel] = pat
                depth[sel] = z
                instance[sel] = obj.inst_id
                triangle[sel] = prim_id[sel]
        return RenderOutput(
            np.rint(color.reshape(H, W, 3) * 255.0).astype(np.uint8),
            nocs.reshape(H, W, 3),
            depth.reshape(H, W),
            instance.reshape(H, W),
            triangle.reshape(H, W),
        )
