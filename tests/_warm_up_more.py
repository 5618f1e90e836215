"""The session's second warm-up: library paths the main warm-up's small mesh does not reach.

``conftest.py`` runs this file in a child process while the main process makes its warm-up
mesh, so that on an empty numba cache the two compile side by side on two cores instead of one
after the other inside the tests (measured on a cold cache: the tests compiled 73 s of kernels
after the warm-up, in the main process alone). It only calls public library entry points and
the compiled kernels the tests check against their references; nothing here is asserted (the
tests do that), and a failure only means the tests compile those kernels themselves.
"""
from __future__ import annotations

import numpy as np


def oracle_paths() -> None:
    """Nearest, linear and smooth labelings: label queries and bisections, serial and
    parallel forms; the calibration's parallel sampling; the voxel passes of other dtypes."""
    from imgmesh.parallel import limited_threads
    from oracles import LabeledImage
    from oracles import _kernels as OK
    from oracles import phantoms

    image = phantoms.three_junction().rasterize(3.0)
    grid = np.ascontiguousarray(image.array)
    affine = image.affine
    lo, hi = (np.asarray(b, float) for b in image.bbox)
    rng = np.random.default_rng(0)
    big = lo + (hi - lo) * rng.random((OK.PARALLEL_POINTS, 3))
    segs = big[: OK.PARALLEL_SEGMENTS]
    for threads in (1, 2):
        with limited_threads(threads):
            for interpolation in ("nearest", "linear", "smooth"):
                for dtype in (np.uint8, np.int32):
                    img = LabeledImage(grid.astype(dtype), affine, interpolation=interpolation)
                    img.labels(big)
                    img.labels(big[:100])
                    img.intersect(segs, segs[::-1])
                    img.intersect(segs[:50], segs[50:100])
                    img.seed_points()
    # the calibration's parallel sampling (used on large images with several threads)
    size = int(grid.max()) + 1
    for g in (grid.astype(np.uint8), grid.astype(np.int32)):
        with limited_threads(2):
            OK.linear_calibration_samples_parallel(g, 2, 0.2, np.zeros(size), -1)
        OK.linear_calibration_samples(g, 2, 0.2, np.zeros(size), -1)


def triangulation_paths() -> None:
    """Weighted insertion with hidden points, removal and moves, and the validity checks."""
    from imgmesh.delaunay import Triangulation

    rng = np.random.default_rng(1)
    pts = rng.integers(0, 16, (300, 3)).astype(float)
    tri = Triangulation.from_points(pts, rng.integers(0, 40, 300).astype(float))
    tri.check()
    tri = Triangulation.from_points(rng.random((300, 3)))
    tri.check()
    tri.remove(5)
    tri.move(7, tri.points[7] + 1e-3)
    tri.check()


def optimizer_paths() -> None:
    """A mesh whose slivers reach every optimizer's compiled paths, exudation included."""
    import imgmesh
    from oracles import phantoms

    image = phantoms.three_junction().rasterize(2.0)
    imgmesh.mesh(image, facet_size=4.0, facet_distance=1.0, cell_size=4.0, thin_structures=True,
                 optimize=("odt", "perturb", "insert", "exude"))


if __name__ == "__main__":
    for step in (oracle_paths, triangulation_paths, optimizer_paths):
        try:
            step()
        except Exception as exc:  # the tests compile what is left and report real failures
            print(f"{step.__name__}: {type(exc).__name__}: {exc}")
