"""Geometry: rotations, projection, crops and their intrinsics, depth back-projection, Umeyama
similarity alignment (plain and RANSAC) and the symmetric-rotation canonicalisation.

One module per job, their public functions importable from here (``from glissando import
geometry``; ``geometry.crop_and_resize``): :mod:`~glissando.geometry.poses` (rotations, sRT,
transforms, projection), :mod:`~glissando.geometry.crops` (boxes, crops, ``K_crop``),
:mod:`~glissando.geometry.alignment` (depth back-projection, Umeyama) and
:mod:`~glissando.geometry.arrays` (their shared numpy-or-torch helpers).

Conventions (the project's, see ``docs/internals.md``):

- **Camera frame**: OpenCV, metres: x right, y down, z forward. ``K`` is the 3x3 intrinsic matrix
  ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``.
- **Pixels**: ``(u, v)`` = (column, row); the *centre* of the top-left pixel is ``(0, 0)``, so an
  image of width ``W`` covers ``u`` in ``[-0.5, W - 0.5]`` (pixel-edge coordinates).
- **Boxes** are ``(x0, y0, x1, y1)`` in pixel-edge coordinates: the box covering a whole
  ``W x H`` image is ``(-0.5, -0.5, W - 0.5, H - 0.5)``; its width is ``x1 - x0``.
- **Crop and resize**: a box resized to ``(W, H)`` maps
  ``u' = (u - x0) * W / (x1 - x0) - 0.5`` (and likewise ``v``): the box's left edge ``x0`` goes to
  the crop's left edge ``-0.5``. So the crop's intrinsics are ``K_crop = A @ K`` with
  ``A = [[sx, 0, -x0 sx - 0.5], [0, sy, -y0 sy - 0.5], [0, 0, 1]]``, ``sx = W / (x1 - x0)``.
  (Written with the corner-at-0 edge coordinate ``e0 = x0 + 0.5`` this is the familiar
  ``u' = (u + 0.5 - e0) sx - 0.5``.)
- **Pose**: ``x_cam = s * R @ x_can + t`` (``R`` in SO(3), ``t`` metres, ``s`` metres: the NOCS
  tight-bbox diagonal). A 4x4 "sRT" matrix is ``[[s R, t], [0, 0, 0, 1]]``.
- **Quaternions**: ``xyzw`` order (roma's), unit norm; :func:`matrix_to_quaternion` returns the
  representative with ``w >= 0``.
- **Angles** at the API are in degrees unless the name says otherwise.

Functions marked "numpy or torch" accept either and return the same kind; numpy paths compute in
the input's floating dtype (float64 for integer input).
"""

from __future__ import annotations

from glissando.geometry.alignment import backproject_depth, umeyama, umeyama_ransac
from glissando.geometry.crops import (
    crop_and_resize,
    crop_and_resize_torch,
    crop_intrinsics,
    mask_box,
    square_box,
)
from glissando.geometry.poses import (
    canonicalize_symmetric_rotation,
    compose_srt,
    decompose_srt,
    geodesic_angle_deg,
    matrix_to_quaternion,
    project_points,
    quaternion_to_matrix,
    rotation_y,
    transform_points,
)

__all__ = [
    "backproject_depth",
    "canonicalize_symmetric_rotation",
    "compose_srt",
    "crop_and_resize",
    "crop_and_resize_torch",
    "crop_intrinsics",
    "decompose_srt",
    "geodesic_angle_deg",
    "mask_box",
    "matrix_to_quaternion",
    "project_points",
    "quaternion_to_matrix",
    "rotation_y",
    "square_box",
    "transform_points",
    "umeyama",
    "umeyama_ransac",
]
