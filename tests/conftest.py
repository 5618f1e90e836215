"""Shared fixtures: one numba warm-up for the whole session.

The kernels are compiled once (and cached on disk, ``cache=True``) before any test runs, so
that tests which start the command line as a subprocess load them from the cache instead of
each paying the compilation inside their time-outs.
"""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def numba_warm_up():
    import imgmesh
    from oracles import phantoms

    image = phantoms.nested_spheres(radii=(6.0, 12.0, 18.0)).rasterize(3.0)
    imgmesh.mesh(image, facet_size=8.0, facet_distance=2.0, cell_size=8.0)
    _warm_parallel_kernels(image)
    yield


def _warm_parallel_kernels(image):
    """The parallel forms are used for large batches only, which the small mesh above has not."""
    import numpy as np

    from imgmesh.geometry import circumspheres_into
    from oracles import _kernels
    from imgmesh import _geometry

    lo, hi = (np.asarray(b, float) for b in image.bbox)
    points = lo + (hi - lo) * np.random.default_rng(0).random((_kernels.PARALLEL_SEGMENTS, 3))
    image.labels(np.repeat(points, _kernels.PARALLEL_POINTS // len(points) + 1, axis=0))
    image.intersect(points, points[::-1])
    tv = np.tile(np.arange(4, dtype=np.int32), (_geometry.PARALLEL_TETS, 1))
    out = np.empty((len(tv), 3)), np.empty(len(tv)), np.empty(len(tv))
    circumspheres_into(tv, points, np.arange(len(tv), dtype=np.int64), *out)
