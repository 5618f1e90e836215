"""Numba kernels of the manifold repair (:mod:`imgmesh.topology`).

The mesh is fixed (``tets`` never change); only ``labels`` do. Label 0 is the outside: a face
with no neighbour tet, or whose neighbour has label 0, borders the outside. Face ``j`` of a tet
is the face opposite its local vertex ``j``.

The *defect* of a vertex ``v`` is read off its star alone. Every interface face containing ``v``
is an edge of the link of ``v`` (the two face vertices other than ``v``); for each patch (label
pair) those link edges form a graph whose connected components are the patch's fans around
``v``, and whose vertices of degree > 2 are the patch's non-manifold edges ``(v, w)``. The
defect is ``sum(fans - 1) + (number of non-manifold patch edges at v)``; the sum of the
defects over all vertices is zero exactly when every patch is an edge-manifold surface whose
faces form a single fan around each vertex. Relabelling a set ``S`` of tets changes the defect
of the vertices of ``S`` only, which makes the repair local.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

_MASK32 = np.int64(0xFFFFFFFF)


@njit(cache=True)
def star_table(tets, n_points):
    """CSR table of the cells around each vertex (counting sort).

    Parameters
    ----------
    tets : (M, k) int64
        Cells of ``k`` vertices each (tets, or triangles for surface stars).
    n_points : int

    Returns
    -------
    start : (N + 1,) int64
    tet_of : (k M,) int64
        ``tet_of[start[v]:start[v + 1]]`` are the cells containing ``v``, in increasing order.
    """
    m = tets.shape[0]
    k = tets.shape[1]
    start = np.zeros(n_points + 1, np.int64)
    for t in range(m):
        for j in range(k):
            start[tets[t, j] + 1] += 1
    for v in range(n_points):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    tet_of = np.empty(k * m, np.int64)
    for t in range(m):
        for j in range(k):
            v = tets[t, j]
            tet_of[fill[v]] = t
            fill[v] += 1
    return start, tet_of


@njit(cache=True)
def rows_touching(rows, mark):
    """Indices (ascending) of the rows of ``rows (M, k) int64`` with a vertex ``v`` where
    ``mark[v]`` is True: ``np.flatnonzero(mark[rows].any(axis=1))`` without the (M, k)
    temporary."""
    m = rows.shape[0]
    k = rows.shape[1]
    out = np.empty(m, np.int64)
    n = 0
    for r in range(m):
        for j in range(k):
            if mark[rows[r, j]]:
                out[n] = r
                n += 1
                break
    return out[:n].copy()


@njit(cache=True, no_cpython_wrapper=True)
def _face_slot(tets, t, j, mask):
    a = tets[t, (j + 1) % 4]
    b = tets[t, (j + 2) % 4]
    c = tets[t, (j + 3) % 4]
    lo = min(a, min(b, c))
    hi = max(a, max(b, c))
    mid = a + b + c - lo - hi
    # no product overflows for fewer than 1e11 vertices
    h = (lo * np.int64(73856093)) ^ (mid * np.int64(19349663)) ^ (hi * np.int64(83492791))
    h ^= h >> 17
    return h & mask, lo, mid, hi


@njit(cache=True)
def face_neighbours(tets):
    """Tet across each face, or -1 on the boundary (open-addressing hash of the faces).

    Parameters
    ----------
    tets : (M, 4) int64

    Returns
    -------
    (M, 4) int64: ``neigh[t, j]`` shares with ``t`` the face opposite local vertex ``j``.
    If a face lies in more than two tets (an invalid mesh), the later ones stay unmatched.
    """
    m = tets.shape[0]
    neigh = np.full((m, 4), -1, np.int64)
    size = 1
    while size < 8 * m:
        size *= 2
    mask = np.int64(size - 1)
    table = np.full(size, -1, np.int64)
    for t in range(m):
        for j in range(4):
            s, lo, mid, hi = _face_slot(tets, t, j, mask)
            while True:
                e = table[s]
                if e < 0:
                    table[s] = 4 * t + j
                    break
                u = e // 4
                i = e % 4
                if neigh[u, i] < 0:
                    _, lo2, mid2, hi2 = _face_slot(tets, u, i, mask)
                    if lo2 == lo and mid2 == mid and hi2 == hi:
                        neigh[u, i] = t
                        neigh[t, j] = u
                        break
                s = (s + 1) & mask
    return neigh


@njit(cache=True, no_cpython_wrapper=True)
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True)
def label_components(neigh, labels):
    """Face-connected components of equal non-zero label.

    Returns
    -------
    comp : (M,) int64
        Component id of each tet (dense, from 0), -1 for label 0.
    n_comp : int
    """
    m = labels.shape[0]
    parent = np.arange(m)
    for t in range(m):
        if labels[t] == 0:
            continue
        for j in range(4):
            n = neigh[t, j]
            if n > t and labels[n] == labels[t]:
                rt = _find(parent, t)
                rn = _find(parent, n)
                if rt != rn:
                    parent[rn] = rt
    comp = np.full(m, -1, np.int64)
    n_comp = 0
    for t in range(m):
        if labels[t] == 0:
            continue
        r = _find(parent, t)
        if comp[r] < 0:
            comp[r] = n_comp
            n_comp += 1
        comp[t] = comp[r]
    return comp, n_comp


@njit(cache=True, no_cpython_wrapper=True)
def _patch_key(a, b):
    lo = min(a, b)
    hi = max(a, b)
    return (np.int64(lo) << 32) | (np.int64(hi) & _MASK32)


@njit(cache=True, no_cpython_wrapper=True)
def _vertex_defect(v, tets, neigh, labels, start, tet_of, work):
    """Defect of vertex ``v`` (see the module notes).

    ``work`` is an (8, K) int64 buffer from :func:`work_buffer`, K >= 3 * (star size) + 3; the other
    ends ``w`` of the non-manifold patch edges ``(v, w)`` are left in ``work[7, :bad_edges]``.

    Returns
    -------
    (extra_fans, bad_places, bad_edges, bad_edges_up):
        ``sum(fans - 1)`` over patches, the number of patches with several fans, the number of
        non-manifold patch edges at ``v``, and of those whose other end is larger than ``v``.
    """
    ea = work[0]
    eb = work[1]
    ek = work[2]
    order = work[3]
    lv = work[4]
    parent = work[5]
    deg = work[6]
    badw = work[7]
    ne = 0
    for s in range(start[v], start[v + 1]):
        t = tet_of[s]
        lt = labels[t]
        for j in range(4):
            x = tets[t, j]
            if x == v:
                continue
            n = neigh[t, j]
            ln = labels[n] if n >= 0 else 0
            if ln == lt or (n >= 0 and n < t):
                continue
            a = -1
            b = -1
            for i in range(4):
                y = tets[t, i]
                if y != v and y != x:
                    if a < 0:
                        a = y
                    else:
                        b = y
            ea[ne] = a
            eb[ne] = b
            ek[ne] = _patch_key(lt, ln)
            ne += 1
    for i in range(ne):
        order[i] = i
    for i in range(1, ne):
        x = order[i]
        k = i - 1
        while k >= 0 and ek[order[k]] > ek[x]:
            order[k + 1] = order[k]
            k -= 1
        order[k + 1] = x
    extra = 0
    places = 0
    bad = 0
    bad_up = 0
    i = 0
    while i < ne:
        k = i
        while k < ne and ek[order[k]] == ek[order[i]]:
            k += 1
        nl = 0
        for q in range(i, k):
            e = order[q]
            for end in range(2):
                w = ea[e] if end == 0 else eb[e]
                found = -1
                for r in range(nl):
                    if lv[r] == w:
                        found = r
                        break
                if found < 0:
                    lv[nl] = w
                    parent[nl] = nl
                    deg[nl] = 0
                    found = nl
                    nl += 1
                deg[found] += 1
                if end == 0:
                    ra = found
                else:
                    rb = found
            ra = _find(parent, ra)
            rb = _find(parent, rb)
            if ra != rb:
                parent[rb] = ra
        fans = 0
        for r in range(nl):
            if parent[r] == r:
                fans += 1
            if deg[r] > 2:
                badw[bad] = lv[r]
                bad += 1
                if lv[r] > v:
                    bad_up += 1
        if fans > 1:
            extra += fans - 1
            places += 1
        i = k
    return extra, places, bad, bad_up


@njit(cache=True, no_cpython_wrapper=True)
def _largest_star(start):
    big = 0
    for v in range(start.shape[0] - 1):
        big = max(big, start[v + 1] - start[v])
    return big


@njit(cache=True, no_cpython_wrapper=True)
def _work_width(start):
    return 3 * _largest_star(start) + 3


@njit(cache=True)
def work_buffer(start):
    """Scratch rows for reading the stars of the table ``start`` (:func:`_vertex_defect`)."""
    return np.empty((8, _work_width(start)), np.int64)


@njit(cache=True)
def on_interface(tets, neigh, labels, n_points):
    """Vertices of at least one interface face (the only ones that can have a defect)."""
    mark = np.zeros(n_points, np.bool_)
    for t in range(tets.shape[0]):
        lt = labels[t]
        for j in range(4):
            n = neigh[t, j]
            ln = labels[n] if n >= 0 else 0
            if ln != lt:
                for i in range(4):
                    if i != j:
                        mark[tets[t, i]] = True
    return mark


def vertex_defects(tets, neigh, labels, start, tet_of):
    """Defect figures of every vertex.

    Returns
    -------
    (N, 4) int64: per vertex ``(extra_fans, bad_places, bad_edges, bad_edges_up)`` as in the
    module notes; ``[:, 1].sum()`` is the number of non-fan (vertex, patch) places and
    ``[:, 3].sum()`` the number of non-manifold patch edges.
    """
    n = start.shape[0] - 1
    out = np.zeros((n, 4), np.int64)
    # (a Python call of the loop the parallel form runs by blocks: one compiled kernel for both)
    defects_range(0, n, on_interface(tets, neigh, labels, n), tets, neigh, labels, start, tet_of, work_buffer(start),
                  out)
    return out


@njit(cache=True)
def defects_range(v0, v1, mark, tets, neigh, labels, start, tet_of, work, out):
    """The figures of vertices ``v0 .. v1 - 1`` with ``mark`` (on an interface) into ``out``
    (:func:`vertex_defects`)."""
    for v in range(v0, v1):
        if not mark[v]:
            continue
        r = _vertex_defect(v, tets, neigh, labels, start, tet_of, work)
        out[v, 0] = r[0]
        out[v, 1] = r[1]
        out[v, 2] = r[2]
        out[v, 3] = r[3]


#: Vertices per block of :func:`vertex_defects_parallel`.
DEFECT_BLOCK = 4096


@njit(cache=True, parallel=True)
def vertex_defects_parallel(tets, neigh, labels, start, tet_of):
    """:func:`vertex_defects` on blocks of vertices in parallel (identical figures: each vertex's
    are read off its star alone, with a work buffer per block)."""
    n = start.shape[0] - 1
    out = np.zeros((n, 4), np.int64)
    width = _work_width(start)
    mark = on_interface(tets, neigh, labels, n)
    for b in prange((n + DEFECT_BLOCK - 1) // DEFECT_BLOCK):
        defects_range(b * DEFECT_BLOCK, min(n, (b + 1) * DEFECT_BLOCK), mark, tets, neigh, labels, start, tet_of,
                      np.empty((8, width), np.int64), out)
    return out


@njit(cache=True, no_cpython_wrapper=True)
def _defect_sum(verts, nv, mesh, labels, work):
    tets, neigh, start, tet_of = mesh[0], mesh[1], mesh[2], mesh[3]
    total = 0
    for q in range(nv):
        r = _vertex_defect(verts[q], tets, neigh, labels, start, tet_of, work)
        total += r[0] + r[2]
    return total


@njit(cache=True, no_cpython_wrapper=True)
def _piece_vertices(piece, n_piece, tets, vmark, verts):
    """Distinct vertices of the tets ``piece[:n_piece]`` into ``verts``; returns their number."""
    nv = 0
    for q in range(n_piece):
        t = piece[q]
        for j in range(4):
            u = tets[t, j]
            if not vmark[u]:
                vmark[u] = True
                verts[nv] = u
                nv += 1
    for q in range(nv):
        vmark[verts[q]] = False
    return nv


@njit(cache=True, no_cpython_wrapper=True)
def _protected(piece, n_piece, labels, orig, comp, comp_left):
    """Whether relabelling ``piece`` would take the last tets of an input component that
    still carry its label."""
    hit = False
    for q in range(n_piece):
        t = piece[q]
        if labels[t] == orig[t] and comp[t] >= 0:
            comp_left[comp[t]] -= 1
            if comp_left[comp[t]] == 0:
                hit = True
    for q in range(n_piece):
        t = piece[q]
        if labels[t] == orig[t] and comp[t] >= 0:
            comp_left[comp[t]] += 1
    return hit


# A move is kept as (score, target, size, delta) in a float64 row, target < 0 for none, and
# its tets in a row of an int64 array.
# mesh = (tets, neigh, start, tet_of, volumes, orig, comp, growable): fixed arrays
# state = (labels, phi, comp_left, defects): labels, defect per vertex, tets left per input
#   component, the (N, 4) figures of vertex_defects (kept up to date by _apply). phi is
#   defects[:, 0] + defects[:, 2], kept as its own array for the moves' hot loops (reading it
#   from the rows instead made the 1 mm head's repair 2-10% slower)
# scratch = (work, vmark, tmark, pmark, verts, piece, saved): buffers, marks all clear between
#   calls (vmark, pmark False; tmark -1)
# sel = (best, best_piece, pool, pool_tets): the best improving move, and the best few
#   non-improving ones (when collecting them) as first steps of a compound move
POOL_DELTA = 2

# Non-literal constants for kernel calls: a literal argument (``-1``, ``False``, a counter that
# starts at 0) makes numba compile the callee once more for that literal type.
_NONE = np.int64(-1)
_ONE = np.int64(1)
_NO = np.bool_(False)
_YES = np.bool_(True)


@njit(cache=True, no_cpython_wrapper=True)
def _better(score, delta, row):
    return row[1] < -0.5 or score < row[0] or (score == row[0] and delta < row[3])


@njit(cache=True, no_cpython_wrapper=True)
def _consider(piece, n_piece, target, mesh, state, scratch, sel, score_mode, collect):
    """Evaluate relabelling the tets ``piece[:n_piece]`` to ``target``, or (``target`` < 0; the
    piece then has one label) to each label the piece borders, the outside only when no other
    label improves. Keeps the best move that lowers the total defect in ``sel``; with
    ``collect``, also the best few that raise it by at most ``POOL_DELTA``.

    The score is the relabelled volume (``score_mode`` 0) or the volume per unit of defect
    removed (1); ties go to the larger decrease.
    """
    tets, neigh, volumes, orig, comp, growable = mesh[0], mesh[1], mesh[4], mesh[5], mesh[6], mesh[7]
    labels, phi, comp_left = state[0], state[1], state[2]
    work, vmark, pmark, verts, saved = scratch[0], scratch[1], scratch[3], scratch[4], scratch[6]
    best, best_piece, pool, pool_tets = sel
    if n_piece == 0 or _protected(piece, n_piece, labels, orig, comp, comp_left):
        return
    vol = 0.0
    for q in range(n_piece):
        t = piece[q]
        if labels[t] == 0 and not growable[t]:
            return
        vol += volumes[t]
        saved[q] = labels[t]
    if target >= 0:
        tg = np.full(1, target, np.int64)
    else:
        a = labels[piece[0]]
        for q in range(n_piece):
            pmark[piece[q]] = True
        buf = np.empty(4 * n_piece, np.int64)
        nt = 0
        for q in range(n_piece):
            t = piece[q]
            for j in range(4):
                n = neigh[t, j]
                if n >= 0 and pmark[n]:
                    continue
                c = labels[n] if n >= 0 else 0
                if c == a:
                    continue
                dup = False
                for r in range(nt):
                    if buf[r] == c:
                        dup = True
                        break
                if not dup:
                    buf[nt] = c
                    nt += 1
        for q in range(n_piece):
            pmark[piece[q]] = False
        tg = buf[:nt]
    nv = _piece_vertices(piece, n_piece, tets, vmark, verts)
    before = 0
    for q in range(nv):
        before += phi[verts[q]]
    for zero_pass in range(2):
        improved = False
        for r in range(tg.shape[0]):
            c = tg[r]
            if (c == 0) != (zero_pass == 1):
                continue
            for q in range(n_piece):
                labels[piece[q]] = c
            after = _defect_sum(verts, nv, mesh, labels, work)
            for q in range(n_piece):
                labels[piece[q]] = saved[q]
            delta = after - before
            if delta >= 0:
                if collect and delta <= POOL_DELTA:
                    worst = 0
                    for s in range(pool.shape[0]):
                        if pool[s, 1] < -0.5:
                            worst = s
                            break
                        if (pool[s, 3] > pool[worst, 3]
                                or (pool[s, 3] == pool[worst, 3] and pool[s, 0] > pool[worst, 0])):
                            worst = s
                    row = pool[worst]
                    if (row[1] < -0.5 or delta < row[3]
                            or (delta == row[3] and vol < row[0])):
                        row[0] = vol
                        row[1] = c
                        row[2] = n_piece
                        row[3] = delta
                        for q in range(n_piece):
                            pool_tets[worst, q] = piece[q]
                continue
            improved = True
            score = vol if score_mode == 0 else vol / (-delta)
            if _better(float(score), float(delta), best):
                best[0] = score
                best[1] = c
                best[2] = n_piece
                best[3] = delta
                for q in range(n_piece):
                    best_piece[q] = piece[q]
        if improved:
            break


@njit(cache=True, no_cpython_wrapper=True)
def _best_move(v, mesh, state, scratch, sel, score_mode, collect):
    """Find the best move at ``v`` (see :mod:`imgmesh.topology`): a run of equal label around
    a non-manifold edge at ``v``, a face-connected piece of equal label of the star, or a
    bridge joining two pieces of one label. Returns the target label, -1 when no move lowers
    the total defect; the move is ``sel[0]`` and its tets ``sel[1][:sel[0][2]]``."""
    tets, neigh, start, tet_of, growable = mesh[0], mesh[1], mesh[2], mesh[3], mesh[7]
    labels = state[0]
    work, tmark, piece = scratch[0], scratch[2], scratch[5]
    best = sel[0]
    s0 = start[v]
    k = start[v + 1] - s0
    best[0] = 0.0
    best[1] = -1.0
    best[2] = 0.0
    best[3] = 0.0
    r = _vertex_defect(v, tets, neigh, labels, start, tet_of, work)
    nbad = r[2]
    bad = work[7, :nbad].copy()
    star = tet_of[s0:s0 + k]
    for q in range(k):
        tmark[star[q]] = q
    local = np.empty(k, np.int64)
    inside = np.empty(k, np.bool_)
    roots = np.empty(k, np.int64)
    # e < nbad: the runs of equal label around the non-manifold edge (v, bad[e]);
    # e == nbad: the face-connected pieces of equal label of the whole star
    for e in range(nbad + 1):
        w = bad[e] if e < nbad else -1
        for q in range(k):
            local[q] = q
            inside[q] = w < 0
            if not inside[q]:
                for j in range(4):
                    if tets[star[q], j] == w:
                        inside[q] = True
        for q in range(k):
            if not inside[q]:
                continue
            t = star[q]
            for j in range(4):
                x = tets[t, j]
                if x == v or x == w:
                    continue
                n = neigh[t, j]
                if n < 0 or labels[n] != labels[t]:
                    continue
                qn = tmark[n]
                if not inside[qn]:
                    continue
                ra = _find(local, q)
                rb = _find(local, qn)
                if ra != rb:
                    local[rb] = ra
        for q in range(k):
            roots[q] = _find(local, q) if inside[q] else -1
        for q in range(k):
            if roots[q] != q:
                continue
            n_piece = 0
            for x in range(k):
                if roots[x] == q:
                    piece[n_piece] = star[x]
                    n_piece += 1
            _consider(piece, np.int64(n_piece), _NONE, mesh, state, scratch, sel, score_mode, collect)
    # bridges: from each piece, the shortest path through tets of other labels (non-zero, or
    # growable) to another piece of its label; the path's tets take the piece's label
    prev = np.empty(k, np.int64)
    queue = np.empty(k, np.int64)
    for q in range(k):
        if roots[q] != q:
            continue
        a = labels[star[q]]
        if a == 0:
            continue
        several = False
        for x in range(k):
            if roots[x] == x and x != q and labels[star[x]] == a:
                several = True
        if not several:
            continue
        head = 0
        tail = 0
        for x in range(k):
            prev[x] = -2
            if roots[x] == q:
                prev[x] = -1
                queue[tail] = x
                tail += 1
        end = -1
        while head < tail and end < 0:
            x = queue[head]
            head += 1
            t = star[x]
            for j in range(4):
                if tets[t, j] == v:
                    continue
                n = neigh[t, j]
                if n < 0:
                    continue
                qn = tmark[n]
                if prev[qn] != -2 or (labels[n] == 0 and not growable[n]):
                    continue
                if labels[n] == a:
                    if roots[qn] != q and roots[x] != q:
                        end = x
                        break
                    continue
                prev[qn] = x
                queue[tail] = qn
                tail += 1
        if end < 0:
            continue
        n_piece = 0
        x = end
        while roots[x] != q:
            piece[n_piece] = star[x]
            n_piece += 1
            x = prev[x]
        _consider(piece, np.int64(n_piece), np.int64(a), mesh, state, scratch, sel, score_mode, collect)
    for q in range(k):
        tmark[star[q]] = -1
    return int(best[1])


@njit(cache=True, no_cpython_wrapper=True)
def _best_among(verts, nv, skip, mesh, state, scratch, sel, near, score_mode):
    """The best move of :func:`_best_move` over the vertices ``verts[:nv]`` other than
    ``skip``; same return convention."""
    best, best_piece = sel[0], sel[1]
    near_best, near_piece = near
    near_best[1] = -1.0
    for q in range(nv):
        w = verts[q]
        if w == skip:
            continue
        c = _best_move(w, mesh, state, scratch, sel, score_mode, _NO)
        if c >= 0 and _better(best[0], best[3], near_best):
            for x in range(4):
                near_best[x] = best[x]
            for x in range(int(best[2])):
                near_piece[x] = best_piece[x]
    for x in range(4):
        best[x] = near_best[x]
    for x in range(int(best[2])):
        best_piece[x] = near_piece[x]
    return int(best[1])


@njit(cache=True, no_cpython_wrapper=True)
def _apply(piece, n_piece, c, v, mesh, state, scratch, queue, log):
    """Relabel ``piece[:n_piece]`` to ``c``, update the defects (``phi`` and the figures of
    ``state[3]``) and component counts, queue the vertices (other than ``v``) left with a
    defect, and append the old labels to ``log`` (``log = (tets, old labels, [count])``,
    skipped when its count is negative)."""
    tets, neigh, start, tet_of, orig, comp = (mesh[0], mesh[1], mesh[2], mesh[3], mesh[5],
                                              mesh[6])
    labels, phi, comp_left, defects = state
    work, vmark, verts = scratch[0], scratch[1], scratch[4]
    nxt, counter, queued = queue
    log_t, log_old, log_n = log
    for x in range(n_piece):
        t = piece[x]
        if log_n[0] >= 0:
            log_t[log_n[0]] = t
            log_old[log_n[0]] = labels[t]
            log_n[0] += 1
        if labels[t] == orig[t] and comp[t] >= 0:
            comp_left[comp[t]] -= 1
        labels[t] = c
        if labels[t] == orig[t] and comp[t] >= 0:
            comp_left[comp[t]] += 1
    nv = _piece_vertices(piece, n_piece, tets, vmark, verts)
    for x in range(nv):
        u = verts[x]
        r = _vertex_defect(u, tets, neigh, labels, start, tet_of, work)
        phi[u] = r[0] + r[2]
        defects[u, 0] = r[0]
        defects[u, 1] = r[1]
        defects[u, 2] = r[2]
        defects[u, 3] = r[3]
        if u != v and phi[u] > 0 and not queued[u]:
            queued[u] = True
            nxt[counter[0]] = u
            counter[0] += 1


@njit(cache=True)
def _pool_order(pool):
    """The rows of ``pool`` by increasing ``delta * 1e30 + score``, as ``np.argsort`` orders
    them: numba's quicksort is a stable insertion sort below 15 elements (the pool has 8 rows),
    written here so that no float64 sort is compiled for eight numbers."""
    keys = pool[:, 3] * 1e30 + pool[:, 0]
    order = np.arange(keys.shape[0])
    for i in range(1, keys.shape[0]):
        k = order[i]
        x = keys[k]
        j = i
        while j > 0 and (x < keys[order[j - 1]] or (np.isnan(keys[order[j - 1]]) and not np.isnan(x))):
            order[j] = order[j - 1]
            j -= 1
        order[j] = k
    return order


# inlined into repair, its one caller: one compilation less of everything it calls
@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _compound(v, mesh, state, scratch, sel, near, queue, log, score_mode, depth):
    """Try the best few moves at ``v`` that do not lower the total defect, each followed by
    up to ``depth`` improving moves around the tets changed so far; keep the first sequence
    whose net change lowers the total defect, undo the others. Returns whether one was kept."""
    tets = mesh[0]
    vmark = scratch[1]
    best, best_piece, pool, pool_tets = sel
    log_t, log_old, log_n = log
    for s in range(pool.shape[0]):
        pool[s, 1] = -1.0
    _best_move(v, mesh, state, scratch, sel, score_mode, _YES)
    order = _pool_order(pool)
    ring = np.empty(4 * log_t.shape[0], np.int64)
    single = np.empty(1, np.int64)
    for s in order:
        if pool[s, 1] < -0.5:
            continue
        log_n[0] = 0
        total = pool[s, 3]
        _apply(pool_tets[s], int(pool[s, 2]), int(pool[s, 1]), _NONE, mesh, state, scratch, queue,
               log)
        for _ in range(depth):
            if log_n[0] + pool_tets.shape[1] > log_t.shape[0]:
                break
            nr = _piece_vertices(log_t, log_n[0], tets, vmark, ring)
            c = _best_among(ring, nr, _NONE, mesh, state, scratch, sel, near, score_mode)
            if c < 0:
                break
            total += best[3]
            _apply(best_piece, int(best[2]), c, _NONE, mesh, state, scratch, queue, log)
            if total < 0:
                break
        if total < 0:
            log_n[0] = -1
            return True
        # undo, last change first
        n_log = log_n[0]
        log_n[0] = -1
        for x in range(n_log - 1, -1, -1):
            single[0] = log_t[x]
            _apply(single, _ONE, np.int64(log_old[x]), _NONE, mesh, state, scratch, queue, log)
    log_n[0] = -1
    return False


@njit(cache=True)
def repair(tets, neigh, labels, start, tet_of, volumes, orig, comp, n_comp, growable, max_passes,
           score_mode, depth, defects):
    """Greedy local repair: relabel tets while the total defect strictly decreases.

    Parameters
    ----------
    tets : (M, 4) int64
    neigh : (M, 4) int64 from :func:`face_neighbours`
    labels : (M,) int32, modified in place
    start, tet_of : from :func:`star_table`
    volumes : (M,) float64
    orig : (M,) int32 the labels before repair
    comp : (M,) int64, n_comp : from :func:`label_components` of ``orig``
    growable : (M,) bool
        Tets of label 0 that moves may give a tissue label (pieces and bridges); the other
        tets of label 0 never change.
    max_passes : int
        Passes over the queue of vertices with a defect (each pass examines the vertices
        whose star the previous pass changed).
    score_mode : int
        0: prefer the smallest piece; 1: the smallest volume per unit of defect removed.
    depth : int
        Improving moves allowed after a non-improving first one in a compound move (0: none).
    defects : (N, 4) int64
        :func:`vertex_defects` of ``labels`` as given (on numba's threads for large meshes:
        :func:`vertex_defects_parallel`): each vertex's defect to start from. Updated in place:
        on return, the figures of the repaired labels (a vertex's figures depend on the labels of
        its star only, and every relabelled tet's vertices are measured again).

    Returns
    -------
    (passes, moves, stuck, restored): passes run, moves kept (a compound one counts once),
    vertices left with a defect and no move in the last pass, relabelled tets given their
    input label back at the end.
    """
    n = start.shape[0] - 1
    m = tets.shape[0]
    work = work_buffer(start)
    big = _largest_star(start)
    phi = np.empty(n, np.int64)
    for v in range(n):
        phi[v] = defects[v, 0] + defects[v, 2]
    comp_left = np.zeros(max(n_comp, 1), np.int64)
    for t in range(m):
        if comp[t] >= 0:
            comp_left[comp[t]] += 1
    mesh = (tets, neigh, start, tet_of, volumes, orig, comp, growable)
    state = (labels, phi, comp_left, defects)
    scratch = (work, np.zeros(n, np.bool_), np.full(m, -1, np.int64), np.zeros(m, np.bool_),
               np.empty(4 * (depth + 1) * (big + 1), np.int64), np.empty(big + 1, np.int64),
               np.empty(big + 1, np.int32))
    # a pool of 8 rows (fewer than 15: see _pool_order)
    sel = (np.zeros(4, np.float64), np.empty(big + 1, np.int64), np.zeros((8, 4), np.float64),
           np.empty((8, big + 1), np.int64))
    near = (np.zeros(4, np.float64), np.empty(big + 1, np.int64))
    log = (np.empty((depth + 1) * (big + 1), np.int64),
           np.empty((depth + 1) * (big + 1), np.int32), np.full(1, -1, np.int64))
    queued = np.zeros(n, np.bool_)
    counter = np.zeros(1, np.int64)
    cur = np.empty(n, np.int64)
    nxt = np.empty(n, np.int64)
    ncur = 0
    for v in range(n):
        if phi[v] > 0:
            cur[ncur] = v
            ncur += 1
    best, best_piece = sel[0], sel[1]
    verts = scratch[4]
    vmark = scratch[1]
    passes = 0
    moves = 0
    stuck = 0
    while ncur > 0 and passes < max_passes:
        passes += 1
        counter[0] = 0
        stuck = 0
        for q in range(ncur):
            queued[cur[q]] = False
        queue = (nxt, counter, queued)
        for q in range(ncur):
            v = cur[q]
            while phi[v] > 0:
                c = _best_move(v, mesh, state, scratch, sel, score_mode, _NO)
                if c < 0:
                    # no move in the star of v helps: try the moves at the other vertices of
                    # its star, whose stars overlap it
                    s0 = start[v]
                    nr = _piece_vertices(tet_of[s0:start[v + 1]], start[v + 1] - s0, tets,
                                         vmark, verts)
                    ring = verts[:nr].copy()
                    c = _best_among(ring, nr, v, mesh, state, scratch, sel, near, score_mode)
                if c < 0:
                    if depth > 0 and _compound(v, mesh, state, scratch, sel, near, queue, log,
                                               score_mode, depth):
                        moves += 1
                        continue
                    stuck += 1
                    break
                _apply(best_piece, int(best[2]), c, v, mesh, state, scratch, queue, log)
                moves += 1
        cur, nxt = nxt, cur
        ncur = counter[0]
    # Moves relabel whole pieces where part of one may have done: give tets back their input
    # label wherever that does not raise the total defect. A tet given back is never changed
    # again, so the sweeps end.
    single = np.empty(1, np.int64)
    counter[0] = 0
    queue = (nxt, counter, queued)
    restored = 0
    again = True
    while again:
        again = False
        for t in range(m):
            if labels[t] == orig[t]:
                continue
            single[0] = t
            nv = _piece_vertices(single, _ONE, tets, vmark, verts)
            before = 0
            for x in range(nv):
                before += phi[verts[x]]
            now = labels[t]
            labels[t] = orig[t]
            after = _defect_sum(verts, nv, mesh, labels, work)
            labels[t] = now
            if after <= before:
                _apply(single, _ONE, np.int64(orig[t]), _NONE, mesh, state, scratch, queue, log)
                restored += 1
                again = True
    for q in range(counter[0]):
        queued[nxt[q]] = False
    return passes, moves, stuck, restored


@njit(cache=True)
def star_problems(faces, patch, n_vertices, edges, check):
    """The non-manifold places found around each vertex ``v`` with ``check[v]``, patch by patch.

    Returns ``(fans, bad, at)``: ``fans (F,) int64``, a group id per (vertex, patch) place whose
    faces around the vertex are not one edge-connected fan, for the faces of that place, else
    -1 (a face in several such places carries the last one, in vertex then patch order); with
    ``edges``, ``bad``, the keys ``(lo * n_vertices + hi) * n_patch + patch`` (by vertex, not
    sorted) of the
    patch edges ``(lo, hi)`` in more than two faces of their patch (found at ``v = lo``: every
    face of such an edge is in ``lo``'s star), else empty; ``at (n_vertices,) bool``, the
    vertices where a place was found. A vertex checked must have all its faces in ``faces``;
    faces of unchecked vertices may be missing (refinement checks only the stars that changed).
    """
    f = faces.shape[0]
    group = np.full(f, -1, np.int64)
    n_patch = 0
    for x in range(f):
        if patch[x] + 1 > n_patch:
            n_patch = patch[x] + 1
    # the incidences (v, face) in vertex order, faces ascending (the star table), each with the
    # face's patch and its two other vertices: the loop below then reads them in order instead
    # of looking each face up
    start, inc_f = star_table(faces, n_vertices)
    inc_p = np.empty(3 * f, np.int64)
    inc_a = np.empty(3 * f, np.int64)
    inc_b = np.empty(3 * f, np.int64)
    for v in range(n_vertices):
        for s in range(start[v], start[v + 1]):
            x = inc_f[s]
            c = 0 if faces[x, 0] == v else (1 if faces[x, 1] == v else 2)
            inc_p[s] = patch[x]
            inc_a[s] = faces[x, (c + 1) % 3]
            inc_b[s] = faces[x, (c + 2) % 3]
    n_groups = 0
    parent = np.empty(64, np.int64)
    buf = np.empty(64, np.int64)
    ends = np.empty(128, np.int64)
    bad = np.empty(16, np.int64)
    n_bad = 0
    at = np.zeros(n_vertices, np.bool_)
    for v in range(n_vertices):
        s, e = start[v], start[v + 1]
        m = e - s
        if m < 2 or not check[v]:
            continue
        if buf.shape[0] < m:
            buf = np.empty(2 * m, np.int64)
        local = buf[:m]  # one buffer for every vertex (an allocation per vertex was half the time)
        for x in range(m):
            local[x] = s + x
        # the incidences by patch (insertion sort: m is small)
        for a in range(1, m):
            x = local[a]
            b = a - 1
            while b >= 0 and inc_p[local[b]] > inc_p[x]:
                local[b + 1] = local[b]
                b -= 1
            local[b + 1] = x
        if parent.shape[0] < m:
            parent = np.empty(2 * m, np.int64)
        if ends.shape[0] < 2 * m:
            ends = np.empty(4 * m, np.int64)
        a = 0
        while a < m:
            b = a
            while b < m and inc_p[local[b]] == inc_p[local[a]]:
                b += 1
            # faces local[a:b] share vertex v and patch; union those sharing another vertex
            for x in range(a, b):
                parent[x] = x
            for x in range(a, b):
                ux = inc_a[local[x]]
                wx = inc_b[local[x]]
                for y in range(x + 1, b):
                    uy = inc_a[local[y]]
                    wy = inc_b[local[y]]
                    if ux == uy or ux == wy or wx == uy or wx == wy:
                        rx = x
                        while parent[rx] != rx:
                            rx = parent[rx]
                        ry = y
                        while parent[ry] != ry:
                            ry = parent[ry]
                        if rx != ry:
                            parent[ry] = rx
            roots = 0
            for x in range(a, b):
                if parent[x] == x:
                    roots += 1
            if roots > 1:
                for x in range(a, b):
                    group[inc_f[local[x]]] = n_groups
                n_groups += 1
                at[v] = True
            if edges and b - a > 2:
                # the other ends u > v of the group's edges at v, sorted: a run of 3 or more is
                # an edge of this patch in more than two faces
                ne = 0
                for x in range(a, b):
                    for c in range(2):
                        u = inc_a[local[x]] if c == 0 else inc_b[local[x]]
                        if u > v:
                            y = ne
                            while y > 0 and ends[y - 1] > u:
                                ends[y] = ends[y - 1]
                                y -= 1
                            ends[y] = u
                            ne += 1
                x = 0
                while x < ne:
                    y = x
                    while y < ne and ends[y] == ends[x]:
                        y += 1
                    if y - x > 2:
                        if n_bad == bad.shape[0]:
                            grown = np.empty(2 * n_bad, np.int64)
                            for z in range(n_bad):  # (a loop: slice assignment compiles its error message)
                                grown[z] = bad[z]
                            bad = grown
                        bad[n_bad] = (v * n_vertices + ends[x]) * n_patch + inc_p[local[a]]
                        n_bad += 1
                        at[v] = True
                    x = y
            a = b
    return group, bad[:n_bad], at


@njit(cache=True)
def fan_problems(faces, patch, n_vertices):
    """Flag (vertex, patch) places whose faces around the vertex are not one edge-connected fan.

    Parameters
    ----------
    faces : (F, 3) int64 vertex ids
    patch : (F,) int64 patch index of each face
    n_vertices : int

    Returns
    -------
    (F,) int64: a group id per problem place for the faces of that place, else -1
    (a face in several problem places carries the last one).
    """
    return star_problems(faces, patch, n_vertices, False, np.ones(n_vertices, np.bool_))[0]


@njit(cache=True)
def edge_groups(faces, patch, n_vertices, bad, fans):
    """Group id of a non-manifold place for each interface face touching one, else -1: first
    the patch edges of ``bad`` (the sorted keys of :func:`star_problems`; ids in that order; a
    face with several carries that of its last edge in the order (0, 1), (1, 2), (2, 0)), then,
    for faces in none of those, the fan problems ``fans`` (ids after the edges').

    Parameters
    ----------
    faces : (F, 3) int64, vertex ids below ``n_vertices``
    patch : (F,) int64, dense patch index of each face
    n_vertices : int
    bad : (B,) int64, sorted
    fans : (F,) int64

    Returns
    -------
    (F,) int64
    """
    f = faces.shape[0]
    group = np.full(f, -1, np.int64)
    nb = bad.shape[0]
    if nb:
        n_patch = 0
        for x in range(f):
            if patch[x] + 1 > n_patch:
                n_patch = patch[x] + 1
        for x in range(f):
            for c in range(3):
                p = faces[x, c]
                q = faces[x, (c + 1) % 3]
                lo = p if p < q else q
                hi = q if p < q else p
                key = (lo * n_vertices + hi) * n_patch + patch[x]
                a = 0  # binary search (bad is short)
                b = nb
                while a < b:
                    mid = (a + b) // 2
                    if bad[mid] < key:
                        a = mid + 1
                    else:
                        b = mid
                if a < nb and bad[a] == key:
                    group[x] = a
    for x in range(f):
        if fans[x] >= 0 and group[x] < 0:
            group[x] = fans[x] + nb
    return group
