"""Shared fixtures: one numba warm-up for the whole session.

The kernels are compiled once (and cached on disk, ``cache=True``) before any test runs, so
that tests which start the command line as a subprocess load them from the cache instead of
each paying the compilation inside their time-outs. When the session collects
``test_compile``, its child process (a minute of compiling into an empty cache of its own) runs
on the second core and the test runs last, so that the child compiles while the other tests run.
Before it, on that core, a second warm-up process (``_warm_up_more.py``) compiles the library
paths the warm-up mesh does not reach, beside the warm-up.
"""
from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest


def pytest_collection_modifyitems(session, config, items):
    # the cold-start test last: its child (started below) compiles while the others run
    items.sort(key=lambda item: item.path.name == "test_compile.py")


def pytest_collection_finish(session):
    session.config._imgmesh_wants_compile_child = any(item.path.name == "test_compile.py"
                                                      for item in session.items)


def pytest_unconfigure(config):
    child = getattr(config, "_imgmesh_compile_child", None)
    if child is not None:
        child.stop()


@pytest.fixture(scope="session", autouse=True)
def numba_warm_up(request):
    import imgmesh
    from oracles import phantoms

    # the library paths this small mesh does not reach compile beside it, in a second process
    # (tests/_warm_up_more.py); the tests do not wait for it: what it has not cached yet when a
    # test needs it, the test compiles itself. After it, on the same core, the cold-start test's
    # child (so that no more than two processes compile at once).
    config = request.config
    more = subprocess.Popen([sys.executable, str(Path(__file__).with_name("_warm_up_more.py"))],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stopping = threading.Event()

    def compile_child_after():
        more.wait()
        if getattr(config, "_imgmesh_wants_compile_child", False) and not stopping.is_set():
            from _compile_child import CompileChild

            config._imgmesh_compile_child = CompileChild()

    config._imgmesh_compile_thread = threading.Thread(target=compile_child_after, daemon=True)
    config._imgmesh_compile_thread.start()
    try:
        image = phantoms.nested_spheres(radii=(6.0, 12.0, 18.0)).rasterize(3.0)
        imgmesh.mesh(image, facet_size=8.0, facet_distance=2.0, cell_size=8.0)
        _warm_parallel_kernels(image)
        yield
    finally:
        stopping.set()
        if more.poll() is None:
            more.kill()
        more.wait()
        config._imgmesh_compile_thread.join()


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
