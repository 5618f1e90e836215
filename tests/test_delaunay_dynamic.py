"""Removal, move and weight change keep the regular triangulation valid (exact checks)."""
from __future__ import annotations

import numpy as np
import pytest

from imgmesh.delaunay import Triangulation
from imgmesh.delaunay.triangulation import SPLIT_MIN_POINTS

from test_delaunay_checks import check_triangulation


def _tetset(t):
    return set(map(tuple, np.sort(np.asarray(t), axis=1).tolist()))


def _same_as_fresh(tri):
    """The perturbed regular triangulation is unique: rebuilding from the surviving vertices (in
    id order, so the perturbation order is the same) must give the same tets."""
    st = tri.vertex_status
    keep = np.flatnonzero((st == 0) | (st == 1))
    fresh = Triangulation()
    ids = fresh.insert_points(tri.points[keep], tri.weights[keep])
    assert np.array_equal(ids, np.arange(keep.size))
    assert np.array_equal(fresh.vertex_status == 0, st[keep] == 0)
    mapped = keep[fresh.finite_tets()]
    assert _tetset(mapped) == _tetset(tri.finite_tets())


@pytest.mark.parametrize("kind", ["random", "lattice", "weighted"])
def test_random_operations(kind):
    rng = np.random.default_rng({"random": 0, "lattice": 1, "weighted": 2}[kind])
    if kind == "random":
        pts = rng.random((400, 3))
        w = None
        step = 0.05
    elif kind == "lattice":
        pts = np.mgrid[0:7, 0:7, 0:7].reshape(3, -1).T.astype(float)
        w = None
        step = 0.5
    else:
        pts = rng.integers(0, 10, (400, 3)).astype(float)
        w = rng.integers(0, 5, 400).astype(float)
        step = 1.0
    tri = Triangulation.from_points(pts, w)
    counts = {"insert": 0, "remove": 0, "move": 0, "weight": 0}
    for it in range(1500):
        st = tri.vertex_status
        live = np.flatnonzero(st == 0)
        op = rng.integers(0, 4) if live.size > 60 else 0
        if op == 0:
            if kind == "random":
                p = rng.random(3)
            else:
                p = rng.integers(0, 14, 3) * 0.5
            wt = float(rng.integers(0, 5)) if kind == "weighted" else 0.0
            tri.insert(p, wt)
            counts["insert"] += 1
        else:
            v = int(rng.choice(live))
            if op == 1:
                tri.remove(v)
                assert tri.vertex_status[v] == 3
                counts["remove"] += 1
            elif op == 2:
                q = tri.points[v] + rng.integers(-1, 2, 3) * step
                r = tri.move(v, q)
                assert np.array_equal(tri.points[r], q)
                counts["move"] += 1
            else:
                wt = float(rng.integers(0, 6)) if kind == "weighted" else 0.0
                tri.set_weight(v, wt)
                assert tri.weights[v] == wt
                counts["weight"] += 1
        if it % 250 == 0:
            tri.check()
    tri.check()
    check_triangulation(tri, tri.points, tri.weights)
    _same_as_fresh(tri)
    assert min(counts.values()) > 200


def test_remove_hull_vertices_down_to_degenerate():
    """Removing hull corners exercises the coplanar-link rebuild and the pending state."""
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [0.25, 0.25, 0.25]])
    tri = Triangulation.from_points(pts)
    tri.check()
    tri.remove(4)
    tri.check()
    check_triangulation(tri, tri.points)
    tri.remove(3)  # left: (0,0,0), (1,0,0), (0,1,0), (.25,.25,.25)
    tri.check()
    tri.remove(5)  # three points left: no tets
    assert not tri.dimension_complete
    assert tri.finite_tets().shape[0] == 0
    tri.insert([0.0, 0.0, 2.0])
    tri.check()
    assert tri.finite_tets().shape[0] == 1


def test_hidden_point_reappears():
    pts = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4], [4, 4, 4]], dtype=float)
    tri = Triangulation.from_points(pts, np.zeros(5))
    # a point with a very negative weight is hidden
    r = tri.insert([1.0, 1.0, 1.0], -50.0)
    assert r.status == "hidden" and tri.vertex_status[r.vertex] == 1
    # a heavy point hides its neighbour, lowering the weight uncovers it again
    heavy = tri.insert([1.2, 1.0, 1.0], 0.0).vertex
    tri.set_weight(heavy, 30.0)
    tri.check()
    tri.set_weight(r.vertex, 0.0)
    assert tri.vertex_status[r.vertex] in (0, 1)
    tri.check()
    tri.remove(heavy)
    tri.check()
    assert tri.vertex_status[r.vertex] == 0
    check_triangulation(tri, tri.points, tri.weights)


def test_remove_errors():
    tri = Triangulation.from_points(np.random.default_rng(3).random((50, 3)))
    tri.remove(3)
    with pytest.raises(ValueError):
        tri.remove(3)
    with pytest.raises(ValueError):
        tri.remove(50)
    with pytest.raises(ValueError):
        tri.move(4, [0.0, 0.0])


def _all_quads(tri):
    alive = np.flatnonzero(tri.tet_alive)
    return {tuple(sorted(q)) for q in tri.tet_vertices[alive].tolist()}


def _move_scene(kind, rng, random_step, lattice_step):
    """``(points, step, inner)``: 300 random points or a 6^3 lattice (cospherical: moves flip
    tets there), the move scale, and the vertices off the hull."""
    if kind == "random":
        pts, step = rng.random((300, 3)), random_step
    else:
        pts, step = np.mgrid[0:6, 0:6, 0:6].reshape(3, -1).T.astype(float), lattice_step
    inner = np.flatnonzero((pts > pts.min(0) + 1e-9).all(axis=1) & (pts < pts.max(0) - 1e-9).all(axis=1))
    return pts, step, inner


def _assert_rows_untouched(tri, res, alive_before, quads_before):
    """Every row alive before ``res`` and neither removed nor created by it holds its quad."""
    untouched = alive_before.copy()
    untouched[res.removed_rows] = False
    untouched[res.created[res.created < len(untouched)]] = False
    np.testing.assert_array_equal(tri.tet_vertices[: len(untouched)][untouched], quads_before[untouched])


@pytest.mark.parametrize("kind", ["random", "lattice"])
def test_relocate_reports_exactly_the_tets_that_changed(kind):
    rng = np.random.default_rng(11)
    pts, step, inner = _move_scene(kind, rng, 0.04, 0.3)
    tri = Triangulation.from_points(pts)
    rows_before = {}
    for k in range(60):
        v = int(rng.choice(inner))
        before = _all_quads(tri)
        alive_before = tri.tet_alive.copy()
        quads_before = tri.tet_vertices.copy()
        target = tri.points[v] + rng.normal(scale=step, size=3)
        res = tri.relocate(v, target)
        assert res is not None and res.moved
        np.testing.assert_array_equal(tri.points[v], target)
        after = _all_quads(tri)
        removed = {tuple(sorted(q)) for q in res.removed.tolist()}
        created = {tuple(sorted(q)) for q in tri.tet_vertices[res.created].tolist()}
        assert np.all(tri.tet_alive[res.created])
        # the old rows reported held exactly the quads reported, and were alive
        assert np.all(alive_before[res.removed_rows])
        np.testing.assert_array_equal(quads_before[res.removed_rows], res.removed)
        assert after == (before - removed) | created
        _assert_rows_untouched(tri, res, alive_before, quads_before)  # every row not reported
        if k % 20 == 19:
            check_triangulation(tri, tri.points)
            _same_as_fresh(tri)
    # a move onto an existing vertex puts the vertex back and still reports the rows
    v, u = int(inner[0]), int(inner[1])
    old = tri.points[v].copy()
    res = tri.relocate(v, tri.points[u])
    assert res is not None and not res.moved
    np.testing.assert_array_equal(tri.points[v], old)
    check_triangulation(tri, tri.points)
    _same_as_fresh(tri)


@pytest.mark.parametrize("kind", ["random", "lattice"])
def test_undo_relocate_restores_the_triangulation(kind):
    """Undoing a move gives back exactly the tets before it (their vertex rows as they were) at
    the rows it reports, the same regular triangulation as moving the vertex back, and every
    other row untouched; a move followed by a change cannot be undone."""
    rng = np.random.default_rng(12)
    pts, step, inner = _move_scene(kind, rng, 0.05, 0.4)
    tri = Triangulation.from_points(pts)
    twin = Triangulation.from_points(pts)
    flipped = 0
    for k in range(80):
        v = int(rng.choice(inner))
        before = _all_quads(tri)
        alive_before = tri.tet_alive.copy()
        quads_before = tri.tet_vertices.copy()
        old = tri.points[v].copy()
        res = tri.relocate(v, old + rng.normal(scale=step, size=3))
        assert res is not None and res.moved
        flipped += _all_quads(tri) != before
        rows = tri.undo_relocate(res, v, old)
        np.testing.assert_array_equal(tri.points[v], old)
        np.testing.assert_array_equal(tri.tet_vertices[rows], res.removed)
        assert np.all(tri.tet_alive[rows]) and len(set(rows.tolist())) == len(rows)
        assert _all_quads(tri) == before
        _assert_rows_untouched(tri, res, alive_before, quads_before)
        # the same as moving back (the twin follows the moves without undo)
        r2 = twin.relocate(v, old + 0.0)
        assert r2 is not None
        if k % 20 == 19:
            check_triangulation(tri, tri.points)
            assert _all_quads(tri) == _all_quads(twin)
    assert flipped > 20  # most moves changed tets: the undo had work to do
    v = int(inner[0])
    old = tri.points[v].copy()
    res = tri.relocate(v, old + 0.3 * step)
    tri.relocate(v, old - 0.5 * step)  # the vertex moved again: the region is not the move's
    with pytest.raises(ValueError, match="changed since the move"):
        tri.undo_relocate(res, v, old)


@pytest.mark.parametrize("kind", ["random", "lattice"])
def test_insert_points_with_hints_is_the_same_triangulation(kind):
    """Locating each point from a hint tet (live, dead, far away or -1) builds the triangulation
    built without hints: the same (exactly checked) tets, for points in general position (a
    hinted batch this large is inserted in two halves of space first, which numbers the new
    tets in another order; a smaller one gives exactly the same arrays), on a lattice, where
    a point can lie on several tets' faces, and for points outside the hull, which any hull
    face that sees them locates."""
    rng = np.random.default_rng(5)
    if kind == "random":
        corners = np.array([[x, y, z] for x in (-1.0, 2.0) for y in (-1.0, 2.0) for z in (-1.0, 2.0)])
        first, more = np.vstack([corners, rng.random((300, 3))]), rng.random((400, 3))
    else:
        grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
        rng.shuffle(grid)
        first, more = grid[:100], grid[100:]
    plain = Triangulation.from_points(first)
    hinted = Triangulation.from_points(first)
    cap = hinted.capacity
    hints = np.where(rng.random(len(more)) < 0.2, -1, rng.integers(0, cap, len(more)))
    assert (~hinted.tet_alive[hints[hints >= 0]]).any()  # some hints are dead slots
    np.testing.assert_array_equal(hinted.insert_points(more, hints=hints), plain.insert_points(more))
    check_triangulation(hinted, hinted.points)

    def tets(tri):
        return sorted(map(tuple, np.sort(tri.tet_vertices[tri.tet_alive], axis=1).tolist()))
    assert tets(hinted) == tets(plain)
    if kind == "random":
        # a smaller hinted batch, one point after the other: the very same arrays
        few_plain, few_hinted = Triangulation.from_points(first), Triangulation.from_points(first)
        few = more[: SPLIT_MIN_POINTS - 1]
        np.testing.assert_array_equal(few_hinted.insert_points(few, hints=hints[: len(few)]),
                                      few_plain.insert_points(few))
        np.testing.assert_array_equal(few_hinted.tet_vertices, few_plain.tet_vertices)
        np.testing.assert_array_equal(few_hinted.tet_neighbors, few_plain.tet_neighbors)
    with pytest.raises(ValueError, match="hints"):
        hinted.insert_points(more[:3], hints=np.zeros(2, np.int64))
