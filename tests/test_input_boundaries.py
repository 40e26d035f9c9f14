"""Inputs read at a boundary of the library (config dicts of checkpoints and weights, Pix3D
entries): each malformed value gets one message naming the field and what was expected."""

from __future__ import annotations

import re

import pytest

from glissando.errors import UserError
from glissando.model import GlissandoConfig


def test_partial_config_dict_takes_the_defaults_of_one_era():
    """A dict without encoder_transform_levels (written before it existed) that also leaves out
    roi_box_size / roi_sampling_ratio takes the former defaults of all three, a consistent
    legacy transform, instead of the new five-level box with the old four levels."""
    data = GlissandoConfig.tiny().to_dict()
    for key in ("encoder_transform_levels", "roi_box_size", "roi_sampling_ratio"):
        del data[key]
    assert GlissandoConfig.from_dict(data) == GlissandoConfig.tiny().legacy_roi()
    # A dict of today (it has the field) that leaves the others out takes today's defaults.
    data = GlissandoConfig.tiny().to_dict()
    del data["roi_box_size"], data["roi_sampling_ratio"]
    assert GlissandoConfig.from_dict(data) == GlissandoConfig.tiny()


def test_error_about_a_field_the_dict_does_not_set_says_so():
    data = GlissandoConfig.tiny().to_dict()
    data["encoder_transform_levels"] = 4
    del data["roi_box_size"]
    with pytest.raises(UserError, match=r"roi_box_size: not in the dict, so the default was used"):
        GlissandoConfig.from_dict(data)
    data = GlissandoConfig.tiny().to_dict()
    data["roi_box_size"] = [1.0, 2.0]  # set by the dict: the plain message
    with pytest.raises(UserError, match=r"roi_box_size must be None") as error:
        GlissandoConfig.from_dict(data)
    assert "not in the dict" not in str(error.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"rot_mat": None}, r"'rot_mat' must be a 3x3 rotation matrix, got None"),
        ({"rot_mat": [[1, 0], [0, 1]]}, r"'rot_mat' must be a 3x3 rotation matrix"),
        ({"trans_mat": "far"}, r"'trans_mat' must be 3 numbers"),
        ({"img_size": [None, 5]}, r"'img_size' must be \[W, H\]"),
        ({"img_size": [0, 5]}, r"'img_size' must be positive"),
        ({"focal_length": "long"}, r"'focal_length' must be a number"),
        ({"bbox": None}, r"'bbox' must be \[x0, y0, x1, y1\]"),
        ({"category": None}, r"category None is not a Pix3D category"),
        ("drop focal_length", r"missing field 'focal_length'"),
        ("not an object", r"expected an object with img, mask, model"),
    ],
)
def test_malformed_pix3d_entries_name_the_field(tmp_path, change, message):
    """A malformed pix3d.json entry is a problem whose reason names the field and what it must
    be, not a raw Python text ("KeyError: 'x'", "cannot reshape array of size 4")."""
    import json

    from glissando.data.fixtures import write_pix3d_fixture
    from glissando.data.pix3d import index_pix3d

    root = tmp_path / "pix3d"
    write_pix3d_fixture(root)
    entries = json.loads((root / "pix3d.json").read_text())
    entry = dict(entries[0])
    if change == "drop focal_length":
        del entry["focal_length"]
    elif change == "not an object":
        entry = [entry["img"]]
    else:
        entry.update(change)
    (root / "pix3d.json").write_text(json.dumps([entry]))
    problems = index_pix3d(root, "all", check_files=False)["problems"]
    assert [p["file"] for p in problems] == ["pix3d.json[0]"]
    assert re.search(message, problems[0]["reason"]), problems[0]["reason"]
    assert not re.search(r"(Key|Type|Index)Error|reshape", problems[0]["reason"])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("pose_hidden", [float("nan")], r"pose_hidden must be of the kind of its default"),
        ("decoder_transform", "abc", r"decoder_transform must be of the kind"),
        ("sa_mlps", [[8, "wide"]] * 5, r"sa_mlps must be of the kind"),
        ("num_points", 64.0, r"num_points must be of the kind"),
        ("image_size", 2_000_000_000, r"image_size must be .* at most 4096 pixels"),
        ("image_size", [32, None], r"image_size must be"),
    ],
)
def test_config_dict_values_of_the_wrong_kind_name_the_field(field, value, message):
    """A weights or checkpoint config whose field holds the wrong type, a NaN or an absurd crop
    size is refused when the dict is read (a NaN width reached torch.empty: an internal error;
    a 2e9-pixel crop side an allocation of exabytes)."""
    data = GlissandoConfig.tiny().to_dict()
    data[field] = value
    with pytest.raises(UserError, match=message):
        GlissandoConfig.from_dict(data)
