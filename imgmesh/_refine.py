"""Numba kernels of the refinement engine (:mod:`imgmesh.refine`).

They read the triangulation's arrays (``tet_vertices``, ``tet_neighbors``, ``tet_alive``,
``points``; the infinite vertex is ``-1``) and the engine's per-tet and per-facet records, and
never call back into Python. Geometry here is floating point on purpose: it only decides *what*
to refine and in which order; the triangulation's validity rests on its own exact predicates.

Facet ``i`` of a tet is the face opposite its local vertex ``i``.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._geometry import triangle_shape


# Local vertex indices of the face opposite local vertex i. Kernels that need a face's
# orientation compute it from the opposite vertex, so the order here carries no convention.
FACE_VERTICES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


@njit(cache=True, no_cpython_wrapper=True)
def _mirror_index(tet_neighbors, n, t):
    for j in range(4):
        if tet_neighbors[n, j] == t:
            return j
    return -1


@njit(cache=True)
def segments_range(ids, k0, k1, changed_mark, tet_vertices, tet_neighbors, labels, cc, points, lo, hi,
                   restricted, rows, a, b, r):
    """The facets of changed tets ``ids[k0:k1]`` for :func:`facet_segments`: marks those with
    equal labels (or two infinite sides) not restricted and stores the others' rows and segment
    ends from row ``r`` on; returns the row after them. Called once per block of tets: a call
    per tet, even inlined, took twice the time of the loop written out (the arrays' reference
    counts at every call). (The serial form calls it from Python on every tet, the parallel
    form on blocks: one compiled kernel for both.)"""
    diag = 0.0  # the box's diagonal
    for c in range(3):
        diag += (hi[c] - lo[c]) * (hi[c] - lo[c])
    diag = np.sqrt(diag)
    for k in range(k0, k1):
        t = ids[k]
        for i in range(4):
            n = tet_neighbors[t, i]
            if changed_mark[n] and n < t:
                continue
            j = _mirror_index(tet_neighbors, n, t)
            if labels[t] == labels[n]:
                restricted[t, i] = False
                restricted[n, j] = False
                continue
            t_inf = tet_vertices[t, 0] < 0 or tet_vertices[t, 1] < 0 or tet_vertices[t, 2] < 0 or tet_vertices[t, 3] < 0
            n_inf = tet_vertices[n, 0] < 0 or tet_vertices[n, 1] < 0 or tet_vertices[n, 2] < 0 or tet_vertices[n, 3] < 0
            if t_inf and n_inf:
                restricted[t, i] = False
                restricted[n, j] = False
                continue
            rows[r, 0] = t
            rows[r, 1] = i
            rows[r, 2] = n
            rows[r, 3] = j
            if not t_inf and not n_inf:
                for c in range(3):
                    a[r, c] = cc[t, c]
                    b[r, c] = cc[n, c]
            else:
                # finite side f with local facet index fi; ray from cc[f] outwards.
                if t_inf:
                    f, fi = n, j
                else:
                    f, fi = t, i
                p0 = points[tet_vertices[f, FACE_VERTICES[fi, 0]]]
                p1 = points[tet_vertices[f, FACE_VERTICES[fi, 1]]]
                p2 = points[tet_vertices[f, FACE_VERTICES[fi, 2]]]
                q = points[tet_vertices[f, fi]]
                ux, uy, uz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
                vx, vy, vz = p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]
                nx = uy * vz - uz * vy
                ny = uz * vx - ux * vz
                nz = ux * vy - uy * vx
                s = nx * (q[0] - p0[0]) + ny * (q[1] - p0[1]) + nz * (q[2] - p0[2])
                if s > 0:
                    nx, ny, nz = -nx, -ny, -nz
                nl = np.sqrt(nx * nx + ny * ny + nz * nz)
                far = 0.0
                for c in range(3):
                    e = max(abs(cc[f, c] - lo[c]), abs(cc[f, c] - hi[c]))
                    far += e * e
                length = np.sqrt(far) + diag + 1.0
                start = cc[f]
                end0 = start[0] + nx / nl * length
                end1 = start[1] + ny / nl * length
                end2 = start[2] + nz / nl * length
                if t_inf:
                    a[r, 0], a[r, 1], a[r, 2] = end0, end1, end2
                    b[r, 0], b[r, 1], b[r, 2] = start[0], start[1], start[2]
                else:
                    a[r, 0], a[r, 1], a[r, 2] = start[0], start[1], start[2]
                    b[r, 0], b[r, 1], b[r, 2] = end0, end1, end2
            r += 1
    return r


def facet_segments(ids, changed_mark, tet_vertices, tet_neighbors, labels, cc, points,
                   lo, hi, restricted):
    """Dual Voronoi segments of the facets of tets ``ids`` whose two sides have different labels.

    Every facet of a changed tet is visited once (pairs of changed tets by the smaller id).
    Facets with equal labels on both sides are marked not restricted, on both sides. For a
    restricted facet between a finite tet and an infinite one, the dual Voronoi ray leaves the
    finite tet's circumcentre along the facet's outward normal and is clipped beyond the box
    ``[lo, hi]`` (where every label is 0).

    Returns
    -------
    rows : (R, 4) int64 array
        ``t, i, n, j``: the facet as facet ``i`` of tet ``t`` and facet ``j`` of tet ``n``.
    a, b : (R, 3) float64 arrays
        Segment ends, ``a`` on the side of ``t`` and ``b`` on the side of ``n``.
    """
    cap = ids.shape[0] * 4
    rows = np.empty((cap, 4), np.int64)
    a = np.empty((cap, 3), np.float64)
    b = np.empty((cap, 3), np.float64)
    r = segments_range(ids, 0, ids.shape[0], changed_mark, tet_vertices, tet_neighbors, labels, cc, points, lo, hi,
                       restricted, rows, a, b, 0)
    return rows[:r], a[:r], b[:r]


#: Changed tets per block of the parallel :func:`facet_segments_parallel`.
SEGMENT_TET_BLOCK = 1024


@njit(cache=True, parallel=True)
def facet_segments_parallel(ids, changed_mark, tet_vertices, tet_neighbors, labels, cc, points,
                            lo, hi, restricted):
    """:func:`facet_segments` on blocks of ``ids`` in parallel, with identical results: each
    block writes its rows from four per tet of the blocks before it, then the rows are moved
    together (each facet is visited by one tet, so no two iterations write the same record)."""
    total = ids.shape[0]
    nblock = (total + SEGMENT_TET_BLOCK - 1) // SEGMENT_TET_BLOCK
    rows = np.empty((4 * total, 4), np.int64)
    a = np.empty((4 * total, 3), np.float64)
    b = np.empty((4 * total, 3), np.float64)
    count = np.zeros(nblock + 1, np.int64)
    for blk in prange(nblock):
        first = 4 * blk * SEGMENT_TET_BLOCK
        count[blk + 1] = segments_range(ids, blk * SEGMENT_TET_BLOCK, min(total, (blk + 1) * SEGMENT_TET_BLOCK),
                                        changed_mark, tet_vertices, tet_neighbors, labels, cc, points, lo, hi,
                                        restricted, rows, a, b, first) - first
    start = np.zeros(nblock + 1, np.int64)
    for blk in range(nblock):
        start[blk + 1] = start[blk] + count[blk + 1]
    out_rows = np.empty((start[nblock], 4), np.int64)
    out_a = np.empty((start[nblock], 3), np.float64)
    out_b = np.empty((start[nblock], 3), np.float64)
    for blk in prange(nblock):
        first = 4 * blk * SEGMENT_TET_BLOCK
        for x in range(count[blk + 1]):
            for c in range(4):
                out_rows[start[blk] + x, c] = rows[first + x, c]
            for c in range(3):
                out_a[start[blk] + x, c] = a[first + x, c]
                out_b[start[blk] + x, c] = b[first + x, c]
    return out_rows, out_a, out_b


def facet_shape(rows, tet_vertices, points, centers, vertex_kind, surface_kind):
    """Shape figures of restricted facets.

    Returns
    -------
    rf2 : (R,) squared radius of the surface Delaunay ball centred at ``centers``
    dist : (R,) distance between the facet's circumcentre and ``centers``
    sin_min : (R,) sine of the facet's smallest angle
    off_surface : (R,) bool, a vertex of the facet is not a surface vertex
    vertices : (R, 3) int64, the facet's vertex ids
    """
    m = rows.shape[0]
    rf2, dist, sin_min, off, verts = facet_shape_outputs(m)
    facet_shape_rows(rows, 0, m, tet_vertices, points, centers, vertex_kind, surface_kind, rf2, dist, sin_min, off,
                     verts)
    return rf2, dist, sin_min, off, verts


#: Facets per block of :func:`facet_shape_parallel`.
SHAPE_BLOCK = 2048


@njit(cache=True, parallel=True)
def facet_shape_parallel(rows, tet_vertices, points, centers, vertex_kind, surface_kind):
    """:func:`facet_shape` on blocks of facets in parallel (identical figures: one row each)."""
    total = rows.shape[0]
    rf2, dist, sin_min, off, verts = facet_shape_outputs(total)
    for b in prange((total + SHAPE_BLOCK - 1) // SHAPE_BLOCK):
        facet_shape_rows(rows, b * SHAPE_BLOCK, min(total, (b + 1) * SHAPE_BLOCK), tet_vertices, points, centers,
                         vertex_kind, surface_kind, rf2, dist, sin_min, off, verts)
    return rf2, dist, sin_min, off, verts


@njit(cache=True)
def facet_shape_outputs(m):
    """The output arrays of :func:`facet_shape` for ``m`` facets (from Python and from the parallel form)."""
    return (np.empty(m, np.float64), np.empty(m, np.float64), np.empty(m, np.float64), np.zeros(m, np.bool_),
            np.empty((m, 3), np.int64))


@njit(cache=True)
def facet_shape_rows(rows, k0, k1, tet_vertices, points, centers, vertex_kind, surface_kind, rf2, dist, sin_min,
                     off, verts):
    """The figures of facets ``rows[k0:k1]`` (:func:`facet_shape`), written in place (from
    Python for all of them, from :func:`facet_shape_parallel` by blocks: one compiled kernel)."""
    for k in range(k0, k1):
        t = rows[k, 0]
        i = rows[k, 1]
        if tet_vertices[t, 0] < 0 or tet_vertices[t, 1] < 0 or tet_vertices[t, 2] < 0 or tet_vertices[t, 3] < 0:
            t = rows[k, 2]
            i = rows[k, 3]
        va = tet_vertices[t, FACE_VERTICES[i, 0]]
        vb = tet_vertices[t, FACE_VERTICES[i, 1]]
        vc = tet_vertices[t, FACE_VERTICES[i, 2]]
        verts[k, 0] = va
        verts[k, 1] = vb
        verts[k, 2] = vc
        if vertex_kind[va] != surface_kind or vertex_kind[vb] != surface_kind or vertex_kind[vc] != surface_kind:
            off[k] = True
        pa = points[va]
        pb = points[vb]
        pc = points[vc]
        d0 = centers[k, 0] - pa[0]
        d1 = centers[k, 1] - pa[1]
        d2 = centers[k, 2] - pa[2]
        rf2[k] = d0 * d0 + d1 * d1 + d2 * d2
        ox, oy, oz, s, n2 = triangle_shape(pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2],
                                           pc[0] - pa[0], pc[1] - pa[1], pc[2] - pa[2],
                                           pc[0] - pb[0], pc[1] - pb[1], pc[2] - pb[2])
        sin_min[k] = s
        if n2 == 0.0:
            dist[k] = np.inf
            continue
        e0 = centers[k, 0] - (pa[0] + ox)
        e1 = centers[k, 1] - (pa[1] + oy)
        e2 = centers[k, 2] - (pa[2] + oz)
        dist[k] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


def store_facets(rows, ok, centers, rf2, fbad, refinable, restricted, f_center, f_r2, f_bad, f_refinable, f_stuck):
    """Write the judgement of facets ``rows`` (``t, i, n, j``, each facet once) on both of
    their sides and return the keys ``t * 4 + i`` (by the smaller tet id) of the bad ones.

    Parameters
    ----------
    rows : (R, 4) int64
    ok : (R,) bool, whether the facet is restricted (its dual segment meets the interface)
    centers : (R, 3) float64, rf2 : (R,) float64, fbad : (R,) float64 (0: not bad),
    refinable : (R,) bool
        What to store; ``f_refinable`` gets ``refinable & ok``, ``f_stuck`` False.
    restricted, f_center, f_r2, f_bad, f_refinable, f_stuck : (T, 4[, 3]) arrays
        Refinement's facet records, written in place.

    Returns
    -------
    (B,) int64, in the order of ``rows``.
    """
    store_facet_rows(rows, 0, rows.shape[0], ok, centers, rf2, fbad, refinable, restricted, f_center, f_r2, f_bad,
                     f_refinable, f_stuck)
    return bad_facet_keys(rows, fbad)


#: Facets per block of :func:`store_facets_parallel`.
STORE_BLOCK = 2048


@njit(cache=True, parallel=True)
def store_facets_parallel(rows, ok, centers, rf2, fbad, refinable, restricted, f_center, f_r2, f_bad, f_refinable,
                          f_stuck):
    """:func:`store_facets` with the records written on numba's threads (each facet's two sides
    by one iteration: no two write the same record); the same records and keys."""
    total = rows.shape[0]
    for b in prange((total + STORE_BLOCK - 1) // STORE_BLOCK):
        store_facet_rows(rows, b * STORE_BLOCK, min(total, (b + 1) * STORE_BLOCK), ok, centers, rf2, fbad, refinable,
                         restricted, f_center, f_r2, f_bad, f_refinable, f_stuck)
    return bad_facet_keys(rows, fbad)


@njit(cache=True)
def store_facet_rows(rows, k0, k1, ok, centers, rf2, fbad, refinable, restricted, f_center, f_r2, f_bad, f_refinable,
                     f_stuck):
    """Both sides of facets ``rows[k0:k1]`` (:func:`store_facets`; from Python for all of them,
    from :func:`store_facets_parallel` by blocks: one compiled kernel)."""
    for k in range(k0, k1):
        for side in range(2):
            t = rows[k, 2 * side]
            i = rows[k, 2 * side + 1]
            restricted[t, i] = ok[k]
            for c in range(3):
                f_center[t, i, c] = centers[k, c]
            f_r2[t, i] = rf2[k]
            f_bad[t, i] = fbad[k]
            f_refinable[t, i] = refinable[k] and ok[k]
            f_stuck[t, i] = False


def judge_cells(cells, size, r2, min_edge2, tet_vertices, vertex_kind, far_kind, ratio_bound, min_size, c_bad,
                bad):
    """The cell criteria on tets ``cells``: ``c_bad`` written for each, ``bad`` (K,) set.

    As :meth:`imgmesh.criteria.Criteria.cell_badness` (the same arithmetic): ``r =
    sqrt(r2)``, badness ``max(r / size, (r / sqrt(min_edge2)) / ratio_bound)`` (NaN when either
    is, as ``np.maximum``); a tet with a vertex of kind ``far_kind`` (a far corner) gets ``1e6 +
    r`` and is bad whatever its size. A tet is bad when its badness is above 1 (or it has a far
    vertex) and ``r >= min_size``; ``c_bad`` is its badness then, else 0.

    Parameters
    ----------
    cells : (K,) int64, tets with a finite circumcentre and a non-zero label
    size : (K,) float64, the cell_size bound at each (``inf``: none)
    r2, min_edge2 : (T,) float64, tet_vertices : (T, 4), vertex_kind : (N,) int8
    c_bad : (T,) float64, written; bad : (K,) bool, written
    """
    judge_cell_rows(cells, 0, cells.shape[0], size, r2, min_edge2, tet_vertices, vertex_kind, far_kind,
                    ratio_bound, min_size, c_bad, bad)


#: Tets per block of :func:`judge_cells_parallel`.
CELL_BLOCK = 4096


@njit(cache=True, parallel=True)
def judge_cells_parallel(cells, size, r2, min_edge2, tet_vertices, vertex_kind, far_kind, ratio_bound, min_size,
                         c_bad, bad):
    """:func:`judge_cells` on blocks of tets in parallel (the same records: one tet each)."""
    total = cells.shape[0]
    for b in prange((total + CELL_BLOCK - 1) // CELL_BLOCK):
        judge_cell_rows(cells, b * CELL_BLOCK, min(total, (b + 1) * CELL_BLOCK), size, r2, min_edge2, tet_vertices,
                        vertex_kind, far_kind, ratio_bound, min_size, c_bad, bad)


@njit(cache=True)
def judge_cell_rows(cells, k0, k1, size, r2, min_edge2, tet_vertices, vertex_kind, far_kind, ratio_bound, min_size,
                    c_bad, bad):
    """Tets ``cells[k0:k1]`` of :func:`judge_cells` (from Python for all of them, from
    :func:`judge_cells_parallel` by blocks: one compiled kernel)."""
    for k in range(k0, k1):
        t = cells[k]
        r = np.sqrt(r2[t])
        q = np.sqrt(min_edge2[t])
        if q != 0.0:
            ratio = r / q
        else:  # (numpy's division by zero: inf, or NaN for 0 / 0)
            ratio = np.inf if r > 0.0 else np.nan
        x = r / size[k]
        y = ratio / ratio_bound
        if x != x or y != y:
            badness = np.nan
        elif x >= y:
            badness = x
        else:
            badness = y
        far = (vertex_kind[tet_vertices[t, 0]] == far_kind or vertex_kind[tet_vertices[t, 1]] == far_kind
               or vertex_kind[tet_vertices[t, 2]] == far_kind or vertex_kind[tet_vertices[t, 3]] == far_kind)
        if far:
            badness = 1e6 + r
        is_bad = (badness > 1.0 or far) and r >= min_size
        c_bad[t] = badness if is_bad else 0.0
        bad[k] = is_bad


@njit(cache=True)
def bad_facet_keys(rows, fbad):
    """Keys ``t * 4 + i`` (by the smaller tet id) of the facets with ``fbad > 0``, in row order."""
    nb = 0
    for k in range(rows.shape[0]):
        if fbad[k] > 0.0:
            nb += 1
    keys = np.empty(nb, np.int64)
    nb = 0
    for k in range(rows.shape[0]):
        if fbad[k] > 0.0:
            low = 0 if rows[k, 0] < rows[k, 2] else 2
            keys[nb] = rows[k, low] * 4 + rows[k, low + 1]
            nb += 1
    return keys


@njit(cache=True)
def select_independent(cand_points, cand_tet, cand_facet, order, use_encroachment,
                       tet_neighbors, cc, r2, restricted, f_center, f_r2,
                       f_refinable, visit, claim, stack, round_stamp, visit_stamp0, claim_limit):
    """Choose candidates whose conflict regions are pairwise disjoint, worst first.

    The conflict region of a point is found by a breadth-first walk from ``cand_tet`` over
    tets whose circumball contains it (``cc``, ``r2``: a ``nan`` centre, as infinite and flat
    tets have, is never entered); an accepted point claims the first
    ``claim_limit`` tets of its walk, and a candidate whose walk meets a claimed tet waits for the
    next round, at once (the rest of its region is not walked). With ``use_encroachment`` (cell
    candidates, Rule 2), a candidate inside the surface Delaunay ball of a restricted facet met on the way
    is replaced by that facet's ball centre, or dropped when the facet is too small to refine;
    and a candidate whose own tet lies in the walked conflict region of a point accepted before
    it (marked ``-round_stamp`` in ``claim``) waits without a walk: that point's insertion
    destroys the tet it would refine.

    Returns
    -------
    accepted : (K,) bool
    out_points : (K, 3) float64, the point to insert for each accepted candidate
    out_facet : (K, 2) int64, ``(t, i)`` of the facet whose centre replaced it, or -1
    dropped : (K,) bool, candidates inside the ball of a facet too small to refine (they
        cannot be inserted until that neighbourhood changes)
    visit_stamp : int, the last visit stamp used (the caller keeps it increasing)
    """
    k_total = cand_points.shape[0]
    accepted = np.zeros(k_total, np.bool_)
    dropped = np.zeros(k_total, np.bool_)
    out_points = np.empty((k_total, 3), np.float64)
    out_facet = np.full((k_total, 2), -1, np.int64)
    vs = visit_stamp0
    for oi in range(order.shape[0]):
        k = order[oi]
        px = cand_points[k, 0]
        py = cand_points[k, 1]
        pz = cand_points[k, 2]
        start = cand_tet[k]
        if use_encroachment and claim[start] == -round_stamp:
            continue
        replaced = False
        ok = True
        for attempt in range(2):
            vs += 1
            top = 0
            stack[0] = start
            visit[start] = vs
            top = 1
            head = 0
            enc_t = -1
            enc_i = -1
            enc_r2 = -1.0
            clash = False
            # without the encroachment test only the neighbourhood that claims matter is walked
            walk_limit = claim_limit if (replaced or not use_encroachment) else stack.shape[0]
            while head < top and head < walk_limit:
                t = stack[head]
                head += 1
                if claim[t] == round_stamp:
                    # too close to a point accepted this round: it waits for the next one (walking
                    # the rest of its conflict region for encroachment would be wasted: it was
                    # 2/3 of the refinement time on the abdomen phantom)
                    clash = True
                    break
                if use_encroachment and not replaced:
                    for i in range(4):
                        if restricted[t, i]:
                            e0 = px - f_center[t, i, 0]
                            e1 = py - f_center[t, i, 1]
                            e2 = pz - f_center[t, i, 2]
                            if e0 * e0 + e1 * e1 + e2 * e2 < f_r2[t, i] and f_r2[t, i] > enc_r2:
                                enc_r2 = f_r2[t, i]
                                enc_t = t
                                enc_i = i
                for i in range(4):
                    n = tet_neighbors[t, i]
                    if n < 0 or visit[n] == vs:
                        continue
                    # an infinite (or flat) tet has a nan centre: the test below is False for it
                    e0 = px - cc[n, 0]
                    e1 = py - cc[n, 1]
                    e2 = pz - cc[n, 2]
                    if e0 * e0 + e1 * e1 + e2 * e2 < r2[n]:
                        visit[n] = vs
                        if top < stack.shape[0]:
                            stack[top] = n
                            top += 1
            if enc_t >= 0 and not replaced:
                if not f_refinable[enc_t, enc_i]:
                    ok = False
                    dropped[k] = True
                    break
                replaced = True
                px = f_center[enc_t, enc_i, 0]
                py = f_center[enc_t, enc_i, 1]
                pz = f_center[enc_t, enc_i, 2]
                out_facet[k, 0] = enc_t
                out_facet[k, 1] = enc_i
                start = enc_t
                continue
            if clash:
                ok = False
            break
        if not ok:
            continue
        # claim the conflict region (the visit list of the last walk)
        # claim the first tets of the walk, the point's own neighbourhood (breadth-first from the
        # tet it refines): a later candidate whose conflict region reaches them is too close to
        # this one and waits for the next round. Claiming the whole conflict region would also
        # hold back far-apart points whose large cavities merely touch, costing rounds.
        for h in range(min(top, claim_limit)):
            claim[stack[h]] = round_stamp
        # every tet pushed was in conflict: the rest of the walk is doomed, not claimed
        for h in range(claim_limit, top):
            if claim[stack[h]] != round_stamp:
                claim[stack[h]] = -round_stamp
        accepted[k] = True
        out_points[k, 0] = px
        out_points[k, 1] = py
        out_points[k, 2] = pz
    return accepted, out_points, out_facet, dropped, vs


@njit(cache=True, no_cpython_wrapper=True)
def sorted_position(a, x):
    """``np.searchsorted(a, x)`` for an ascending 1-D ``a`` (the first index with ``a[i] >= x``),
    written out: numba's searchsorted is several kernels more to compile on a first run."""
    lo = 0
    hi = a.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def seeds_covered(seed_ids, seed_pairs, todo, todo_v, which, star, restricted, labels, tet_neighbors):
    """Which seeds still to check (``todo``) have, for each non-zero label of their pair, a
    restricted facet in their vertex's star with that label on one side.

    Parameters
    ----------
    seed_ids : (S,) int64 vertex of each seed; seed_pairs : (S, 2) int64 its label pair
    todo : (S,) bool
    todo_v : (V,) int64, sorted, the vertices of the seeds to check
    which, star : (K,) int64, the stars of ``todo_v`` (``Triangulation.incident_tets_of``)
    restricted : (T, 4) bool; labels : (T,) int32; tet_neighbors : (T, 4) int32

    Returns
    -------
    (S,) bool, False where not ``todo``. (A neighbour index of -1 reads the last row, as numpy's
    indexing did in the code this replaces.)
    """
    nv = todo_v.shape[0]
    nt = labels.shape[0]
    start = np.zeros(nv + 1, np.int64)
    for q in range(star.shape[0]):
        t = star[q]
        for i in range(4):
            if restricted[t, i]:
                start[which[q] + 1] += 2
    for w in range(nv):
        start[w + 1] += start[w]
    sides = np.empty(start[nv], np.int64)
    pos = start[:nv].copy()
    for q in range(star.shape[0]):
        t = star[q]
        w = which[q]
        for i in range(4):
            if restricted[t, i]:
                n = tet_neighbors[t, i]
                sides[pos[w]] = labels[t]
                sides[pos[w] + 1] = labels[n if n >= 0 else n + nt]
                pos[w] += 2
    covered = np.zeros(seed_ids.shape[0], np.bool_)
    for s in range(seed_ids.shape[0]):
        if not todo[s]:
            continue
        v = seed_ids[s]
        w = sorted_position(todo_v, v)
        found = w < nv and todo_v[w] == v
        ok = True
        for c in range(2):
            p = seed_pairs[s, c]
            if p == 0:
                continue
            seen = False
            if found:
                for x in range(start[w], start[w + 1]):
                    if sides[x] == p:
                        seen = True
                        break
            ok = ok and seen
        covered[s] = ok
    return covered


@njit(cache=True)
def merge_unique(a, b):
    """The values of ``a`` (ascending, without repeats) and ``b`` (ascending), ascending and
    once each (``np.unique(np.concatenate((a, b)))`` by a merge)."""
    out = np.empty(a.shape[0] + b.shape[0], np.int64)
    i = 0
    j = 0
    n = 0
    while i < a.shape[0] or j < b.shape[0]:
        if j >= b.shape[0] or (i < a.shape[0] and a[i] <= b[j]):
            x = a[i]
            i += 1
        else:
            x = b[j]
            j += 1
        if n == 0 or x != out[n - 1]:
            out[n] = x
            n += 1
    return out[:n]


@njit(cache=True)
def merge_bad_cells(a, b, tet_alive, c_bad, c_stuck, n_tets):
    """The ids in ``a`` or ``b`` (each ascending, without repeats) of live tets below ``n_tets``
    with a positive badness that are not given up: ascending, once each (a merge, no sort)."""
    ids = merge_unique(a, b)
    n = 0
    for x in ids:
        if x < n_tets and tet_alive[x] and c_bad[x] > 0.0 and not c_stuck[x]:
            ids[n] = x
            n += 1
    return ids[:n]


@njit(cache=True)
def collect_bad_cells(c_bad, c_stuck, tet_alive, n_tets):
    """Ids of live tets with a positive badness that are not given up."""
    count = 0
    for t in range(n_tets):
        if tet_alive[t] and c_bad[t] > 0.0 and not c_stuck[t]:
            count += 1
    out = np.empty(count, np.int64)
    k = 0
    for t in range(n_tets):
        if tet_alive[t] and c_bad[t] > 0.0 and not c_stuck[t]:
            out[k] = t
            k += 1
    return out


@njit(cache=True)
def restricted_keys(star, tet_neighbors, restricted):
    """Keys ``4 * t + i`` of the restricted facets of the tets ``star`` (with repeats), each
    seen from its smaller tet id ``t`` (its local index ``i`` there), for
    :func:`collect_restricted_faces`: sorted and distinct by the caller."""
    keys = np.empty(4 * star.shape[0], np.int64)
    k = 0
    for h in range(star.shape[0]):
        s = star[h]
        for i in range(4):
            if restricted[s, i]:
                n = tet_neighbors[s, i]
                if s < n:
                    keys[k] = 4 * s + i
                else:
                    keys[k] = 4 * n + _mirror_index(tet_neighbors, n, s)
                k += 1
    return keys[:k].copy()


@njit(cache=True)
def collect_restricted_faces(restricted, tet_alive, tet_vertices, tet_neighbors, labels, n_tets, near, keys,
                             from_keys):
    """The restricted facets with a vertex in ``near`` (all: every vertex), once each, seen
    from their finite side, in the order of their smaller tet id and local index.

    Parameters
    ----------
    near : (N,) bool
        Over the vertices: which faces to list (refinement's manifold check lists the faces at
        the vertices whose stars changed).
    keys : (K,) int64, ascending and distinct
        With ``from_keys``: the facets ``4 * t + i`` to read, among which every restricted
        facet with a vertex in ``near`` (:func:`restricted_keys` of the stars of those vertices),
        instead of a pass over every tet: the same lists.

    Returns
    -------
    faces : (F, 3) int64 vertex ids (from the finite tet, ``FACE_VERTICES`` order)
    pairs : (F, 2) int64 sorted label pairs
    fin, fi : (F,) int64 the finite tet and the facet's local index in it
    """
    count = 0  # the restricted facets (an upper bound of those listed)
    if from_keys:
        count = keys.shape[0]
    else:
        for t in range(n_tets):
            if not tet_alive[t]:
                continue
            for i in range(4):
                if restricted[t, i] and t < tet_neighbors[t, i]:
                    count += 1
    faces = np.empty((count, 3), np.int64)
    pairs = np.empty((count, 2), np.int64)
    fin = np.empty(count, np.int64)
    fi = np.empty(count, np.int64)
    k = 0
    n_rows = keys.shape[0] if from_keys else 4 * n_tets
    for r in range(n_rows):
        key = keys[r] if from_keys else r
        t = key >> 2
        i = key & 3
        if not tet_alive[t]:
            continue
        n = tet_neighbors[t, i]
        if not (restricted[t, i] and t < n):
            continue
        f = t
        li = i
        if tet_vertices[t, 0] < 0 or tet_vertices[t, 1] < 0 or tet_vertices[t, 2] < 0 or tet_vertices[t, 3] < 0:
            f = n
            li = _mirror_index(tet_neighbors, n, t)
        listed = False
        for c in range(3):
            v = tet_vertices[f, FACE_VERTICES[li, c]]
            faces[k, c] = v
            listed = listed or near[v]
        if not listed:
            continue
        a = labels[t]
        b = labels[n]
        if a > b:
            a, b = b, a
        pairs[k, 0] = a
        pairs[k, 1] = b
        fin[k] = f
        fi[k] = li
        k += 1
    return faces[:k].copy(), pairs[:k].copy(), fin[:k].copy(), fi[:k].copy()
