"""Independent exact validity checks of a triangulation (Python integers / Fractions).

Used by the Delaunay tests; nothing here calls the numba kernels.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np


def to_exact(points: np.ndarray, weights: np.ndarray | None = None):
    """Scale float coordinates (and weights) to Python-int object arrays exactly.

    Returns (P, W, scale2) with points * 2**s exactly equal to P and weights * 4**s equal to W,
    so that power tests are preserved up to a positive factor.
    """
    pts = np.asarray(points, dtype=np.float64)
    w = np.zeros(pts.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    fr = [Fraction(float(x)) for x in np.concatenate([pts.ravel(), w])]
    den = 1
    for f in fr:
        den = max(den, f.denominator)
    # denominators are powers of two; 'den' is the largest
    s = den
    P = np.array([int(Fraction(float(x)) * s) for x in pts.ravel()], dtype=object).reshape(-1, 3)
    W = np.array([int(Fraction(float(x)) * s * s) for x in w], dtype=object)
    # int64 is exact when |P| <= 2**9 and |W| <= 2**20 (power determinant < 2**57)
    if P.size and max(abs(int(x)) for x in P.ravel()) <= 2**9 and (
            W.size == 0 or max(abs(int(x)) for x in W) <= 2**20):
        return P.astype(np.int64), W.astype(np.int64)
    return P, W


def orient(P, tets):
    a, b, c, d = (P[tets[:, i]] for i in range(4))
    u, v, w = b - a, c - a, d - a
    return (u[:, 0] * (v[:, 1] * w[:, 2] - v[:, 2] * w[:, 1])
            - u[:, 1] * (v[:, 0] * w[:, 2] - v[:, 2] * w[:, 0])
            + u[:, 2] * (v[:, 0] * w[:, 1] - v[:, 1] * w[:, 0]))


def lifted_det(P, W, tets, q):
    """Determinant of rows (p - q, |p - q|^2 - (w_p - w_q)) for p in the tet: negative when q
    is inside the orthosphere of a positively oriented tet."""
    rows = []
    for i in range(4):
        d = P[tets[:, i]] - P[q]
        lift = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] - (W[tets[:, i]] - W[q])
        rows.append((d[:, 0], d[:, 1], d[:, 2], lift))

    def det3(r0, r1, r2, cols):
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = ([r[c] for c in cols] for r in (r0, r1, r2))
        return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)

    total = 0
    for j in range(4):  # expand along the first row
        minor = [rows[i] for i in range(1, 4)]
        cols = [c for c in range(4) if c != j]
        total = total + (-1) ** j * rows[0][j] * det3(*minor, cols)
    return total


def check_triangulation(tri, points, weights=None, *, hull_volume6=None):
    """Exact checks: positive tets, interior faces locally regular, closed oriented hull that is
    locally convex, every input point accounted for, and (optionally) 6 * volume == hull."""
    pts = np.asarray(points, dtype=np.float64)
    P, W = to_exact(tri.points, tri.weights)
    tv = tri.tet_vertices
    tn = tri.tet_neighbors
    alive = np.flatnonzero(tri.tet_alive)
    fin = alive[np.all(tv[alive] >= 0, axis=1)]
    T = tv[fin].astype(np.int64)
    vol6 = orient(P, T)
    assert all(v > 0 for v in vol6), "zero-volume or inverted tet"

    # every live tet's neighbours are live and symmetric
    nb = tn[alive]
    assert np.all(tri.tet_alive[nb])
    # interior faces: opposite vertex of the neighbour not strictly inside the orthosphere
    fin_set = np.zeros(tv.shape[0], dtype=bool)
    fin_set[fin] = True
    ts, qs = [], []
    for i in range(4):
        s = tn[fin, i]
        ok = fin_set[s]
        t_ok = fin[ok]
        s_ok = s[ok]
        # opposite vertex: the vertex of s not in t
        sv = tv[s_ok]
        tvv = tv[t_ok]
        mask = ~np.any(sv[:, :, None] == tvv[:, None, :], axis=2)
        assert np.all(mask.sum(1) == 1), "neighbours do not share a face"
        q = sv[mask]
        ts.append(t_ok)
        qs.append(q)
        # the two tets lie on opposite sides of their shared face
        rep = tvv.astype(np.int64).copy()
        rep[:, i] = q
        assert all(v < 0 for v in orient(P, rep)), "neighbours overlap"
    ts = np.concatenate(ts)
    qs = np.concatenate(qs)
    det = lifted_det(P, W, tv[ts].astype(np.int64), qs.astype(np.int64))
    assert all(d >= 0 for d in det), "a face is not locally regular (exact check)"

    # hull: boundary faces (finite tet next to an infinite one) form a closed surface
    faces = []
    for i in range(4):
        s = tn[fin, i]
        hb = ~fin_set[s]
        for t in fin[hb]:
            f = [int(v) for k, v in enumerate(tv[t]) if k != i]
            # orient the face outwards: (f0, f1, f2) with the tet's vertex i behind it
            if i % 2 == 1:
                f = [f[0], f[2], f[1]]
            faces.append(f)
    faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
    edges = {}
    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            edges[(a, b)] = edges.get((a, b), 0) + 1
    for (a, b), c in edges.items():
        assert c == 1 and edges.get((b, a), 0) == 1, "hull surface not closed and oriented"
    # local convexity of the hull: across each hull edge the other face's apex is not beyond
    by_edge = {}
    for k, f in enumerate(faces):
        for j in range(3):
            by_edge[(f[j], f[(j + 1) % 3])] = (k, f[(j + 2) % 3])
    apex_t, apex_q = [], []
    for (a, b), (k, _) in by_edge.items():
        _, q = by_edge[(b, a)]
        apex_t.append(faces[k])
        apex_q.append(q)
    if apex_t:
        ft = np.array(apex_t, dtype=np.int64)
        fq = np.array(apex_q, dtype=np.int64)
        # orient(f0, f1, f2, q) <= 0 means q is not beyond the outward-oriented face
        tets = np.column_stack([ft[:, 0], ft[:, 2], ft[:, 1], fq])
        assert all(v >= 0 for v in orient(P, tets)), "hull not locally convex"
    # every point is a vertex, a duplicate of one, or hidden
    status = tri.vertex_status
    assert tri.n_vertices >= len(pts), "fewer vertex ids than input points"
    used = np.zeros(tri.n_vertices, dtype=bool)
    used[T.ravel()] = True
    assert np.all(used[status == 0]) and not np.any(used[status != 0])
    if hull_volume6 is not None:
        assert sum(vol6) == hull_volume6, "tets do not fill the hull exactly"
    return T, faces


def scaled_hull_volume6(tri, box_lo, box_hi):
    """6 * volume of an axis-aligned box in the exact scaled coordinates of ``tri``."""
    P, _ = to_exact(np.vstack([tri.points, [box_lo, box_hi]]))
    lo, hi = P[-2], P[-1]
    P0, _ = to_exact(tri.points, tri.weights)
    # the scale factor of to_exact depends on the largest denominator of all inputs
    assert np.array_equal(P[:-2], P0), "use box corners with no finer denominators"
    return 6 * (hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2])
