"""Reference tests of the sliver-perturbation kernels (``imgmesh/optimize/_kernels.py``) and of
``imgmesh/delaunay/_query.py::member``.

Every kernel is run with the dtypes :mod:`imgmesh.optimize.perturbation` passes (tet tables
int32, labels int32, ids / quads / marks int64, dims int8), so the compiled specialisations
the pass uses are the ones tested, against references written here in numpy or pure Python:

- ``member`` against ``np.isin``;
- ``move_candidates`` against its numpy statement (the circumcentre by a linear solve);
- ``volume_change`` against numpy determinants and ``perturbation.volumes_by_label``;
- ``min_dihedral``, ``tets_min_dihedral``, ``region_min_dihedral``, ``star_quality`` against
  :func:`imgmesh.geometry.dihedral_angles`; the sign decisions of ``star_quality`` (a tet of
  the moved star inverted or flat) against exact :class:`fractions.Fraction` determinants on
  integer points, where the kernel's floating point determinant is exact too;
- ``vertex_interface`` against the interface faces of the vertex's star found with a dict of
  sorted face triples;
- ``relabel_region`` against a pure-Python statement of its contract (dicts of sorted face
  triples, every labelling of each connected part of the changed region enumerated), on real
  moves made by :meth:`imgmesh.delaunay.Triangulation.relocate`;
- ``relabel_region_flexible`` against a pure-Python version of its documented rule (labels
  from the region's boundary, else from the removed tet holding the centroid) and of its
  acceptance checks (per label pair: vertex set, edge counts, Euler characteristic, new
  triangles only between interface vertices, their angle and size).

Triangulations come from :meth:`Triangulation.from_points` of random points and of lattice
points (cospherical: even tiny moves flip tets there), labelled by simple partitions of the
tet centroids (quadrants, layers, a ball cut in two, oblique stripes: planar and parallel
patches, junction curves and corners, a label-0 region, the hull's infinite tets as label 0).
Moves are random directions, steps from 1e-6 to 1.2 shortest edges.

What is exact and what is floating point
----------------------------------------
- Exact (``==``): ``member``; every status code and label of ``relabel_region`` (pure
  combinatorics); the labels of ``relabel_region_flexible`` except where its centroid rule is
  a near tie between two labels (then the kernel's label must be one of the tied ones); the
  face count and label pair of ``vertex_interface``; which ``star_quality`` candidates are -1
  on integer points (Fraction determinants).
- Floating point, same formulas in numpy: angles to 1e-7..1e-9 degrees, ``vertex_interface``'s
  normal (the sum of the faces' cross products, i.e. twice the area-weighted normal) to 1e-12.

Findings (docstring of ``relabel_region_flexible`` against its code)
---------------------------------------------------------------------
Accepted results (RELABEL_OK) were seen that break three literal readings of the docstring
(recorded as DOC_ONLY in the tests, not required):

- "the same count on every edge of R's boundary faces": the kernel compares counts only on
  edges of interface triangles that are faces of R's boundary; an interior diagonal flip of a
  patch whose old edge lies on a non-interface face of R's boundary is accepted. Over the
  whole complex the patches keep their topology in every accepted result seen (vertices,
  Euler characteristic, edges changing only 0 <-> 2: ``same_patch_topology``), so the
  docstring overstates rather than the code being wrong;
- "each at least facet_floor degrees": the bound is ``min(facet_floor, smallest angle of the
  old interface triangles of R)``;
- "no larger (circumradius) than the largest one before": the bound is 1.5 times that.

``relabel_region_flexible`` is not a superset of ``relabel_region``: where the strict kernel
succeeds, the flexible one gives the same labels in most moves (and then succeeds), but its
centroid rule can give other labels and fail (LOST / ANGLE) on moves the strict kernel
accepts. perturbation.py only calls it after the strict kernel failed, so this is by design.
"""
from __future__ import annotations

import math
from collections import Counter
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from imgmesh.delaunay import Triangulation
from imgmesh.delaunay import _query
from imgmesh.geometry import circumspheres_into, dihedral_angles, vertex_dim
from imgmesh.optimize import _kernels as K

SETTINGS = settings(max_examples=30, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

OK, BOUNDARY, CONFLICT, LOST = K.RELABEL_OK, K.RELABEL_BOUNDARY, K.RELABEL_CONFLICT, K.RELABEL_LOST
ANGLE, SIZE = K.RELABEL_ANGLE, K.RELABEL_SIZE
FACET_FLOOR = 25.0  # perturb()'s default facet_angle


# ------------------------------------------------------------------------------ inputs
def _norm(c):
    return np.linalg.norm(c - 5.0, axis=1)


# label of a tet from its centroid (coordinates in [0, 10])
PARTITIONS = {
    "quadrants": lambda c: 1 + (c[:, 0] > 5.1) + 2 * (c[:, 1] > 4.9),  # four patches, one junction line
    "layers": lambda c: 1 + np.floor(c[:, 2] / 2.6).astype(np.int64) % 3,  # parallel patches
    "halfball": lambda c: np.where(_norm(c) < 3.3, 2 + (c[:, 0] > 5.2), 1),  # junction circle
    "zero_slab": lambda c: np.where(c[:, 2] > 6.7, 0, 1 + (c[:, 0] > 4.6)),  # a label-0 region
    # thin oblique stripes of three labels: interfaces everywhere, junctions and corners
    "stripes": lambda c: 1 + np.floor(0.9 * c[:, 0] + 0.4 * c[:, 1] + 0.6 * c[:, 2]).astype(np.int64) % 3,
}


def random_points(seed, n=140):
    return np.random.default_rng(seed).uniform(0.0, 10.0, (n, 3))


def lattice_points(n=6):
    g = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return g.astype(np.float64) * (10.0 / (n - 1))


class Scene:
    """A triangulation with a label per tet row (infinite and dead rows 0), as the labelled
    complex keeps it."""

    def __init__(self, points, partition):
        self.tri = Triangulation.from_points(points)
        tri = self.tri
        tv = tri.tet_vertices
        self.labels = np.zeros(tv.shape[0], np.int32)
        finite = tri.tet_alive & (tv >= 0).all(axis=1)
        self.labels[finite] = PARTITIONS[partition](tri.points[tv[finite]].mean(axis=1))

    def fit(self):
        cap = self.tri.tet_vertices.shape[0]
        if len(self.labels) < cap:
            self.labels = np.concatenate([self.labels, np.zeros(cap - len(self.labels), np.int32)])

    def dims(self):
        """vertex_dim of the labelled tets, -1 for vertices in none (LabelledComplex.vertex_dims)."""
        tri = self.tri
        tv = tri.tet_vertices
        keep = tri.tet_alive & (tv >= 0).all(axis=1) & (self.labels[: len(tv)] != 0)
        tets = tv[keep].astype(np.int64)
        d = vertex_dim(tets, self.labels[: len(tv)][keep], tri.n_vertices).astype(np.int8)
        used = np.zeros(tri.n_vertices, bool)
        used[tets.ravel()] = True
        d[~used] = -1
        return d

    def interior_vertices(self, margin):
        """Vertices whose star is finite and which lie ``margin`` inside the box."""
        tri = self.tri
        p = tri.points
        inside = np.flatnonzero(((p > margin) & (p < 10.0 - margin)).all(axis=1))
        return [int(v) for v in inside if (tri.tet_vertices[tri.incident_tets(int(v))] >= 0).all()]

    def shortest_edge(self, v):
        tri = self.tri
        quads = tri.tet_vertices[tri.incident_tets(v)]
        others = np.unique(quads[(quads != v) & (quads >= 0)])
        return float(np.sqrt(((tri.points[others] - tri.points[v]) ** 2).sum(axis=1).min()))

    def target(self, v, rng, fractions):
        """``v`` moved by a random fraction of its shortest edge in a random direction, or None
        when that is outside the convex hull: a lattice vertex moved onto the hull's flat
        faces has a star that relocate cannot remove (it returns None, documented), so it
        could not move back; perturbation moves vertices far inside the hull."""
        d = rng.normal(size=3)
        p = self.tri.points[v] + rng.choice(fractions) * self.shortest_edge(v) * d / np.linalg.norm(d)
        t = self.tri.locate(p, hint=int(self.tri.incident_tets(v)[0]))
        return None if self.tri.is_infinite([t])[0] else p

    def live_faces(self):
        """{sorted face triple: [rows of the live tets that have it]} over the whole
        triangulation (infinite tets included: the infinite vertex is -1)."""
        tri = self.tri
        faces = {}
        for row in np.flatnonzero(tri.tet_alive):
            for f in face_triples(tri.tet_vertices[row]):
                faces.setdefault(f, []).append(int(row))
        return faces


class Move:
    """One ``relocate`` of a vertex, with what perturbation.py hands the relabelling kernels."""

    def __init__(self, scene, v, p):
        self.scene, self.v = scene, v
        tri = scene.tri
        self.old_point = tri.points[v].copy()
        self.dims = scene.dims()  # before the move, as _Perturber keeps them
        self.res = tri.relocate(v, np.asarray(p, np.float64))
        self.ok = self.res is not None and self.res.moved
        if self.res is None:
            return
        scene.fit()
        self.removed_rows = self.res.removed_rows.astype(np.int64)
        self.removed = self.res.removed.astype(np.int64)
        self.removed_labels = scene.labels[self.res.removed_rows].astype(np.int64)
        self.created = self.res.created.astype(np.int64)
        self.created_quads = tri.tet_vertices[self.res.created].astype(np.int64)

    def args(self):
        tri = self.scene.tri
        return (tri.tet_vertices, tri.tet_neighbors, self.scene.labels, self.created, self.removed,
                self.removed_labels)

    def strict(self, removed=None, removed_labels=None):
        tri = self.scene.tri
        mark = np.zeros(tri.tet_vertices.shape[0], np.int64)
        out = np.full(len(self.created), -7, np.int64)
        args = list(self.args())
        if removed is not None:
            args[4] = removed
        if removed_labels is not None:
            args[5] = removed_labels
        code = K.relabel_region(*args, mark, 1, out)
        return int(code), out

    def flexible(self, dims=None, floor=FACET_FLOOR):
        tri = self.scene.tri
        mark = np.zeros(tri.tet_vertices.shape[0], np.int64)
        out = np.full(len(self.created), -7, np.int64)
        code = K.relabel_region_flexible(*self.args(), tri.points, self.v, self.old_point,
                                         self.dims if dims is None else dims, float(floor), mark, 1, out)
        return int(code), out

    def outer_labels(self):
        """{face triple of R's boundary: label of the tet outside it} (dict over the live
        triangulation, not tet_neighbors)."""
        if getattr(self, "_outer", None) is None:
            self._outer = self._outer_labels()
        return self._outer

    def _outer_labels(self):
        created = set(self.created.tolist())
        out = {}
        for f, rows in self.scene.live_faces().items():
            inner = [r for r in rows if r in created]
            if len(inner) == 1 and len(rows) == 2:
                outside = rows[0] if rows[1] == inner[0] else rows[1]
                out[f] = int(self.scene.labels[outside])
        return out


def face_triples(quad):
    q = [int(x) for x in quad]
    return [tuple(sorted(q[:i] + q[i + 1:])) for i in range(4)]


def face_map(quads):
    """{sorted face triple: [indices of the quads that have it]}."""
    faces = {}
    for k, q in enumerate(quads):
        for f in face_triples(q):
            faces.setdefault(f, []).append(k)
    return faces


def quad_key(q):
    return tuple(sorted(int(x) for x in q))


# ------------------------------------------------------------------------------ member
ids = st.lists(st.integers(-3, 40), max_size=30)


@given(ids, ids)
@settings(max_examples=200, deadline=None)
def test_member_matches_isin(a, b):
    for dtype in (np.int32, np.int64):
        A, B = np.array(a, dtype), np.array(b, dtype)
        got = _query.member(A, B)
        assert got.dtype == np.bool_
        np.testing.assert_array_equal(got, np.isin(A, B))


def test_member_on_relocate_rows():
    """As relocate calls it: cavity rows against the created rows."""
    rng = np.random.default_rng(0)
    cav = rng.choice(5000, 300, replace=False).astype(np.int32)
    created = np.concatenate([cav[::3], rng.choice(5000, 50).astype(np.int32)])
    np.testing.assert_array_equal(_query.member(cav, created), np.isin(cav, created))
    np.testing.assert_array_equal(_query.member(created, cav), np.isin(created, cav))
    assert _query.member(np.zeros(0, np.int32), cav).shape == (0,)
    assert not _query.member(cav, np.zeros(0, np.int32)).any()


# ------------------------------------------------------------------------------ dihedral angles
def ref_min_dihedral(points, quads):
    """Smallest dihedral angle per tet with numpy; 0 where a face is degenerate (NaN there)."""
    ang = dihedral_angles(points, np.asarray(quads, np.int64).reshape(-1, 4))
    return np.where(np.isnan(ang).any(axis=1), 0.0, ang.min(axis=1))


coords = st.floats(-10.0, 10.0, allow_nan=False, width=64)


@given(st.lists(st.tuples(coords, coords, coords), min_size=4, max_size=4, unique=True))
@settings(max_examples=200, deadline=None)
def test_min_dihedral_matches_dihedral_angles(corners):
    P = np.array(corners, np.float64)
    six = abs(np.linalg.det(P[1:] - P[0]))
    scale = max(np.abs(P).max(), 1e-300)
    assume(six > 1e-6 * scale ** 3)  # away from flat (acos near 1 amplifies rounding)
    for perm in ((0, 1, 2, 3), (1, 0, 2, 3), (3, 2, 0, 1)):
        got = K.min_dihedral(P, *perm)
        assert abs(got - ref_min_dihedral(P, [perm])[0]) < 1e-6


def test_min_dihedral_known_and_degenerate_tets():
    P = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1],  # regular
                  [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1],  # corner: 3 x 90, 3 x acos(1/sqrt3)
                  [2, 0, 0], [0, 0, 0], [1, 0, 0]], np.float64)
    assert K.min_dihedral(P, 0, 1, 2, 3) == pytest.approx(math.degrees(math.acos(1 / 3)), abs=1e-12)
    assert K.min_dihedral(P, 4, 5, 6, 7) == pytest.approx(math.degrees(math.acos(1 / math.sqrt(3))), abs=1e-12)
    # flat (four coplanar points, proper faces): 0, as numpy's smallest angle
    assert K.min_dihedral(P, 4, 5, 6, 8) == 0.0
    assert ref_min_dihedral(P, [[4, 5, 6, 8]])[0] == 0.0
    # coincident points: the kernel says 0 ("0 for a degenerate one"), numpy NaN
    assert K.min_dihedral(P, 4, 9, 5, 6) == 0.0
    assert K.min_dihedral(P, 4, 5, 10, 6) == 0.0  # 10 == 5


def _triangulation_rows(seed):
    tri = Triangulation.from_points(random_points(seed, 120))
    rows = tri.finite_tet_ids().astype(np.int64)
    return tri, rows


@pytest.mark.parametrize("seed", [0, 1])
def test_tets_min_dihedral_and_region_min_dihedral(seed):
    tri, rows = _triangulation_rows(seed)
    tv = tri.tet_vertices
    want = ref_min_dihedral(tri.points, tv[rows])
    np.testing.assert_allclose(K.tets_min_dihedral(tri.points, tv, rows), want, rtol=0, atol=1e-7)
    sub = rows[::-3].copy()  # any order, any subset, repeats
    sub = np.concatenate([sub, sub[:5]])
    np.testing.assert_allclose(K.tets_min_dihedral(tri.points, tv, sub), ref_min_dihedral(tri.points, tv[sub]),
                               rtol=0, atol=1e-7)
    assert K.tets_min_dihedral(tri.points, tv, np.zeros(0, np.int64)).shape == (0,)

    rng = np.random.default_rng(seed)
    quads = tv[rows].astype(np.int64)
    for frac in (0.0, 0.1, 0.5, 1.0):
        labels = np.where(rng.random(len(rows)) < frac, rng.integers(1, 4, len(rows)), 0).astype(np.int64)
        labelled = labels != 0
        want = ref_min_dihedral(tri.points, quads[labelled]).min(initial=180.0)
        assert K.region_min_dihedral(tri.points, quads, labels) == pytest.approx(want, abs=1e-7)
        # try_vertex passes the star's labels as the complex keeps them (int32)
        assert K.region_min_dihedral(tri.points, quads, labels.astype(np.int32)) == pytest.approx(want, abs=1e-7)
    assert K.region_min_dihedral(tri.points, np.zeros((0, 4), np.int64), np.zeros(0, np.int64)) == 180.0


# ------------------------------------------------------------------------------ star_quality
def exact_orient(P):
    """Sign of det(P1 - P0, P2 - P0, P3 - P0) in exact rational arithmetic."""
    F = [[Fraction(float(x)) for x in row] for row in P]
    b = [F[1][i] - F[0][i] for i in range(3)]
    c = [F[2][i] - F[0][i] for i in range(3)]
    d = [F[3][i] - F[0][i] for i in range(3)]
    det = b[0] * (c[1] * d[2] - c[2] * d[1]) - b[1] * (c[0] * d[2] - c[2] * d[0]) + b[2] * (c[0] * d[1] - c[1] * d[0])
    return (det > 0) - (det < 0)


def ref_star_quality(points, quads, labels, v, cand, exact=False):
    out = np.empty(len(cand))
    for c, p in enumerate(cand):
        pts = points.copy()
        pts[v] = p
        P = pts[quads]
        if exact:
            positive = all(exact_orient(T) > 0 for T in P)
        else:
            positive = bool((np.linalg.det(P[:, 1:] - P[:, :1]) > 0).all())
        if not positive:
            out[c] = -1.0
            continue
        lab = np.asarray(labels) != 0
        out[c] = ref_min_dihedral(pts, quads[lab]).min(initial=180.0)
    return out


@pytest.mark.parametrize("seed", [2, 3])
def test_star_quality_random_stars(seed):
    tri = Triangulation.from_points(random_points(seed, 120))
    rng = np.random.default_rng(seed)
    checked = inverted = 0
    for v in range(0, tri.n_vertices, 5):
        star = tri.incident_tets(v)
        quads = tri.tet_vertices[star].astype(np.int64)
        if (quads < 0).any():
            continue
        labels = rng.integers(0, 3, len(star)).astype(np.int64)
        others = np.unique(quads[quads != v])
        h = 0.5 * np.sqrt(((tri.points[others] - tri.points[v]) ** 2).sum(axis=1).min())
        cand = tri.points[v] + rng.normal(size=(12, 3)) * np.repeat([0.02, 0.3, 1.0, 3.0], 3)[:, None] * h
        cand = np.vstack([cand, tri.points[v]])  # the current point: the star's own quality
        got = K.star_quality(tri.points, quads, labels, v, np.ascontiguousarray(cand), 0)
        want = ref_star_quality(tri.points, quads, labels, v, cand)
        # away from a sign decision at rounding level, the two agree on -1 too
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-7)
        assert got[-1] == pytest.approx(K.region_min_dihedral(tri.points, quads, labels), abs=1e-12)
        # only the keep best wanted: the same best, scores and order; the others may stop early,
        # with a partial minimum (not below the exact one) under the keep-th best
        for keep in (1, 2, 4):
            part = K.star_quality(tri.points, quads, labels, v, np.ascontiguousarray(cand), keep)
            best = np.argsort(-got, kind="stable")[:keep]
            assert np.argsort(-part, kind="stable")[:keep].tolist() == best.tolist()
            np.testing.assert_array_equal(part[best], got[best])
            rest = np.setdiff1d(np.arange(len(cand)), best)
            assert np.all(part[rest] >= got[rest]) and np.all(part[rest] <= got[best[-1]])
        checked += len(cand)
        inverted += int((got == -1).sum())
    assert checked > 100 and 0 < inverted < checked


def ref_move_candidates(points, v, quads, a, b, c, g, fractions, normal, surface):
    """numpy statement of move_candidates (the circumcentre by a linear solve)."""
    p = points[v]
    others = np.unique(quads[quads != v])
    shortest = np.sqrt(((points[others] - p) ** 2).sum(axis=1).min())
    n = np.cross(points[b] - points[a], points[c] - points[a])
    if np.dot(n, p - points[a]) < 0:
        n = -n
    dirs = [n / np.linalg.norm(n), -n / np.linalg.norm(n)] if np.linalg.norm(n) > 0 else []
    rel = points[[a, b, c]] - p
    if abs(np.linalg.det(rel)) > 1e-12:
        off = np.linalg.solve(2 * rel, (rel ** 2).sum(axis=1))  # |o - x_i| = |o| for every corner
        if np.linalg.norm(off) > 0:
            dirs += [-off / np.linalg.norm(off), off / np.linalg.norm(off)]
    dirs = np.array(dirs + list(g / np.linalg.norm(g, axis=1, keepdims=True))).reshape(-1, 3)
    if surface:
        dirs = dirs - np.outer(dirs @ normal, normal)
        length = np.linalg.norm(dirs, axis=1)
        dirs = dirs[length > 1e-6] / length[length > 1e-6, None]
    steps = np.asarray(fractions) * shortest
    return (p + steps[None, :, None] * dirs[:, None, :]).reshape(-1, 3), np.tile(steps, len(dirs))


@pytest.mark.parametrize("seed", [4, 5])
def test_move_candidates_matches_reference(seed):
    tri = Triangulation.from_points(random_points(seed, 120))
    rng = np.random.default_rng(seed)
    fractions = np.array([0.05, 0.1, 0.2, 0.35])
    checked = 0
    for v in range(0, tri.n_vertices, 4):
        star = tri.incident_tets(v)
        quads = tri.tet_vertices[star].astype(np.int64)
        if (quads < 0).any():
            continue
        a, b, c = [int(x) for x in quads[rng.integers(len(quads))] if x != v]
        # the circumcentre as the perturbation gives it (imgmesh.geometry.circumspheres_into)
        cc, r2, me2 = np.empty((1, 3)), np.empty(1), np.empty(1)
        circumspheres_into(np.array([[v, a, b, c]], np.int32), tri.points, np.zeros(1, np.int64), cc, r2, me2)
        centre = cc[0]
        g = rng.normal(size=(4, 3))
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        for surface in (False, True):
            got, base = K.move_candidates(tri.points, v, quads, a, b, c, centre, g, fractions, normal, surface)
            want, want_base = ref_move_candidates(tri.points, v, quads, a, b, c, g, fractions, normal, surface)
            assert got.shape == want.shape == (len(want_base), 3)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
            np.testing.assert_allclose(base, want_base, rtol=1e-12)
            checked += len(got)
    # a flat sliver face and a direction along the normal: no normal directions, one dropped
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [0, 1, 0]])
    quads = np.array([[0, 1, 2, 4]], np.int64)
    flat = (pts, 0, quads, 1, 2, 3, np.full(3, np.nan), np.array([[0.0, 0, 2]]), fractions, np.array([0.0, 0, 1]))
    got, _ = K.move_candidates(*flat, True)
    assert got.shape == (0, 3)
    got, _ = K.move_candidates(*flat, False)
    np.testing.assert_allclose(got, np.outer(fractions, [0, 0, 1]), atol=1e-15)
    assert checked > 500


@pytest.mark.parametrize("seed", [6, 7])
def test_volume_change_matches_volumes_by_label(seed):
    """volume_change against numpy (per-label sums of numpy determinants, the moved vertex read
    at its old point in the old tets), on real moves; label 0 counts nowhere and labels past
    the table count to its last entry."""
    from imgmesh.optimize.perturbation import volumes_by_label

    tri = Triangulation.from_points(random_points(seed, 150))
    rng = np.random.default_rng(seed)
    done = 0
    for v in rng.choice(tri.n_vertices, 40, replace=False):
        v = int(v)
        old = tri.points[v].copy()
        if (tri.tet_vertices[tri.incident_tets(v)] < 0).any():
            continue
        res = tri.relocate(v, old + rng.normal(scale=0.02, size=3))
        assert res is not None
        new_quads = tri.tet_vertices[res.created]
        new_labels = rng.integers(0, 5, len(new_quads)).astype(np.int64)
        old_labels = rng.integers(0, 5, len(res.removed)).astype(np.int32)
        got = K.volume_change(tri.points, new_quads, new_labels, res.removed, old_labels, v, old, 4)
        before = tri.points.copy()
        before[v] = old

        def ref(points, quads, labels):
            det = np.linalg.det(points[quads[:, 1:]] - points[quads[:, :1]]) / 6.0
            keep = labels != 0
            return np.bincount(np.minimum(labels[keep], 3), weights=det[keep], minlength=4)

        want = ref(tri.points, new_quads, new_labels) - ref(before, res.removed, old_labels)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
        np.testing.assert_allclose(got, volumes_by_label(tri.points, new_quads, new_labels, 4)
                                   - volumes_by_label(before, res.removed, old_labels, 4), rtol=0, atol=0)
        tri.undo_relocate(res, v, old)
        done += 1
    assert done > 10


def test_star_quality_exact_signs_on_the_lattice():
    """Integer points: every determinant is exact in floating point, so the kernel's -1 (an
    inverted or flat tet) must be exactly the Fraction answer, flat candidates included."""
    pts = lattice_points(5) / 2.5  # integer coordinates 0..4
    tri = Triangulation.from_points(pts)
    rng = np.random.default_rng(7)
    flat = positive = 0
    for v in range(tri.n_vertices):
        star = tri.incident_tets(v)
        quads = tri.tet_vertices[star].astype(np.int64)
        if (quads < 0).any():
            continue
        labels = rng.integers(0, 2, len(star)).astype(np.int64)
        # candidates on the lattice of half units around v: many on the planes of link faces
        cand = tri.points[v] + rng.integers(-2, 3, (20, 3)) * 0.5
        got = K.star_quality(tri.points, quads, labels, v, cand, 0)
        want = ref_star_quality(tri.points, quads, labels, v, cand, exact=True)
        np.testing.assert_array_equal(got == -1.0, want == -1.0)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-7)
        for p in cand:
            P = np.where((quads == v)[:, :, None], p, tri.points[quads])
            flat += any(exact_orient(T) == 0 for T in P)
        positive += int((got >= 0).sum())
    assert flat > 0 and positive > 0


def test_star_quality_unlabelled_star_is_180():
    tri = Triangulation.from_points(random_points(4, 60))
    v = int(np.argmin(((tri.points - 5.0) ** 2).sum(axis=1)))
    quads = tri.tet_vertices[tri.incident_tets(v)].astype(np.int64)
    assert (quads >= 0).all()
    got = K.star_quality(tri.points, quads, np.zeros(len(quads), np.int64), v, tri.points[v][None].copy(), 0)
    assert got[0] == 180.0


# ------------------------------------------------------------------------------ vertex_interface
def ref_vertex_interface(tri, labels, v):
    """Interface faces of v's star through v, from a dict of sorted face triples."""
    star = tri.incident_tets(v)
    quads = tri.tet_vertices[star]
    faces = {}
    for q, t in zip(quads, star):
        for f in face_triples(q):
            if v in f:
                opposite = int(sum(q) - sum(f))
                faces.setdefault(f, []).append((int(labels[t]), opposite))
    n, pairs, normal, angle = 0, set(), np.zeros(3), 180.0
    P = tri.points
    for f, sides in faces.items():
        assert len(sides) == 2  # a face through v is shared by two tets of v's star
        (la, oa), (lb, ob) = sorted(sides)
        if la == lb:
            continue
        n += 1
        pairs.add((la, lb))
        a, b, c = f
        nrm = np.cross(P[b] - P[a], P[c] - P[a])  # |.| = twice the area
        # away from the smaller label's tet, or into the larger's when the smaller is infinite
        if (np.dot(nrm, P[a] - P[oa]) if oa >= 0 else np.dot(nrm, P[ob] - P[a])) < 0:
            nrm = -nrm
        normal += nrm
        for p, q, s in ((a, b, c), (b, c, a), (c, a, b)):
            u, w = P[q] - P[p], P[s] - P[p]
            cos = np.dot(u, w) / (np.linalg.norm(u) * np.linalg.norm(w))
            angle = min(angle, math.degrees(math.acos(min(1.0, max(-1.0, cos)))))
    lo, hi = pairs.pop() if len(pairs) == 1 else (-1, -1)
    return n, lo, hi, angle, normal


@given(seed=st.integers(0, 10**6), partition=st.sampled_from(sorted(PARTITIONS)),
       lattice=st.booleans())
@SETTINGS
def test_vertex_interface_matches_reference(seed, partition, lattice):
    pts = lattice_points(5) if lattice else random_points(seed, 100)
    sc = Scene(pts, partition)
    tri = sc.tri
    rng = np.random.default_rng(seed)
    verts = rng.choice(tri.n_vertices, 25, replace=False)  # hull vertices (infinite tets) too
    for v in verts:
        v = int(v)
        star = tri.incident_tets(v).astype(np.int64)
        normal = np.full(3, np.nan)
        n, lo, hi, angle = K.vertex_interface(v, star, tri.tet_vertices, tri.tet_neighbors, sc.labels,
                                              tri.points, normal)
        rn, rlo, rhi, rangle, rnormal = ref_vertex_interface(tri, sc.labels, v)
        assert (n, lo, hi) == (rn, rlo, rhi)
        assert angle == pytest.approx(rangle, abs=1e-9)
        np.testing.assert_allclose(normal, rnormal, rtol=1e-12, atol=1e-12 * (1 + np.abs(rnormal).max()))
        if n == 0:
            assert (lo, hi, angle) == (-1, -1, 180.0) and (normal == 0).all()


def test_vertex_interface_on_the_hull():
    """A star with infinite tets (label 0) next to labelled tets: the hull faces through v are
    interface faces whose normal must point from label 0 into the mesh. Perturbation never
    asks this (it skips vertices whose star has infinite tets), the docstring does not exclude
    it. Minimal case: one tet, labelled 1; the normal at vertex 0 must be along (1, 1, 1)
    (the kernel of commit 0912315 gave (1, -1, -1): it oriented a hull face seen from its
    infinite tet away from points[-1], the infinite vertex's id -1 used as an index)."""
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    tri = Triangulation.from_points(pts)
    tv = tri.tet_vertices
    labels = np.where(tri.tet_alive & (tv >= 0).all(axis=1), 1, 0).astype(np.int32)
    normal = np.zeros(3)
    n, lo, hi, angle = K.vertex_interface(0, tri.incident_tets(0).astype(np.int64), tv, tri.tet_neighbors, labels,
                                          tri.points, normal)
    rn, rlo, rhi, rangle, rnormal = ref_vertex_interface(tri, labels, 0)
    np.testing.assert_allclose(rnormal, [1, 1, 1])
    assert (n, lo, hi, angle) == (rn, rlo, rhi, pytest.approx(rangle)) == (3, 0, 1, pytest.approx(45.0))
    np.testing.assert_allclose(normal, rnormal)


def test_vertex_interface_normal_points_from_smaller_to_larger_label():
    """A plane x = 5 between labels 1 (x < 5) and 2: the normal of a vertex on it is +x, and
    swapping the labels' order (2 left, 1 right) turns it to -x."""
    grid = lattice_points(6)  # coordinates 0, 2, ..., 10
    pts = grid + np.random.default_rng(1).normal(scale=0.05, size=grid.shape)
    pts[grid[:, 0] == 6.0, 0] = 6.0  # a flat layer of vertices at x = 6: its faces make the plane
    for left, right, sign in ((1, 2, 1.0), (2, 1, -1.0)):
        tri = Triangulation.from_points(pts)
        tv = tri.tet_vertices
        labels = np.zeros(tv.shape[0], np.int32)
        fin = tri.tet_alive & (tv >= 0).all(axis=1)
        cx = tri.points[tv[fin]].mean(axis=1)[:, 0]
        labels[fin] = np.where(cx < 6.0, left, right)
        done = 0
        for v in np.flatnonzero((tri.points[:, 0] == 6.0) & (np.abs(tri.points[:, 1:] - 5) < 3).all(axis=1)):
            star = tri.incident_tets(int(v)).astype(np.int64)
            normal = np.zeros(3)
            n, lo, hi, _ = K.vertex_interface(int(v), star, tv, tri.tet_neighbors, labels, tri.points, normal)
            assert n > 0 and (lo, hi) == (1, 2)
            unit = normal / np.linalg.norm(normal)
            np.testing.assert_allclose(unit, [sign, 0, 0], atol=1e-9)
            done += 1
        assert done >= 4


# ------------------------------------------------------------------------------ relabel_region
def ref_relabel_region(created_quads, removed_quads, removed_labels):
    """The contract of relabel_region in pure Python: ``(code, labels)``.

    Faces are sorted vertex triples. A face of one created tet is a face of R's boundary: it
    must be a face of exactly one removed tet, whose label the created tet takes (BOUNDARY if
    not such a face; CONFLICT if a created tet gets two labels). Every face of two removed tets
    with different labels (an interior interface face) must be a face of two created tets
    (LOST if not), which then carry the same two labels; any other face of two created tets
    has one label on both sides. These constraints determine each connected part of the
    created tets from any one of its tets (equal, or the other label of the pair), so every
    labelling is enumerated from each label for one tet of the part; a part with no boundary
    face (no fixed label) or without a labelling satisfying all its constraints is CONFLICT.

    Code precedence (the kernel's, whose checks run in this order): BOUNDARY, then a created
    tet with two boundary labels, then LOST, then the rest. BOUNDARY and a double boundary
    label in one region make the kernel's code depend on the tets' order; tests avoid that.
    """
    before = face_map(removed_quads)
    after = face_map(created_quads)
    nc = len(created_quads)
    for f, ks in after.items():
        assert len(ks) in (1, 2)
        if len(ks) == 1 and len(before.get(f, ())) != 1:
            return BOUNDARY, None
        if len(ks) == 2 and f in before and len(before[f]) != 2:
            return BOUNDARY, None
    fixed = {}
    for f, ks in after.items():
        if len(ks) == 1:
            k, want = ks[0], int(removed_labels[before[f][0]])
            if fixed.setdefault(k, want) != want:
                return CONFLICT, None
    pair_of = {}
    for f, ds in before.items():
        if len(ds) == 2 and removed_labels[ds[0]] != removed_labels[ds[1]]:
            if len(after.get(f, ())) != 2:
                return LOST, None
            pair_of[f] = (int(removed_labels[ds[0]]), int(removed_labels[ds[1]]))
    edges = {k: [] for k in range(nc)}  # k -> [(other, pair or None)]
    for f, ks in after.items():
        if len(ks) == 2:
            edges[ks[0]].append((ks[1], pair_of.get(f)))
            edges[ks[1]].append((ks[0], pair_of.get(f)))
    candidates = sorted({int(x) for x in removed_labels})
    labels = [None] * nc
    seen = [False] * nc
    for start in range(nc):
        if seen[start]:
            continue
        part, todo = [], [start]
        seen[start] = True
        while todo:
            k = todo.pop()
            part.append(k)
            for o, _ in edges[k]:
                if not seen[o]:
                    seen[o] = True
                    todo.append(o)
        if not any(k in fixed for k in part):
            return CONFLICT, None
        solutions = []
        for guess in candidates:
            lab = {start: guess}
            todo, good = [start], True
            while todo and good:
                k = todo.pop()
                for o, pair in edges[k]:
                    if pair is None:
                        want = lab[k]
                    elif lab[k] in pair:
                        want = pair[1] if lab[k] == pair[0] else pair[0]
                    else:
                        good = False
                        break
                    if o not in lab:
                        lab[o] = want
                        todo.append(o)
                    elif lab[o] != want:
                        good = False
                        break
            if good and all(lab[k] == fixed[k] for k in part if k in fixed):
                solutions.append(lab)
        assert len(solutions) <= 1  # the labels along a path are a bijection of the start's
        if not solutions:
            return CONFLICT, None
        for k in part:
            labels[k] = solutions[0][k]
    return OK, np.array(labels, np.int64)


def contract_holds(created_quads, labels, removed_quads, removed_labels):
    """The relabel_region contract, checked directly on a labelling."""
    before = face_map(removed_quads)
    after = face_map(created_quads)
    for f, ks in after.items():
        if len(ks) == 1:  # R's boundary keeps its inner label
            if len(before.get(f, ())) != 1 or labels[ks[0]] != removed_labels[before[f][0]]:
                return False
        else:
            new = {int(labels[k]) for k in ks}
            old = {int(removed_labels[d]) for d in before.get(f, ())}
            if len(new) == 2 and new != old:  # no new interface face, none changes its pair
                return False
    for f, ds in before.items():  # every interior interface face is still one
        if len(ds) == 2 and removed_labels[ds[0]] != removed_labels[ds[1]]:
            ks = after.get(f, ())
            if len(ks) != 2 or {int(labels[k]) for k in ks} != {int(removed_labels[d]) for d in ds}:
                return False
    return True


def moves_of(scene, rng, n_moves, fractions, margin=1.0):
    verts = scene.interior_vertices(margin)
    for v in rng.choice(verts, min(n_moves, len(verts)), replace=False):
        p = scene.target(int(v), rng, fractions)
        if p is not None:
            yield int(v), p


def restore(scene, move, created_labels):
    """Move the vertex back and give the tets back their labels by quad (the perturbation undoes
    the move instead, with Triangulation.undo_relocate: the same tets)."""
    scene.labels[move.created] = created_labels
    back = scene.tri.relocate(move.v, move.old_point)
    assert back is not None
    scene.fit()
    before = {quad_key(q): int(lab) for q, lab in zip(back.removed, scene.labels[back.removed_rows])}
    before.update((quad_key(q), int(lab)) for q, lab in zip(move.removed, move.removed_labels))
    scene.labels[back.created] = [before[quad_key(q)] for q in scene.tri.tet_vertices[back.created]]


STEPS_TINY = (1e-7, 1e-6)
STEPS_ALL = (1e-6, 0.05, 0.1, 0.2, 0.35, 0.5, 0.8, 1.2)


@given(seed=st.integers(0, 10**6), partition=st.sampled_from(sorted(PARTITIONS)))
@SETTINGS
def test_relabel_region_tiny_moves_keep_the_old_labels(seed, partition):
    """Random points (general position): a tiny move keeps the combinatorics, so the created
    tets are the removed ones and must get their old labels."""
    sc = Scene(random_points(seed), partition)
    rng = np.random.default_rng(seed)
    for v, p in moves_of(sc, rng, 6, STEPS_TINY):
        mv = Move(sc, v, p)
        assert mv.ok
        old = {quad_key(q): int(lab) for q, lab in zip(mv.removed, mv.removed_labels)}
        assert sorted(old) == sorted(quad_key(q) for q in mv.created_quads)
        code, out = mv.strict()
        assert code == OK
        assert out.tolist() == [old[quad_key(q)] for q in mv.created_quads]
        rcode, rlab = ref_relabel_region(mv.created_quads, mv.removed, mv.removed_labels)
        assert rcode == OK and rlab.tolist() == out.tolist()
        fcode, fout = mv.flexible()
        assert fcode == OK and fout.tolist() == out.tolist()
        restore(sc, mv, out)


def check_strict_move(mv):
    """relabel_region against the reference on one move; returns (code, flipped)."""
    code, out = mv.strict()
    rcode, rlab = ref_relabel_region(mv.created_quads, mv.removed, mv.removed_labels)
    assert code == rcode, (code, rcode)
    if code == OK:
        assert out.tolist() == rlab.tolist()
        assert contract_holds(mv.created_quads, out, mv.removed, mv.removed_labels)
    flipped = sorted(quad_key(q) for q in mv.created_quads) != sorted(quad_key(q) for q in mv.removed)
    return code, out, flipped


@given(seed=st.integers(0, 10**6), partition=st.sampled_from(sorted(PARTITIONS)),
       lattice=st.booleans(), margin=st.sampled_from([0.0, 1.0]))
@SETTINGS
def test_relabel_region_matches_reference(seed, partition, lattice, margin):
    """margin 0: vertices next to the hull, whose changed region may hold infinite tets."""
    pts = lattice_points(6) if lattice else random_points(seed)
    sc = Scene(pts, partition)
    rng = np.random.default_rng(seed)
    for v, p in moves_of(sc, rng, 8, STEPS_ALL, margin):
        mv = Move(sc, v, p)
        if not mv.ok:
            continue
        code, out, _ = check_strict_move(mv)
        restore(sc, mv, out if code == OK else mv.created * 0 - 1)


def test_relabel_region_sweep_covers_flips_and_failures():
    """A fixed sweep: every code the kernel can give on real moves occurs (so the reference
    comparison is not vacuous), flips are accepted with labels that differ from any 'same
    quad' guess, and on the lattice even tiny moves flip."""
    codes = Counter()
    flips_ok = 0
    tiny_lattice_flips = 0
    for seed, partition, lattice in [(0, "quadrants", False), (1, "halfball", False), (2, "layers", True),
                                     (3, "zero_slab", True), (4, "halfball", True)]:
        sc = Scene(lattice_points(6) if lattice else random_points(seed), partition)
        rng = np.random.default_rng(seed)
        for v, p in moves_of(sc, rng, 40, STEPS_ALL):
            mv = Move(sc, v, p)
            if not mv.ok:
                continue
            code, out, flipped = check_strict_move(mv)
            codes[code] += 1
            flips_ok += flipped and code == OK
            if lattice and flipped and np.linalg.norm(p - mv.old_point) < 1e-3:
                tiny_lattice_flips += 1
            restore(sc, mv, out if code == OK else mv.created * 0 - 1)
    assert codes[OK] > 20 and codes[CONFLICT] > 0 and codes[LOST] > 0, codes
    assert flips_ok > 10
    assert tiny_lattice_flips > 0


def test_relabel_region_boundary_and_forged_inputs():
    """Inputs no real move gives: a removed tet left out (R's boundary no longer matches:
    BOUNDARY), and labels that make an old interior face an interface that the move flips
    away (LOST), each against the reference."""
    sc = Scene(random_points(11), "quadrants")
    rng = np.random.default_rng(11)
    boundary = lost = 0
    for v, p in moves_of(sc, rng, 30, (0.35, 0.5, 0.8)):
        mv = Move(sc, v, p)
        if not mv.ok:
            continue
        flat = np.ones(len(mv.removed), np.int64)  # one label: no boundary label conflicts
        for drop in (0, len(mv.removed) - 1):
            keep = np.arange(len(mv.removed)) != drop
            code, _ = mv.strict(removed=mv.removed[keep].copy(), removed_labels=flat[keep].copy())
            assert code == ref_relabel_region(mv.created_quads, mv.removed[keep], flat[keep])[0] == BOUNDARY
            boundary += 1
        # an interior face of the removed tets that is not a face after the move
        before, after = face_map(mv.removed), face_map(mv.created_quads)
        gone = [f for f, ds in before.items() if len(ds) == 2 and f not in after]
        if gone:
            labs = flat.copy()
            labs[before[gone[0]][0]] = 2  # one tet of label 2 inside, away from R's boundary?
            on_boundary = any(len(before[f]) == 1 for f in face_triples(mv.removed[before[gone[0]][0]]))
            code, _ = mv.strict(removed_labels=labs)
            rcode = ref_relabel_region(mv.created_quads, mv.removed, labs)[0]
            assert code == rcode
            if not on_boundary:
                assert code == LOST
                lost += 1
        restore(sc, mv, mv.created * 0 - 1)
    assert boundary > 10 and lost > 0


# ------------------------------------------------------------------------------ relabel_region_flexible
def _old_coords(points, v, old_point):
    P = points.copy()
    P[v] = old_point
    return P


def _tri_min_angle(P, f):
    a, b, c = (P[i] for i in f)
    best = 180.0
    for p, q, s in ((a, b, c), (b, c, a), (c, a, b)):
        u, w = q - p, s - p
        nu, nw = np.linalg.norm(u), np.linalg.norm(w)
        if nu == 0 or nw == 0:
            return 0.0
        best = min(best, math.degrees(math.acos(min(1.0, max(-1.0, np.dot(u, w) / (nu * nw))))))
    return best


def _tri_circumradius(P, f):
    a, b, c = (P[i] for i in f)
    area2 = np.linalg.norm(np.cross(b - a, c - a))
    if area2 == 0:
        return math.inf
    return np.linalg.norm(b - a) * np.linalg.norm(c - a) * np.linalg.norm(c - b) / (2 * area2)


def ref_flexible_labels(mv):
    """The documented labelling of relabel_region_flexible: ``(code, labels, allowed)``.

    A created tet whose faces on R's boundary all have one inner label takes it; any other
    takes the label of the removed tet (old geometry: v at its old point) that contains its
    centroid (new geometry), i.e. whose smallest barycentric coordinate of the centroid is
    largest. ``allowed[k]`` is the set of labels of the removed tets within 1e-9 of that
    largest value: more than one on a near tie (a centroid on a face between two labels, as on
    the lattice), where rounding decides."""
    before, after = face_map(mv.removed), face_map(mv.created_quads)
    pts_new = mv.scene.tri.points
    P_old = _old_coords(pts_new, mv.v, mv.old_point)
    labels, allowed = [], []
    for k, q in enumerate(mv.created_quads):
        inner = set()
        for f in face_triples(q):
            if len(after[f]) == 1:
                if len(before.get(f, ())) != 1:
                    return BOUNDARY, None, None
                inner.add(int(mv.removed_labels[before[f][0]]))
        if len(inner) == 1:
            labels.append(inner.pop())
            allowed.append({labels[-1]})
            continue
        assert (q >= 0).all()
        centroid = pts_new[q].mean(axis=0)
        scores = []
        for d, rq in enumerate(mv.removed):
            if (rq < 0).any():
                continue
            T = P_old[rq]
            if not np.linalg.det(T[1:] - T[0]) > 0:
                continue
            lam = np.linalg.solve((T[1:] - T[0]).T, centroid - T[0])
            scores.append((min(1.0 - lam.sum(), *lam), d))
        if not scores:
            return CONFLICT, None, None
        best = max(s for s, _ in scores)
        pick = next(d for s, d in scores if s == best)
        labels.append(int(mv.removed_labels[pick]))
        allowed.append({int(mv.removed_labels[d]) for s, d in scores if s > best - 1e-9})
    return OK, np.array(labels, np.int64), allowed


def interface_triangles(quads, labels, outer):
    """{face triple: (lo, hi)} of the interface triangles of a region: faces of two of its tets
    with different labels, and faces of one of its tets (R's boundary) whose label differs
    from the label outside (``outer``)."""
    out = {}
    for f, ks in face_map(quads).items():
        la = int(labels[ks[0]])
        lb = int(labels[ks[1]]) if len(ks) == 2 else outer[f]
        if la != lb:
            out[f] = (min(la, lb), max(la, lb))
    return out


EDGES = ((0, 1), (1, 2), (0, 2))


def _edges(faces):
    return Counter((f[i], f[j]) for f in faces for i, j in EDGES)


# Where the docstring of relabel_region_flexible says more than the kernel checks (findings,
# see the module notes): these are recorded, not required.
DOC_ONLY = {"count on an edge of R's boundary (any face)", "angle below facet_floor",
            "larger than the largest before"}


def flexible_violations(mv, labels, floor=FACET_FLOOR, dims=None):
    """The acceptance checks of relabel_region_flexible on a labelling of the created tets, as
    documented: the set of failed checks (empty: accepted), with the DOC_ONLY readings of the
    docstring that the kernel does not implement:

    - it compares edge counts on the edges of the interface triangles that are faces of R's
      boundary (old or new), not on every edge of R's boundary faces;
    - a new interface triangle's smallest angle is bounded by ``min(facet_floor, the smallest
      angle of the old interface triangles of R)``, not by ``facet_floor``;
    - its circumradius by 1.5 times the largest before, not by the largest before.
    """
    dims = mv.dims if dims is None else dims
    outer = mv.outer_labels()
    old = interface_triangles(mv.removed, mv.removed_labels, outer)
    new = interface_triangles(mv.created_quads, labels, outer)
    boundary_faces = [f for f, ds in face_map(mv.removed).items() if len(ds) == 1]
    boundary_edges = set(_edges(boundary_faces))
    P_new = mv.scene.tri.points
    P_old = _old_coords(P_new, mv.v, mv.old_point)
    bad = set()
    if old:
        old_min_angle = min(_tri_min_angle(P_old, f) for f in old)
        old_max_r = max(_tri_circumradius(P_old, f) for f in old)
    for f, pair in new.items():
        if old.get(f) == pair:
            continue
        if any(not 0 <= dims[u] <= 2 for u in f):
            bad.add("not between interface vertices")
        angle, r = _tri_min_angle(P_new, f), _tri_circumradius(P_new, f)
        if not old or angle < min(floor, old_min_angle) - 1e-9:
            bad.add("angle")
        if angle < floor - 1e-9:
            bad.add("angle below facet_floor")
        if not old or r > 1.5 * old_max_r:
            bad.add("size")
        if not old or r > old_max_r:
            bad.add("larger than the largest before")
    for pair in set(old.values()) | set(new.values()):
        F_old = [f for f, p in old.items() if p == pair]
        F_new = [f for f, p in new.items() if p == pair]
        on_boundary = set(_edges([f for f in F_old + F_new if f in outer]))
        V_old = {u for f in F_old for u in f}
        V_new = {u for f in F_new for u in f}
        if V_old != V_new:
            bad.add("vertices")
        E_old, E_new = _edges(F_old), _edges(F_new)
        for e in set(E_old) | set(E_new):
            if E_old[e] != E_new[e]:
                if e in on_boundary:
                    bad.add("count on an edge of an interface triangle of R's boundary")
                if e in boundary_edges:
                    bad.add("count on an edge of R's boundary (any face)")
                if E_old[e] not in (0, 2) or E_new[e] not in (0, 2):
                    bad.add("count on a junction or border edge")
        if len(V_old) - len(E_old) + len(F_old) != len(V_new) - len(E_new) + len(F_new):
            bad.add("euler")
    return bad


def patch_topology(scene):
    """Per label pair of the whole triangulation's interface triangles: (vertices, edge
    counts, Euler characteristic)."""
    tris = {}
    for f, rows in scene.live_faces().items():
        la, lb = sorted(int(scene.labels[r]) for r in rows)
        if la != lb:
            tris[f] = (la, lb)
    out = {}
    for pair in set(tris.values()):
        F = [f for f, p in tris.items() if p == pair]
        V = {u for f in F for u in f}
        E = _edges(F)
        out[pair] = (V, E, len(V) - len(E) + len(F))
    return out


def same_patch_topology(before, after):
    """What the flexible kernel is for, on the whole complex: per pair the same vertices and
    Euler characteristic, and edge counts changing only between 0 and 2 (no junction or
    border edge appears, disappears or changes)."""
    for pair in set(before) | set(after):
        Vb, Eb, cb = before.get(pair, (set(), Counter(), 0))
        Va, Ea, ca = after.get(pair, (set(), Counter(), 0))
        if Vb != Va or cb != ca:
            return False
        if any(Eb[e] != Ea[e] and not (Eb[e] in (0, 2) and Ea[e] in (0, 2)) for e in set(Eb) | set(Ea)):
            return False
    return True


def new_interface_vertices(mv, labels):
    """Vertices of the interface triangles after the move that were not ones before."""
    outer = mv.outer_labels()
    old = interface_triangles(mv.removed, mv.removed_labels, outer)
    new = interface_triangles(mv.created_quads, labels, outer)
    return sorted({u for f, p in new.items() if old.get(f) != p for u in f})


def check_flexible_move(mv, stats, topology_before=None, floor=FACET_FLOOR, dims=None):
    code, out = mv.flexible(dims, floor)
    rcode, rlab, allowed = ref_flexible_labels(mv)
    stats[("flexible", code)] += 1
    if rcode != OK:  # no labelling at all
        assert code == rcode
        return code, out
    assert code != BOUNDARY and code != CONFLICT  # every created tet got a label
    assert all(int(x) in a for x, a in zip(out, allowed))
    ambiguous = any(len(a) > 1 for a in allowed)
    if not ambiguous:
        assert out.tolist() == rlab.tolist()
    stats[("ambiguous", ambiguous)] += 1
    bad = flexible_violations(mv, out, floor, dims)
    for reason in bad & DOC_ONLY:
        stats[("doc only", code, reason)] += 1
    bad -= DOC_ONLY
    if code == OK:
        assert not bad, bad  # the guarantees of an accepted result
        if topology_before is not None:
            kept = mv.scene.labels[mv.created].copy()
            mv.scene.labels[mv.created] = out
            assert same_patch_topology(topology_before, patch_topology(mv.scene))
            mv.scene.labels[mv.created] = kept
    elif not ambiguous:
        # a rejection has its reason in the reference: the kernel checks each new triangle
        # (vertices, angle, size) as it meets it, then the patches
        topological = bad - {"angle", "size"}
        assert {ANGLE: "angle" in bad, SIZE: "size" in bad, LOST: bool(topological)}[code], (code, bad)
        if len(bad) == 1:
            assert code == {"angle": ANGLE, "size": SIZE}.get(next(iter(bad)), LOST), (code, bad)
        stats[("rejected", code)] += 1
    return code, out


def interface_vertices(sc):
    """The vertices of ``sc`` on an interface (vertex_dim 0 to 2), away from the hull."""
    dims = sc.dims()
    return [v for v in sc.interior_vertices(1.0) if 0 <= dims[v] <= 2]


def interface_moves(sc, verts, rng, count, steps, *, topology=True):
    """Moves of up to ``count`` of ``verts`` (chosen by ``rng``) to targets at ``steps``: yields
    ``(move, patch topology before it or None)`` for each move the triangulation made; the
    caller restores it before asking for the next."""
    for v in rng.choice(verts, min(count, len(verts)), replace=False):
        v = int(v)
        p = sc.target(v, rng, steps)
        if p is None:
            continue
        before = patch_topology(sc) if topology else None
        mv = Move(sc, v, p)
        if mv.ok:
            yield mv, before


@given(seed=st.integers(0, 10**6), partition=st.sampled_from(sorted(PARTITIONS)),
       lattice=st.booleans())
@SETTINGS
def test_relabel_region_flexible_accepted_results_keep_the_patches(seed, partition, lattice):
    """Moves of interface vertices (corners too; in any direction: the kernel does not need the
    vertex on its interface): the flexible labels against the documented rule, every accepted result
    against the documented checks."""
    pts = lattice_points(6) if lattice else random_points(seed)
    sc = Scene(pts, partition)
    rng = np.random.default_rng(seed)
    stats = Counter()
    verts = interface_vertices(sc)
    assume(verts)
    for mv, before in interface_moves(sc, verts, rng, 6, STEPS_ALL):
        code, out = check_flexible_move(mv, stats, before)
        restore(sc, mv, out if code == OK else mv.created * 0 - 1)


def test_relabel_region_flexible_sweep_and_agreement_with_strict():
    """A fixed sweep over interface vertices: accepted flips occur (the comparison is not
    vacuous); where relabel_region succeeds, the flexible kernel succeeds with the same labels
    whenever its rule reproduces them (and then necessarily: nothing changed), and where its
    rule gives other labels both results are checked on their own contracts."""
    stats = Counter()
    same = differ = flexible_flips = 0
    for seed, partition, lattice in [(0, "quadrants", False), (1, "halfball", False), (2, "layers", True),
                                     (3, "zero_slab", True), (5, "halfball", True), (6, "layers", False),
                                     (7, "stripes", False), (8, "stripes", True)]:
        sc = Scene(lattice_points(6) if lattice else random_points(seed, 200), partition)
        rng = np.random.default_rng(seed)
        for mv, before in interface_moves(sc, interface_vertices(sc), rng, 16, STEPS_ALL):
            scode, sout, _ = check_strict_move(mv)
            fcode, fout = check_flexible_move(mv, stats, before)
            # the angle and size bounds on their own: no angle floor, a high one
            for floor in (0.0, 60.0):
                check_flexible_move(mv, stats, floor=floor)
            # forged dims: the vertices of the new interface triangles marked interior
            fresh = new_interface_vertices(mv, fout)
            if fcode == OK and fresh:
                forged = mv.dims.copy()
                forged[fresh] = 3
                assert check_flexible_move(mv, stats, dims=forged)[0] == LOST
                stats["forged dims rejected"] += 1
            if scode == OK:
                if fout.tolist() == sout.tolist():
                    assert fcode == OK
                    same += 1
                else:
                    differ += 1
                    stats[("strict ok, flexible other labels", fcode)] += 1
            elif fcode == OK:
                flexible_flips += 1
            restore(sc, mv, sout if scode == OK else (fout if fcode == OK else mv.created * 0 - 1))
    assert same > 20 and flexible_flips > 0, (same, flexible_flips, stats)
    assert stats[("rejected", LOST)] and stats[("rejected", ANGLE)], stats
    assert stats["forged dims rejected"] > 0, stats


def test_relabel_region_flexible_angle_and_size_bounds():
    """Larger moves of interface vertices with no angle floor (the size bound alone decides
    on new triangles) and a high one: rejections for size and for angle against the
    reference, accepted results against the checks."""
    stats = Counter()
    for seed, partition in [(1, "quadrants"), (2, "layers"), (4, "quadrants")]:
        sc = Scene(random_points(seed, 200), partition)
        rng = np.random.default_rng(seed)
        for mv, _ in interface_moves(sc, interface_vertices(sc), rng, 30, (0.35, 0.5, 0.8, 1.2), topology=False):
            for floor in (0.0, 60.0):
                check_flexible_move(mv, stats, floor=floor)
            restore(sc, mv, mv.created * 0 - 1)
    assert stats[("rejected", SIZE)] > 0 and stats[("rejected", ANGLE)] > 0 and stats[("flexible", OK)] > 0, stats


# moves (found by a sweep like the ones above) whose flexible labels keep every patch's
# vertices and edge counts in R but not its Euler characteristic
EULER_ONLY = [(0, "stripes", 118, (1.378270928979827, 3.294638122478933, 7.406879679118992)),
              (7, "halfball", 160, (2.8640916369363816, 3.093077320079068, 4.3992163561649456)),
              (7, "stripes", 164, (8.592987113553846, 4.6556061251883785, 6.663491537798927))]


@pytest.mark.parametrize("seed, partition, v, p", EULER_ONLY)
def test_relabel_region_flexible_rejects_a_change_of_euler_characteristic(seed, partition, v, p):
    sc = Scene(random_points(seed, 200), partition)
    before = patch_topology(sc)
    mv = Move(sc, v, np.array(p))
    assert mv.ok
    code, out = check_flexible_move(mv, Counter())
    assert code == LOST
    assert flexible_violations(mv, out) - DOC_ONLY == {"euler"}
    # and the change is real on the whole complex: the labels would change a patch's topology
    sc.labels[mv.created] = out
    assert not same_patch_topology(before, patch_topology(sc))
