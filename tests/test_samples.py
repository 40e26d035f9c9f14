"""Protocol sample lists (glissando.data.samples, ``glissando data subset``): seeded, written to a
file that names the images and objects, and selected back exactly."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from glissando.cli import main
from glissando.data import samples
from glissando.data.fixtures import write_nocs_fixture
from glissando.data.options import DatasetOptions
from glissando.data.registry import build_dataset
from glissando.errors import UserError


@pytest.fixture(scope="module")
def camera_val(tmp_path_factory):
    """A CAMERA val fixture of 12 images x 3 objects over bottle, camera, mug and laptop."""
    root = tmp_path_factory.mktemp("samples") / "nocs"
    write_nocs_fixture(
        root,
        "camera",
        "val",
        n_images=12,
        objects_per_image=3,
        seed=5,
        categories=("bottle", "camera", "mug", "laptop"),
    )
    return root


def _subset(root, out, *extra) -> dict:
    code = main(["data", "subset", str(root), "--split", "camera_val", "--out", str(out), *extra])
    assert code == 0
    return json.loads(out.read_text())


def test_ablation_subset_file_is_the_same_for_the_same_seed(camera_val, tmp_path):
    first = _subset(camera_val, tmp_path / "a.json", "--per-category", "3", "--seed", "7")
    again = _subset(camera_val, tmp_path / "b.json", "--per-category", "3", "--seed", "7")
    other = _subset(camera_val, tmp_path / "c.json", "--per-category", "3", "--seed", "8")
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert first == again and first["samples"] != other["samples"]
    # The default categories are the documented three, 3 objects each, named by image + object.
    assert first["categories"] == list(samples.ABLATION_CATEGORIES)
    counts = Counter(e["category"] for e in first["samples"])
    assert counts == {c: 3 for c in samples.ABLATION_CATEGORIES}
    dataset = build_dataset("nocs", camera_val, "camera_val", DatasetOptions())
    names = {(e["image"], e["object"]): e["category"] for e in dataset.sample_names()}
    for entry in first["samples"]:
        assert names[(entry["image"], entry["object"])] == entry["category"]
    assert first["available"] == dict(
        Counter(c for c in names.values() if c in samples.ABLATION_CATEGORIES)
    )
    # Selected back: exactly the listed objects, whatever order the dataset holds them in.
    chosen = samples.select_samples(dataset, first)
    held = [(dataset[i]["image_id"], dataset.records[i]["instance_id"]) for i in chosen.indices]
    assert sorted(held) == sorted((e["image"], e["object"]) for e in first["samples"])


def test_image_subset_keeps_every_object_of_the_drawn_images(camera_val, tmp_path):
    listed = _subset(camera_val, tmp_path / "images.json", "--images", "5", "--seed", "1")
    assert listed == _subset(camera_val, tmp_path / "again.json", "--images", "5", "--seed", "1")
    dataset = build_dataset("nocs", camera_val, "camera_val", DatasetOptions())
    per_image = Counter(e["image"] for e in dataset.sample_names())
    drawn = Counter(e["image"] for e in listed["samples"])
    assert len(drawn) == 5 and all(drawn[i] == per_image[i] for i in drawn)
    assert listed["available"] == {"images": 12}


def test_bad_sample_lists_are_clear_errors(camera_val, tmp_path):
    dataset = build_dataset("nocs", camera_val, "camera_val", DatasetOptions())
    with pytest.raises(UserError, match="not found"):
        samples.read_sample_list(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{}")
    with pytest.raises(UserError, match="not a glissando-sample-list"):
        samples.read_sample_list(tmp_path / "junk.json")
    listed = samples.per_category_list(dataset, "camera_val", ["mug"], 2, seed=0)
    listed["samples"].append({"image": "CAMERA/val/99999/0000", "object": 1, "category": "mug"})
    with pytest.raises(UserError, match="1 of its 3 samples .* CAMERA/val/99999/0000 object 1"):
        samples.select_samples(dataset, listed, where="x.json")
    assert (
        main(
            [
                "data",
                "subset",
                str(camera_val),
                "--split",
                "camera_val",
                "--out",
                str(tmp_path / "x.json"),
                "--per-category",
                "2",
                "--categories",
                "sofa",
            ]
        )
        == 2
    )
