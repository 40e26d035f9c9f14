"""Tests of the restricted unpickler (glissando.io_pickle) and the `glissando nocs-eval` CLI."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from glissando.cli import main
from glissando.errors import UserError
from glissando.evaluation.nocs_map import nocs_map
from glissando.geometry import compose_srt
from glissando.io_pickle import restricted_load, restricted_loads


class _Evil:
    """Unpickling this runs ``os.system(command)`` under a plain ``pickle.load``."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def _results_image(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n = 3
    gt_RTs = np.stack(
        [compose_srt(rng.uniform(0.1, 0.3), np.eye(3), rng.normal(size=3) * 0.2) for _ in range(n)]
    )
    pred_RTs = gt_RTs.copy()
    pred_RTs[:, :3, 3] += rng.normal(scale=0.02, size=(n, 3))
    return {
        "image_path": f"data/real_test/scene_1/{seed:04d}",
        "gt_class_ids": np.array([1, 3, 6], dtype=np.int32),
        "gt_bboxes": np.zeros((n, 4), dtype=np.int32),
        "gt_RTs": gt_RTs,
        "gt_scales": rng.uniform(0.3, 0.7, (n, 3)),
        "gt_handle_visibility": np.array([1, 1, 0]),
        "pred_class_ids": np.array([1, 3, 6]),
        "pred_RTs": pred_RTs,
        "pred_scales": rng.uniform(0.3, 0.7, (n, 3)),
        "pred_scores": np.array([0.9, 0.8, 0.7], dtype=np.float32),
        "pred_bboxes": np.zeros((n, 4)),
    }


# --------------------------------------------------------------------------------------------------
# restricted unpickler


@pytest.mark.parametrize("protocol", [0, 2, 3, 4, 5])
def test_restricted_load_round_trips_numpy_and_builtins(tmp_path, protocol):
    obj = {
        "floats": np.arange(12.0).reshape(3, 4),
        "transposed": np.arange(6, dtype=np.float32).reshape(2, 3).T,
        "ints": np.array([1, 2], np.int32),
        "strings": np.array(["a", "bc"]),
        "objects": np.array([1, "s"], dtype=object),
        "scalar": np.float32(2.5),
        "int64": np.int64(7),
        "nested": [1, 2.0, (3, "x"), {4, 5}, b"bytes", None, True, complex(1, 2)],
    }
    path = tmp_path / "gt.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    back = restricted_load(path)
    assert back.keys() == obj.keys()
    for key in ("floats", "transposed", "ints", "strings", "objects"):
        np.testing.assert_array_equal(back[key], obj[key])
        assert back[key].dtype == obj[key].dtype
    assert back["scalar"] == obj["scalar"] and back["scalar"].dtype == np.float32
    assert back["int64"] == 7 and back["nested"] == obj["nested"]


def test_restricted_load_maps_numpy_core_to_numpy_2(tmp_path):
    # A protocol-2 pickle names its globals as text lines; rewrite them as NumPy 1 wrote them.
    data = pickle.dumps({"a": np.arange(5.0)}, protocol=2)
    if b"numpy._core" in data:
        data = data.replace(b"numpy._core", b"numpy.core")
    assert b"numpy.core.multiarray" in data
    path = tmp_path / "numpy1.pkl"
    path.write_bytes(data)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # importing numpy.core on NumPy 2 would warn
        back = restricted_load(path)
    np.testing.assert_array_equal(back["a"], np.arange(5.0))


def test_restricted_load_refuses_os_system_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "results_evil.pkl"
    path.write_bytes(pickle.dumps({"x": _Evil(f"touch {marker}")}, protocol=2))
    with pytest.raises(UserError) as info:
        restricted_load(path)
    message = str(info.value)
    assert str(path) in message and "system" in message and "refusing" in message
    assert not marker.exists()


@pytest.mark.parametrize(
    "payload",
    [
        pickle.dumps(eval, protocol=4),  # builtins.eval: a builtin, but not an inert type
        pickle.dumps(getattr, protocol=2),
        pickle.dumps(np.load, protocol=3),  # numpy, but not array reconstruction
        pickle.dumps(_Evil("true"), protocol=0),
    ],
)
def test_restricted_loads_refuses_other_globals(payload):
    with pytest.raises(UserError, match="refusing to unpickle the global"):
        restricted_loads(payload, "payload.pkl")


def test_restricted_load_bad_files(tmp_path):
    with pytest.raises(UserError, match="cannot read"):
        restricted_load(tmp_path / "missing.pkl")
    broken = tmp_path / "broken.pkl"
    broken.write_bytes(pickle.dumps(np.arange(10.0))[:-7])
    with pytest.raises(UserError, match="broken.pkl: not a readable pickle"):
        restricted_load(broken)


# --------------------------------------------------------------------------------------------------
# CLI


def test_nocs_eval_cli_scores_folder_and_writes_json(tmp_path, capsys):
    images = [_results_image(seed) for seed in range(4)]
    for i, image in enumerate(images):
        (tmp_path / f"results_real_test_scene_1_{i:04d}.pkl").write_bytes(pickle.dumps(image))
    (tmp_path / "ignored.pkl").write_bytes(pickle.dumps(_Evil("true")))  # not results_*.pkl
    out_json = tmp_path / "out" / "map.json"
    rc = main(["nocs-eval", str(tmp_path), "--iou", "exact", "--json", str(out_json)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "NOCS mAP of 4 images" in printed and "| **mean** |" in printed
    assert "10deg10cm" in printed and "| mug | 4 |" in printed
    data = json.loads(out_json.read_text())
    want = nocs_map(images, iou="exact")
    assert data["mAP"]["IoU25"] == pytest.approx(want["mAP"]["IoU25"])
    assert data["mAP"]["10deg5cm"] == pytest.approx(want["mAP"]["10deg5cm"])
    assert data["per_class"]["bowl"]["IoU50"] is None  # no ground truth: NaN -> null
    assert data["iou"] == "exact"


def test_nocs_eval_cli_user_errors(tmp_path, capsys):
    assert main(["nocs-eval", str(tmp_path / "nope")]) == 2
    assert "folder not found" in capsys.readouterr().err
    assert main(["nocs-eval", str(tmp_path)]) == 2
    assert "no results_*.pkl" in capsys.readouterr().err
    marker = tmp_path / "pwned"
    (tmp_path / "results_bad.pkl").write_bytes(pickle.dumps(_Evil(f"touch {marker}")))
    assert main(["nocs-eval", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "results_bad.pkl" in err and "refusing" in err and not marker.exists()
    (tmp_path / "results_bad.pkl").write_bytes(pickle.dumps({"gt_class_ids": np.ones(1)}))
    assert main(["nocs-eval", str(tmp_path)]) == 2
    assert "missing keys" in capsys.readouterr().err


def test_garbage_global_names_are_called_corrupt_not_code():
    """Random bytes that decode to a GLOBAL opcode name no Python object: a corrupt file, not
    "pickled code"; a real global outside the allowed set is still refused as code."""
    with pytest.raises(UserError, match="not a readable pickle") as info:
        restricted_loads(b"c!!#\n%%\n.", "noise.pkl")
    assert "refusing" not in str(info.value)
    with pytest.raises(UserError, match="refusing to unpickle the global 'os.system'"):
        restricted_loads(b"cos\nsystem\n.", "evil.pkl")


@pytest.mark.parametrize(
    "key,value,message",
    [
        ("gt_RTs", "identity", "gt_RTs must be numbers of shape"),
        ("pred_scores", {"a": 1}, "pred_scores must be numbers"),
        ("gt_class_ids", np.array([1.5, 3, 6]), "non-integer"),
        ("pred_scales", np.full((3, 3), np.nan), "NaN or infinite"),
        ("pred_RTs", np.zeros((3, 3, 3)), "pred_RTs must be numbers of shape"),
        ("gt_handle_visibility", [None, 1, 1], "gt_handle_visibility must be numbers"),
    ],
)
def test_results_fields_of_the_wrong_type_are_named(key, value, message):
    image = _results_image(0)
    image[key] = value
    with pytest.raises(ValueError, match=message):
        nocs_map([image])


def test_nocs_eval_skips_bad_files_counts_them_and_warns_about_unknown_ids(tmp_path, capsys):
    """One corrupt or malformed file is skipped and reported; the others are scored (equal to
    nocs_map on them) and the exit code says something was skipped. Class ids outside 1..6 are
    counted and named, not dropped without a word."""
    good = [_results_image(seed) for seed in range(3)]
    good[1]["pred_class_ids"] = np.array([1, 9, 6])
    good[2]["gt_class_ids"] = np.array([1, 0, 6], dtype=np.int32)
    for i, image in enumerate(good):
        (tmp_path / f"results_real_test_scene_1_{i:04d}.pkl").write_bytes(pickle.dumps(image))
    (tmp_path / "results_real_test_scene_1_0007.pkl").write_bytes(b"\x80\x04 truncated")
    broken = _results_image(7)
    broken["gt_RTs"] = "oops"
    (tmp_path / "results_real_test_scene_1_0008.pkl").write_bytes(pickle.dumps(broken))
    out_json = tmp_path / "map.json"
    assert main(["nocs-eval", str(tmp_path), "--json", str(out_json)]) == 2
    captured = capsys.readouterr()
    assert "results_real_test_scene_1_0007.pkl: not a readable pickle" in captured.err
    assert "results_real_test_scene_1_0008.pkl: gt_RTs must be numbers" in captured.err
    assert "2 results file(s) skipped" in captured.err and "Traceback" not in captured.err
    assert "1 pred object(s) with class ids outside 1..6 were not scored (id 9: 1)" in captured.err
    assert "1 gt object(s) with class ids outside 1..6 were not scored (id 0: 1)" in captured.err
    assert "NOCS mAP of 3 images" in captured.out
    data = json.loads(out_json.read_text())
    assert data["mAP"]["IoU50"] == pytest.approx(nocs_map(good)["mAP"]["IoU50"])
    assert data["unscored_class_ids"] == {"gt": {"0": 1}, "pred": {"9": 1}}
