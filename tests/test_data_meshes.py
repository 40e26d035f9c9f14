"""Canonical clouds: sampling, farthest-point selection (against a naive loop) and the cache."""

from __future__ import annotations

import numpy as np
import pytest

from glissando.data.fixtures import box_vertices, write_obj
from glissando.data.meshes import (
    cache_dir,
    cached_canonical_points,
    farthest_point_indices,
    sample_canonical_points,
)
from glissando.data.schema import SampleError


def _fps_naive(points, n, start=0):
    chosen = [start]
    distance = np.full(len(points), np.inf)
    for _ in range(n - 1):
        distance = np.minimum(distance, ((points - points[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(np.argmax(distance)))
    return np.array(chosen)


@pytest.mark.parametrize("m,n", [(50, 10), (1000, 64), (3000, 300)])
def test_fps_matches_naive_loop(m, n):
    points = np.random.default_rng(m).random((m, 3)).astype(np.float32)
    fast = farthest_point_indices(points, n)
    slow = _fps_naive(points.astype(np.float64), n)
    np.testing.assert_array_equal(fast, slow)  # same greedy sequence, starting at index 0


def test_sampled_cloud_is_on_the_surface_in_the_canonical_frame(tmp_path):
    extents = np.array([0.3, 0.8, 0.5])
    extents /= np.linalg.norm(extents)
    mesh = tmp_path / "model.obj"
    write_obj(mesh, box_vertices(extents) + [0.0, 0.0, 0.1])  # off-centre along z
    points = sample_canonical_points(mesh, 500, np.diag([1.0, 1.0, -1.0]))
    assert points.shape == (500, 3) and points.dtype == np.float32
    moved = points - [0.0, 0.0, -0.1]  # the z flip moved the centre to -0.1
    on_face = np.isclose(np.abs(moved), extents / 2, atol=1e-5).any(axis=1)
    assert on_face.all() and np.all(np.abs(moved) <= extents / 2 + 1e-5)
    # Farthest-point sampling spreads the points: all six faces are covered.
    for axis in range(3):
        for sign in (-1, 1):
            assert np.any(np.isclose(moved[:, axis], sign * extents[axis] / 2, atol=1e-5))


def test_cache_by_content_hash(tmp_path, monkeypatch):
    mesh = tmp_path / "a.obj"
    write_obj(mesh, box_vertices([0.5, 0.5, 0.7]))
    first = cached_canonical_points(mesh, 128, cache=tmp_path / "c")
    entries = list((tmp_path / "c" / "points").glob("*.npy"))
    assert len(entries) == 1
    renamed = tmp_path / "b.obj"
    mesh.rename(renamed)
    import glissando.data.meshes as meshes

    def fail(*args, **kwargs):
        raise AssertionError("cache miss")

    monkeypatch.setattr(meshes, "sample_canonical_points", fail)
    np.testing.assert_array_equal(
        cached_canonical_points(renamed, 128, cache=tmp_path / "c"), first
    )  # same bytes, other name: a hit
    monkeypatch.undo()
    write_obj(renamed, box_vertices([0.5, 0.5, 0.9]))  # new content: a miss
    other = cached_canonical_points(renamed, 128, cache=tmp_path / "c")
    assert not np.allclose(other, first)
    entries[0].write_bytes(b"corrupt")  # a corrupt entry is recomputed
    np.testing.assert_array_equal(
        cached_canonical_points(mesh.with_name("b.obj"), 128, cache=tmp_path / "c"), other
    )


def test_cache_dir_resolution(monkeypatch, tmp_path):
    monkeypatch.setenv("GLISSANDO_CACHE", str(tmp_path / "env"))
    assert cache_dir() == tmp_path / "env"
    assert cache_dir(tmp_path / "x") == tmp_path / "x"
    monkeypatch.delenv("GLISSANDO_CACHE")
    assert cache_dir().name == "glissando"


def test_bad_meshes_raise_sample_error(tmp_path):
    with pytest.raises(SampleError, match="missing.obj"):
        sample_canonical_points(tmp_path / "missing.obj", 10)
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(SampleError, match="empty.obj"):
        sample_canonical_points(tmp_path / "empty.obj", 10)
