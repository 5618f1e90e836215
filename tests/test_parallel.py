"""One mesh on several cores: the parallel forms of the kernels give the serial kernels' results
bit for bit, ``imgmesh.mesh(threads=)`` gives identical arrays for 1 and 2 threads on the 2 mm
head, and the thread option is checked and restored."""
from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
import pytest

import imgmesh
from imgmesh import _geometry
from imgmesh.delaunay import _insert
from imgmesh.errors import MeshingError
from imgmesh.parallel import check_threads, limited_threads
from oracles import _kernels as OK
from oracles.image import LabeledImage

REPO = Path(__file__).resolve().parents[1]
HEAD_2MM = REPO / "sample_volumes" / "mni_head_labels_2mm.nii.gz"
TWO = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba has one thread here")


@pytest.fixture(scope="module")
def grid_inputs():
    rng = np.random.default_rng(7)
    grid = rng.integers(0, 4, size=(9, 8, 7)).astype(np.uint8)
    grid[2:7, 2:6, 2:5] = 3
    minv = np.ascontiguousarray(np.linalg.inv(np.diag([1.5, 1.0, 2.0]) @ np.array(
        [[np.cos(0.4), -np.sin(0.4), 0], [np.sin(0.4), np.cos(0.4), 0], [0, 0, 1]])))
    t = np.array([-1.0, 2.0, 0.5])
    n = 3 * OK.POINT_BLOCK + 17  # several blocks and a partial one
    points = rng.uniform(-4.0, 16.0, size=(n, 3))
    points[::97] = np.nan
    bias = np.zeros(4)
    bias[1:] = [0.03, -0.02, 0.05]
    smoothed = np.ascontiguousarray(rng.dirichlet(np.ones(4), size=(9, 8, 7))[..., :3].astype(np.float32))
    return grid, minv, t, points, bias, smoothed


def _kernel_args(grid_inputs, kind):
    """The points, and the arguments before them of the ``kind`` kernels."""
    grid, minv, t, points, bias, smoothed = grid_inputs
    labels = np.array([1, 2, 3], np.int32)
    args = {"nearest": (grid, minv, t), "linear": (grid, minv, t, bias),
            "smooth": (smoothed, labels, minv, t)}[kind]
    return points, args


def _bisection_inputs(points, rng):
    a = points[: 2 * OK.SEGMENT_BLOCK + 5].copy()
    b = a + rng.normal(scale=3.0, size=a.shape)
    steps = rng.integers(0, 40, size=len(a)).astype(np.int64)
    return a, b, steps


@TWO
@pytest.mark.parametrize("kind", ["nearest", "linear", "smooth"])
def test_parallel_label_queries_equal_serial(grid_inputs, kind):
    points, args = _kernel_args(grid_inputs, kind)
    serial = getattr(OK, f"labels_{kind}")
    parallel = getattr(OK, f"labels_{kind}_parallel")
    ref = np.empty(len(points), np.int32)
    serial(*args, points, ref)
    # the serial kernel point by point is the definition
    one = np.empty(1, np.int32)
    for k in range(0, len(points), 251):
        serial(*args, points[k:k + 1], one)
        assert one[0] == ref[k]
    for threads in (1, 2):
        out = np.full(len(points), -7, np.int32)
        with limited_threads(threads):
            parallel(*args, points, out)
        np.testing.assert_array_equal(out, ref)
    assert len(np.unique(ref)) >= 3


@TWO
@pytest.mark.parametrize("kind", ["nearest", "linear", "smooth"])
def test_parallel_bisection_equals_serial(grid_inputs, kind):
    points, args = _kernel_args(grid_inputs, kind)
    a, b, steps = _bisection_inputs(points, np.random.default_rng(3))

    def bisect(kernel):
        lo, hi = a.copy(), b.copy()
        la = np.full(len(a), -7, np.int32)
        lb = np.full(len(a), -7, np.int32)
        kernel(*args, lo, hi, la, lb, steps)
        return lo, hi, la, lb

    ref = bisect(getattr(OK, f"bisect_{kind}"))
    assert np.count_nonzero(ref[2] != ref[3]) > 10
    for threads in (1, 2):
        with limited_threads(threads):
            got = bisect(getattr(OK, f"bisect_{kind}_parallel"))
        for x, y in zip(got, ref):
            np.testing.assert_array_equal(x, y)


@TWO
def test_parallel_circumspheres_equal_serial():
    rng = np.random.default_rng(11)
    points = rng.normal(size=(500, 3))
    tv = rng.integers(0, 500, size=(3 * _geometry.TET_BLOCK + 9, 4)).astype(np.int32)
    tv[::50, 2] = -1  # infinite tets
    tv[1::50, 1] = tv[1::50, 0]  # flat tets
    ids = rng.permutation(len(tv)).astype(np.int64)

    def run(kernel):
        cc = np.full((len(tv), 3), -7.0)
        r2 = np.full(len(tv), -7.0)
        me = np.full(len(tv), -7.0)
        kernel(tv, points, ids, cc, r2, me)
        return cc, r2, me

    ref = run(_geometry.tet_geometry)
    for threads in (1, 2):
        with limited_threads(threads):
            got = run(_geometry.tet_geometry_parallel)
        for x, y in zip(got, ref):
            np.testing.assert_array_equal(x, y)


def _canonical_tets(tri):
    return sorted(map(tuple, np.sort(tri.tet_vertices[tri.tet_alive], axis=1).tolist()))


@pytest.mark.parametrize("kind", ["random", "lattice"])
def test_split_insertion_is_serial_insertion(kind, monkeypatch):
    """A hinted batch inserted in two halves of space (then the points neither half could take,
    one after the other) is the triangulation serial insertion gives, exactly (the same tets,
    checked in integers), and the same arrays on 1 and 2 threads. In general position most
    points are inserted by the halves; on a lattice every cavity search meets a degenerate
    power test, which the halves leave to the serial pass."""
    from imgmesh.delaunay import Triangulation
    from imgmesh.delaunay import triangulation as T
    from test_delaunay_checks import check_triangulation

    rng = np.random.default_rng(13)
    if kind == "random":
        corners = np.array([[x, y, z] for x in (-1.0, 2.0) for y in (-1.0, 2.0) for z in (-1.0, 2.0)])
        first, more = np.vstack([corners, rng.random((2000, 3))]), rng.random((1500, 3))
    else:
        grid = np.stack(np.meshgrid(*[np.arange(9.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
        rng.shuffle(grid)
        first, more = grid[:200], grid[200:]

    def build(split, threads):
        monkeypatch.setattr(T, "SPLIT_MIN_POINTS", 256 if split else 10 ** 9)
        tri = Triangulation.from_points(first)
        tri.track_changes(True)
        hints = np.array([tri.locate(p) for p in more], np.int64)
        with limited_threads(threads):
            ids = tri.insert_points(more, hints=hints)
        return tri, ids, tri.pop_changed()

    serial, serial_ids, serial_changed = build(False, 1)
    runs = [build(True, threads) for threads in ((1, 2) if numba.config.NUMBA_NUM_THREADS >= 2 else (1,))]
    for tri, ids, changed in runs:
        check_triangulation(tri, tri.points)
        np.testing.assert_array_equal(ids, serial_ids)
        assert _canonical_tets(tri) == _canonical_tets(serial)
        # the tets created, as change tracking reports them: the same tets
        assert sorted(map(tuple, np.sort(tri.tet_vertices[changed], axis=1).tolist())) == \
            sorted(map(tuple, np.sort(serial.tet_vertices[serial_changed], axis=1).tolist()))
        assert np.all(tri.tet_alive[tri.vertex_tet[tri.vertex_status == 0]])
    n, by_halves = runs[0][0]._split_stats
    assert n == len(more)
    assert by_halves > n // 2 if kind == "random" else by_halves == 0
    for tri, _, _ in runs[1:]:
        for name in ("tet_vertices", "tet_neighbors", "tet_alive", "vertex_tet", "vertex_status"):
            np.testing.assert_array_equal(getattr(tri, name), getattr(runs[0][0], name), err_msg=name)


def test_weighted_batches_are_not_split():
    """A batch with a weighted point may hide vertices, which the halves do not handle: it is
    inserted one point after the other: the same arrays as with the split turned off."""
    from imgmesh.delaunay import Triangulation
    from imgmesh.delaunay import triangulation as T

    rng = np.random.default_rng(17)
    first, more = rng.random((500, 3)), rng.random((400, 3))
    weights = np.zeros(len(more))
    weights[7] = 0.01
    tris = []
    for limit in (T.SPLIT_MIN_POINTS, 10 ** 9):
        tri = Triangulation.from_points(first)
        hints = np.array([tri.locate(p) for p in more], np.int64)
        old, T.SPLIT_MIN_POINTS = T.SPLIT_MIN_POINTS, limit
        try:
            tri.insert_points(more, weights, hints=hints)
        finally:
            T.SPLIT_MIN_POINTS = old
        tris.append(tri)
    assert tris[0]._split_stats == (0, 0)  # never split
    for name in ("tet_vertices", "tet_neighbors", "vertex_status"):
        np.testing.assert_array_equal(getattr(tris[0], name), getattr(tris[1], name), err_msg=name)


def test_thread_option_is_checked_and_restored():
    before = numba.get_num_threads()
    for bad in (0, -1, 1.5, True, "2", numba.config.NUMBA_NUM_THREADS + 1):
        with pytest.raises(MeshingError, match="threads"):
            check_threads(bad)
        with pytest.raises(MeshingError, match="threads"):
            imgmesh.mesh(LabeledImage(np.ones((3, 3, 3), np.uint8)), threads=bad)
    with limited_threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with pytest.raises(RuntimeError):
        with limited_threads(1):
            raise RuntimeError("inside")
    assert numba.get_num_threads() == before


@TWO
def test_one_and_two_threads_give_identical_meshes(monkeypatch):
    """The 2 mm head at coarse criteria, refinement and the passes after it (the optimizers call
    the same circumspheres and oracle kernels): 1 thread (serial kernels only) against 2
    threads with every batch of a few hundred or more sent to the parallel forms."""
    image = LabeledImage.from_file(HEAD_2MM)
    # without the thin-structure sampling: at these sizes it refines every tissue (36,461 ->
    # 98,735 vertices) with the same kernels, which would only double the test's time
    criteria = dict(facet_size=8.0, facet_distance=3.0, cell_size=10.0, optimize=(), thin_structures=False)
    before = numba.get_num_threads()
    one = imgmesh.mesh(image, threads=1, **criteria)
    assert numba.get_num_threads() == before and one.info["threads"] == 1

    calls = {"labels": 0, "bisect": 0, "spheres": 0, "split insertion": 0}

    def counted(name, kernel):
        def call(*args):
            calls[name] += 1
            return kernel(*args)
        return call

    monkeypatch.setattr(OK, "PARALLEL_POINTS", 512)
    monkeypatch.setattr(OK, "PARALLEL_SEGMENTS", 128)
    monkeypatch.setattr(_geometry, "PARALLEL_TETS", 512)
    monkeypatch.setattr(OK, "labels_linear_parallel", counted("labels", OK.labels_linear_parallel))
    monkeypatch.setattr(OK, "bisect_linear_parallel", counted("bisect", OK.bisect_linear_parallel))
    monkeypatch.setattr(_geometry, "tet_geometry_parallel", counted("spheres", _geometry.tet_geometry_parallel))
    monkeypatch.setattr(_insert, "insert_sides_parallel", counted("split insertion", _insert.insert_sides_parallel))
    two = imgmesh.mesh(image, threads=2, **criteria)
    assert numba.get_num_threads() == before and two.info["threads"] == 2
    assert min(calls.values()) > 0, calls
    assert one.n_tets > 50_000
    for name in ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim"):
        a, b = getattr(one, name), getattr(two, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)


def test_cli_threads_option(tmp_path, monkeypatch, capsys):
    import subprocess
    import sys

    import imgmesh.api
    from imgmesh import cli
    from oracles import phantoms

    image = tmp_path / "spheres.nii.gz"
    phantoms.nested_spheres(radii=(4.0, 8.0, 12.0)).save(image, spacing=2.0)
    for bad in ("0", "x", str(numba.config.NUMBA_NUM_THREADS + 1)):
        result = subprocess.run([sys.executable, "-m", "imgmesh.cli", "mesh", str(image), str(tmp_path / "o.vtu"),
                                 "--threads", bad], capture_output=True, text=True, timeout=300)
        assert result.returncode == 2 and "--threads" in result.stderr, result.stderr
    seen = []
    real = imgmesh.api.mesh

    def mesh(oracle, **kwargs):
        seen.append((kwargs["threads"], numba.get_num_threads()))
        return real(oracle, **kwargs)

    monkeypatch.setattr(imgmesh.api, "mesh", mesh)
    out = tmp_path / "o.vtu"
    before = numba.get_num_threads()
    assert cli.main(["mesh", str(image), str(out), "--threads", "1", "--facet-size", "6", "--cell-size", "6",
                     "--optimize", "none", "--quiet"]) == 0
    assert seen == [(1, 1)] and out.exists()
    assert numba.get_num_threads() == before


@TWO
@pytest.mark.parametrize("q", [1, 2])
def test_parallel_calibration_sampling_equals_serial(q):
    image = LabeledImage.from_file(HEAD_2MM, preserve_volumes=False)
    grid = np.ascontiguousarray(image.array[20:70, 10:90, 15:80]).astype(np.uint8)
    size = int(grid.max()) + 1
    margin = 0.2
    fixed = np.zeros(size)
    n, out_l, out_w = OK.linear_calibration_samples(grid, q, margin, fixed, -1)
    out_l, out_w = out_l[:n], out_w[:n]
    assert n > 1000 and fixed.sum() > 0
    for threads in (1, 2):
        for window in (1 << 20, 5000):  # (5000: windows of one or a few slabs, so many windows)
            with limited_threads(threads):
                fixed_p = np.zeros(size)
                got_n, got_l, got_w = OK.linear_calibration_samples_parallel(grid, q, margin, fixed_p, -1, window)
            assert got_n == n
            np.testing.assert_array_equal(fixed_p, fixed)
            np.testing.assert_array_equal(got_l[:n], out_l)
            np.testing.assert_array_equal(got_w[:n], out_w)
        # stopped past a limit: more rows than the limit, as the serial kernel
        with limited_threads(threads):
            stop_n = OK.linear_calibration_samples_parallel(grid, q, margin, np.zeros(size), n // 3)[0]
        assert n // 3 < stop_n <= n


@TWO
def test_calibration_identical_with_one_and_two_threads():
    with limited_threads(1):
        one = LabeledImage.from_file(HEAD_2MM)
    with limited_threads(2):
        two = LabeledImage.from_file(HEAD_2MM)
    assert one.label_offsets == two.label_offsets and one.calibration == two.calibration


def test_one_mesh_is_serial_by_default():
    """threads=None means imgmesh.parallel.DEFAULT_THREADS (1), whatever numba's own setting."""
    from oracles import phantoms

    from imgmesh.parallel import DEFAULT_THREADS

    before = numba.get_num_threads()
    m = imgmesh.mesh(phantoms.nested_spheres(radii=(5.0, 10.0, 15.0)), facet_size=6.0, cell_size=6.0,
                     optimize=())
    assert m.info["threads"] == DEFAULT_THREADS == 1
    assert numba.get_num_threads() == before
