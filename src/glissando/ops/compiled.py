"""numba for the compiled CPU kernels (:mod:`glissando.ops.emd.numba_auction`,
:mod:`glissando.ops.nearest_cpu`), imported in one place.

numba is a dependency (pyproject.toml); where it does not import, ``numba`` is None and every
caller runs its pure-PyTorch or numpy path instead.
"""

from __future__ import annotations

try:
    import numba
except ImportError:  # pragma: no cover - exercised only on installs without numba
    numba = None

__all__ = ["njit", "numba"]


def njit(function):
    """``numba.njit`` with the on-disk cache (compiled once per machine and numba version, a
    few seconds) and the GIL released (kernels run on a thread pool); where numba does not
    import, the plain function (its callers then never call it)."""
    if numba is None:
        return function
    return numba.njit(cache=True, nogil=True)(function)
