"""Rotations (quaternions, geodesic angle, rotation about y, the symmetric canonicalisation), sRT
matrices, point transforms and the pinhole projection (conventions: :mod:`glissando.geometry`).
"""

from __future__ import annotations

import numpy as np

from glissando.geometry.arrays import as_float_array, check_last_dims, is_torch, swap_last

# --------------------------------------------------------------------------------------------------
# rotations


def quaternion_to_matrix(q):
    """Unit quaternions ``(..., 4)`` in ``xyzw`` order -> rotation matrices ``(..., 3, 3)``.

    The quaternion is normalised first (so a raw network output is accepted; a zero quaternion
    gives NaN). Torch (differentiable, through roma) or numpy (converted, returned as numpy).
    """
    import roma
    import torch

    check_last_dims(q, (4,), "q")
    if not is_torch(q):
        qt = torch.from_numpy(as_float_array(q, "q"))
        return quaternion_to_matrix(qt).numpy()
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return roma.unitquat_to_rotmat(q)


def matrix_to_quaternion(R):
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)``, ``xyzw``, ``w >= 0``.

    Uses roma's Markley/Shepperd conversion (robust for slightly non-orthonormal input). The sign
    is fixed to ``w >= 0`` so equal rotations give equal quaternions. Torch or numpy.
    """
    import roma
    import torch

    check_last_dims(R, (3, 3), "R")
    if not is_torch(R):
        Rt = torch.from_numpy(as_float_array(R, "R"))
        return matrix_to_quaternion(Rt).numpy()
    q = roma.rotmat_to_unitquat(R)
    sign = torch.where(q[..., 3:4] < 0, -1.0, 1.0).to(q.dtype)
    return q * sign


def geodesic_angle_deg(R1, R2):
    """Geodesic angle in degrees, ``(...)``, of ``R1 @ R2^T`` for rotations ``(..., 3, 3)``.

    Computed as ``atan2(sin, cos)`` with ``cos = (trace(M) - 1) / 2`` and ``sin`` the norm of the
    axis part ``vee(M - M^T) / 2`` of ``M = R1 R2^T``: accurate at 0 and 180 degrees, unlike
    ``arccos``, and never NaN. Numpy or torch (differentiable except exactly at angle 0).
    """
    check_last_dims(R1, (3, 3), "R1")
    check_last_dims(R2, (3, 3), "R2")
    M = R1 @ swap_last(R2)
    cos = (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0) / 2.0
    ax = M[..., 2, 1] - M[..., 1, 2]
    ay = M[..., 0, 2] - M[..., 2, 0]
    az = M[..., 1, 0] - M[..., 0, 1]
    if is_torch(M):
        import torch

        sin = torch.sqrt(ax * ax + ay * ay + az * az) / 2.0
        return torch.rad2deg(torch.atan2(sin, cos))
    sin = np.sqrt(ax * ax + ay * ay + az * az) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def rotation_y(phi):
    """Rotation by ``phi`` radians about +y: ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]`` (..., 3, 3).

    Numpy (also for Python floats) or torch.
    """
    if is_torch(phi):
        import torch

        c, s = torch.cos(phi), torch.sin(phi)
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        rows = [
            torch.stack([c, zero, s], -1),
            torch.stack([zero, one, zero], -1),
            torch.stack([-s, zero, c], -1),
        ]
        return torch.stack(rows, -2)
    phi = np.asarray(phi, dtype=np.float64)
    c, s = np.cos(phi), np.sin(phi)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack(
        [np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1), np.stack([-s, zero, c], -1)],
        -2,
    )


def canonicalize_symmetric_rotation(R, return_angle: bool = False):
    """Canonical representative of a rotation of a shape symmetric about its own y axis.

    docs/formats.md 1.6 (Object-DeformNet's rule): ``phi = atan2(R02 - R20, R00 + R22)`` and
    ``R <- R @ Ry(-phi)``. Afterwards ``R02 == R20`` and ``R00 + R22 >= 0``; the symmetry axis
    ``R[:, 1]`` is unchanged, and applying it twice changes nothing. Canonical points that must
    keep their posed positions transform as ``x <- Ry(phi) @ x``.

    Args:
        R: ``(..., 3, 3)`` rotations, numpy or torch (batched).
        return_angle: also return ``phi`` ``(...)`` in radians.
    Returns:
        ``R_canonical`` ``(..., 3, 3)``, or ``(R_canonical, phi)``.
    """
    check_last_dims(R, (3, 3), "R")
    if is_torch(R):
        import torch

        phi = torch.atan2(R[..., 0, 2] - R[..., 2, 0], R[..., 0, 0] + R[..., 2, 2])
    else:
        R = as_float_array(R, "R")
        phi = np.arctan2(R[..., 0, 2] - R[..., 2, 0], R[..., 0, 0] + R[..., 2, 2])
    Ry = rotation_y(-phi)
    if not is_torch(R):
        Ry = Ry.astype(R.dtype, copy=False)
    out = R @ Ry
    return (out, phi) if return_angle else out


def compose_srt(s, R, t):
    """``(s (...), R (..., 3, 3), t (..., 3))`` -> 4x4 sRT matrices ``(..., 4, 4)`` (numpy)."""
    R = as_float_array(R, "R")
    check_last_dims(R, (3, 3), "R")
    s = np.asarray(s, dtype=R.dtype)
    t = np.asarray(t, dtype=R.dtype)
    batch = np.broadcast_shapes(R.shape[:-2], s.shape, t.shape[:-1])
    out = np.zeros(batch + (4, 4), dtype=R.dtype)
    out[..., :3, :3] = s[..., None, None] * R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def decompose_srt(RT, orthonormalize: bool = False):
    """4x4 sRT matrices ``(..., 4, 4)`` -> ``(s (...), R (..., 3, 3), t (..., 3))`` (numpy).

    The project's one sRT split: ``s = cbrt(det(sR))`` and ``R = sR / s`` (the NOCS evaluation's
    normalisation); with ``orthonormalize`` R is the rotation nearest to ``sR / s`` (SVD), for
    stored matrices whose rounding left ``sR / s`` slightly off SO(3) (the REAL275 ground-truth
    pickles). Raises ``ValueError`` where ``det(sR) <= 0`` (not a scaled rotation).
    """
    RT = as_float_array(RT, "RT")
    check_last_dims(RT, (4, 4), "RT")
    sR = RT[..., :3, :3]
    det = np.linalg.det(sR)
    if np.any(~(det > 0)):
        raise ValueError(f"RT: the 3x3 block must be a scaled rotation (det > 0), got det={det}")
    s = np.cbrt(det)
    R = sR / s[..., None, None]
    if orthonormalize:
        U, _, Vt = np.linalg.svd(R)
        D = np.ones(R.shape[:-1])
        D[..., 2] = np.sign(np.linalg.det(U @ Vt))
        R = (U * D[..., None, :]) @ Vt
    return s, R, RT[..., :3, 3].copy()


# --------------------------------------------------------------------------------------------------
# transforms and projection


def transform_points(x, R, t, s=None):
    """``s * x @ R^T + t``: canonical points ``(..., N, 3)`` -> camera points ``(..., N, 3)``.

    ``R (..., 3, 3)``, ``t (..., 3)`` metres, ``s (...)`` or a Python number (default 1).
    Numpy or torch; batch dimensions broadcast.
    """
    check_last_dims(x, (3,), "x")
    check_last_dims(R, (3, 3), "R")
    check_last_dims(t, (3,), "t")
    y = x @ swap_last(R)
    if s is not None:
        if isinstance(s, (int, float)):
            y = y * s
        else:
            y = y * s[..., None, None]
    return y + t[..., None, :]


def project_points(x_cam, K):
    """Pinhole projection: camera points ``(..., N, 3)`` with ``K (..., 3, 3)`` -> pixels
    ``(..., N, 2)`` as ``(u, v)``.

    ``(u, v) = (p_0 / p_2, p_1 / p_2)`` with ``p = K x``. Points must have ``z > 0``; no clamping is
    applied (so ``z = 0`` gives inf and gradients stay exact elsewhere). Numpy or torch.
    """
    check_last_dims(x_cam, (3,), "x_cam")
    check_last_dims(K, (3, 3), "K")
    p = x_cam @ swap_last(K)
    return p[..., :2] / p[..., 2:3]
