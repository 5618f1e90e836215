"""Exactness of the incremental regular triangulation (insertion, location, queries)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay

from imgmesh.delaunay import INFINITE, Triangulation, TriangulationError, delaunay

from test_delaunay_checks import check_triangulation, orient, scaled_hull_volume6, to_exact


def _tetset(t):
    return set(map(tuple, np.sort(np.asarray(t), axis=1).tolist()))


def _lattice(n, step=1.0):
    g = np.mgrid[0:n, 0:n, 0:n].reshape(3, -1).T.astype(float)
    return g * step


def test_random_equals_scipy():
    rng = np.random.default_rng(0)
    pts = rng.random((20000, 3))
    tri = Triangulation.from_points(pts)
    tri.check()
    assert _tetset(tri.finite_tets()) == _tetset(Delaunay(pts).simplices)
    assert np.all(tri.vertex_status == 0)


def test_lattice_30_exact():
    pts = _lattice(30)
    tri = Triangulation.from_points(pts)
    tri.check()
    check_triangulation(tri, pts, hull_volume6=6 * 29**3)


@pytest.mark.parametrize("kind", ["half", "bcc", "fcc"])
def test_lattice_with_midpoints(kind):
    n = 7
    base = _lattice(n)
    if kind == "half":  # all edge, face and cell midpoints: coordinates are multiples of 1/2
        pts = _lattice(2 * n - 1, 0.5)
    elif kind == "bcc":
        pts = np.vstack([base, _lattice(n - 1) + 0.5])
    else:
        c = _lattice(n - 1)
        faces = [c + [0.5, 0.5, 0], c + [0.5, 0, 0.5], c + [0, 0.5, 0.5]]
        pts = np.vstack([base] + faces)
    pts = np.random.default_rng(1).permutation(pts)
    tri = Triangulation.from_points(pts)
    tri.check()
    check_triangulation(tri, pts,
                        hull_volume6=scaled_hull_volume6(tri, [0, 0, 0], [n - 1] * 3))


def test_integer_sphere_points():
    """All points exactly cospherical (x^2 + y^2 + z^2 = 425), plus scaled copies by 1/8."""
    r = 21
    g = np.mgrid[-r:r + 1, -r:r + 1, -r:r + 1].reshape(3, -1).T
    sph = g[(g**2).sum(1) == 425].astype(float)
    assert sph.shape[0] == 336
    pts = np.vstack([sph, sph / 8.0, [[0.0, 0.0, 0.0]]])
    tri = Triangulation.from_points(pts)
    tri.check()
    check_triangulation(tri, pts)
    assert np.all(tri.vertex_status == 0)


def test_coplanar_slabs():
    rng = np.random.default_rng(2)
    layers = []
    for z in (0, 1, 3):
        xy = rng.integers(0, 12, (150, 2))
        layers.append(np.column_stack([xy, np.full(150, z)]))
    pts = np.vstack(layers + [np.array([[0, 0, 0], [11, 0, 0], [0, 11, 0], [11, 11, 0],
                                        [0, 0, 3], [11, 0, 3], [0, 11, 3], [11, 11, 3]])])
    pts = pts.astype(float)
    tri = Triangulation.from_points(pts)
    tri.check()
    check_triangulation(tri, pts, hull_volume6=6 * 11 * 11 * 3)
    # duplicates are reported with a vertex at the same place
    st_ = tri.vertex_status
    assert np.any(st_ == 2)
    ids = Triangulation().insert_points(pts)
    assert np.array_equal(pts[ids], pts)


def test_incremental_equals_batch_on_lattice():
    """The perturbed regular triangulation is unique: one-by-one insertion in any order gives
    the same tets as the batch."""
    pts = np.random.default_rng(3).permutation(_lattice(6))
    batch = Triangulation.from_points(pts)
    inc = Triangulation(capacity=16)
    for p in pts:
        res = inc.insert(p)
        assert res.status == "inserted"
    inc.check()
    assert _tetset(inc.finite_tets()) == _tetset(batch.finite_tets())


def test_insert_result_and_conflict_region():
    rng = np.random.default_rng(4)
    tri = Triangulation.from_points(rng.random((500, 3)))
    for p in rng.random((200, 3)):
        pred = np.sort(tri.conflict_region(p))
        before = tri.tet_vertices.copy()
        res = tri.insert(p)
        assert res.status == "inserted"
        assert np.array_equal(np.sort(res.deleted), pred)
        assert not np.any(tri.tet_alive[res.deleted])
        assert np.all(tri.tet_alive[res.created])
        assert not set(res.created.tolist()) & set(res.deleted.tolist())
        assert np.array_equal(tri.tet_vertices[res.deleted], before[res.deleted])
        assert np.all(np.any(tri.tet_vertices[res.created] == res.vertex, axis=1))
    tri.check()
    # duplicates and points outside the hull
    res = tri.insert(tri.points[10])
    assert res.status == "duplicate" and res.vertex == 10 and res.created.size == 0
    n = tri.n_vertices
    res = tri.insert([5.0, 5.0, 5.0])
    assert res.status == "inserted" and res.vertex == n
    tri.check()


def test_locate_and_centers():
    rng = np.random.default_rng(5)
    pts = rng.random((1000, 3))
    tri = Triangulation.from_points(pts)
    for q in rng.random((100, 3)) * 0.5 + 0.25:
        t = tri.locate(q)
        v = tri.tet_vertices[t]
        assert np.all(v >= 0)
        p = tri.points[v]
        # q inside the closed tet: all four sub-orientations non-negative
        for i in range(4):
            r = p.copy()
            r[i] = q
            assert np.linalg.det(r[1:] - r[0]) >= -1e-12
    t = tri.locate([3.0, 0.5, 0.5])
    assert tri.is_infinite([t])[0]
    ids = tri.finite_tet_ids()[:50]
    c = tri.circumcenters(ids)
    d = np.linalg.norm(tri.points[tri.tet_vertices[ids]] - c[:, None, :], axis=2)
    assert np.allclose(d, d[:, :1])
    assert np.allclose(tri.power_centers(ids), c)
    with pytest.raises(ValueError):
        tri.circumcenters(np.flatnonzero(tri.is_infinite(np.arange(tri.capacity))
                                         & tri.tet_alive)[:1])
    inc = tri.incident_tets(7)
    assert np.all(np.any(tri.tet_vertices[inc] == 7, axis=1))
    assert inc.size == np.sum(np.any(tri.tet_vertices[tri.tet_alive] == 7, axis=1))
    # the finite mask of any number of rows, against numpy
    tri.remove(3)  # (dead rows among the live ones)
    reference = tri.tet_alive & (tri.tet_vertices >= 0).all(axis=1)
    assert not reference[tri.finite_tet_ids().max() + 1:].any()
    for rows in (tri.capacity, tri.finite_tet_ids().max() + 1, 17, 0):
        np.testing.assert_array_equal(tri.finite_mask(rows), reference[:rows])
    np.testing.assert_array_equal(np.flatnonzero(tri.finite_mask()), tri.finite_tet_ids())


def test_pending_degenerate_start():
    tri = Triangulation()
    for x in range(5):
        assert tri.insert([float(x), 0.0, 0.0]).status == "inserted"  # collinear
    assert tri.insert([1.0, 0.0, 0.0]).status == "duplicate"
    tri.insert([0.0, 1.0, 0.0])
    assert tri.finite_tets().shape[0] == 0
    res = tri.insert([0.0, 0.0, 1.0])
    assert res.status == "inserted"
    tri.check()
    assert tri.finite_tets().shape[0] > 0
    check_triangulation(tri, tri.points)


def test_weighted_random_and_hidden():
    rng = np.random.default_rng(6)
    pts = rng.integers(0, 16, (600, 3)).astype(float)
    w = rng.integers(0, 40, 600).astype(float)
    tri = Triangulation.from_points(pts, w)
    tri.check()
    check_triangulation(tri, pts, w)
    st_ = tri.vertex_status
    assert np.any(st_ == 1), "expected some hidden points with such weights"
    # hidden points lie in a tet whose orthosphere they do not penetrate (exact)
    P, W = to_exact(tri.points, tri.weights)
    from test_delaunay_checks import lifted_det
    for v in np.flatnonzero(st_ == 1)[:50]:
        t = tri.locate(tri.points[v])
        tv = tri.tet_vertices[t]
        if np.all(tv >= 0):
            assert lifted_det(P, W, tv[None].astype(np.int64), np.array([v]))[0] >= 0


def test_delaunay_function_and_validation():
    rng = np.random.default_rng(7)
    pts = rng.random((300, 3))
    tets = delaunay(pts)
    assert tets.dtype == np.int32 and tets.shape[1] == 4
    P, _ = to_exact(pts)
    assert all(v > 0 for v in orient(P, tets.astype(np.int64)))
    with pytest.raises(ValueError):
        delaunay(np.zeros((4, 2)))
    with pytest.raises(ValueError):
        delaunay([[0, 0, np.nan]] * 4)
    with pytest.raises(ValueError):
        Triangulation.from_points(pts, np.zeros(3))
    assert INFINITE == -1


def test_check_detects_corruption():
    tri = Triangulation.from_points(np.random.default_rng(8).random((100, 3)))
    t = tri.finite_tet_ids()[0]
    tri.tet_vertices[t, [0, 1]] = tri.tet_vertices[t, [1, 0]]
    with pytest.raises(TriangulationError):
        tri.check()


_small_int_points = st.lists(
    st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(0, 3)), min_size=4, max_size=40)


@settings(max_examples=60, deadline=None)
@given(_small_int_points, st.booleans(), st.randoms(use_true_random=False))
def test_hypothesis_degenerate_sets(points, weighted, rnd):
    pts = np.array(points, dtype=float)
    w = np.array([rnd.randint(0, 2) for _ in points], dtype=float) if weighted else None
    tri = Triangulation.from_points(pts, w)
    if not tri.dimension_complete:
        return  # coplanar input: no tets
    tri.check()
    T, _ = check_triangulation(tri, pts, w)
    if not weighted:
        from scipy.spatial import ConvexHull
        P, _ = to_exact(tri.points)
        assert abs(sum(orient(P, T)) / 6.0 - ConvexHull(pts).volume) < 1e-9


def test_hilbert_order_and_brio():
    from imgmesh.delaunay._sort import brio_order, hilbert_keys

    g = _lattice(8)
    keys = hilbert_keys(g, np.zeros(3), np.full(3, 7.0))
    order = np.argsort(keys)
    steps = np.abs(np.diff(g[order], axis=0)).sum(axis=1)
    assert np.all(steps == 1), "consecutive Hilbert cells must be face neighbours"
    pts = np.random.default_rng(9).random((5000, 3))
    o = brio_order(pts, seed=3)
    assert np.array_equal(np.sort(o), np.arange(5000))
    assert np.array_equal(o, brio_order(pts, seed=3))


def test_stamp_wraparound():
    """The int32 tet marks are re-based when the stamp counter gets large."""
    from imgmesh.delaunay import _insert as K

    rng = np.random.default_rng(10)
    tri = Triangulation.from_points(rng.random((200, 3)))
    tri._meta[K.M_STAMP] = tri._meta[K.M_MARKBASE] + 2_000_000_000 - 6
    for p in rng.random((20, 3)):
        tri.insert(p)
    tri.remove(5)
    tri.check()
    assert tri._meta[K.M_STAMP] - tri._meta[K.M_MARKBASE] < 1000
    check_triangulation(tri, tri.points)


def test_insert_validation():
    tri = Triangulation.from_points(np.random.default_rng(11).random((50, 3)))
    with pytest.raises(ValueError):
        tri.insert([0.1, 0.2])
    with pytest.raises(ValueError):
        tri.insert([0.1, 0.2, np.inf])
    with pytest.raises(ValueError):
        tri.locate([0.1, 0.2])
    n = tri.n_vertices
    assert tri.insert([0.3, 0.3, 0.3], hint=np.int64(tri.finite_tet_ids()[0])).vertex == n
    tri.check()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(*(st.integers(-2, 2),) * 3), min_size=0, max_size=14),
       st.sampled_from([1.0, 0.1, 2.0**-30, 3.0]), st.booleans())
def test_first_simplex_in_numpy_equals_the_kernel(coords, scale, free_slots):
    """A triangulation starts itself in numpy (``triangulation._first_simplex``,
    ``_build_simplex``: no kernel to compile for four points); vertex removal uses the kernels
    ``_simplex.find_simplex`` / ``make_simplex``. Both pick the same positions on degenerate
    sets (repeated, collinear, coplanar points; scaled lattices whose filters cannot decide) and
    build the same slots, rows and links, the free list included."""
    from imgmesh.delaunay import _insert as K
    from imgmesh.delaunay import _simplex
    from imgmesh.delaunay.triangulation import _build_simplex, _first_simplex

    pts = np.array(coords, dtype=np.float64).reshape(-1, 3) * scale + 0.25 * scale
    cand = np.arange(len(pts), dtype=np.int64)
    got = _first_simplex(pts, cand)
    want = _simplex.find_simplex(pts, cand)
    np.testing.assert_array_equal(got, want)
    if got[3] < 0:
        return
    first = cand[got]
    arrays = []
    for build in ("numpy", "kernel"):
        tri = Triangulation(capacity=16)
        tri._pts = np.ascontiguousarray(pts)
        tri._vstat = np.full(len(pts), K.V_PENDING, tri._vstat.dtype)
        tri._vtet = np.full(len(pts), -1, tri._vtet.dtype)
        if free_slots:  # two slots released before the start: reused first
            for t in (3, 1):
                tri._alive[t] = False
                tri._tn[t, 0] = tri._meta[K.M_FREE]
                tri._meta[K.M_FREE] = t
                tri._meta[K.M_NFREE] += 1
            tri._meta[K.M_USED] = 4
        if build == "numpy":
            _build_simplex(tri, *[int(u) for u in first])
        else:
            _simplex.make_simplex(tri._pts, tri._vstat, tri._vtet, tri._tv, tri._tn, tri._alive, tri._meta,
                                  *[int(u) for u in first])
        arrays.append((tri._tv.copy(), tri._tn.copy(), tri._alive.copy(), tri._meta.copy(), tri._vstat.copy(),
                       tri._vtet.copy()))
    for x, y in zip(*arrays):
        np.testing.assert_array_equal(x, y)


def test_first_simplex_decides_nearly_collinear_points_exactly():
    """Points a hair off a line (below the floating-point filter's reach) count as
    non-collinear, as the kernel's exact stage says; a later point the filter certifies is
    not preferred to them."""
    from imgmesh.delaunay import _simplex
    from imgmesh.delaunay.triangulation import _first_simplex

    for k in range(1, 40):
        pts = np.array([[0.5, 0.5, 0.5], [12.0, 12.0, 12.0], [24.0, 24.0, 24.0 + k * 2.0**-48],
                        [0.0, 5.0, 1.0], [1.0, 2.0, 7.0]])
        cand = np.arange(5, dtype=np.int64)
        got = _first_simplex(pts, cand)
        np.testing.assert_array_equal(got, _simplex.find_simplex(pts, cand))
        assert got[2] == 2


def test_first_simplex_after_a_long_degenerate_prefix():
    """Candidates collinear (then coplanar) beyond the numpy start's window: the kernel's
    positions, found in linear time; all degenerate: -1 entries."""
    from imgmesh.delaunay import _simplex
    from imgmesh.delaunay.triangulation import FIRST_SIMPLEX_WINDOW, _first_simplex

    n = 3 * FIRST_SIMPLEX_WINDOW
    line = np.c_[np.arange(n, dtype=np.float64), 2.0 * np.arange(n), 3.0 * np.arange(n)]
    plane = np.c_[np.arange(n, dtype=np.float64), np.arange(n) % 7, np.zeros(n)]
    for pts in (np.r_[line, [[1.0, 0.0, 0.0], [0.0, 0.0, 5.0]]], np.r_[plane, [[0.0, 0.0, 1.0]]], line, plane):
        cand = np.arange(len(pts), dtype=np.int64)
        got = _first_simplex(pts, cand)
        np.testing.assert_array_equal(got, _simplex.find_simplex(pts, cand))
    assert _first_simplex(line, np.arange(n, dtype=np.int64))[2] == -1
    assert _first_simplex(np.r_[line, [[1.0, 0.0, 0.0], [0.0, 0.0, 5.0]]], np.arange(n + 2, dtype=np.int64))[3] == n + 1


def test_coordinates_outside_the_exact_range():
    """The predicates are exact for magnitudes from COORDINATE_MIN (WEIGHT_MIN) to COORDINATE_MAX
    (WEIGHT_MAX): smaller ones are taken as 0 by every operation that takes points or weights,
    larger ones refused; the caller's arrays are left as they were."""
    from imgmesh.delaunay._predicates import COORDINATE_MAX, COORDINATE_MIN, WEIGHT_MIN

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    given = pts.copy()
    given[4, 2] = COORDINATE_MIN / 2  # below the range: 0
    weights = np.array([0.0, 0.0, 0.0, 0.0, WEIGHT_MIN / 3])
    tri = Triangulation.from_points(given, weights)
    assert given[4, 2] != 0.0 and weights[4] != 0.0  # (untouched)
    assert tri.points[4, 2] == 0.0 and tri.weights[4] == 0.0
    tri.check()
    v = tri.insert([0.5, 0.5, COORDINATE_MIN / 2]).vertex
    assert tri.points[v, 2] == 0.0
    target = np.array([0.25, COORDINATE_MIN / 4, 0.25])
    tri.move(v, target)
    assert tri.points[v, 1] == 0.0 and target[1] != 0.0
    tri.check()
    for bad in ([[COORDINATE_MAX, 0.0, 0.0]], [[0.0, -2 * COORDINATE_MAX, 0.0]]):
        with pytest.raises(ValueError, match="exact predicates"):
            tri.insert_points(np.array(bad))
    with pytest.raises(ValueError, match="exact predicates"):
        tri.insert([0.0, 0.0, COORDINATE_MAX])
    with pytest.raises(ValueError, match="exact predicates"):
        tri.move(v, [COORDINATE_MAX, 0.0, 0.0])
    tri.check()
