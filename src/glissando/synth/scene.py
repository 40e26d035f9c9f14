"""What a renderer draws and returns: the scene description (:class:`SceneSpec` with its
objects, meshes, materials and planes), the :class:`RenderOutput` and the :class:`Renderer`
interface (conventions: :mod:`glissando.synth.render`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PATTERN_PLAIN, PATTERN_STRIPES, PATTERN_CHECKER, PATTERN_SWIRL, PATTERN_BAND = range(5)


@dataclass
class Material:
    """Procedural surface: ``albedo = mix(color_a, color_b, pattern(p))``, Blinn-Phong lit.

    ``p`` is the canonical (NOCS) coordinate for objects and plane-local metres for the plane.
    Patterns: 0 plain, 1 stripes along y, 2 3-D checker, 3 swirl, 4 a horizontal band (label).
    """

    color_a: tuple[float, float, float] = (0.7, 0.7, 0.7)
    color_b: tuple[float, float, float] = (0.3, 0.3, 0.3)
    pattern: int = PATTERN_PLAIN
    frequency: float = 4.0
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)
    specular: float = 0.2
    shininess: float = 16.0


@dataclass
class RenderMesh:
    """Triangle arrays ready for rendering (built once per shape and cached).

    Attributes:
        positions: (V, 3) float32 canonical coordinates (also the NOCS attribute).
        normals: (V, 3) float32 unit vertex normals in the canonical frame (smooth within
            creases, split at sharp edges).
        faces: (F, 3) int32.
    """

    positions: np.ndarray
    normals: np.ndarray
    faces: np.ndarray

    @classmethod
    def from_shape(cls, vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 35.0):
        """Split vertices at edges sharper than ``crease_deg`` and compute vertex normals."""
        import trimesh

        mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
        smooth = trimesh.graph.smooth_shade(mesh, angle=np.radians(crease_deg))
        normals = np.asarray(smooth.vertex_normals, dtype=np.float32)
        return cls(
            np.ascontiguousarray(smooth.vertices, dtype=np.float32),
            np.ascontiguousarray(normals),
            np.ascontiguousarray(smooth.faces, dtype=np.int32),
        )


@dataclass
class RenderObject:
    """One object instance: ``x_cam = s * R @ x_can + t`` (metres)."""

    key: str  # names the mesh for renderer-side caching (same key = same RenderMesh)
    mesh: RenderMesh
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    s: float  # metres (bbox diagonal)
    inst_id: int  # >= 1, written to the instance map
    material: Material = field(default_factory=Material)


@dataclass
class PlaneSpec:
    """The textured support plane, a square of ``half_size`` metres around ``center``.

    ``R`` columns are the plane's local axes in the camera frame (x, y in the plane, z its normal);
    plane-local points ``(a, b, 0)`` map to ``R @ (a, b, 0) + center``.
    """

    R: np.ndarray
    center: np.ndarray
    half_size: float
    material: Material = field(default_factory=Material)


@dataclass
class SceneSpec:
    """Everything a renderer needs for one frame (camera frame throughout).

    ``light_dir`` points from the surface towards the light (unit, camera frame).
    ``background_top`` / ``background_bottom`` give the vertical gradient behind everything.
    """

    width: int
    height: int
    K: np.ndarray
    objects: list[RenderObject]
    plane: PlaneSpec | None = None
    light_dir: tuple[float, float, float] = (0.3, -0.8, -0.5)
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    light_intensity: float = 0.8
    ambient: float = 0.35
    exposure: float = 1.0
    background_top: tuple[float, float, float] = (0.6, 0.7, 0.8)
    background_bottom: tuple[float, float, float] = (0.3, 0.3, 0.35)
    near: float = 0.02
    far: float = 50.0


@dataclass
class RenderOutput:
    """Per-pixel results, all (H, W[, 3]) in image row order (row 0 = top).

    Attributes:
        color: uint8 RGB (8-bit, as written to ``_color.png``).
        nocs: float32 canonical coordinates in [-0.5, 0.5] (0 where no object).
        depth: float32 camera-space z in metres of the visible object surface (0 where no object;
            the plane and background have no depth, as in CAMERA).
        instance: int32 instance id (0 where no object).
        triangle: int32 index of the visible triangle in its object's ``RenderMesh.faces``
            (-1 where no object); lets tests compare the renderers surface by surface.
    """

    color: np.ndarray
    nocs: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    triangle: np.ndarray


class Renderer:
    """Interface: ``render(scene) -> RenderOutput``; ``name`` is ``"gl"`` or ``"embree"``."""

    name = "base"

    def render(self, scene: SceneSpec) -> RenderOutput:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass


def check_scene(scene: SceneSpec) -> None:
    """``ValueError`` for a scene no renderer can draw: a non-positive image size, a ``K`` that is
    not 3 x 3, instance ids that are not distinct and >= 1."""
    if scene.width <= 0 or scene.height <= 0:
        raise ValueError(f"image size must be positive, got {scene.width}x{scene.height}")
    K = np.asarray(scene.K)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    ids = [o.inst_id for o in scene.objects]
    if any(i < 1 for i in ids) or len(set(ids)) != len(ids):
        raise ValueError(f"instance ids must be distinct and >= 1, got {ids}")


def camera_vertices(obj: RenderObject) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float32 camera-space positions and normals of an object's mesh.

    Both renderers use these exact float32 arrays, so that they intersect the same triangles.
    """
    R = np.asarray(obj.R, np.float64)
    cam = float(obj.s) * obj.mesh.positions.astype(np.float64) @ R.T + np.asarray(obj.t, float)
    nrm = obj.mesh.normals.astype(np.float64) @ R.T
    return cam.astype(np.float32), nrm.astype(np.float32)


def plane_vertices(plane: PlaneSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The support plane's quad: camera positions, plane-local coords, normals (4, 3), faces."""
    hs = float(plane.half_size)
    local = np.array([[-hs, -hs, 0], [hs, -hs, 0], [hs, hs, 0], [-hs, hs, 0]], np.float64)
    R = np.asarray(plane.R, np.float64)
    cam = local @ R.T + np.asarray(plane.center, np.float64)
    normal = np.tile(R[:, 2], (4, 1))
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return cam.astype(np.float32), local.astype(np.float32), normal.astype(np.float32), faces
