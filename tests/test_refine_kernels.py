"""Reference tests of the refinement kernels (``imgmesh/_refine.py``) and of the circumsphere
kernel ``imgmesh/_geometry.py::tet_geometry`` (public: :func:`imgmesh.geometry.circumspheres_into`).

The references are in ``tests/_refine_reference.py``. Triangulations come from
:meth:`imgmesh.delaunay.Triangulation.from_points` on random points and on integer lattice
points (every five corners of a cube cospherical), arguments have the dtypes the caller
(``imgmesh/refine.py``) passes, so the tests run the compiled specialisations refinement uses.

What is exact and what is floating point
----------------------------------------
- Exact (``==`` / ``array_equal``): every id, index, mask and count (``pop_changed``,
  ``facet_segments`` rows and ``restricted`` updates, ``facet_shape`` vertices and
  ``off_surface``, ``select_independent``'s choice, ``collect_*``, ``incident_tets_of``);
  the copied circumcentres of ``facet_segments``; ``tet_geometry``'s ``min_edge2``, which is
  the minimum of the six squared edges evaluated in floating point the same way (for integer
  points it equals the exact minimum).
- ``select_independent``'s in-ball tests are float comparisons; the reference evaluates the
  same float expression, so its choice must be identical, not close.
- Floating point against exact (:class:`fractions.Fraction`) values with error bounds derived
  from the operations: ``tet_geometry``'s circumcentre and squared radius, ``facet_shape``'s
  ``rf2``, ``dist`` and ``sin_min``, the direction of ``facet_segments``' clipped rays. On
  integer points the differences, squared lengths and determinants are exact integers, so only
  the last few roundings remain (bounds of a few ``eps`` = 2**-53); on random floats the bounds
  carry the condition number of the problem (a permanent over ``|det|``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from imgmesh import _geometry, _refine as K
from imgmesh.delaunay import Triangulation
from imgmesh.geometry import circumspheres_into

import _refine_reference as R
from _refine_reference import EPS, F, fvec

KIND_SURFACE = 2  # imgmesh.complex.KIND_SURFACE: the kernels only compare against it
CLAIM_LIMITS = (1, 3, 16, 1 << 20)

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ------------------------------------------------------------------------------ inputs
def lattice_points(n, step=1.0, offset=0.0):
    g = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return g.astype(np.float64) * step + offset


def triangulate(points):
    tri = Triangulation.from_points(np.asarray(points, dtype=np.float64))
    assume(tri.dimension_complete)
    return tri


def all_live(tri):
    return np.flatnonzero(tri.tet_alive).astype(np.int64)


def geometry_of(tri):
    """Circumspheres of every live tet, as refinement keeps them (rows of capacity size)."""
    cap = tri.capacity
    cc = np.full((cap, 3), np.nan)
    r2 = np.full(cap, np.inf)
    me2 = np.full(cap, np.inf)
    circumspheres_into(tri.tet_vertices, tri.points, all_live(tri), cc, r2, me2)
    return cc, r2, me2


def finite_mask(tri):
    return tri.tet_alive & (tri.tet_vertices >= 0).all(axis=1)


def random_labels(tri, rng, n_labels=3, infinite_zero=True):
    labels = rng.integers(0, n_labels, tri.capacity).astype(np.int32)
    if infinite_zero:
        labels[(tri.tet_vertices < 0).any(axis=1)] = 0
    return labels


integer_sets = st.lists(st.tuples(*(st.integers(0, 5),) * 3), min_size=5, max_size=40, unique=True)
float_sets = st.integers(0, 2**32 - 1)  # seed of uniform random points


def points_from(kind, data):
    if kind == "int":
        return np.array(data, dtype=np.float64)
    rng = np.random.default_rng(data)
    return rng.random((int(rng.integers(8, 60)), 3))


point_sets = st.one_of(st.tuples(st.just("int"), integer_sets), st.tuples(st.just("float"), float_sets))


def test_face_vertices_are_the_faces_opposite_each_vertex():
    assert [tuple(r) for r in K.FACE_VERTICES] == list(R.FACE_VERTICES)
    for i, face in enumerate(R.FACE_VERTICES):
        assert sorted(face + (i,)) == [0, 1, 2, 3]


# ----------------------------------------------------------------------- tet_geometry
def _check_circumspheres(points, tv, ids, cc, r2, me2, *, integer):
    """Compare kernel output rows ``ids`` against exact circumspheres of the float points."""
    for t in ids:
        row = [int(v) for v in tv[t]]
        if min(row) < 0:
            assert np.isnan(cc[t]).all() and r2[t] == np.inf and me2[t] == np.inf
            continue
        p = [fvec(points[v]) for v in row]
        x, m = R.exact_circumsphere(*p)
        # min_edge2: exactly the minimum of the six float squared edges (same evaluation order)
        six = []
        for a in range(4):
            for b in range(a + 1, 4):
                e = points[row[b]] - points[row[a]]
                six.append(float(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]))
        assert me2[t] == min(six), (t, me2[t], six)
        exact_min = min(R.dot(R.sub(p[b], p[a]), R.sub(p[b], p[a])) for a in range(4) for b in range(a + 1, 4))
        if integer:
            assert me2[t] == exact_min
        else:
            assert abs(F(me2[t]) - exact_min) <= 6 * EPS * exact_min
        if x is None:  # coplanar: the determinant is exactly zero for integer input
            assert np.isnan(cc[t]).all() and r2[t] == np.inf, t
            continue
        det = R.det3(m)
        centre = [p[0][c] + x[c] for c in range(3)]
        r2_exact = R.dot(x, x)
        if integer:
            # differences, squares, determinants are exact integers: x = N * (0.5 / det) has
            # two roundings, the centre one more, r2 three products and two sums
            for c in range(3):
                tol = EPS * abs(centre[c]) + 2.02 * EPS * abs(x[c])
                assert abs(F(cc[t, c]) - centre[c]) <= tol, (t, c)
            assert abs(F(r2[t]) - r2_exact) <= 8 * EPS * r2_exact, t
        else:
            # first-order bound: every term of the numerators (permanent of |M_c|) and of the
            # determinant (permanent of |M|) carries at most ~12 eps, then the division
            dperm = R.perm3(m)
            cond = dperm / abs(float(det))
            assert cond < 1e10, "too flat a tet for the first-order bound"
            rhs = [R.dot(v, v) / 2 for v in m]
            x_err = []
            for c in range(3):
                mc = [list(v) for v in m]
                for r in range(3):
                    mc[r][c] = rhs[r]
                nperm = R.perm3(mc)
                xe = 32 * EPS * (nperm / abs(float(det)) + abs(float(x[c])) * cond) + 2 * EPS * abs(float(x[c]))
                x_err.append(xe)
                tol = xe + EPS * abs(float(centre[c])) * 2
                assert abs(F(cc[t, c]) - centre[c]) <= tol, (t, c, float(F(cc[t, c]) - centre[c]), tol)
            rx = math.sqrt(float(r2_exact))
            r_err = sum(e * e for e in x_err) ** 0.5
            tol = 2 * rx * r_err + r_err**2 + 8 * EPS * float(r2_exact)
            assert abs(F(r2[t]) - r2_exact) <= tol, t


@pytest.mark.parametrize("step,offset", [(1.0, 0.0), (0.5, 1000.0), (3.0, -7.0)])
def test_tet_geometry_on_lattice_is_within_roundings_of_exact(step, offset):
    pts = lattice_points(4, step, offset)
    tri = Triangulation.from_points(pts)
    cc, r2, me2 = geometry_of(tri)
    ids = all_live(tri)
    assert (tri.tet_vertices[ids] < 0).any() and (tri.tet_vertices[ids] >= 0).all(axis=1).any()
    _check_circumspheres(tri.points, tri.tet_vertices, ids, cc, r2, me2, integer=True)
    # every Delaunay tet of the unit lattice has a vertex-free circumball, radius >= sqrt(3)/2 step
    fin = ids[(tri.tet_vertices[ids] >= 0).all(axis=1)]
    assert np.all(r2[fin] >= 0.75 * step**2 * (1 - 1e-15))


@SETTINGS
@given(point_sets)
def test_tet_geometry_matches_exact_circumspheres(kind_data):
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    cc, r2, me2 = geometry_of(tri)
    _check_circumspheres(tri.points, tri.tet_vertices, all_live(tri), cc, r2, me2, integer=kind == "int")


@SETTINGS
@given(st.lists(st.tuples(*(st.integers(-4, 4),) * 3), min_size=4, max_size=12, unique=True),
       st.lists(st.lists(st.integers(-1, 11), min_size=4, max_size=4), min_size=1, max_size=30),
       st.integers(0, 2**31))
def test_tet_geometry_synthetic_tables(points, rows, seed):
    """Any tet table: flat (coplanar) and negatively oriented rows, infinite ones, repeated
    vertices; only rows ``ids`` are written."""
    points = np.array(points, dtype=np.float64)
    n = len(points)
    tv = np.array([[v if v < 0 else v % n for v in row] for row in rows], dtype=np.int32)
    rng = np.random.default_rng(seed)
    ids = np.flatnonzero(rng.random(len(tv)) < 0.7).astype(np.int64)
    cc = np.full((len(tv), 3), -123.0)
    r2 = np.full(len(tv), -5.0)
    me2 = np.full(len(tv), -6.0)
    _geometry.tet_geometry(tv, points, ids, cc, r2, me2)
    untouched = np.setdiff1d(np.arange(len(tv)), ids)
    assert (cc[untouched] == -123.0).all() and (r2[untouched] == -5.0).all() and (me2[untouched] == -6.0).all()
    _check_circumspheres(points, tv, ids, cc, r2, me2, integer=True)
    # the wrapper is the kernel
    cc2, r22, me22 = np.full_like(cc, -123.0), np.full_like(r2, -5.0), np.full_like(me2, -6.0)
    circumspheres_into(tv, points, ids, cc2, r22, me22)
    np.testing.assert_array_equal(cc2, cc)
    np.testing.assert_array_equal(r22, r2)
    np.testing.assert_array_equal(me22, me2)


# ------------------------------------------------------------ pop_changed (refine._update)
@SETTINGS
@given(point_sets, st.integers(0, 2**31), st.lists(st.integers(1, 12), min_size=1, max_size=3),
       st.sampled_from(["log", "overflow", "remove"]))
def test_pop_changed_is_the_snapshot_difference(kind_data, seed, batches, mode):
    """The tets refinement re-evaluates are exactly those a snapshot comparison finds: live
    tets whose vertices changed (or whose slot was dead), whether the creation log is used,
    overflows (then a scan) or a removal forces every live tet."""
    import imgmesh.delaunay.triangulation as T

    with pytest.MonkeyPatch.context() as mp:
        if mode == "overflow":  # a log too small for the batch: the changed tets are found by a scan
            mp.setattr(T, "LOG_PER_POINT", 1)
            mp.setattr(T, "LOG_SLACK", 0)
        _check_pop_changed(kind_data, seed, batches, mode)


def _check_pop_changed(kind_data, seed, batches, mode):
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    rng = np.random.default_rng(seed)
    tri.track_changes(True)
    assert len(tri.pop_changed()) == 0  # nothing created since tracking started
    snap_tv = tri.tet_vertices.copy()
    snap_alive = tri.tet_alive.copy()
    lo, hi = tri.points.min(0), tri.points.max(0)
    fresh_any = False
    for n_new in batches:
        new = lo + rng.random((n_new, 3)) * (hi - lo + 1.0) - 0.5
        if kind == "int":
            new = np.round(new * 2) / 2  # half-integers: more cospherical ties
        n_before = tri.n_vertices
        ids = np.asarray(tri.insert_points(new))
        fresh_any |= bool(((ids >= n_before) & (tri.vertex_status[ids] == 0)).any())
    if mode == "remove":
        inside = np.flatnonzero(tri.vertex_status[: tri.n_vertices] == 0)
        tri.remove(int(inside[0]))
        got = tri.pop_changed()
        np.testing.assert_array_equal(got, all_live(tri))
        return
    n = tri.capacity
    grown_tv = np.full((n, 4), -2, np.int32)
    grown_tv[: len(snap_tv)] = snap_tv
    grown_alive = np.zeros(n, np.bool_)
    grown_alive[: len(snap_alive)] = snap_alive
    expected, _, _ = R.ref_snapshot_changed(tri.tet_vertices, tri.tet_alive, grown_tv, grown_alive, n)
    got = tri.pop_changed()
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, expected)
    if fresh_any:  # a vertex was added: it created tets
        assert len(got) > 0
    assert len(tri.pop_changed()) == 0  # a new record starts empty


def test_pop_changed_needs_tracking():
    from imgmesh.errors import TriangulationError

    tri = Triangulation()
    with pytest.raises(TriangulationError, match="tracking is off"):
        tri.pop_changed()


# --------------------------------------------------------------------- facet_segments
@SETTINGS
@given(point_sets, st.integers(0, 2**31), st.booleans(), st.sampled_from([0.3, 1.0]))
def test_facet_segments(kind_data, seed, infinite_zero, fraction_changed):
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    rng = np.random.default_rng(seed)
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    cc, _, _ = geometry_of(tri)
    labels = random_labels(tri, rng, 3, infinite_zero)
    live = all_live(tri)
    ids = live[rng.random(len(live)) < fraction_changed]
    rng.shuffle(ids)  # the contract is by tet id, not by the order of ids
    ids = ids.astype(np.int64)
    mark = np.zeros(cap, np.bool_)
    mark[ids] = True
    restricted = rng.random((cap, 4)) < 0.5
    before = restricted.copy()
    pts = tri.points
    lo0, hi0 = pts.min(0), pts.max(0)
    shrink = rng.random() * 0.4
    lo = lo0 + shrink * (hi0 - lo0)
    hi = hi0 - shrink * (hi0 - lo0)
    rows, a, b = K.facet_segments(ids, mark, tv, tn, labels, cc, pts, lo, hi, restricted)

    table = R.facet_table(tv, tri.tet_alive)
    exp_rows, cleared = R.ref_facet_segments_visit(table, tv, ids, labels)
    got = {}
    for r, (t, i, n, j) in enumerate(rows.tolist()):
        key = frozenset({(t, i), (n, j)})
        assert key not in got, f"facet {key} reported twice"
        got[key] = r
    assert set(got) == set(exp_rows)
    for key, r in got.items():
        t, i, n, j = rows[r]
        assert (t, i, n, j) == exp_rows[key]  # seen from a changed tet, the smaller id if both
        assert tn[t, i] == n and tn[n, j] == t
        t_inf, n_inf = R.is_infinite_row(tv[t]), R.is_infinite_row(tv[n])
        if not t_inf and not n_inf:
            assert np.array_equal(a[r], cc[t]) and np.array_equal(b[r], cc[n])
            continue
        f, fi = (n, j) if t_inf else (t, i)
        start, end = (b[r], a[r]) if t_inf else (a[r], b[r])
        assert np.array_equal(start, cc[f])  # the ray leaves the finite tet's circumcentre ...
        d = end - start
        nrm = np.array([float(c) for c in R.outward_normal_exact(pts, tv, f, fi)])
        # ... along the outward normal of the hull facet (a float unit normal times a length)
        assert np.dot(d, nrm) > 0
        sin_angle = np.linalg.norm(np.cross(d / np.linalg.norm(d), nrm / np.linalg.norm(nrm)))
        assert sin_angle <= 1e-9, sin_angle
        # ... and ends outside the box, farther than any box point from its start
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        assert np.linalg.norm(d) > np.linalg.norm(corners - start, axis=1).max()
        assert np.any(end < lo) or np.any(end > hi)
    # restricted: cleared on both sides of equal-label and infinite-infinite facets, else untouched
    expected = before.copy()
    for t, i in cleared:
        expected[t, i] = False
    np.testing.assert_array_equal(restricted, expected)


# ------------------------------------------------------------------------ facet_shape
def _check_facet_shape(points, tv, rows, centers, kind, out, *, integer):
    rf2, dist, sin_min, off, verts = out
    for k, (t, i, n, j) in enumerate(rows.tolist()):
        f, fi = (n, j) if R.is_infinite_row(tv[t]) else (t, i)
        face = [int(tv[f, c]) for c in R.FACE_VERTICES[fi]]
        assert verts[k].tolist() == face
        assert off[k] == any(kind[v] != KIND_SURFACE for v in face)
        pa, pb, pc = (fvec(points[v]) for v in face)
        centre = fvec(centers[k])
        rf2_e, dist2_e, sin2_e, n2_e = R.ref_facet_shape_exact(pa, pb, pc, centre)
        if integer:
            assert F(rf2[k]) == rf2_e
        else:
            assert abs(F(rf2[k]) - rf2_e) <= 8 * EPS * rf2_e
        if n2_e == 0:  # degenerate: exactly detected for integer points
            assert dist[k] == np.inf and sin_min[k] == 0.0
            continue
        assert np.isfinite(dist[k]) and sin_min[k] > 0
        # the scale of the points and the conditioning of the triangle (longest edge^3 / 2 area)
        lmax2 = max(R.dot(R.sub(q, p), R.sub(q, p)) for p, q in ((pa, pb), (pa, pc), (pb, pc)))
        lmax = math.sqrt(float(lmax2))
        area2 = math.sqrt(float(n2_e))
        scale = max(abs(float(c)) for c in pa + centre) + lmax**3 / area2
        dist_e = math.sqrt(float(dist2_e))
        sin_e = math.sqrt(float(sin2_e))
        if integer:
            # u, v, n, squared lengths and the numerators are exact integers: the offset
            # N * (0.5 / n2) has two roundings, the centre pa + offset one more (so the centre
            # is within eps |cc| + 2 eps |cc - pa| per coordinate), the distance from it about
            # three more; sin_min three (two sqrt and the division; the product is exact)
            cc_e = R.exact_triangle_circumcentre(pa, pb, pc)
            cc_norm = math.sqrt(float(R.dot(cc_e, cc_e)))
            circumradius = math.sqrt(float(R.dot(R.sub(cc_e, pa), R.sub(cc_e, pa))))
            tol = EPS * (1.01 * cc_norm + 2.02 * circumradius + 4 * dist_e)
            assert abs(dist[k] - dist_e) <= tol, (k, dist[k], dist_e, tol)
            assert abs(sin_min[k] - sin_e) <= 4 * EPS * sin_e, (k, sin_min[k], sin_e)
        else:
            u = math.sqrt(float(R.dot(R.sub(pb, pa), R.sub(pb, pa))))
            v = math.sqrt(float(R.dot(R.sub(pc, pa), R.sub(pc, pa))))
            cond = u * v / area2  # 1 / sin of the angle at pa: cancellation in u x v
            assert abs(dist[k] - dist_e) <= 32 * EPS * (scale * cond + dist_e), (k, dist[k], dist_e)
            assert abs(sin_min[k] - sin_e) <= 16 * EPS * cond * sin_e + 4 * EPS * sin_e, (k, sin_min[k], sin_e)


@SETTINGS
@given(point_sets, st.integers(0, 2**31))
def test_facet_shape_on_restricted_facets(kind_data, seed):
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    rng = np.random.default_rng(seed)
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    cc, _, _ = geometry_of(tri)
    labels = random_labels(tri, rng)
    ids = all_live(tri)
    mark = np.zeros(cap, np.bool_)
    mark[ids] = True
    pts = tri.points
    rows, a, b = K.facet_segments(ids, mark, tv, tn, labels, cc, pts, pts.min(0), pts.max(0),
                                  np.zeros((cap, 4), np.bool_))
    assume(len(rows) > 0)
    # a centre on each dual segment, as oracle.intersect returns; integer points: on a
    # half-integer grid so that every figure of the kernel is exact or nearly so
    w = rng.random((len(rows), 1))
    centers = a + w * (b - a)
    if kind == "int":
        centers = np.round(centers * 2) / 2
    centers = np.ascontiguousarray(centers)
    kind_arr = np.where(rng.random(tri.n_vertices) < 0.7, KIND_SURFACE, 3).astype(np.int8)
    out = K.facet_shape(rows, tv, pts, centers, kind_arr, KIND_SURFACE)
    _check_facet_shape(pts, tv, rows, centers, kind_arr, out, integer=kind == "int")


@SETTINGS
@given(st.lists(st.tuples(*(st.integers(-6, 6),) * 3), min_size=3, max_size=10),
       st.lists(st.tuples(st.integers(0, 9), st.integers(0, 9), st.integers(0, 9), st.integers(0, 9),
                          st.integers(0, 3), st.booleans()), min_size=1, max_size=20),
       st.lists(st.tuples(*(st.integers(-16, 16),) * 3), min_size=20, max_size=20))
def test_facet_shape_synthetic_integer_triangles(points, tets, centres):
    """Any triangles, degenerate ones included (collinear or repeated vertices): the rows need
    not come from a triangulation, and the finite side is whichever row has no -1."""
    points = np.array(points, dtype=np.float64)
    n = len(points)
    tv, rows = [], []
    for a, b, c, d, i, inf_first in tets:
        t = len(tv)
        tv.append([a % n, b % n, c % n, d % n])
        # the infinite partner row: the kernel must take the facet from the finite row
        tv.append([-1, 0, 0, 0])
        rows.append([t + 1, 0, t, i] if inf_first else [t, i, t + 1, 0])
    tv = np.array(tv, dtype=np.int32)
    rows = np.array(rows, dtype=np.int64)
    centers = np.array(centres[: len(rows)], dtype=np.float64) / 2
    kind = np.array([KIND_SURFACE if v % 3 else 3 for v in range(n)], np.int8)
    out = K.facet_shape(rows, tv, points, centers, kind, KIND_SURFACE)
    _check_facet_shape(points, tv, rows, centers, kind, out, integer=True)


# ------------------------------------------------------------------ select_independent
def _refinement_state(tri, rng, kind):
    """Labels, restricted facets with surface balls on their dual segments, as refine keeps them."""
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    cc, r2, _ = geometry_of(tri)
    labels = random_labels(tri, rng, 2 if rng.random() < 0.5 else 3)
    ids = all_live(tri)
    mark = np.zeros(cap, np.bool_)
    mark[ids] = True
    pts = tri.points
    rows, a, b = K.facet_segments(ids, mark, tv, tn, labels, cc, pts, pts.min(0), pts.max(0),
                                  np.zeros((cap, 4), np.bool_))
    restricted = np.zeros((cap, 4), np.bool_)
    f_center = np.full((cap, 4, 3), np.nan)
    f_r2 = np.zeros((cap, 4))
    f_refinable = np.zeros((cap, 4), np.bool_)
    if len(rows):
        w = rng.random((len(rows), 1)) if kind == "float" else 0.5
        centers = a + w * (b - a)
        rf2 = K.facet_shape(rows, tv, pts, np.ascontiguousarray(centers), np.zeros(tri.n_vertices, np.int8),
                            KIND_SURFACE)[0]
        refinable = rng.random(len(rows)) < 0.75
        for tt, ii in ((rows[:, 0], rows[:, 1]), (rows[:, 2], rows[:, 3])):
            restricted[tt, ii] = True
            f_center[tt, ii] = centers
            f_r2[tt, ii] = rf2
            f_refinable[tt, ii] = refinable
    return cc, r2, labels, rows, restricted, f_center, f_r2, f_refinable


@SETTINGS
@given(point_sets, st.integers(0, 2**31), st.sampled_from(["cells", "facets", "seeds"]),
       st.sampled_from(CLAIM_LIMITS), st.booleans())
def test_select_independent_matches_greedy_reference(kind_data, seed, mode, claim_limit, stale):
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    rng = np.random.default_rng(seed)
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    cc, r2, labels, rows, restricted, f_center, f_r2, f_refinable = _refinement_state(tri, rng, kind)
    fin = np.flatnonzero(finite_mask(tri))
    if mode == "facets":  # Rule 1: surface-ball centres from the finite side, no encroachment test
        assume(len(rows) > 0)
        low = rows[:, 0] < rows[:, 2]
        t = np.where(low, rows[:, 0], rows[:, 2])
        i = np.where(low, rows[:, 1], rows[:, 3])
        points = f_center[t, i]
        n = tn[t, i].astype(np.int64)
        start = np.where((tv[t] < 0).any(axis=1), n, t).astype(np.int64)
        use_enc = False
    else:  # Rule 2 (with encroachment) or seed coverage (without): circumcentres of finite tets
        cells = fin[labels[fin] != 0] if mode == "cells" else fin
        cells = cells[rng.random(len(cells)) < 0.6]
        assume(len(cells) > 0)
        points = cc[cells]
        start = cells.astype(np.int64)
        use_enc = mode == "cells"
    points = np.ascontiguousarray(points, dtype=np.float64)
    badness = rng.random(len(points))
    badness[rng.random(len(points)) < 0.2] = 1.0  # ties: the smaller index first
    order = np.lexsort((np.arange(len(badness)), -badness)).astype(np.int64)

    round_stamp = 7
    visit_stamp0 = 1000
    if stale:  # stamps left by earlier rounds must not matter
        visit = rng.integers(0, visit_stamp0 + 1, cap).astype(np.int64)
        claim = rng.integers(0, round_stamp, cap).astype(np.int64)
    else:
        visit = np.zeros(cap, np.int64)
        claim = np.zeros(cap, np.int64)
    claim_before = claim.copy()
    stack = np.zeros(cap, np.int64)
    accepted, out_points, out_facet, dropped, vs = K.select_independent(
        points, start, np.zeros((len(points), 2), np.int64), order, use_enc, tn, cc, r2, restricted,
        f_center, f_r2, f_refinable, visit, claim, stack, round_stamp, visit_stamp0, claim_limit)

    e_acc, e_pts, e_fac, e_drop, walks, examined, doomed, waited = R.ref_select_independent(
        points, start, order, use_enc, tv, tn, cc, r2, restricted, f_center, f_r2, f_refinable, claim_limit)
    np.testing.assert_array_equal(accepted, e_acc)
    np.testing.assert_array_equal(dropped, e_drop)
    np.testing.assert_array_equal(out_points[accepted], e_pts[e_acc])
    np.testing.assert_array_equal(out_facet[accepted], e_fac[e_acc])
    assert vs == visit_stamp0 + walks
    assert visit.max() <= vs

    # the documented guarantees, stated directly
    claimed_by = {int(k): set(examined[int(k)]) for k in np.flatnonzero(accepted)}
    assert accepted[order[0]] or dropped[order[0]]  # the worst one goes first: nothing is claimed yet
    ks = sorted(claimed_by)
    for x in range(len(ks)):
        assert 1 <= len(claimed_by[ks[x]]) <= claim_limit
        for y in range(x + 1, len(ks)):
            assert not claimed_by[ks[x]] & claimed_by[ks[y]], "accepted walks overlap within the claim limit"
    position = {int(k): p for p, k in enumerate(order)}
    for k in range(len(points)):
        if accepted[k]:
            if out_facet[k, 0] >= 0:  # replaced by the centre of an encroached, refinable facet
                ft, fi = out_facet[k]
                assert use_enc and restricted[ft, fi] and f_refinable[ft, fi]
                e0, e1, e2 = (float(points[k, c] - f_center[ft, fi, c]) for c in range(3))
                assert e0 * e0 + e1 * e1 + e2 * e2 < f_r2[ft, fi]
                assert np.array_equal(out_points[k], f_center[ft, fi])
            else:
                assert np.array_equal(out_points[k], points[k])
        elif not dropped[k]:
            # it waits only because it clashes with a candidate accepted before it, or (Rule 2)
            # because such a candidate's conflict region holds its own tet
            earlier = [j for j in claimed_by if position[j] < position[k]]
            if k in waited:
                assert use_enc and any(int(start[k]) in R.conflict_walk(
                    int(start[j]) if out_facet[j, 0] < 0 else int(out_facet[j, 0]), tuple(out_points[j]),
                    tv, tn, cc, r2, None) for j in earlier), k
                continue
            assert any(claimed_by[j] & set(examined[k]) for j in earlier), k
    if not use_enc:
        assert not dropped.any() and (out_facet == -1).all()
    union = set().union(*claimed_by.values()) if claimed_by else set()
    now = np.flatnonzero(claim == round_stamp)
    assert set(now.tolist()) == union
    assert set(np.flatnonzero(claim == -round_stamp).tolist()) == doomed
    others = np.setdiff1d(np.arange(cap), np.flatnonzero(np.abs(claim) == round_stamp))
    np.testing.assert_array_equal(claim[others], claim_before[others])


def test_select_independent_claims_block_within_a_round():
    """Two candidates in the same tet: the second waits; in a new round (new stamp) it goes."""
    tri = Triangulation.from_points(lattice_points(3))
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    cc, r2, _ = geometry_of(tri)
    t = int(np.flatnonzero(finite_mask(tri))[0])
    points = np.ascontiguousarray(np.stack([cc[t], cc[t]]))
    start = np.array([t, t], np.int64)
    none = np.zeros((cap, 4), np.bool_)
    args = (np.zeros((cap, 4, 3)), np.zeros((cap, 4)), none)
    visit, claim, stack = np.zeros(cap, np.int64), np.zeros(cap, np.int64), np.zeros(cap, np.int64)
    acc, pts, fac, drop, vs = K.select_independent(points, start, np.zeros((2, 2), np.int64),
                                                   np.array([1, 0], np.int64), False, tn, cc, r2, none,
                                                   *args, visit, claim, stack, 1, 0, 16)
    assert acc.tolist() == [False, True] and vs == 2
    acc, _, _, _, vs = K.select_independent(points[:1], start[:1], np.zeros((1, 2), np.int64),
                                            np.array([0], np.int64), False, tn, cc, r2, none, *args,
                                            visit, claim, stack, 2, vs, 16)
    assert acc.tolist() == [True] and vs == 3


# ------------------------------------------------ collect_bad_cells, restricted faces, incident
finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                          st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 5e-324]))


@SETTINGS
@given(st.lists(st.tuples(finite_or_not, st.booleans(), st.booleans()), max_size=50), st.integers(0, 60))
def test_collect_bad_cells(entries, n_tets):
    c_bad = np.array([e[0] for e in entries], dtype=np.float64)
    c_stuck = np.array([e[1] for e in entries], dtype=np.bool_)
    alive = np.array([e[2] for e in entries], dtype=np.bool_)
    n_tets = min(n_tets, len(entries))
    got = K.collect_bad_cells(c_bad, c_stuck, alive, n_tets)
    np.testing.assert_array_equal(got, R.ref_collect_bad_cells(c_bad, c_stuck, alive, n_tets))
    assert got.dtype == np.int64


@SETTINGS
@given(st.lists(st.tuples(finite_or_not, st.booleans(), st.booleans()), min_size=1, max_size=50),
       st.integers(0, 60), st.integers(0, 2**31))
def test_merge_bad_cells(entries, n_tets, seed):
    """Two ascending id lists without repeats (ids up to the table, some beyond ``n_tets``, some
    in both) merge into what the candidate collection lists, ascending, once each."""
    c_bad = np.array([e[0] for e in entries], dtype=np.float64)
    c_stuck = np.array([e[1] for e in entries], dtype=np.bool_)
    alive = np.array([e[2] for e in entries], dtype=np.bool_)
    n_tets = min(n_tets, len(entries))
    rng = np.random.default_rng(seed)
    a = np.flatnonzero(rng.random(len(entries)) < 0.5).astype(np.int64)
    b = np.flatnonzero(rng.random(len(entries)) < 0.3).astype(np.int64)
    got = K.merge_bad_cells(a, b, alive, c_bad, c_stuck, n_tets)
    np.testing.assert_array_equal(got, R.ref_merge_bad_cells(a, b, c_bad, c_stuck, alive, n_tets))
    assert got.dtype == np.int64
    np.testing.assert_array_equal(K.merge_bad_cells(b, a, alive, c_bad, c_stuck, n_tets), got)


@SETTINGS
@given(st.lists(st.integers(-5, 40), max_size=40, unique=True), st.lists(st.integers(-5, 40), max_size=60))
def test_merge_unique_is_numpys_unique(a, b):
    """The facet candidates' merge: an ascending list without repeats and an ascending one with
    repeats give what np.unique of both gives."""
    a = np.sort(np.array(a, np.int64))
    b = np.sort(np.array(b, np.int64))
    got = K.merge_unique(a, b)
    np.testing.assert_array_equal(got, np.unique(np.concatenate((a, b))))
    assert got.dtype == np.int64


@SETTINGS
@given(point_sets, st.integers(0, 2**31))
def test_collect_restricted_faces(kind_data, seed):
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    rng = np.random.default_rng(seed)
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    labels = random_labels(tri, rng, 4, infinite_zero=rng.random() < 0.5)
    table = R.facet_table(tv, tri.tet_alive)
    # restricted as refinement keeps it: on both sides, never between two infinite tets
    restricted = np.zeros((cap, 4), np.bool_)
    for (t, i), (n, j) in table.values():
        if labels[t] != labels[n] and not (R.is_infinite_row(tv[t]) and R.is_infinite_row(tv[n])):
            restricted[t, i] = restricted[n, j] = True
    every = np.ones(tri.n_vertices, np.bool_)
    no_keys = np.zeros(0, np.int64)
    faces, pairs, fin, fi = K.collect_restricted_faces(restricted, tri.tet_alive, tv, tn, labels, cap, every,
                                                       no_keys, False)
    got = sorted(tuple(f) + tuple(p) + (a, b) for f, p, a, b in
                 zip(faces.tolist(), pairs.tolist(), fin.tolist(), fi.tolist()))
    assert len(got) == int(restricted.sum()) // 2
    reference = R.ref_collect_restricted_faces(table, tv, restricted, labels)
    assert got == reference
    assert (faces >= 0).all() and (pairs[:, 0] <= pairs[:, 1]).all()
    assert not (tv[fin] < 0).any()
    # the faces at some vertices: those of the list with a vertex among them, in the same order
    near = rng.random(tri.n_vertices) < 0.3
    sub = K.collect_restricted_faces(restricted, tri.tet_alive, tv, tn, labels, cap, near, no_keys, False)
    keep = near[faces].any(axis=1)
    for whole, part in zip((faces, pairs, fin, fi), sub):
        np.testing.assert_array_equal(part, whole[keep])
    # read from the restricted facets of the near vertices' stars (refinement's later checks):
    # the same lists, in the same order
    _, star = tri.incident_tets_of(np.flatnonzero(near))
    keys = np.unique(K.restricted_keys(star, tn, restricted))
    assert all(restricted[k >> 2, k & 3] for k in keys.tolist())
    from_stars = K.collect_restricted_faces(restricted, tri.tet_alive, tv, tn, labels, cap, near, keys, True)
    for want, got in zip(sub, from_stars):
        np.testing.assert_array_equal(got, want)


@SETTINGS
@given(point_sets, st.integers(0, 2**31))
def test_incident_tets_of_many_vertices(kind_data, seed):
    """``Triangulation.incident_tets_of`` (the refinement's seed coverage): each vertex's star
    as :meth:`Triangulation.incident_tets` walks it, in order, vertex by vertex."""
    kind, data = kind_data
    tri = triangulate(points_from(kind, data))
    rng = np.random.default_rng(seed)
    vertices = np.flatnonzero(rng.random(tri.n_vertices) < 0.3)
    which, tets = tri.incident_tets_of(vertices)
    assert (np.diff(which) >= 0).all()
    for k, v in enumerate(vertices.tolist()):
        np.testing.assert_array_equal(tets[which == k], tri.incident_tets(v))


def _seeds_covered_reference(seed_ids, seed_pairs, todo, todo_v, which, star, restricted, labels, tet_neighbors):
    """The numpy form the refinement used (keys vertex * top + label, np.isin)."""
    star_v = todo_v[which]
    k, i = np.nonzero(restricted[star])
    lab_t = labels[star[k]].astype(np.int64)
    lab_n = labels[tet_neighbors[star[k], i]].astype(np.int64)
    top = int(max(seed_pairs.max(initial=0), lab_t.max(initial=0), lab_n.max(initial=0))) + 1
    keys = np.concatenate([star_v[k] * top + lab_t, star_v[k] * top + lab_n])
    has = [np.isin(seed_ids * top + seed_pairs[:, c], keys) | (seed_pairs[:, c] == 0) for c in (0, 1)]
    return todo & has[0] & has[1]


@pytest.mark.parametrize("seed", range(6))
def test_seeds_covered_matches_the_numpy_form(seed):
    """Seed coverage (a restricted facet with each non-zero label of the seed's pair in its
    vertex's star) against the numpy code it replaces, on a random triangulation with random
    labels, restricted facets and seeds (some of label 0, some not to check)."""
    rng = np.random.default_rng(seed)
    tri = Triangulation.from_points(rng.random((300, 3)))
    n_tets = tri.capacity
    labels = rng.integers(0, 4, n_tets).astype(np.int32)
    restricted = rng.random((n_tets, 4)) < 0.02
    seed_ids = rng.choice(tri.n_vertices, 80, replace=False).astype(np.int64)
    seed_pairs = np.sort(rng.integers(0, 4, (80, 2)), axis=1).astype(np.int64)
    todo = rng.random(80) < 0.8
    todo_v = np.unique(seed_ids[todo])
    which, star = tri.incident_tets_of(todo_v)
    star = star.astype(np.int64)
    args = (seed_ids, seed_pairs, todo, todo_v, which, star, restricted, labels, tri.tet_neighbors)
    got = K.seeds_covered(*args)
    want = _seeds_covered_reference(*args)
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < todo.sum()  # (both outcomes occur)


@SETTINGS
@given(point_sets, st.integers(0, 2**31))
def test_store_facets_is_the_numpy_form(kind_data, seed):
    """store_facets writes both sides of each facet as numpy's fancy assignments did, and lists
    the bad facets' keys by their smaller tet id, in row order."""
    tri = triangulate(points_from(*kind_data))
    rng = np.random.default_rng(seed)
    tv, tn, cap = tri.tet_vertices, tri.tet_neighbors, tri.capacity
    table = R.facet_table(tv, tri.tet_alive)
    sides = [sorted(pair, key=lambda s: rng.random()) for pair in table.values()]
    pick = [s for s in sides if rng.random() < 0.6]
    rows = np.array([[t, i, n, j] for (t, i), (n, j) in pick], np.int64).reshape(-1, 4)
    r = len(rows)
    ok = rng.random(r) < 0.8
    centers = np.where(ok[:, None], rng.normal(size=(r, 3)), np.nan)
    rf2 = rng.random(r)
    fbad = np.where(rng.random(r) < 0.4, 1.0 + rng.random(r), 0.0)
    refinable = rng.random(r) < 0.7

    def records():
        return (rng.random((cap, 4)) < 0.5, rng.normal(size=(cap, 4, 3)), rng.random((cap, 4)),
                rng.random((cap, 4)), rng.random((cap, 4)) < 0.5, rng.random((cap, 4)) < 0.5)

    got = records()
    want = tuple(a.copy() for a in got)
    parallel = tuple(a.copy() for a in got)
    keys = K.store_facets(rows, ok, centers, rf2, fbad, refinable, *got)
    np.testing.assert_array_equal(K.store_facets_parallel(rows, ok, centers, rf2, fbad, refinable, *parallel), keys)
    for a, b in zip(parallel, got):
        np.testing.assert_array_equal(a, b)
    restricted, f_center, f_r2, f_bad, f_refinable, f_stuck = want
    for tt, ii in ((rows[:, 0], rows[:, 1]), (rows[:, 2], rows[:, 3])):
        restricted[tt, ii] = ok
        f_center[tt, ii] = centers
        f_r2[tt, ii] = rf2
        f_bad[tt, ii] = fbad
        f_refinable[tt, ii] = refinable & ok
        f_stuck[tt, ii] = False
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    low = rows[:, 0] < rows[:, 2]
    bad = fbad > 0
    expect = (np.where(low, rows[:, 0], rows[:, 2]) * 4 + np.where(low, rows[:, 1], rows[:, 3]))[bad]
    np.testing.assert_array_equal(keys, expect)


@pytest.mark.parametrize("seed", range(2))
def test_facet_segments_parallel_is_the_serial_kernel(seed):
    """The parallel form over several blocks gives the serial rows, ends and restricted marks."""
    rng = np.random.default_rng(seed)
    tri = Triangulation.from_points(rng.random((1500, 3)))
    cap = tri.capacity
    tv, tn = tri.tet_vertices, tri.tet_neighbors
    alive = np.flatnonzero(tri.tet_alive).astype(np.int64)
    ids = np.sort(rng.choice(alive, size=int(0.7 * len(alive)), replace=False))
    assert len(ids) > 2 * K.SEGMENT_TET_BLOCK
    cc, r2, me = np.full((cap, 3), np.nan), np.full(cap, np.inf), np.full(cap, np.inf)
    circumspheres_into(tv, tri.points, alive, cc, r2, me)
    labels = rng.integers(0, 3, cap).astype(np.int32)
    labels[(tv[:cap] < 0).any(axis=1)] = 0
    mark = np.zeros(cap, np.bool_)
    mark[ids] = True
    lo, hi = np.zeros(3), np.ones(3)
    start = rng.random((cap, 4)) < 0.5
    serial, parallel = start.copy(), start.copy()
    want = K.facet_segments(ids, mark, tv, tn, labels, cc, tri.points, lo, hi, serial)
    got = K.facet_segments_parallel(ids, mark, tv, tn, labels, cc, tri.points, lo, hi, parallel)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    np.testing.assert_array_equal(parallel, serial)
    assert len(want[0]) > 0 and not np.array_equal(serial, start)


def test_store_facets_parallel_over_several_blocks():
    rng = np.random.default_rng(3)
    cap, r = 40_000, 3 * K.STORE_BLOCK + 17
    slots = rng.choice(4 * cap, size=2 * r, replace=False)  # distinct (tet, facet) records
    rows = np.stack([slots[:r] // 4, slots[:r] % 4, slots[r:] // 4, slots[r:] % 4], 1).astype(np.int64)
    ok, refinable = rng.random(r) < 0.9, rng.random(r) < 0.8
    centers, rf2 = rng.normal(size=(r, 3)), rng.random(r)
    fbad = np.where(rng.random(r) < 0.3, 1.0 + rng.random(r), 0.0)
    serial = (np.zeros((cap, 4), np.bool_), np.zeros((cap, 4, 3)), np.zeros((cap, 4)), np.zeros((cap, 4)),
              np.zeros((cap, 4), np.bool_), np.ones((cap, 4), np.bool_))
    parallel = tuple(a.copy() for a in serial)
    want = K.store_facets(rows, ok, centers, rf2, fbad, refinable, *serial)
    np.testing.assert_array_equal(K.store_facets_parallel(rows, ok, centers, rf2, fbad, refinable, *parallel), want)
    for a, b in zip(parallel, serial):
        np.testing.assert_array_equal(a, b)
    assert len(want) == int((fbad > 0).sum()) > 0


def test_facet_shape_and_centroids_parallel_are_the_serial_kernels():
    """Over several blocks the parallel forms give the serial figures and centroids, bit for bit."""
    rng = np.random.default_rng(4)
    tri = Triangulation.from_points(rng.random((2500, 3)))
    tv, cap = tri.tet_vertices, tri.capacity
    alive = np.flatnonzero(tri.tet_alive).astype(np.int64)
    table = R.facet_table(tv, tri.tet_alive)
    rows = np.array([[t, i, n, j] for (t, i), (n, j) in table.values()], np.int64)
    rows = rows[~((tv[rows[:, 0]] < 0).any(axis=1) & (tv[rows[:, 2]] < 0).any(axis=1))]
    assert len(rows) > 2 * K.SHAPE_BLOCK
    centers = rng.random((len(rows), 3))
    kind = rng.integers(0, 3, tri.n_vertices).astype(np.int8)
    for g, w in zip(K.facet_shape_parallel(rows, tv, tri.points, centers, kind, 1),
                    K.facet_shape(rows, tv, tri.points, centers, kind, 1)):
        np.testing.assert_array_equal(g, w)
    fin = alive[~(tv[alive] < 0).any(axis=1)]
    assert len(fin) > 2 * _geometry.TET_BLOCK
    want, got = np.empty((len(fin), 3)), np.empty((len(fin), 3))
    _geometry.tet_centroids(tv, tri.points, fin, want)
    _geometry.tet_centroids_parallel(tv, tri.points, fin, got)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("ratio_bound", [3.0, math.inf])
def test_judge_cells_is_the_numpy_criteria(ratio_bound):
    """``judge_cells`` (the update's cell judgement) against numpy's statements it replaced:
    ``Criteria.cell_badness``'s arithmetic, far corners bad at ``1e6 + r``, the ``min_size``
    floor; with the special values (zero shortest edge, zero radius, unbounded sizes, NaN), and
    its parallel form over several blocks the same records."""
    rng = np.random.default_rng(8)
    n_tets, k = 3 * K.CELL_BLOCK + 11, 3 * K.CELL_BLOCK + 5
    r2 = rng.random(n_tets) * 4.0
    me2 = rng.random(n_tets) * 0.5
    me2[:40] = 0.0
    r2[:20] = 0.0
    r2[40:45] = np.nan
    tv = rng.integers(0, 500, (n_tets, 4)).astype(np.int32)
    kind = np.where(rng.random(500) < 0.01, 2, 1).astype(np.int8)
    cells = np.sort(rng.choice(n_tets, k, replace=False)).astype(np.int64)
    cells[:60] = np.arange(60)
    cells = np.unique(cells)
    size = np.where(rng.random(len(cells)) < 0.2, np.inf, 0.5 + rng.random(len(cells)))
    min_size = 0.3
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(r2[cells])
        badness = np.maximum(r / size, (r / np.sqrt(me2[cells])) / ratio_bound)
    far = (kind[tv[cells]] == 2).any(axis=1)
    badness = np.where(far, 1e6 + r, badness)
    want_bad = ((badness > 1.0) | far) & (r >= min_size)
    want = np.full(n_tets, -7.0)
    want[cells] = np.where(want_bad, badness, 0.0)
    for judge in (K.judge_cells, K.judge_cells_parallel):
        c_bad, bad = np.full(n_tets, -7.0), np.zeros(len(cells), np.bool_)
        judge(cells, size, r2, me2, tv, kind, 2, ratio_bound, min_size, c_bad, bad)
        np.testing.assert_array_equal(bad, want_bad)
        np.testing.assert_array_equal(c_bad, want)
    assert want_bad.any() and not want_bad.all() and far.any()
