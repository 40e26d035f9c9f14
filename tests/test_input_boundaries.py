"""Inputs read at a boundary of the library (config dicts of checkpoints and weights, Pix3D
entries): each malformed value gets one message naming the field and what was expected."""

from __future__ import annotations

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
