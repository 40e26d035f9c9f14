"""Tests of glissando.metrics: Chamfer, APP, pose errors, 3D IoU (legacy and exact), VOC AP and
the NOCS mAP evaluation, Pix3D Chamfer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from glissando import metrics as M
from glissando.evaluation import nocs_map as NM
from glissando.geometry import compose_srt, rotation_y

CAMERA_ID, LAPTOP_ID, BOTTLE_ID, MUG_ID = 3, 5, 1, 6
EXTENTS = np.array([0.3, 0.5, 0.3])


def srt(t=(0.0, 0.0, 0.0), R=None, s=1.0):
    return compose_srt(s, np.eye(3) if R is None else R, np.asarray(t, dtype=float))


# --------------------------------------------------------------------------------------------------
# Chamfer, diameter, APP


def _chamfer_naive(a, b):
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return 1000 * (d2.min(1).mean() + d2.min(0).mean())


@pytest.mark.parametrize(("n", "m"), [(1, 1), (5, 9), (300, 200)])
def test_chamfer_matches_naive(n, m):
    rng = np.random.default_rng(n)
    a, b = rng.uniform(-0.5, 0.5, (n, 3)), rng.uniform(-0.5, 0.5, (m, 3))
    assert M.chamfer_x1000(a, b) == pytest.approx(_chamfer_naive(a, b), rel=1e-12)
    batched = M.chamfer_x1000(np.stack([a, a + 0.1]), np.stack([b, b]))
    assert batched.shape == (2,)
    assert batched[1] == pytest.approx(_chamfer_naive(a + 0.1, b), rel=1e-12)


def test_chamfer_hand_case_and_errors():
    # One point each, 0.1 apart: 0.01 per direction, summed, x1000 = 20.
    assert M.chamfer_x1000([[0, 0, 0]], [[0.1, 0, 0]]) == pytest.approx(20.0)
    with pytest.raises(ValueError, match="pc1 must be"):
        M.chamfer_x1000(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="empty"):
        M.chamfer_x1000(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="share B"):
        M.chamfer_x1000(np.zeros((2, 4, 3)), np.zeros((3, 4, 3)))


@pytest.mark.parametrize("n", [2, 10, 500])
def test_diameter_matches_all_pairs(n):
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3)) * [1.0, 0.3, 2.0]
    brute = pdist(pts).max()
    assert M.diameter(pts) == pytest.approx(brute, rel=1e-12)
    flat = pts.copy()
    flat[:, 2] = 0.0  # coplanar: no 3-D hull
    brute_flat = pdist(flat).max()
    assert M.diameter(flat) == pytest.approx(brute_flat, rel=1e-12)


def test_app_on_shifted_copies():
    rng = np.random.default_rng(0)
    pc = rng.uniform(-0.1, 0.1, (400, 3)) + [0, 0, 1.0]
    d = M.diameter(pc)
    # A copy shifted by delta has every nearest-neighbour distance <= delta (its own twin is there).
    small = pc + [0.15 * d, 0, 0]
    m1, m2, d_gt, d_pred = M.app_distances(pc, small)
    assert m1 <= 0.15 * d + 1e-12 and m2 <= 0.15 * d + 1e-12
    assert d_gt == pytest.approx(d) and d_pred == pytest.approx(d)
    assert M.app(pc, small, alpha=0.2) == 1.0 and M.app(pc, small, alpha=0.5) == 1.0
    # Shifted by 2 diameters, every distance is at least one diameter: APP fails at both alphas.
    far = pc + [2 * d, 0, 0]
    assert M.app(pc, far, 0.2) == 0.0 and M.app(pc, far, 0.5) == 0.0
    # m1 and m2 are means of nearest-neighbour distances (naive twin); APP uses each own diameter.
    other = rng.uniform(-0.1, 0.1, (150, 3)) * [1, 3, 1] + [0, 0, 1.0]
    dist = np.linalg.norm(pc[:, None] - other[None], axis=2)
    m1, m2, _, d_pred = M.app_distances(pc, other)
    assert m1 == pytest.approx(dist.min(1).mean()) and m2 == pytest.approx(dist.min(0).mean())
    want = float(m1 <= 0.2 * d and m2 <= 0.2 * d_pred)
    assert M.app(pc, other, 0.2) == want
    # A pure scale-up: the gt-side test passes, the prediction-side test uses the larger diameter.
    with pytest.raises(ValueError, match="alpha"):
        M.app(pc, pc, 0.0)


def test_pix3d_chamfer_normalises_each_cloud():
    rng = np.random.default_rng(1)
    gt = rng.uniform(0, 1, (300, 3)) * [2.0, 1.0, 0.5]
    # A scaled and shifted copy of the same shape scores 0 under the protocol.
    assert M.pix3d_chamfer(3.0 * gt + [5, -2, 1], gt) == pytest.approx(0.0, abs=1e-12)
    norm = M.pix3d_normalize(gt)
    lo, hi = norm.min(0), norm.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    assert (hi - lo).max() == pytest.approx(2.0)
    pred = rng.uniform(0, 1, (200, 3))
    assert M.pix3d_chamfer(pred, gt) == pytest.approx(
        _chamfer_naive(M.pix3d_normalize(pred), norm), rel=1e-12
    )


# --------------------------------------------------------------------------------------------------
# pose errors


def test_rotation_error_plain_symmetric_and_scaled():
    R = Rotation.random(random_state=2).as_matrix()
    for deg in (0.0, 3.0, 45.0, 120.0):
        about_y = R @ rotation_y(np.radians(deg))
        about_x = R @ Rotation.from_euler("x", deg, degrees=True).as_matrix()
        # Symmetric objects: rotation about their own y axis is no error; tilts are.
        assert M.rotation_error_deg(about_y, R, symmetric=True) == pytest.approx(0.0, abs=1e-5)
        assert M.rotation_error_deg(about_y, R) == pytest.approx(deg, abs=1e-5)
        assert M.rotation_error_deg(about_x, R, symmetric=True) == pytest.approx(deg, abs=1e-5)
        # Scaled rotations (the 3x3 block of an sRT) are normalised by cbrt(det).
        assert M.rotation_error_deg(0.3 * about_x, 2.0 * R) == pytest.approx(deg, abs=1e-5)
    # Batched with a per-item symmetric flag.
    A = np.stack([R @ rotation_y(0.5), R @ rotation_y(0.5)])
    out = M.rotation_error_deg(A, np.stack([R, R]), symmetric=np.array([True, False]))
    np.testing.assert_allclose(out, [0.0, np.degrees(0.5)], atol=1e-5)
    with pytest.raises(ValueError, match="det > 0"):
        M.rotation_error_deg(-np.eye(3), np.eye(3))


def test_rotation_error_clipping_versus_official_nan():
    # A unit-determinant matrix whose "cosine" exceeds 1: the official code gives NaN.
    e = 1e-4
    B = np.diag([1 + e, 1 + e, 1 / (1 + e) ** 2])
    assert M.rotation_error_deg(np.eye(3), B) == pytest.approx(0.0, abs=1e-6)
    assert math.isnan(M.rotation_error_deg(np.eye(3), B, clip=False))


def test_translation_error_and_accuracies():
    assert M.translation_error_cm([0, 0, 1], [0.03, 0.04, 1]) == pytest.approx(5.0)
    np.testing.assert_allclose(M.translation_error_cm(np.zeros((2, 3)), np.eye(3)[:2]), [100, 100])
    rot = np.array([1.0, 9.9, 10.0, 4.0, np.nan])
    trans = np.array([1.0, 9.9, 1.0, 11.0, 1.0])
    assert M.pose_accuracy(rot, trans) == pytest.approx(2 / 5)  # strict <, NaN fails
    acc = M.degree_cm_accuracy(rot, trans, pairs=((5, 2), (10, 10)))
    assert acc == {"5deg2cm": pytest.approx(1 / 5), "10deg10cm": pytest.approx(2 / 5)}


# --------------------------------------------------------------------------------------------------
# 3D IoU


def _legacy_iou_as_official(RT_1, RT_2, s1, s2):
    # Twin written in the official code's own layout: corners as a (3, 8) array, min/max over
    # axis 0 (over x, y, z of each corner).
    def corners_3x8(RT, s):
        signs = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)]).T
        homog = np.vstack([signs * (np.asarray(s)[:, None] / 2), np.ones((1, 8))])
        return (RT @ homog)[:3]

    b1, b2 = corners_3x8(RT_1, s1), corners_3x8(RT_2, s2)
    mx1, mn1, mx2, mn2 = b1.max(0), b1.min(0), b2.max(0), b2.min(0)
    lo, hi = np.maximum(mn1, mn2), np.minimum(mx1, mx2)
    inter = 0.0 if (hi - lo).min() < 0 else np.prod(hi - lo)
    with np.errstate(invalid="ignore", divide="ignore"):
        return inter / (np.prod(mx1 - mn1) + np.prod(mx2 - mn2) - inter)


def _exact_iou_halfspaces(RT_1, RT_2, s1, s2):
    # Independent twin: scipy HalfspaceIntersection of the 12 face planes, interior point from a
    # Chebyshev-centre linear programme.
    def halfspaces(RT, s):
        Mi = np.linalg.inv(RT[:3, :3] * (np.asarray(s) / 2))
        c = RT[:3, 3]
        rows = []
        for k in range(3):
            for sign in (1, -1):
                a = sign * Mi[k]
                rows.append(np.append(a, -(a @ c) - 1.0))  # a x + b <= 0
        return np.array(rows)

    H = np.vstack([halfspaces(RT_1, s1), halfspaces(RT_2, s2)])
    A, b = H[:, :3], -H[:, 3]
    norms = np.linalg.norm(A, axis=1)
    lp = linprog(
        [0, 0, 0, -1],
        A_ub=np.hstack([A, norms[:, None]]),
        b_ub=b,
        bounds=[(None, None)] * 3 + [(0, None)],
    )
    v1 = abs(np.linalg.det(RT_1[:3, :3] * np.asarray(s1)))
    v2 = abs(np.linalg.det(RT_2[:3, :3] * np.asarray(s2)))
    if lp.status != 0 or lp.x[3] < 1e-9:
        inter = 0.0
    else:
        inter = ConvexHull(HalfspaceIntersection(H, lp.x[:3]).intersections).volume
    return inter / (v1 + v2 - inter)


def test_iou_hand_cases():
    I = srt()
    # Identical non-cube boxes: 1.0 for both.
    assert NM.iou_3d_legacy(I, I, EXTENTS, EXTENTS) == pytest.approx(1.0)
    assert NM.iou_3d(I, I, EXTENTS, EXTENTS) == pytest.approx(1.0)
    # 0.1 m shift along x of a 0.3 x 0.5 x 0.3 box: 0.2/0.3 overlap -> exact IoU 0.2/0.4 = 0.5;
    # the legacy value is 0.289 (docs/formats.md 1.7).
    shifted = srt((0.1, 0, 0))
    assert NM.iou_3d(shifted, I, EXTENTS, EXTENTS) == pytest.approx(0.5, abs=1e-12)
    assert NM.iou_3d_legacy(shifted, I, EXTENTS, EXTENTS) == pytest.approx(0.289, abs=5e-4)
    # Identical cubes at the origin: every corner's x, y, z span is 0 -> 0/0 = NaN (official).
    cube = np.full(3, 0.3)
    assert math.isnan(NM.iou_3d_legacy(I, I, cube, cube))
    assert NM.iou_3d(I, I, cube, cube) == pytest.approx(1.0)
    # Nested, disjoint and touching boxes (exact).
    assert NM.iou_3d(I, I, EXTENTS / 2, EXTENTS) == pytest.approx(1 / 8)
    assert NM.iou_3d(srt((1, 0, 0)), I, EXTENTS, EXTENTS) == 0.0
    assert NM.iou_3d(srt((0.3, 0, 0)), I, EXTENTS, EXTENTS) == pytest.approx(0.0, abs=1e-12)
    # The sRT scale makes the box metric: a twice-scaled box holds the unit one: 1/8.
    assert NM.iou_3d(srt(s=2.0), I, EXTENTS, EXTENTS) == pytest.approx(1 / 8)


def test_iou_symmetric_takes_best_rotation_about_y():
    gt = srt((0, 0, 1))
    # A 0.3 x 0.5 x 0.2 box rotated 90 deg about y: poor plain IoU, perfect after the symmetry
    # search (the 20 steps are 18 deg apart; step 15 turns it back by 270 deg = -90 deg).
    ext = np.array([0.3, 0.5, 0.2])
    pred = srt((0, 0, 1), R=rotation_y(np.pi / 2))
    plain = NM.iou_3d(pred, gt, ext, ext)
    assert plain < 0.7
    assert NM.iou_3d(pred, gt, ext, ext, symmetric=True) == pytest.approx(1.0)
    assert NM.iou_3d_legacy(pred, gt, ext, ext, symmetric=True) >= NM.iou_3d_legacy(
        pred, gt, ext, ext
    )


def test_exact_iou_matches_halfspace_twin_and_is_symmetric():
    rng = np.random.default_rng(3)
    for trial in range(30):
        R1, R2 = Rotation.random(2, random_state=rng.integers(1 << 30)).as_matrix()
        if trial % 2:  # nearly coincident boxes too, for large overlaps
            R2 = R1 @ Rotation.from_rotvec(rng.normal(scale=0.2, size=3)).as_matrix()
        s1, s2 = rng.uniform(0.5, 1.5, 2)
        t1 = rng.normal(scale=0.1, size=3)
        t2 = t1 + rng.normal(scale=0.15 if trial % 2 == 0 else 0.02, size=3)
        e1, e2 = rng.uniform(0.1, 0.6, 3), rng.uniform(0.1, 0.6, 3)
        A, B = srt(t1, R1, s1), srt(t2, R2, s2)
        got = NM.iou_3d(A, B, e1, e2)
        assert got == pytest.approx(_exact_iou_halfspaces(A, B, e1, e2), abs=1e-9)
        assert got == pytest.approx(NM.iou_3d(B, A, e2, e1), abs=1e-12)
        # Invariant under a common rigid motion.
        G = srt(rng.normal(size=3), Rotation.random(random_state=1).as_matrix())
        assert NM.iou_3d(G @ A, G @ B, e1, e2) == pytest.approx(got, abs=1e-9)


def test_legacy_iou_matches_official_layout_twin():
    rng = np.random.default_rng(4)
    for _ in range(30):
        R1, R2 = Rotation.random(2, random_state=rng.integers(1 << 30)).as_matrix()
        A = srt(rng.normal(scale=0.2, size=3) + [0, 0, 1], R1, rng.uniform(0.1, 0.5))
        B = srt(rng.normal(scale=0.2, size=3) + [0, 0, 1], R2, rng.uniform(0.1, 0.5))
        e1, e2 = rng.uniform(0.2, 0.6, 3), rng.uniform(0.2, 0.6, 3)
        want = _legacy_iou_as_official(A, B, e1, e2)
        got = NM.iou_3d_legacy(A, B, e1, e2)
        assert got == pytest.approx(want, abs=1e-12) or (math.isnan(got) and math.isnan(want))
        # Symmetric: the official loop, best = max(best, iou) from 0 over 20 turns of box 1.
        best = 0
        for i in range(20):
            turn = np.eye(4)
            turn[:3, :3] = rotation_y(2 * math.pi * i / 20)
            best = max(best, _legacy_iou_as_official(A @ turn, B, e1, e2))
        assert NM.iou_3d_legacy(A, B, e1, e2, symmetric=True) == pytest.approx(best, abs=1e-12)


def test_iou_argument_errors():
    with pytest.raises(ValueError, match="4x4"):
        NM.iou_3d(np.eye(3), np.eye(4), EXTENTS, EXTENTS)
    with pytest.raises(ValueError, match="positive extents"):
        NM.iou_3d(np.eye(4), np.eye(4), [0.1, 0, 0.1], EXTENTS)


# --------------------------------------------------------------------------------------------------
# VOC AP and the NOCS mAP


def test_voc_ap_hand_computed():
    # 3 ground truths; by score: TP, FP, TP, FP.
    # precision 1, 1/2, 2/3, 1/2; recall 1/3, 1/3, 2/3, 2/3; non-increasing envelope from the
    # right: 1, 2/3, 2/3, 1/2; AP = 1/3 * 1 + 1/3 * 2/3 + 1/3 * 0 (recall 1 never reached) = 5/9.
    matched = [False, True, True, False]
    scores = [0.8, 0.9, 0.7, 0.6]  # unsorted on purpose
    assert NM.voc_ap(matched, scores, num_gt=3) == pytest.approx(5 / 9)
    assert NM.voc_ap([True, True], [0.5, 0.4], num_gt=2) == pytest.approx(1.0)
    assert NM.voc_ap([], [], num_gt=4) == 0.0
    assert math.isnan(NM.voc_ap([False], [1.0], num_gt=0))
    with pytest.raises(ValueError, match="num_gt"):
        NM.voc_ap([True, True], [1, 1], num_gt=1)


def _image(gt, pred, handle=None):
    """gt: [(class_id, RT)], pred: [(class_id, RT, score)] with the shared EXTENTS."""
    out = {
        "gt_class_ids": np.array([c for c, _ in gt], dtype=np.int32),
        "gt_RTs": np.array([RT for _, RT in gt]).reshape(-1, 4, 4),
        "gt_scales": np.tile(EXTENTS, (len(gt), 1)),
        "pred_class_ids": np.array([c for c, _, _ in pred], dtype=np.int32),
        "pred_RTs": np.array([RT for _, RT, _ in pred]).reshape(-1, 4, 4),
        "pred_scales": np.tile(EXTENTS, (len(pred), 1)),
        "pred_scores": np.array([s for _, _, s in pred], dtype=np.float32),
    }
    out["gt_handle_visibility"] = np.ones(len(gt)) if handle is None else np.asarray(handle)
    return out


def test_nocs_map_tiny_hand_problem():
    """Class 'camera' (non-symmetric), boxes 0.3 x 0.5 x 0.3 with s = 1.

    image 1: G1 at (0, 0, 1); P1 (0.9) = G1 exactly; P2 (0.6) 10 cm off G1 (IoU 0.5; a duplicate).
    image 2: G2 at (1, 0, 1), G3 at (-1, 0, 1); P3 (0.8) 12 cm off G2 along x (exact IoU
    0.18 / 0.42 = 0.43), P4 (0.7) = G3 rotated 7 deg about x (IoU > 0.75); plus one laptop ground
    truth with no prediction.

    Score order P1, P3, P4, P2; 3 camera ground truths.
    IoU25: TP TP TP FP -> recall reaches 1 at precision 1: AP 1.
    IoU50 and IoU75: TP FP TP FP -> AP 5/9 (see test_voc_ap_hand_computed).
    Pose pairs come from the IoU > 0.1 matching: P1-G1, P3-G2, P4-G3 (P2 unmatched, left out).
    5deg2cm: P1 only (P3 12 cm, P4 7 deg): TP FP FP -> 1/3.
    10deg5cm, 10deg10cm: TP FP TP -> 5/9. 5deg (100 cm): TP TP FP -> 2/3. 10cm: TP FP TP -> 5/9.
    Laptop: ground truth, no predictions: AP 0 everywhere; mean = camera / 2.
    """
    tilt = Rotation.from_euler("x", 7, degrees=True).as_matrix()
    images = [
        _image(
            [(CAMERA_ID, srt((0, 0, 1)))],
            [(CAMERA_ID, srt((0, 0, 1)), 0.9), (CAMERA_ID, srt((0.1, 0, 1)), 0.6)],
        ),
        _image(
            [
                (CAMERA_ID, srt((1, 0, 1))),
                (CAMERA_ID, srt((-1, 0, 1))),
                (LAPTOP_ID, srt((0, 2, 3))),
            ],
            [(CAMERA_ID, srt((1.12, 0, 1)), 0.8), (CAMERA_ID, srt((-1, 0, 1), tilt), 0.7)],
        ),
    ]
    # Premises of the hand computation.
    assert NM.iou_3d(srt((-1, 0, 1), tilt), srt((-1, 0, 1)), EXTENTS, EXTENTS) > 0.75
    assert NM.iou_3d(srt((1.12, 0, 1)), srt((1, 0, 1)), EXTENTS, EXTENTS) == pytest.approx(
        0.18 / 0.42
    )
    out = NM.nocs_map(images, iou="exact")
    cam = out["per_class"]["camera"]
    want = {
        "IoU25": 1.0,
        "IoU50": 5 / 9,
        "IoU75": 5 / 9,
        "5deg2cm": 1 / 3,
        "5deg5cm": 1 / 3,
        "10deg2cm": 5 / 9,
        "10deg5cm": 5 / 9,
        "10deg10cm": 5 / 9,
        "5deg": 2 / 3,
        "10deg": 1.0,
        "2cm": 5 / 9,
        "10cm": 5 / 9,
    }
    for key, value in want.items():
        assert cam[key] == pytest.approx(value), key
        assert out["per_class"]["laptop"][key] == 0.0
        assert out["mAP"][key] == pytest.approx(value / 2), key
    assert out["num_gt"] == {"bottle": 0, "bowl": 0, "camera": 3, "can": 0, "laptop": 1, "mug": 0}
    assert out["num_pred"]["camera"] == 4
    assert math.isnan(out["per_class"]["bottle"]["IoU25"])  # no ground truth: left out of the mean
    # Without the IoU pre-match for pose, P2 joins as a false positive (score 0.6, last): the
    # 5deg2cm sequence TP FP FP FP still gives 1/3, the 10cm one TP FP TP FP gives 5/9 too.
    all_pairs = NM.nocs_map(images, iou="exact", pose_iou_threshold=None)
    assert all_pairs["per_class"]["camera"]["5deg2cm"] == pytest.approx(1 / 3)
    # Legacy IoU depends on absolute position; it runs and stays within [0, 1] here.
    legacy = NM.nocs_map(images, iou="legacy")
    assert 0.0 <= legacy["per_class"]["camera"]["IoU25"] <= 1.0


def test_nocs_map_symmetric_classes_and_hidden_handles():
    turn = rotation_y(np.radians(60))
    gt_bottle, pred_bottle = srt((0, 0, 1)), srt((0, 0, 1), turn)
    images = [
        _image(
            [(BOTTLE_ID, gt_bottle), (MUG_ID, srt((1, 0, 1))), (MUG_ID, srt((-1, 0, 1)))],
            [
                (BOTTLE_ID, pred_bottle, 1.0),
                (MUG_ID, srt((1, 0, 1), turn), 0.9),  # handle hidden: symmetric, a match
                (MUG_ID, srt((-1, 0, 1), turn), 0.8),  # handle visible: 60 deg off, no match
            ],
            handle=[1, 0, 1],
        )
    ]
    out = NM.nocs_map(images, iou="exact")
    assert out["per_class"]["bottle"]["5deg2cm"] == pytest.approx(1.0)
    assert out["per_class"]["bottle"]["IoU75"] == pytest.approx(1.0)
    # Mug: TP (hidden handle) then FP: AP 1/2 at 5deg2cm; both boxes overlap their gt at IoU25.
    assert out["per_class"]["mug"]["5deg2cm"] == pytest.approx(0.5)
    assert out["per_class"]["mug"]["IoU25"] == pytest.approx(1.0)
    # The same bottle as a camera (non-symmetric) fails 5deg2cm.
    as_camera = [_image([(CAMERA_ID, gt_bottle)], [(CAMERA_ID, pred_bottle, 1.0)])]
    assert NM.nocs_map(as_camera, iou="exact")["per_class"]["camera"]["5deg2cm"] == 0.0


def test_greedy_pose_match_nan_passes_like_official():
    rot = np.array([[np.nan, 1.0]])
    trans = np.array([[0.0, 50.0]])
    pm, gm = NM._greedy_pose_match(rot, trans, deg=5, cm=2)
    # NaN sums sort last; gt 1 fails (50 cm), the NaN pair passes every test.
    assert pm.tolist() == [0] and gm.tolist() == [0, -1]


# Ties: the official evaluation orders by ``np.argsort(v)[::-1]``, equal values in reverse input
# order. The reference below is written from the official algorithm's description (docs/metrics.md,
# "NOCS mAP") with plain Python loops and Python's sort on (value, index) keys, independently of
# the module's vectorised code.

_SYMMETRIC_NAMES = ("bottle", "bowl", "can")


def _official_order(values):
    """Descending value, equal values in reverse input order."""
    return sorted(range(len(values)), key=lambda k: (values[k], k), reverse=True)


def _reference_rotation_deg(RT_1, RT_2, symmetric):
    R1 = RT_1[:3, :3] / np.cbrt(np.linalg.det(RT_1[:3, :3]))
    R2 = RT_2[:3, :3] / np.cbrt(np.linalg.det(RT_2[:3, :3]))
    if symmetric:
        y1, y2 = R1[:, 1], R2[:, 1]
        cos = y1 @ y2 / (np.linalg.norm(y1) * np.linalg.norm(y2))
    else:
        cos = (np.trace(R1 @ R2.T) - 1) / 2
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def _reference_ap(entries, num_gt):
    """VOC all-point AP of pooled ``[(score, hit)]`` in the official order."""
    precision, recall, hits = [0.0], [0.0], 0
    for rank, k in enumerate(_official_order([score for score, _ in entries]), start=1):
        hits += entries[k][1]
        precision.append(hits / rank)
        recall.append(hits / num_gt)
    precision.append(0.0)
    recall.append(1.0)
    for i in range(len(precision) - 2, -1, -1):
        precision[i] = max(precision[i], precision[i + 1])
    return sum(
        (recall[i] - recall[i - 1]) * precision[i]
        for i in range(1, len(recall))
        if recall[i] != recall[i - 1]
    )


def _reference_nocs_map(results, iou_thresholds, pose_grid, pose_iou=0.1):
    """Per class name: {metric: AP}, the official way (legacy IoU, pose pre-matched at 0.1)."""
    names = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    iou_hits = {c: {t: [] for t in iou_thresholds} for c in names}
    pose_hits = {c: {g: [] for g in pose_grid} for c in names}
    num_gt = dict.fromkeys(names, 0)
    num_pose_gt = dict.fromkeys(names, 0)
    for r in results:
        for c_id, name in enumerate(names, start=1):
            gts = [j for j in range(len(r["gt_class_ids"])) if r["gt_class_ids"][j] == c_id]
            preds = [i for i in range(len(r["pred_class_ids"])) if r["pred_class_ids"][i] == c_id]
            preds = [preds[k] for k in _official_order([r["pred_scores"][i] for i in preds])]
            num_gt[name] += len(gts)
            symmetric = {
                g: name in _SYMMETRIC_NAMES or (name == "mug" and not r["gt_handle_visibility"][g])
                for g in gts
            }
            iou = {
                (p, g): NM.iou_3d_legacy(
                    r["pred_RTs"][p],
                    r["gt_RTs"][g],
                    r["pred_scales"][p],
                    r["gt_scales"][g],
                    symmetric=symmetric[g],
                )
                for p in preds
                for g in gts
            }
            assert not any(math.isnan(v) for v in iou.values())  # Python sorts need numbers
            matched_at = {}
            for t in sorted({*iou_thresholds, pose_iou}):
                taken, hit = set(), {}
                for p in preds:
                    free = [gts[k] for k in _official_order([iou[p, g] for g in gts])]
                    free = [g for g in free if g not in taken]
                    hit[p] = bool(free) and iou[p, free[0]] > t
                    if hit[p]:
                        taken.add(free[0])
                matched_at[t] = (hit, taken)
                if t in iou_hits[name]:
                    iou_hits[name][t] += [(r["pred_scores"][p], hit[p]) for p in preds]
            hit, taken = matched_at[pose_iou]
            pose_preds = [p for p in preds if hit[p]]
            pose_gts = [g for g in gts if g in taken]
            num_pose_gt[name] += len(pose_gts)
            for deg, cm in pose_grid:
                used = set()
                for p in pose_preds:
                    errors = {
                        g: (
                            _reference_rotation_deg(r["pred_RTs"][p], r["gt_RTs"][g], symmetric[g]),
                            100 * np.linalg.norm(r["pred_RTs"][p][:3, 3] - r["gt_RTs"][g][:3, 3]),
                        )
                        for g in pose_gts
                    }
                    # Ascending error sum, equal sums in input order.
                    for g in sorted(pose_gts, key=lambda g: (sum(errors[g]), pose_gts.index(g))):
                        if g not in used and errors[g][0] <= deg and errors[g][1] <= cm:
                            used.add(g)
                            break
                    else:
                        g = None
                    pose_hits[name][deg, cm].append((r["pred_scores"][p], g is not None))
    out = {}
    for name in names:
        entry = {
            f"IoU{100 * t:g}": _reference_ap(iou_hits[name][t], num_gt[name])
            for t in iou_thresholds
        }
        for deg, cm in pose_grid:
            entry[f"{deg:g}deg{cm:g}cm"] = (
                _reference_ap(pose_hits[name][deg, cm], num_pose_gt[name])
                if num_pose_gt[name]
                else 0.0
            )
        out[name] = entry
    return out


def _tied_results(seed, score_levels, images=30):
    """Random images with every class present and predictions near their ground truths (some
    duplicates, some with the wrong class), scores drawn from ``score_levels``: many ties."""
    rng = np.random.default_rng(seed)
    results = []
    for index in range(images):
        classes = rng.integers(1, 7, rng.integers(1, 4))
        classes[0] = index % 6 + 1
        gt_RTs = [
            srt(
                rng.normal(0, 0.3, 3) + [0, 0, 1.5],
                Rotation.random(random_state=seed * 100 + index + k).as_matrix(),
                rng.uniform(0.1, 0.4),
            )
            for k in range(len(classes))
        ]
        gt_scales = [e / np.linalg.norm(e) for e in rng.uniform(0.3, 1.0, (len(classes), 3))]
        pred = []
        for g, c in enumerate(classes):
            for _ in range(rng.integers(0, 3)):
                RT = gt_RTs[g].copy()
                RT[:3, :3] = RT[:3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix()
                RT[:3, 3] += rng.normal(0, 0.03, 3)
                wrong = rng.random() < 0.1
                pred.append(
                    (
                        rng.integers(1, 7) if wrong else c,
                        RT,
                        gt_scales[g] * rng.uniform(0.9, 1.1, 3),
                    )
                )
        results.append(
            {
                "gt_class_ids": np.asarray(classes, dtype=np.int64),
                "gt_RTs": np.array(gt_RTs).reshape(-1, 4, 4),
                "gt_scales": np.array(gt_scales).reshape(-1, 3),
                "gt_handle_visibility": rng.integers(0, 2, len(classes)),
                "pred_class_ids": np.array([c for c, _, _ in pred], dtype=np.int64),
                "pred_RTs": np.array([RT for _, RT, _ in pred]).reshape(-1, 4, 4),
                "pred_scales": np.array([e for _, _, e in pred]).reshape(-1, 3),
                "pred_scores": rng.choice(score_levels, len(pred)),
            }
        )
    return results


@pytest.mark.parametrize(("seed", "levels"), [(0, [1.0]), (1, [1.0, 0.5]), (2, [0.9, 0.8, 0.7])])
def test_nocs_map_ties_match_slow_official_reference(seed, levels):
    results = _tied_results(seed, levels)
    grid = [(5, 2), (10, 5), (10, 10)]
    want = _reference_nocs_map(results, (0.25, 0.5, 0.75), grid)
    got = NM.nocs_map(results, iou="legacy")
    assert got["tie_order"] == "official"
    for name, entry in want.items():
        for metric, value in entry.items():
            assert got["per_class"][name][metric] == pytest.approx(value, abs=1e-12), (name, metric)
    # The data make ties matter: the old rule (ties in input order) gives other values.
    stable = NM.nocs_map(results, iou="legacy", tie_order="stable")
    assert any(
        stable["per_class"][name][metric] != pytest.approx(value, abs=1e-9)
        for name, entry in want.items()
        for metric, value in entry.items()
    )


def test_official_descending_order_reverses_ties():
    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 5, 17, 200, 3000):
        values = rng.integers(0, 4, n).astype(np.float64)
        assert NM.official_descending_order(values).tolist() == _official_order(values.tolist())
    assert NM.official_descending_order(np.ones(4)).tolist() == [3, 2, 1, 0]
    # NaN first, as np.argsort puts it last before the reversal.
    assert NM.official_descending_order([0.5, np.nan, 0.9]).tolist() == [1, 2, 0]


def test_tied_scores_decide_the_ap():
    # One ground truth and two predictions of score 1: P0 12 cm off (exact IoU 0.43, a match at
    # IoU25 only), then P1 exact. Official: matching takes P1 first (ties reversed), P1 TP, P0 FP;
    # the AP reverses the tied pooled list [P1, P0] once more: P0 (FP) then P1 (TP) -> AP 1/2 at
    # every threshold. In input order: P0 takes it at IoU25 (TP, FP -> AP 1); at IoU50 P0 FP,
    # P1 TP -> AP 1/2.
    near, exact = srt((0.12, 0, 1)), srt((0, 0, 1))
    one_image = [
        _image([(CAMERA_ID, srt((0, 0, 1)))], [(CAMERA_ID, near, 1.0), (CAMERA_ID, exact, 1.0)])
    ]
    official = NM.nocs_map(one_image, iou="exact")["per_class"]["camera"]
    stable = NM.nocs_map(one_image, iou="exact", tie_order="stable")["per_class"]["camera"]
    assert official["IoU25"] == official["IoU50"] == official["IoU75"] == pytest.approx(0.5)
    assert stable["IoU25"] == pytest.approx(1.0)
    assert stable["IoU50"] == stable["IoU75"] == pytest.approx(0.5)
    # Pooled over images the later image's tied predictions come first: a FP in image 1 and a
    # TP in image 2, two ground truths: TP, FP -> AP 1/2 x 1; in input order FP, TP -> 1/2 x 1/2.
    two_images = [
        _image([(CAMERA_ID, srt((0, 0, 1)))], [(CAMERA_ID, srt((2, 0, 1)), 1.0)]),
        _image([(CAMERA_ID, srt((0, 0, 1)))], [(CAMERA_ID, srt((0, 0, 1)), 1.0)]),
    ]
    pooled = NM.nocs_map(two_images, iou="exact")["per_class"]["camera"]
    pooled_stable = NM.nocs_map(two_images, iou="exact", tie_order="stable")["per_class"]["camera"]
    assert pooled["IoU50"] == pytest.approx(0.5)
    assert pooled_stable["IoU50"] == pytest.approx(0.25)
    assert NM.voc_ap([False, True], [1.0, 1.0], num_gt=1) == pytest.approx(1.0)
    assert NM.voc_ap([False, True], [1.0, 1.0], num_gt=1, tie_order="stable") == pytest.approx(0.5)
    with pytest.raises(ValueError, match="tie_order must be one of 'official', 'stable'"):
        NM.nocs_map(one_image, tie_order="random")
    with pytest.raises(ValueError, match="tie_order"):
        NM.voc_ap([True], [1.0], num_gt=1, tie_order="reverse")


def test_nocs_map_input_errors():
    good = _image([(CAMERA_ID, srt())], [(CAMERA_ID, srt(), 1.0)])
    bad = dict(good)
    del bad["pred_scores"]
    with pytest.raises(ValueError, match=r"results\[1\].*missing keys \['pred_scores'\]"):
        NM.nocs_map([good, bad])
    worse = dict(good, gt_scales=np.ones((2, 3)))
    with pytest.raises(ValueError, match="gt_scales has 2 entries for 1 objects"):
        NM.nocs_map([worse])
    with pytest.raises(ValueError, match="iou must be"):
        NM.nocs_map([good], iou="fast")
    degenerate = _image([(CAMERA_ID, srt())], [(CAMERA_ID, np.diag([0.0, 0, 0, 1]), 1.0)])
    degenerate["image_path"] = "scene_1/0007"
    with pytest.raises(ValueError, match=r"results\[0\] \(scene_1/0007\): .*degenerate"):
        NM.nocs_map([degenerate], iou="exact")
    with pytest.raises(ValueError, match="expected a dict"):
        NM.nocs_map([[1, 2]])
    empty = _image([(CAMERA_ID, srt())], [])
    assert NM.nocs_map([empty], iou="exact")["per_class"]["camera"]["IoU25"] == 0.0
