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
    yield
