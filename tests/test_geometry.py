"""Tests of glissando.geometry: rotations, projection, crops and K_crop, back-projection, Umeyama
(plain and RANSAC) and the symmetric-rotation canonicalisation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import roma
import torch
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from glissando import geometry as geo
from glissando.geometry import alignment

SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def random_rotations(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


# --------------------------------------------------------------------------------------------------
# rotations


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_quaternion_matrix_round_trip(batch):
    torch.manual_seed(0)
    q = torch.randn(*batch, 4, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    R = geo.quaternion_to_matrix(q)
    assert R.shape == (*batch, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    assert torch.all(torch.linalg.det(R) > 0.999)
    q2 = geo.matrix_to_quaternion(R)
    assert torch.all(q2[..., 3] >= 0)
    # q and -q are the same rotation; the returned representative has w >= 0.
    q_pos = torch.where(q[..., 3:4] < 0, -q, q)
    torch.testing.assert_close(q2, q_pos)
    torch.testing.assert_close(geo.quaternion_to_matrix(q2), R)


def test_quaternion_xyzw_order_matches_scipy():
    # scipy's Rotation also uses scalar-last (x, y, z, w) quaternions: an independent reference.
    rot = Rotation.random(7, random_state=3)
    q = rot.as_quat()  # xyzw
    np.testing.assert_allclose(geo.quaternion_to_matrix(q), rot.as_matrix(), atol=1e-12)
    q_back = geo.matrix_to_quaternion(rot.as_matrix())
    assert isinstance(q_back, np.ndarray)
    np.testing.assert_allclose(np.abs(np.sum(q_back * q, axis=1)), 1.0, atol=1e-12)


def test_quaternion_to_matrix_normalises_and_has_gradients():
    q = torch.tensor([[0.0, 0.0, 2.0, 0.0]], dtype=torch.float64)  # 180 deg about z, not unit
    R = geo.quaternion_to_matrix(q)
    torch.testing.assert_close(R[0], torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=R.dtype)))
    qr = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(geo.quaternion_to_matrix, (qr,))


def _geodesic_naive_deg(R1, R2):
    # Slow, obviously correct twin: one matrix at a time through arccos of the clipped cosine.
    out = np.empty(R1.shape[:-2])
    for idx in np.ndindex(*R1.shape[:-2]):
        c = (np.trace(R1[idx] @ R2[idx].T) - 1) / 2
        out[idx] = math.degrees(math.acos(min(1.0, max(-1.0, c))))
    return out


@pytest.mark.parametrize("n", [1, 10, 100])
def test_geodesic_angle_matches_naive(n):
    R1, R2 = random_rotations(n, 1), random_rotations(n, 2)
    np.testing.assert_allclose(
        geo.geodesic_angle_deg(R1, R2), _geodesic_naive_deg(R1, R2), atol=1e-6
    )
    torch_val = geo.geodesic_angle_deg(torch.from_numpy(R1), torch.from_numpy(R2))
    np.testing.assert_allclose(torch_val.numpy(), _geodesic_naive_deg(R1, R2), atol=1e-6)


def test_geodesic_angle_known_values_and_gradient():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    base = random_rotations(1, 5)[0]
    for deg in [1e-4, 0.5, 37.0, 90.0, 179.9, 180.0]:
        Rd = Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
        got = geo.geodesic_angle_deg(Rd @ base, base)
        assert abs(got - deg) < 1e-7, (deg, got)
    # Gradients match the arccos formula's (away from 0 and 180 degrees).
    R1 = torch.from_numpy(random_rotations(6, 7)).requires_grad_(True)
    R2 = torch.from_numpy(random_rotations(6, 8))
    geo.geodesic_angle_deg(R1, R2).sum().backward()
    R1b = R1.detach().clone().requires_grad_(True)
    cos = ((R1b @ R2.transpose(-1, -2)).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    torch.rad2deg(torch.acos(cos)).sum().backward()
    # The two formulas agree on SO(3); their gradients agree on the tangent space only, so compare
    # the directional derivatives along the tangent directions R1 hat(w) of R1 -> R1 exp(hat(w)).
    w = torch.randn(6, 3, dtype=torch.float64)
    zero = torch.zeros(6, dtype=torch.float64)
    hat = torch.stack(
        [
            torch.stack([zero, -w[:, 2], w[:, 1]], -1),
            torch.stack([w[:, 2], zero, -w[:, 0]], -1),
            torch.stack([-w[:, 1], w[:, 0], zero], -1),
        ],
        -2,
    )
    tangent = R1.detach() @ hat
    d1 = (R1.grad * tangent).sum(dim=(-1, -2))
    d2 = (R1b.grad * tangent).sum(dim=(-1, -2))
    torch.testing.assert_close(d1, d2, rtol=1e-3, atol=1e-4)


# --------------------------------------------------------------------------------------------------
# transforms and projection


def _transform_project_naive(x, R, t, s, K):
    out = np.empty(x.shape[:-1] + (2,))
    for b in range(x.shape[0]):
        for i in range(x.shape[1]):
            p = s[b] * R[b] @ x[b, i] + t[b]
            h = K[b] @ p
            out[b, i] = h[:2] / h[2]
    return out


@pytest.mark.parametrize("n", [1, 7, 50])
def test_transform_and_project_match_naive(n):
    rng = np.random.default_rng(n)
    B = 3
    x = rng.uniform(-0.5, 0.5, (B, n, 3))
    R = random_rotations(B, n)
    t = np.stack([rng.uniform(-0.2, 0.2, B), rng.uniform(-0.2, 0.2, B), rng.uniform(0.5, 2, B)], 1)
    s = rng.uniform(0.1, 0.4, B)
    K = np.tile(np.array([[577.5, 0.3, 319.5], [0, 570.0, 239.5], [0, 0, 1]]), (B, 1, 1))
    want = _transform_project_naive(x, R, t, s, K)
    got = geo.project_points(geo.transform_points(x, R, t, s), K)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    xt, Rt, tt, st, Kt = (torch.tensor(a, requires_grad=True) for a in (x, R, t, s, K))
    got_t = geo.project_points(geo.transform_points(xt, Rt, tt, st), Kt)
    np.testing.assert_allclose(got_t.detach().numpy(), want, rtol=1e-12)
    # Gradients against autograd of a per-point torch loop (the naive twin in torch).
    got_t.sum().backward()
    grads = [a.grad.clone() for a in (xt, Rt, tt, st, Kt)]
    xs, Rs, ts, ss, Ks = (torch.tensor(a, requires_grad=True) for a in (x, R, t, s, K))
    total = 0
    for b in range(B):
        for i in range(n):
            h = Ks[b] @ (ss[b] * Rs[b] @ xs[b, i] + ts[b])
            total = total + (h[:2] / h[2]).sum()
    total.backward()
    for g, ref in zip(grads, (xs.grad, Rs.grad, ts.grad, ss.grad, Ks.grad)):
        torch.testing.assert_close(g, ref)


def test_transform_points_default_scale_and_shape_errors():
    x = np.ones((4, 3))
    np.testing.assert_allclose(
        geo.transform_points(x, np.eye(3), np.array([1.0, 2, 3])), x + [1, 2, 3]
    )
    with pytest.raises(ValueError, match="x must have shape"):
        geo.transform_points(np.ones((4, 2)), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="K must have shape"):
        geo.project_points(np.ones((4, 3)), np.eye(2))


# --------------------------------------------------------------------------------------------------
# boxes, crops and intrinsics


def test_square_box_values():
    box = geo.square_box((10.0, 20.0, 30.0, 60.0), margin=0.5)
    # w=20, h=40 -> side 60, centre (20, 40)
    np.testing.assert_allclose(box, [-10.0, 10.0, 50.0, 70.0])
    tiny = geo.square_box(np.array([5.0, 5.0, 5.5, 5.0]), margin=0.0, min_size=8.0)
    np.testing.assert_allclose(tiny, [1.25, 1.0, 9.25, 9.0])
    batch = geo.square_box(torch.tensor([[0.0, 0.0, 4.0, 2.0], [1.0, 1.0, 2.0, 5.0]]), margin=0.0)
    torch.testing.assert_close(batch, torch.tensor([[0.0, -1.0, 4.0, 3.0], [-0.5, 1.0, 3.5, 5.0]]))
    with pytest.raises(ValueError, match="x1 >= x0"):
        geo.square_box((10, 0, 5, 3), 0.1)


def test_mask_box_pixel_edges():
    mask = np.zeros((10, 12), bool)
    mask[3:5, 2:9] = True
    np.testing.assert_allclose(geo.mask_box(mask), [1.5, 2.5, 8.5, 4.5])
    with pytest.raises(ValueError, match="empty"):
        geo.mask_box(np.zeros((3, 3)))


def test_crop_intrinsics_formula_and_batch():
    K = np.array([[591.0, 0.0, 322.5], [0.0, 590.2, 244.1], [0.0, 0.0, 1.0]])
    box = np.array([100.25, 50.5, 300.25, 250.5])
    Kc = geo.crop_intrinsics(K, box, (128, 128))
    sx = sy = 128 / 200
    want = np.array(
        [
            [591.0 * sx, 0.0, (322.5 - 100.25) * sx - 0.5],
            [0.0, 590.2 * sy, (244.1 - 50.5) * sy - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(Kc, want, rtol=1e-12)
    # The whole image resized to its own size is the identity.
    full = geo.crop_intrinsics(K, (-0.5, -0.5, 639.5, 479.5), (640, 480))
    np.testing.assert_allclose(full, K, rtol=1e-12)
    Kt = geo.crop_intrinsics(
        torch.tensor(np.stack([K, K])), torch.tensor(np.stack([box, box + 3])), (64, 48)
    )
    np.testing.assert_allclose(Kt[1].numpy(), geo.crop_intrinsics(K, box + 3, (64, 48)))


def _gaussian_blob(height, width, u, v, sigma):
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    return np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * sigma**2))


def _centroid(img):
    rows, cols = np.mgrid[: img.shape[0], : img.shape[1]]
    return np.array([(cols * img).sum(), (rows * img).sum()]) / img.sum()


def test_single_bright_pixel_lands_on_k_crop_projection():
    """A 3-D point projects (with K) onto a pixel made bright; after crop+resize its projection
    with K_crop is exactly the output pixel holding the bright value."""
    K = np.array([[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for _ in range(20):
        u, v = int(rng.integers(50, 590)), int(rng.integers(50, 430))
        z = rng.uniform(0.5, 2.0)
        point = np.linalg.solve(K, [u * z, v * z, z])
        np.testing.assert_allclose(geo.project_points(point[None], K)[0], [u, v], atol=1e-9)
        image = np.zeros((480, 640, 3), np.uint8)
        image[v, u] = 255
        # An integer upscale factor whose output grid holds a sample exactly at the pixel centre:
        # choose the box so that u' = (u - x0) * sx - 0.5 is an integer.
        scale = int(rng.integers(2, 5))
        side = 128 / scale
        x0 = u - (int(rng.integers(5, 120)) + 0.5) / scale
        y0 = v - (int(rng.integers(5, 120)) + 0.5) / scale
        box = (x0, y0, x0 + side, y0 + side)
        crop = geo.crop_and_resize(image, box, (128, 128))
        uv_crop = geo.project_points(point[None], geo.crop_intrinsics(K, box, (128, 128)))[0]
        np.testing.assert_allclose(uv_crop, np.round(uv_crop), atol=1e-6)
        uc, vc = np.round(uv_crop).astype(int)
        assert crop[vc, uc, 0] == 255
        assert np.unravel_index(np.argmax(crop[..., 0]), crop.shape[:2]) == (vc, uc)
        # The bilinear tent of an integer-factor upscale is symmetric about the point: centroid.
        np.testing.assert_allclose(_centroid(crop[..., 0].astype(float)), uv_crop, atol=1e-9)


@pytest.mark.parametrize("antialias", [False, True])
def test_blob_centroid_follows_k_crop_for_random_boxes(antialias):
    """A smooth blob at a sub-pixel position: its centroid in the crop is where K_crop projects
    its 3-D point, for up- and down-scaling, non-square boxes and boxes leaving the image."""
    K = np.array([[600.0, 0, 321.3], [0, 590.0, 238.7], [0, 0, 1]])
    rng = np.random.default_rng(1)
    for _ in range(12):
        u, v = rng.uniform(150, 490), rng.uniform(120, 360)
        z = rng.uniform(0.5, 2.0)
        point = np.linalg.solve(K, [u * z, v * z, z])
        sigma = 5.0
        image = _gaussian_blob(480, 640, u, v, sigma).astype(np.float32)
        w, h = rng.uniform(40, 400), rng.uniform(40, 400)
        x0, y0 = u - rng.uniform(0.3, 0.7) * w, v - rng.uniform(0.3, 0.7) * h
        box = (x0, y0, x0 + w, y0 + h)
        out = (96, 80)
        crop = geo.crop_and_resize(image, box, out, antialias=antialias)
        assert crop.shape == (80, 96) and crop.dtype == np.float32
        uv_crop = geo.project_points(point[None], geo.crop_intrinsics(K, box, out))[0]
        # Tolerance: 2% of an output pixel-sized blob width (the blob is >= 0.5 px wide after a 8x
        # downscale; bilinear sampling of a sampled Gaussian biases the centroid very little).
        np.testing.assert_allclose(_centroid(crop.astype(np.float64)), uv_crop, atol=0.05)


@pytest.mark.parametrize("shape", [(37, 53), (40, 30, 3), (25, 31, 1)])
@pytest.mark.parametrize("box", [(3.2, -4.7, 30.1, 20.0), (-10.0, -10.0, 60.0, 50.0), (5, 5, 9, 8)])
def test_crop_and_resize_matches_scipy_map_coordinates(shape, box):
    rng = np.random.default_rng(2)
    image = rng.uniform(0, 1, shape)
    out = (23, 17)
    got = geo.crop_and_resize(image, box, out)
    # Twin: scipy's order-1 spline with zero padding ("grid-constant") at the mapped positions.
    x0, y0, x1, y1 = box
    u = (np.arange(out[0]) + 0.5) * (x1 - x0) / out[0] + x0
    v = (np.arange(out[1]) + 0.5) * (y1 - y0) / out[1] + y0
    vv, uu = np.meshgrid(v, u, indexing="ij")
    channels = image[..., None] if image.ndim == 2 else image
    want = np.stack(
        [
            map_coordinates(channels[..., c], [vv, uu], order=1, mode="grid-constant", cval=0.0)
            for c in range(channels.shape[2])
        ],
        -1,
    )
    want = want[..., 0] if image.ndim == 2 else want
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_crop_and_resize_nearest_dtypes_and_errors():
    ids = np.arange(20 * 30, dtype=np.uint16).reshape(20, 30)
    box = (-2.5, 3.5, 27.5, 13.5)
    got = geo.crop_and_resize(ids, box, (15, 5), order=0, fill=7)
    assert got.dtype == np.uint16
    for r in range(5):
        for c in range(15):
            u = (c + 0.5) * 2 - 2.5
            v = (r + 0.5) * 2 + 3.5
            ui, vi = math.floor(u + 0.5), math.floor(v + 0.5)
            want = ids[vi, ui] if 0 <= ui < 30 and 0 <= vi < 20 else 7
            assert got[r, c] == want
    # The full-image box at the image's own size is the identity (pixel-edge box convention).
    rgb = np.random.default_rng(0).integers(0, 256, (12, 17, 3), dtype=np.uint8)
    np.testing.assert_array_equal(geo.crop_and_resize(rgb, (-0.5, -0.5, 16.5, 11.5), (17, 12)), rgb)
    np.testing.assert_array_equal(
        geo.crop_and_resize(rgb, (-0.5, -0.5, 16.5, 11.5), (17, 12), order=0), rgb
    )
    # Nearest sampling of bytes, booleans and floats gives the values of sampling a float copy
    # (it copies no image: the masks' and NOCS maps' path in the NOCS loader).
    rng = np.random.default_rng(1)
    for image in (rgb, rng.random((12, 17)) > 0.5, rng.random((12, 17, 3)).astype(np.float32)):
        for box in ((-3.2, 1.1, 20.4, 9.7), (2.0, -4.0, 9.0, 3.0)):
            fast = geo.crop_and_resize(image, box, (9, 7), order=0)
            slow = geo.crop_and_resize(image.astype(np.float64), box, (9, 7), order=0)
            assert fast.dtype == image.dtype
            np.testing.assert_array_equal(fast.astype(np.float64), slow)
    # A 2x upscale of pixel (1, 1) = box (0.5, 0.5, 1.5, 1.5) samples u, v in {0.75, 1.25}; the
    # image 3 v + u is linear, so bilinear interpolation reproduces it exactly.
    ramp = np.arange(9.0).reshape(3, 3)
    np.testing.assert_allclose(
        geo.crop_and_resize(ramp, (0.5, 0.5, 1.5, 1.5), (2, 2)), [[3.0, 3.5], [4.5, 5.0]]
    )
    # At the corner pixel (0, 0) the samples at -0.25 blend with the zero padding: 0.75 * 0.75.
    one = np.zeros((3, 3))
    one[0, 0] = 1.0
    np.testing.assert_allclose(geo.crop_and_resize(one, (-0.5, -0.5, 0.5, 0.5), (2, 2)), 0.5625)
    img8 = np.full((10, 10, 3), 200, np.uint8)
    up = geo.crop_and_resize(img8, (-0.5, -0.5, 9.5, 9.5), (20, 20))
    assert up.dtype == np.uint8 and np.all(up[2:-2, 2:-2] == 200)
    with pytest.raises(ValueError, match="x1 > x0"):
        geo.crop_and_resize(img8, (5, 5, 5, 9), (4, 4))
    with pytest.raises(ValueError, match="out_size"):
        geo.crop_and_resize(img8, (0, 0, 5, 9), (4, 0))
    with pytest.raises(ValueError, match="image must be"):
        geo.crop_and_resize(np.zeros((2, 3, 4, 5)), (0, 0, 1, 1), (4, 4))


@pytest.mark.parametrize("out", [(16, 16), (31, 20)])
def test_crop_and_resize_torch_matches_numpy(out):
    rng = np.random.default_rng(3)
    images = rng.uniform(0, 1, (3, 2, 40, 50))
    boxes = np.array([[3.2, -4.7, 30.1, 20.0], [-10.0, -10.0, 60.0, 50.0], [10, 12, 14, 13.5]])
    got = geo.crop_and_resize_torch(torch.tensor(images), torch.tensor(boxes), out)
    assert got.shape == (3, 2, out[1], out[0])
    for b in range(3):
        want = geo.crop_and_resize(images[b].transpose(1, 2, 0), boxes[b], out).transpose(2, 0, 1)
        np.testing.assert_allclose(got[b].numpy(), want, atol=1e-10)
    # Gradient with respect to the image: grid_sample's adjoint equals the numpy sampler's
    # linear map applied transposed (check via a random linear functional).
    img_t = torch.tensor(images, requires_grad=True)
    weights = torch.tensor(rng.normal(size=(3, 2, out[1], out[0])))
    (geo.crop_and_resize_torch(img_t, torch.tensor(boxes), out) * weights).sum().backward()
    probe = rng.normal(size=images.shape)
    lhs = (img_t.grad.numpy() * probe).sum()
    rhs = sum(
        (
            geo.crop_and_resize(probe[b].transpose(1, 2, 0), boxes[b], out).transpose(2, 0, 1)
            * weights[b].numpy()
        ).sum()
        for b in range(3)
    )
    assert abs(lhs - rhs) < 1e-9 * max(1.0, abs(rhs))


# --------------------------------------------------------------------------------------------------
# depth


def test_backproject_depth_round_trip():
    K = np.array([[577.5, 0.7, 319.5], [0, 577.5, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.4, 3.0, (48, 64))
    depth[5, 7] = 0.0
    depth[6, 8] = np.nan
    mask = np.ones_like(depth, bool)
    mask[:, :3] = False
    points, pixels = geo.backproject_depth(depth, K, mask)
    assert points.shape == (48 * 61 - 2, 3) and pixels.shape == (48 * 61 - 2, 2)
    assert pixels.dtype == np.int64 and not np.any(pixels[:, 0] < 3)
    np.testing.assert_allclose(points[:, 2], depth[pixels[:, 1], pixels[:, 0]])
    np.testing.assert_allclose(geo.project_points(points, K), pixels, atol=1e-9)
    with pytest.raises(ValueError, match="mask shape"):
        geo.backproject_depth(depth, K, mask[1:])


# --------------------------------------------------------------------------------------------------
# Umeyama


@pytest.mark.parametrize("n", [3, 4, 50, 2000])
def test_umeyama_recovers_random_similarity_exactly(n):
    rng = np.random.default_rng(n)
    for trial in range(5):
        src = rng.uniform(-0.5, 0.5, (n, 3))
        R = random_rotations(1, 10 * n + trial)[0]
        s, t = rng.uniform(0.05, 2.0), rng.normal(size=3)
        dst = s * src @ R.T + t
        s_hat, R_hat, t_hat = geo.umeyama(src, dst)
        assert abs(s_hat - s) < 1e-10
        np.testing.assert_allclose(R_hat, R, atol=1e-10)
        np.testing.assert_allclose(t_hat, t, atol=1e-10)


def test_umeyama_matches_roma_and_handles_reflection_and_planes():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(40, 3))
    dst = 0.7 * src @ random_rotations(1, 0)[0].T + 0.1 * rng.normal(size=(40, 3))
    s_hat, R_hat, t_hat = geo.umeyama(src, dst)
    # Independent implementation: roma's rigid registration with scaling.
    R_r, t_r, s_r = roma.rigid_points_registration(
        torch.tensor(src), torch.tensor(dst), compute_scaling=True
    )
    np.testing.assert_allclose(R_hat, R_r.numpy(), atol=1e-10)
    np.testing.assert_allclose(t_hat, t_r.numpy(), atol=1e-10)
    assert abs(s_hat - float(s_r)) < 1e-10
    # A mirrored target still gives a proper rotation.
    _, R_m, _ = geo.umeyama(src, src * [1, 1, -1])
    assert np.linalg.det(R_m) > 0.999
    # Planar (but not collinear) points determine the similarity.
    planar = src.copy()
    planar[:, 2] = 0
    Rp = random_rotations(1, 9)[0]
    s_p, R_p, _ = geo.umeyama(planar, 2 * planar @ Rp.T + 1)
    np.testing.assert_allclose(R_p, Rp, atol=1e-9)
    assert abs(s_p - 2) < 1e-10
    _, _, _ = geo.umeyama(src, dst, with_scale=False)
    s_rigid, _, _ = geo.umeyama(src, 3 * src, with_scale=False)
    assert s_rigid == 1.0


@pytest.mark.parametrize(
    ("src", "match"),
    [
        (np.zeros((2, 3)), "at least 3"),
        (np.zeros((5, 3)), "degenerate"),
        (np.outer(np.arange(6.0), [1.0, 2.0, 3.0]), "degenerate"),
        (np.full((4, 3), np.nan), "finite"),
    ],
)
def test_umeyama_degenerate_inputs_raise(src, match):
    with pytest.raises(ValueError, match=match):
        geo.umeyama(src, src + 1.0)


def test_umeyama_shape_error():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        geo.umeyama(np.zeros((5, 3)), np.zeros((4, 3)))


@pytest.mark.parametrize("outlier_fraction", [0.0, 0.3, 0.6])
def test_umeyama_ransac_recovers_pose_and_inliers(outlier_fraction):
    rng = np.random.default_rng(6)
    n = 300
    src = rng.uniform(-0.5, 0.5, (n, 3))
    R, s, t = random_rotations(1, 11)[0], 0.25, np.array([0.1, -0.05, 0.9])
    dst = s * src @ R.T + t + rng.normal(scale=1e-4, size=(n, 3))
    outliers = rng.random(n) < outlier_fraction
    dst[outliers] += rng.uniform(-0.3, 0.3, (outliers.sum(), 3))
    s_hat, R_hat, t_hat, inliers = geo.umeyama_ransac(src, dst, threshold=0.01, iterations=300)
    assert geo.geodesic_angle_deg(R_hat, R) < 0.1
    assert abs(s_hat - s) < 1e-3 and np.linalg.norm(t_hat - t) < 1e-3
    # Every true inlier is found; the outliers kept lie within the threshold by chance.
    assert inliers[~outliers].all()
    resid = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
    assert np.all(resid[inliers & outliers] < 0.012)
    # Plain Umeyama on the same data is visibly wrong when there are outliers.
    if outlier_fraction > 0.2:
        assert geo.geodesic_angle_deg(geo.umeyama(src, dst)[1], R) > 1.0
    # Seeded: the same call gives the same answer.
    again = geo.umeyama_ransac(src, dst, threshold=0.01, iterations=300)
    np.testing.assert_array_equal(again[3], inliers)
    np.testing.assert_allclose(again[1], R_hat)


def test_umeyama_ransac_errors():
    src = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(ValueError, match="at least 4"):
        geo.umeyama_ransac(src[:3], src[:3], 0.1)
    with pytest.raises(ValueError, match="threshold"):
        geo.umeyama_ransac(src, src, 0.0)
    with pytest.raises(ValueError, match="no non-degenerate hypothesis"):
        geo.umeyama_ransac(src, np.zeros_like(src), 0.1)


def test_four_distinct_indices_are_distinct_and_cover_range():
    idx = alignment._four_distinct(np.random.default_rng(0), 5000, 6)
    assert all(len(set(row)) == 4 for row in idx.tolist())
    counts = np.bincount(idx.ravel(), minlength=6)
    np.testing.assert_allclose(counts / counts.sum(), 1 / 6, atol=0.01)


@pytest.mark.real_data
def test_umeyama_on_real_camera_sample():
    """docs/formats.md 1.4: coord-0.5 aligned to back-projected CAMERA depth fits to the coord
    map's 8-bit quantisation (about 1 mm here), and RANSAC agrees with the plain fit."""
    root = SHARED_DATA / "nocs-samples"
    if not root.is_dir():
        pytest.skip(f"real sample data not found at {root} (../shared/data is absent in a clone)")
    from PIL import Image

    stem = root / "CAMERA" / "train" / "00000" / "0000_"
    mask = np.array(Image.open(f"{stem}mask.png"))[..., 0]
    coord = np.array(Image.open(f"{stem}coord.png"))[..., :3] / 255.0
    coord[..., 2] = 1.0 - coord[..., 2]
    raw = np.array(Image.open(f"{stem}depth.png")).astype(np.int64)
    depth_mm = raw[..., 1] * 256 + raw[..., 0]
    depth_mm[depth_mm == 32001] = 0
    K = np.array([[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1]])
    ids = [i for i in np.unique(mask) if i != 255]
    assert len(ids) >= 3
    for inst in ids:
        points, pixels = geo.backproject_depth(depth_mm / 1000.0, K, mask == inst)
        nocs = coord[pixels[:, 1], pixels[:, 0]] - 0.5
        s, R, t = geo.umeyama(nocs, points)
        resid = np.linalg.norm(s * nocs @ R.T + t - points, axis=1)
        assert np.sqrt(np.mean(resid**2)) < 0.0015 and resid.max() < 0.004
        assert 0.05 < s < 1.0
        s2, R2, t2, inl = geo.umeyama_ransac(nocs, points, threshold=0.003, iterations=100)
        assert inl.mean() > 0.95
        assert geo.geodesic_angle_deg(R2, R) < 0.5 and np.linalg.norm(t2 - t) < 0.002


# --------------------------------------------------------------------------------------------------
# symmetric canonicalisation


def test_canonicalize_symmetric_rotation_properties_numpy_and_torch():
    R = random_rotations(500, 12)
    Rc, phi = geo.canonicalize_symmetric_rotation(R, return_angle=True)
    np.testing.assert_allclose(Rc[:, 0, 2], Rc[:, 2, 0], atol=1e-12)
    assert np.all(Rc[:, 0, 0] + Rc[:, 2, 2] >= -1e-12)
    np.testing.assert_allclose(Rc[:, :, 1], R[:, :, 1], atol=1e-12)  # symmetry axis unchanged
    np.testing.assert_allclose(np.linalg.det(Rc), 1.0, atol=1e-12)
    np.testing.assert_allclose(geo.canonicalize_symmetric_rotation(Rc), Rc, atol=1e-12)
    # R = Rc Ry(phi): the removed part is a rotation about the object's own y axis.
    np.testing.assert_allclose(Rc @ geo.rotation_y(phi), R, atol=1e-12)
    # A y-symmetric shape (the unit circle about y at height 0.3) poses to the same set: points
    # posed with Rc, mapped back with R^T, are still on that circle.
    theta = np.linspace(0, 2 * np.pi, 9)
    circle = np.stack([np.cos(theta), np.full(9, 0.3), np.sin(theta)], 1)
    back = np.einsum("bji,bjk,nk->bni", R, Rc, circle)
    np.testing.assert_allclose(back[..., 1], 0.3, atol=1e-12)
    np.testing.assert_allclose(np.hypot(back[..., 0], back[..., 2]), 1.0, atol=1e-12)
    # Torch, batched (2, 250), same values.
    Rt = torch.tensor(R.reshape(2, 250, 3, 3))
    np.testing.assert_allclose(geo.canonicalize_symmetric_rotation(Rt).numpy().reshape(R.shape), Rc)
    # Rotating about y leaves the canonical form unchanged.
    Ry = geo.rotation_y(np.linspace(-3, 3, 500))
    np.testing.assert_allclose(geo.canonicalize_symmetric_rotation(R @ Ry), Rc, atol=1e-10)


def test_canonicalize_symmetric_rotation_torch_gradient():
    R = torch.tensor(random_rotations(4, 13), requires_grad=True)
    assert torch.autograd.gradcheck(geo.canonicalize_symmetric_rotation, (R,))


def test_srt_compose_decompose():
    R = random_rotations(3, 14)
    s = np.array([0.2, 1.0, 3.0])
    t = np.arange(9.0).reshape(3, 3)
    RT = geo.compose_srt(s, R, t)
    s2, R2, t2 = geo.decompose_srt(RT)
    np.testing.assert_allclose(s2, s)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t)
    with pytest.raises(ValueError, match="scaled rotation"):
        geo.decompose_srt(np.diag([1.0, 1.0, -1.0, 1.0]))
