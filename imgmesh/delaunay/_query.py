"""Numba kernels answering queries on the triangulation state of :mod:`imgmesh.delaunay._insert`:
incident tets, finite tets, relabelling after a batch, and the validity check."""
from __future__ import annotations

import numpy as np
from numba import njit

from ._insert import (
    M_NALIVE,
    M_USED,
    V_HIDDEN,
    V_IN,
    in_conflict,
    inf_index,
    locate,
    orient_sub,
    tet_stamp,
)
from ._predicates import orient3d


# --------------------------------------------------------------------------------------------
@njit(cache=True)
def incident_tets(tv, tn, mark, meta, vtet, v, out):
    """Tetrahedra incident to vertex ``v`` (finite and infinite) into ``out``; returns the count,
    or ``-1`` if ``out`` is too small."""
    t0 = vtet[v]
    if t0 < 0:
        return 0
    stamp, ls = tet_stamp(meta, mark)
    out[0] = t0
    mark[t0] = ls
    n = 1
    i = 0
    while i < n:
        t = out[i]
        i += 1
        for j in range(4):
            if tv[t, j] == v:
                continue
            s = tn[t, j]
            if mark[s] == ls:
                continue
            mark[s] = ls
            if n >= out.shape[0]:
                return -1
            out[n] = s
            n += 1
    return n


@njit(cache=True)
def incident_tets_many(tv, tn, mark, meta, vtet, vs, out_v, out_t):
    """Tetrahedra incident to each vertex ``vs[k]`` (:func:`incident_tets`): pairs ``(k, tet)``
    into ``out_v``/``out_t``, vertex by vertex; returns the count, or ``-1`` if the outputs are
    too small."""
    n = 0
    for k in range(vs.shape[0]):
        c = incident_tets(tv, tn, mark, meta, vtet, vs[k], out_t[n:])
        if c < 0:
            return -1
        out_v[n:n + c] = k
        n += c
    return n


@njit(cache=True)
def relabel_tets(tv, meta, base, rank, ids, n_ids):
    """Replace every vertex id ``v >= base`` by ``rank[v]``: in tets ``ids[:n_ids]``, or in
    every used tet when ``n_ids < 0``."""
    n = meta[M_USED] if n_ids < 0 else n_ids
    for k in range(n):
        t = k if n_ids < 0 else ids[k]
        for i in range(4):
            v = tv[t, i]
            if v >= base:
                tv[t, i] = rank[v]


@njit(cache=True)
def distinct(ids, n, seen, alive_only, alive):
    """The distinct values of ``ids[:n]`` in the order they first occur (those with
    ``alive[t]`` when ``alive_only``); ``seen`` is a False scratch array over tet slots, left
    False. (Callers sort the result with numpy: numba's sort would be a few seconds more to
    compile on a first run.)"""
    out = np.empty(n, np.int64)
    k = 0
    for q in range(n):
        t = ids[q]
        if not seen[t] and (not alive_only or alive[t]):
            seen[t] = True
            out[k] = t
            k += 1
    for q in range(k):
        seen[out[q]] = False
    return out[:k]


@njit(cache=True)
def live_tets_with_vertex_from(tv, alive, meta, base):
    """Ids (ascending) of live tets with a vertex id ``>= base``: after insertions only, the
    tets created since vertex ``base`` was added (every new tet has a new vertex as apex)."""
    used = meta[M_USED]
    out = np.empty(used, np.int64)
    k = 0
    for t in range(used):
        if alive[t]:
            for i in range(4):
                if tv[t, i] >= base:
                    out[k] = t
                    k += 1
                    break
    return out[:k]


@njit(cache=True)
def finite_mask(tv, alive, used):
    m = np.zeros(used, dtype=np.bool_)
    for t in range(used):
        if alive[t] and tv[t, 0] >= 0 and tv[t, 1] >= 0 and tv[t, 2] >= 0 and tv[t, 3] >= 0:
            m[t] = True
    return m


@njit(cache=True)
def check_kernel(pts, wts, rank, vstat, vtet, tv, tn, alive, meta, nv):
    """Validity check.  Returns ``(code, tet, face)``; code 0 means valid.

    1 dead neighbour, 2 asymmetric adjacency, 3 mismatched shared face, 4 non-positive finite
    tet, 5 non-positive infinite tet (hull not convex-oriented), 6 face not locally regular,
    7 vertex_tet wrong, 8 live-count mismatch, 9 duplicate vertex in a tet.
    """
    used = meta[M_USED]
    nalive = 0
    for t in range(used):
        if not alive[t]:
            continue
        nalive += 1
        for i in range(4):
            for k in range(i + 1, 4):
                if tv[t, i] == tv[t, k]:
                    return 9, t, i
        k = inf_index(tv, t)
        if k < 0:
            a, b, c, d = tv[t, 0], tv[t, 1], tv[t, 2], tv[t, 3]
            if orient3d(pts[a, 0], pts[a, 1], pts[a, 2], pts[b, 0], pts[b, 1], pts[b, 2],
                        pts[c, 0], pts[c, 1], pts[c, 2], pts[d, 0], pts[d, 1], pts[d, 2]) <= 0:
                return 4, t, -1
        for i in range(4):
            s = tn[t, i]
            if s < 0 or s >= used or not alive[s]:
                return 1, t, i
            back = -1
            for j in range(4):
                if tn[s, j] == t:
                    back = j
            if back < 0:
                return 2, t, i
            # the shared face must have the same vertices
            for m in range(4):
                if m == i:
                    continue
                found = False
                for l in range(4):
                    if l != back and tv[s, l] == tv[t, m]:
                        found = True
                if not found:
                    return 3, t, i
            q = tv[s, back]
            if q < 0:
                continue
            if k >= 0 and i == k:
                # the finite tet behind the hull face lies on the inner side
                if orient_sub(pts, tv, t, k, pts[q, 0], pts[q, 1], pts[q, 2]) >= 0:
                    return 5, t, i
                continue
            if in_conflict(pts, wts, rank, tv, tn, t, pts[q, 0], pts[q, 1], pts[q, 2], wts[q],
                           rank[q]):
                if k >= 0:
                    return 5, t, i
                return 6, t, i
    if nalive != meta[M_NALIVE]:
        return 8, -1, -1
    for v in range(nv):
        if vstat[v] == V_IN:
            t = vtet[v]
            if t < 0 or t >= used or not alive[t]:
                return 7, v, -1
            ok = False
            for i in range(4):
                if tv[t, i] == v:
                    ok = True
            if not ok:
                return 7, v, -1
    return 0, -1, -1


@njit(cache=True)
def check_hidden(pts, wts, rank, vstat, tv, tn, alive, meta, nv):
    """First hidden vertex that is in conflict with the tet containing it (it should be a
    vertex), or -1."""
    for v in range(nv):
        if vstat[v] != V_HIDDEN:
            continue
        t = locate(pts, tv, tn, alive, meta, pts[v, 0], pts[v, 1], pts[v, 2], -1, np.int64(0), 0.0, np.int64(-1))
        if in_conflict(pts, wts, rank, tv, tn, t, pts[v, 0], pts[v, 1], pts[v, 2], wts[v],
                       rank[v]):
            return v
    return -1


@njit(cache=True)
def member(a, b):
    """``out[i] = a[i] in b`` for the short id arrays of one move (a linear scan: no sort)."""
    out = np.zeros(a.shape[0], dtype=np.bool_)
    for i in range(a.shape[0]):
        x = a[i]
        for j in range(b.shape[0]):
            if b[j] == x:
                out[i] = True
                break
    return out
