"""Numba kernels that start a triangulation: the first affinely independent points and the
first tet with its four infinite neighbours (state layout as in :mod:`imgmesh.delaunay._insert`).

Vertex removal (:mod:`imgmesh.delaunay._remove`) starts the small triangulations of a hole with
them inside compiled code; a :class:`~imgmesh.delaunay.Triangulation` starts itself with their
numpy forms (``triangulation._first_simplex`` and ``_build_simplex``: the same positions, slots
and links), so that a first run compiles neither these two kernels nor the exact 2-D predicate
just to place four points; only a degenerate input whose first
``triangulation.FIRST_SIMPLEX_WINDOW`` candidates are all collinear or coplanar is searched by
:func:`find_simplex` (``tests/test_delaunay.py`` checks that both forms agree)."""
from __future__ import annotations

import numpy as np
from numba import njit

from ._insert import INF, M_LAST, M_NALIVE, V_IN, alloc_tet
from ._predicates import orient2d_exact, orient3d


@njit(cache=True)
def find_simplex(pts, cand):
    """Positions ``(i0, i1, i2, i3)`` in ``cand`` of four affinely independent points (the first
    ones in ``cand`` order), or ``-1`` entries if the points are degenerate."""
    n = cand.shape[0]
    res = np.full(4, -1, dtype=np.int64)
    if n == 0:
        return res
    a = cand[0]
    res[0] = 0
    i1 = -1
    for i in range(1, n):
        b = cand[i]
        if pts[b, 0] != pts[a, 0] or pts[b, 1] != pts[a, 1] or pts[b, 2] != pts[a, 2]:
            i1 = i
            break
    if i1 < 0:
        return res
    res[1] = i1
    b = cand[i1]
    i2 = -1
    for i in range(i1 + 1, n):
        c = cand[i]
        if (orient2d_exact(pts[a, 0], pts[a, 1], pts[b, 0], pts[b, 1], pts[c, 0], pts[c, 1]) != 0
                or orient2d_exact(pts[a, 1], pts[a, 2], pts[b, 1], pts[b, 2],
                                  pts[c, 1], pts[c, 2]) != 0
                or orient2d_exact(pts[a, 0], pts[a, 2], pts[b, 0], pts[b, 2],
                                  pts[c, 0], pts[c, 2]) != 0):
            i2 = i
            break
    if i2 < 0:
        return res
    res[2] = i2
    c = cand[i2]
    for i in range(i2 + 1, n):
        d = cand[i]
        if orient3d(pts[a, 0], pts[a, 1], pts[a, 2], pts[b, 0], pts[b, 1], pts[b, 2],
                    pts[c, 0], pts[c, 1], pts[c, 2], pts[d, 0], pts[d, 1], pts[d, 2]) != 0:
            res[3] = i
            break
    return res


@njit(cache=True, no_cpython_wrapper=True)
def link_brute(tv, tn, tets):
    """Set the neighbours among the tetrahedra ``tets`` by comparing faces (small sets only)."""
    m = tets.shape[0]
    for x in range(m):
        t = tets[x]
        for i in range(4):
            for y in range(m):
                s = tets[y]
                if s == t:
                    continue
                # face of t opposite i shared with s?
                shared = 0
                for k in range(4):
                    if k == i:
                        continue
                    for l in range(4):
                        if tv[s, l] == tv[t, k]:
                            shared += 1
                            break
                if shared == 3:
                    tn[t, i] = s
                    break


@njit(cache=True)
def make_simplex(pts, vstat, vtet, tv, tn, alive, meta, a, b, c, d):
    """Build the first tetrahedron on vertices ``a, b, c, d`` (affinely independent) and its four
    infinite neighbours."""
    if orient3d(pts[a, 0], pts[a, 1], pts[a, 2], pts[b, 0], pts[b, 1], pts[b, 2],
                pts[c, 0], pts[c, 1], pts[c, 2], pts[d, 0], pts[d, 1], pts[d, 2]) < 0:
        c, d = d, c
    tets = np.empty(5, dtype=np.int64)
    for i in range(5):
        tets[i] = alloc_tet(tn, alive, meta)
    t0 = tets[0]
    tv[t0, 0] = a
    tv[t0, 1] = b
    tv[t0, 2] = c
    tv[t0, 3] = d
    for j in range(4):
        t = tets[j + 1]
        for i in range(4):
            tv[t, i] = tv[t0, i]
        tv[t, j] = INF
        # flip the orientation: swap the first two positions other than j
        p0 = 0 if j != 0 else 1
        p1 = p0 + 1
        if p1 == j:
            p1 += 1
        tmp = tv[t, p0]
        tv[t, p0] = tv[t, p1]
        tv[t, p1] = tmp
    link_brute(tv, tn, tets)
    for u in (a, b, c, d):
        vtet[u] = t0
        vstat[u] = V_IN
    meta[M_LAST] = t0
    meta[M_NALIVE] = 5
