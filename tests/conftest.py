"""Shared test set-up."""

from __future__ import annotations

import os
import tempfile

import pytest

# Keep every cache the tests fill (mesh clouds, dataset indices) out of the user's home folder and
# away from earlier runs: one fresh folder per test process, set before any test imports glissando.
os.environ["GLISSANDO_CACHE"] = tempfile.mkdtemp(prefix="glissando-test-cache-")
# Two cores: keep torch from oversubscribing them when pytest-xdist runs two workers.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True, scope="session")
def _single_torch_thread():
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a hard dependency
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
