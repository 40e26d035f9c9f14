"""The per-category rotation statistics, the scale-agnostic pose metrics and the size and depth
bound of generated data in the evaluation (glissando.evaluation.records, .report)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from glissando.evaluation.records import aggregate, object_metrics, size_depth_bound
from glissando.evaluation.report import BOUND_LABEL, _method_tables
from glissando.geometry import rotation_y
from glissando.synth.bounds import scale_error_bound


def _rotation_about_x(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _record(category, error_deg, t, s, t_pred, s_pred, symmetric=False):
    R = rotation_y(0.3)
    return {
        "category": category,
        "symmetric": symmetric,
        "handle_visible": True,
        "R": R,
        "R_pred": _rotation_about_x(error_deg) @ R,
        "t": np.asarray(t, float),
        "t_pred": np.asarray(t_pred, float),
        "s": s,
        "s_pred": s_pred,
        "image_id": "x",
    }


def test_rotation_shares_medians_and_scale_agnostic_translation():
    records = [
        _record("camera", 5.0, [0, 0, 0.6], 0.2, [0, 0, 0.6], 0.2),
        _record("camera", 15.0, [0, 0, 0.6], 0.2, [0, 0, 0.9], 0.3),  # size and depth x1.5
        _record("camera", 25.0, [0, 0, 0.6], 0.2, [0.1, 0, 0.6], 0.2),
        _record("camera", 95.0, [0, 0, 0.6], 0.2, [0, 0, 0.6], 0.2),
        _record("mug", 8.0, [0, 0, 0.5], 0.15, [0, 0, 0.5], 0.15),
    ]
    object_metrics(records)
    assert [r["rot_under_10deg"] for r in records[:4]] == [1.0, 0.0, 0.0, 0.0]
    assert [r["rot_under_20deg"] for r in records[:4]] == [1.0, 1.0, 0.0, 0.0]
    assert [r["rot_under_30deg"] for r in records[:4]] == [1.0, 1.0, 1.0, 0.0]
    # A size and depth off by one factor: 15 cm of metric error, none in box diagonals.
    assert records[1]["trans_err_cm"] == pytest.approx(30.0)
    assert records[1]["trans_err_diag"] == pytest.approx(0.0, abs=1e-12)
    assert records[2]["trans_err_diag"] == pytest.approx(0.1 / 0.2)
    assert [r["acc_10deg_0.2d"] for r in records] == [1.0, 0.0, 0.0, 0.0, 1.0]
    table = aggregate(records, ["camera", "mug"])
    assert table["camera"]["rot_err_median_deg"] == pytest.approx(20.0, abs=1e-6)
    assert table["camera"]["rot_under_10deg"] == pytest.approx(0.25)
    assert table["mug"]["rot_err_median_deg"] == pytest.approx(8.0, abs=1e-6)
    # Overall: the mean over categories, as every other metric.
    assert table["overall"]["rot_err_median_deg"] == pytest.approx(14.0, abs=1e-6)
    assert table["all_objects"]["rot_err_median_deg"] == pytest.approx(15.0, abs=1e-6)


def test_the_size_bound_is_reported_beside_the_size_and_translation_errors():
    records = [
        _record("camera", 5.0, [0, 0, 0.6], 0.12, [0, 0, 0.6], 0.2),
        _record("laptop", 5.0, [0, 0.1, 0.8], 0.40, [0, 0, 0.6], 0.2),
    ]
    object_metrics(records)
    bound = size_depth_bound(records, ["camera", "laptop"])
    assert bound["camera"]["scale_err_pct"] == pytest.approx(100 * scale_error_bound("camera"))
    c = math.sqrt(0.12 * 0.22)  # the camera range's geometric mean
    assert bound["camera"]["trans_err_cm"] == pytest.approx(100 * 0.6 * abs(c / 0.12 - 1))
    # 10deg10cm of that predictor with an exact rotation: the camera's 21 cm miss fails; an
    # object of near the range's geometric-mean size passes.
    assert bound["camera"]["acc_10deg10cm"] == 0.0
    near = [_record("camera", 5.0, [0, 0, 0.6], 0.16, [0, 0, 0.6], 0.2)]
    object_metrics(near)
    assert size_depth_bound(near, ["camera"])["camera"]["acc_10deg10cm"] == 1.0
    methods = {"Glissando-Net": aggregate(records, ["camera", "laptop"])}
    text = _method_tables(methods, ["camera", "laptop"], bound)
    size_table = text.split("### Size")[1]
    assert BOUND_LABEL in size_table and f"{100 * scale_error_bound('laptop'):.2f}" in size_table
    assert BOUND_LABEL in text.split("### Pose: 10deg10cm")[1].split("###")[0]
    assert "### Rotation: median error" in text and "under 10 / 20 / 30 deg" in text
    assert BOUND_LABEL not in _method_tables(methods, ["camera", "laptop"])
