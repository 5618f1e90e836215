"""Numba kernel of vertex removal from the regular triangulation.

The star of the vertex ``v`` (all tets incident to it, infinite ones included) is a ball whose
boundary is the link of ``v``.  After removal the hole is filled by tets of the regular
triangulation of the remaining points; every such tet, and every face of the link, is also a
simplex of the regular triangulation of the *link vertices alone* (a lower-hull facet of a lifted
point set stays a lower-hull facet of any subset holding its vertices; the same holds for hull
faces).  So we triangulate the link vertices in a small separate triangulation with the same
kernels, local ids sorted like the global ids so that the symbolic perturbation (vertex-index
order) is the same, find the link faces in it, and copy the tets on the inner side of the link.
This is the approach of Devillers & Teillaud (*Perturbations and vertex removal in a 3D Delaunay
triangulation*, SODA 2003).  When the link vertices are coplanar (only possible for some hull
vertices) the caller rebuilds instead.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._insert import (
    INF,
    M_LAST,
    M_NCAV,
    M_NALIVE,
    M_NHIDDEN,
    M_NNEW,
    M_WEIGHTED,
    R_NEED_TETS,
    R_NEED_WORK,
    V_HIDDEN,
    V_IN,
    V_REMOVED,
    alloc_tet,
    free_slots,
    insert_many,
    new_meta,
    release_tet,
    tet_stamp,
)
from ._simplex import find_simplex, make_simplex

RM_OK = 0
RM_DEGENERATE = 3  # caller must rebuild from scratch
RM_NOT_VERTEX = 4


@njit(cache=True, no_cpython_wrapper=True)
def _grow_tets(tv, tn, alive, mark):
    cap = tv.shape[0]
    tv2 = np.full((2 * cap, 4), -2, dtype=np.int32)
    tn2 = np.full((2 * cap, 4), -1, dtype=np.int32)
    alive2 = np.zeros(2 * cap, dtype=np.bool_)
    mark2 = np.zeros(2 * cap, dtype=np.int32)
    tv2[:cap] = tv
    tn2[:cap] = tn
    alive2[:cap] = alive
    mark2[:cap] = mark
    return tv2, tn2, alive2, mark2


@njit(cache=True, no_cpython_wrapper=True)
def _work(w):
    h = 16
    while h < 8 * w + 32:
        h *= 2
    return (np.zeros(w, dtype=np.int32), np.zeros(2 * w + 8, dtype=np.int32),
            np.zeros(2 * w + 8, dtype=np.int32), np.zeros(h, dtype=np.int64),
            np.zeros(h, dtype=np.int32), np.zeros(h, dtype=np.int64))


@njit(cache=True, no_cpython_wrapper=True)
def triangulate_small(pts, wts, rank, weighted):
    """Regular triangulation of a few points inserted in index order.

    Returns ``(ok, tv, tn, alive, meta, vstat)``; ``ok`` is False when the points are coplanar
    or some point did not become a vertex.
    """
    n = pts.shape[0]
    vstat = np.full(n, V_REMOVED, dtype=np.int8)
    vtet = np.full(n, -1, dtype=np.int32)
    vmark = np.zeros(n, dtype=np.int64)
    cap = 8 * n + 64
    tv = np.full((cap, 4), -2, dtype=np.int32)
    tn = np.full((cap, 4), -1, dtype=np.int32)
    alive = np.zeros(cap, dtype=np.bool_)
    mark = np.zeros(cap, dtype=np.int32)
    meta = new_meta()
    meta[M_WEIGHTED] = weighted
    cand = np.arange(n)
    sel = find_simplex(pts, cand)
    if sel[3] < 0:
        return False, tv, tn, alive, meta, vstat
    make_simplex(pts, vstat, vtet, tv, tn, alive, meta, sel[0], sel[1], sel[2], sel[3])
    rest = np.empty(n - 4, dtype=np.int64)
    k = 0
    for i in range(n):
        if i != sel[0] and i != sel[1] and i != sel[2] and i != sel[3]:
            rest[k] = i
            k += 1
    out = rest.copy()
    no_log = np.zeros(0, dtype=np.int32)  # the small rebuild logs nothing
    # int64 values, not the literals 64 and 0: one compilation of _work and insert_many
    w = np.int64(64)
    cav, bnd, newt, hkey, hval, hstamp = _work(w)
    start = np.int64(0)
    while start < rest.shape[0]:
        start, code = insert_many(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, meta,
                                  cav, bnd, newt, hkey, hval, hstamp, rest, start, out, no_log,
                                  np.zeros(0, np.int64), np.zeros(0, np.int8), np.int64(-1), np.int64(0), 0.0,
                                  np.zeros(0, np.bool_))
        if code == R_NEED_TETS:
            tv, tn, alive, mark = _grow_tets(tv, tn, alive, mark)
        elif code == R_NEED_WORK:
            w *= 2
            cav, bnd, newt, hkey, hval, hstamp = _work(w)
    for i in range(n):
        if vstat[i] != V_IN:
            return False, tv, tn, alive, meta, vstat
    return True, tv, tn, alive, meta, vstat


@njit(cache=True, no_cpython_wrapper=True)
def _parity(x, y):
    """+1 if tuple ``x`` is an even permutation of ``y`` (same elements), -1 if odd."""
    perm = np.empty(4, dtype=np.int64)
    for i in range(4):
        for j in range(4):
            if y[j] == x[i]:
                perm[i] = j
    sign = 1
    for i in range(4):
        for j in range(i + 1, 4):
            if perm[i] > perm[j]:
                sign = -sign
    return sign


@njit(cache=True, no_cpython_wrapper=True)
def _sort3(a, b, c):
    """``a, b, c`` in ascending order."""
    if a > b:
        a, b = b, a
    if b > c:
        b, c = c, b
    if a > b:
        a, b = b, a
    return a, b, c


@njit(cache=True, no_cpython_wrapper=True)
def _triangle_key(a, b, c, kk):
    """Key of the triangle of local vertices ``a, b, c`` (``< kk``), in any order."""
    a, b, c = _sort3(a, b, c)
    return (a * kk + b) * kk + c


@njit(cache=True, no_cpython_wrapper=True)
def _face_slot(key, mask):
    """First slot of ``key`` in a table of ``mask + 1`` (a power of two) slots."""
    return ((key * 0x9E3779B1) ^ (key >> 29)) & mask


@njit(cache=True)
def remove_vertex(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, meta, cav, newt, v, box):
    """Remove vertex ``v``.  Returns a code: ``RM_OK``, ``R_NEED_TETS`` / ``R_NEED_WORK`` (grow
    and retry; nothing changed), ``RM_DEGENERATE`` (rebuild; nothing changed) or
    ``RM_NOT_VERTEX``.  On success ``box[:6]`` is the bounding box of the old star (where hidden
    points may reappear) and ``newt[:meta[M_NNEW]]`` the new tets."""
    if vstat[v] != V_IN:
        return RM_NOT_VERTEX
    # 1. star of v
    stamp, ls = tet_stamp(meta, mark)
    t0 = vtet[v]
    cav[0] = t0
    mark[t0] = ls
    ns = 1
    i = 0
    while i < ns:
        t = cav[i]
        i += 1
        for j in range(4):
            if tv[t, j] == v:
                continue
            s = tn[t, j]
            if mark[s] == ls:
                continue
            # s is incident to v iff it contains v
            inc = False
            for k in range(4):
                if tv[s, k] == v:
                    inc = True
            if not inc:
                continue
            mark[s] = ls
            if ns >= cav.shape[0]:
                return R_NEED_WORK
            cav[ns] = s
            ns += 1
    # 2. link vertices (global ids, sorted)
    nl = 0
    lk = np.empty(3 * ns + 4, dtype=np.int64)
    for q in range(ns):
        t = cav[q]
        for j in range(4):
            u = tv[t, j]
            if u >= 0 and u != v and vmark[u] != stamp:
                vmark[u] = stamp
                lk[nl] = u
                nl += 1
    lk = np.sort(lk[:nl])
    if nl < 4:
        return RM_DEGENERATE
    lp = np.empty((nl, 3), np.float64)
    lw = np.empty(nl, np.float64)
    lrank = np.empty(nl, dtype=np.int64)
    for a in range(nl):
        u = lk[a]
        lrank[a] = rank[u]
        lp[a, 0] = pts[u, 0]
        lp[a, 1] = pts[u, 1]
        lp[a, 2] = pts[u, 2]
        lw[a] = wts[u]
    ok, stv, stn, salive, smeta, svstat = triangulate_small(lp, lw, lrank, meta[M_WEIGHTED])
    if not ok:
        return RM_DEGENERATE
    sused = smeta[0]
    # 3. faces of the small triangulation, keyed by their sorted local vertex triple, in an
    # open-addressing table (each face is there twice, once per tet; sorting the keys instead
    # took 60% of a removal)
    kk = nl + 1
    mask = 15
    while mask + 1 < 8 * sused:
        mask = 2 * mask + 1
    hkeys = np.full(mask + 1, -1, dtype=np.int64)
    hcode = np.empty(mask + 1, dtype=np.int64)
    tri3 = np.empty(3, dtype=np.int64)
    for t in range(sused):
        if not salive[t]:
            continue
        for f in range(4):
            m = 0
            for j in range(4):
                if j != f:
                    u = stv[t, j]
                    tri3[m] = nl if u < 0 else u
                    m += 1
            key = _triangle_key(tri3[0], tri3[1], tri3[2], kk)
            h = _face_slot(key, mask)
            while hkeys[h] >= 0:
                h = (h + 1) & mask
            hkeys[h] = key
            hcode[h] = 4 * t + f
    # 4. match every link face to the small tet on v's side
    bout = np.full(4 * sused, -1, dtype=np.int64)  # outside big tet across (T, f)
    bstar = np.full(4 * sused, -1, dtype=np.int64)  # big star tet of that face
    inside = np.zeros(sused, dtype=np.bool_)
    queue = np.empty(sused, dtype=np.int64)
    nq = 0
    x = np.empty(4, dtype=np.int64)
    y = np.empty(4, dtype=np.int64)
    for q in range(ns):
        s = cav[q]
        iv = -1
        for j in range(4):
            if tv[s, j] == v:
                iv = j
        m = 0
        for j in range(4):
            u = tv[s, j]
            if u < 0:
                x[j] = -1
            elif u == v:
                x[j] = -3
            else:
                x[j] = np.searchsorted(lk, u)
            if j != iv:
                tri3[m] = nl if x[j] < 0 else x[j]
                m += 1
        key = _triangle_key(tri3[0], tri3[1], tri3[2], kk)
        h = _face_slot(key, mask)
        found = False
        while hkeys[h] >= 0:
            if hkeys[h] != key:
                h = (h + 1) & mask
                continue
            c = hcode[h]
            tt = c >> 2
            f = c & 3
            x[iv] = stv[tt, f]
            for j in range(4):
                y[j] = stv[tt, j]
            if _parity(x, y) > 0:
                if bout[c] >= 0:
                    return RM_DEGENERATE
                bout[c] = tn[s, iv]
                bstar[c] = s
                if not inside[tt]:
                    inside[tt] = True
                    queue[nq] = tt
                    nq += 1
                found = True
                break
            h = (h + 1) & mask
        x[iv] = -3
        if not found:
            return RM_DEGENERATE
    # 5. flood the inside of the link
    qi = 0
    while qi < nq:
        tt = queue[qi]
        qi += 1
        for f in range(4):
            if bout[4 * tt + f] >= 0:
                continue
            nb = stn[tt, f]
            if not inside[nb]:
                inside[nb] = True
                if nq >= sused:
                    return RM_DEGENERATE
                queue[nq] = nb
                nq += 1
    if free_slots(tv, meta) < nq:
        return R_NEED_TETS
    if newt.shape[0] < nq:
        return R_NEED_WORK
    # 6. copy the inside tets
    smap = np.full(sused, -1, dtype=np.int64)
    for a in range(nq):
        tt = queue[a]
        nt = alloc_tet(tn, alive, meta)
        smap[tt] = nt
        newt[a] = nt
        for j in range(4):
            u = stv[tt, j]
            tv[nt, j] = INF if u < 0 else lk[u]
    for a in range(nq):
        tt = queue[a]
        nt = smap[tt]
        for f in range(4):
            c = 4 * tt + f
            if bout[c] >= 0:
                o = bout[c]
                s = bstar[c]
                tn[nt, f] = o
                for k in range(4):
                    if tn[o, k] == s:
                        tn[o, k] = nt
                        break
            else:
                tn[nt, f] = smap[stn[tt, f]]
        for j in range(4):
            u = tv[nt, j]
            if u >= 0:
                vtet[u] = nt
    # 7. bounding box of the old star, then release it
    for d in range(3):
        box[d] = pts[v, d]
        box[3 + d] = pts[v, d]
    for a in range(nl):
        for d in range(3):
            box[d] = min(box[d], lp[a, d])
            box[3 + d] = max(box[3 + d], lp[a, d])
    for q in range(ns):
        release_tet(tn, alive, meta, cav[q])
    vstat[v] = V_REMOVED
    vtet[v] = -1
    meta[M_NALIVE] += nq - ns
    meta[M_LAST] = newt[0]
    meta[M_NNEW] = nq
    return RM_OK


@njit(cache=True)
def hidden_in_box(pts, vstat, nv, box):
    """Hidden vertices whose point lies in ``box`` (lo, hi); their status is reset to pending so
    that they can be inserted again."""
    out = np.empty(nv, dtype=np.int64)
    n = 0
    for u in range(nv):
        if vstat[u] == V_HIDDEN:
            p0 = pts[u, 0]
            p1 = pts[u, 1]
            p2 = pts[u, 2]
            if (box[0] <= p0 <= box[3] and box[1] <= p1 <= box[4] and box[2] <= p2 <= box[5]):
                out[n] = u
                n += 1
    return out[:n]


@njit(cache=True)
def forget_hidden(vstat, meta, ids, new_status):
    """Mark hidden vertices ``ids`` as ``new_status`` before re-insertion or removal."""
    for u in ids:
        if vstat[u] == V_HIDDEN:
            meta[M_NHIDDEN] -= 1
        vstat[u] = new_status


@njit(cache=True, no_cpython_wrapper=True)
def _triple_slot(a, b, c, mask):
    """First slot of the sorted vertex triple ``a <= b <= c`` in a table of ``mask + 1`` slots."""
    h = (a * 0x9E3779B1) ^ (b * 0x85EBCA77) ^ (c * 0xC2B2AE3D)
    return (h ^ (h >> 29)) & mask


@njit(cache=True, no_cpython_wrapper=True)
def _put(table, used, h, x, y, z, kind, t, i):
    """Fill the free slot ``h`` of :func:`refill_region`'s face table."""
    used[h] = True
    table[h, 0] = x
    table[h, 1] = y
    table[h, 2] = z
    table[h, 3] = kind
    table[h, 4] = t
    table[h, 5] = i


@njit(cache=True)
def refill_region(vtet, tv, tn, alive, mark, meta, region, quads, rows):
    """Replace the live tets ``region`` (R,) by the tets ``quads`` (Q, 4) that filled the same
    region before them (both triangulate one polyhedron with the same boundary faces): the
    inverse of a change such as a vertex move, without any predicate.

    ``quads`` rows are as they were (vertex order, so orientation, kept). Every face of a quad
    must be either a face of exactly one other quad or a boundary face of the region (a face of
    a region tet whose neighbour is outside it); every boundary face must be a face of one quad.

    Returns ``RM_OK`` with the new rows of the quads in ``rows[:Q]``, ``R_NEED_TETS`` (grow and
    retry) or ``RM_DEGENERATE`` when the faces do not match (nothing changed in either case).
    """
    nr = region.shape[0]
    nq = quads.shape[0]
    if free_slots(tv, meta) + nr < nq:
        return R_NEED_TETS
    stamp, ls = tet_stamp(meta, mark)
    for a in range(nr):
        mark[region[a]] = ls
    mask = 15
    while mask + 1 < 2 * (4 * nr + 4 * nq):
        mask = 2 * mask + 1
    # an entry (a row of ``table``: the sorted triple, then 1, outer tet, its index towards the
    # region, for a boundary face, matched by a quad face; 0, quad, face for a quad face still
    # unmatched)
    table = np.empty((mask + 1, 6), np.int64)
    used = np.zeros(mask + 1, np.bool_)
    done = np.zeros(mask + 1, np.bool_)
    nbound = 0
    for a in range(nr):
        t = region[a]
        for f in range(4):
            n = tn[t, f]
            if mark[n] == ls:
                continue
            j = -1
            for i in range(4):
                if tn[n, i] == t:
                    j = i
            if j < 0:
                return RM_DEGENERATE
            x, y, z = _sort3(tv[t, (f + 1) & 3], tv[t, (f + 2) & 3], tv[t, (f + 3) & 3])
            h = _triple_slot(x, y, z, mask)
            while used[h]:
                h = (h + 1) & mask
            _put(table, used, h, x, y, z, 1, n, j)
            nbound += 1
    # match the quads' faces (nothing written to the triangulation yet)
    link = np.empty((nq, 4), np.int64)  # >= 0: quad * 4 + face; < 0: -(slot + 1) of a boundary face
    matched = 0
    for q in range(nq):
        for f in range(4):
            x, y, z = _sort3(quads[q, (f + 1) & 3], quads[q, (f + 2) & 3], quads[q, (f + 3) & 3])
            h = _triple_slot(x, y, z, mask)
            found = -1
            while used[h]:
                if not done[h] and table[h, 0] == x and table[h, 1] == y and table[h, 2] == z:
                    found = h
                    break
                h = (h + 1) & mask
            if found >= 0:
                done[found] = True
                if table[found, 3] == 1:
                    link[q, f] = -(found + 1)
                    matched += 1
                else:
                    link[q, f] = table[found, 4] * 4 + table[found, 5]
                    link[table[found, 4], table[found, 5]] = q * 4 + f
                continue
            _put(table, used, h, x, y, z, 0, q, f)
            link[q, f] = -1  # until its twin comes
    if matched != nbound:
        return RM_DEGENERATE
    for h in range(mask + 1):
        if used[h] and not done[h]:
            return RM_DEGENERATE
    # write: the region's rows go back to the free list, the quads take rows
    for a in range(nr):
        release_tet(tn, alive, meta, region[a])
    for q in range(nq):
        t = alloc_tet(tn, alive, meta)
        rows[q] = t
        for j in range(4):
            tv[t, j] = quads[q, j]
    for q in range(nq):
        t = rows[q]
        for f in range(4):
            c = link[q, f]
            if c >= 0:
                tn[t, f] = rows[c >> 2]
            else:
                h = -c - 1
                n = table[h, 4]
                tn[t, f] = n
                tn[n, table[h, 5]] = t
        for j in range(4):
            u = tv[t, j]
            if u >= 0:
                vtet[u] = t
    meta[M_NALIVE] += nq - nr
    if nq > 0:
        meta[M_LAST] = rows[0]
    meta[M_NCAV] = 0
    meta[M_NNEW] = 0
    return RM_OK
