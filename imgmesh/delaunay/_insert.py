"""Numba kernels of the incremental regular triangulation: location, conflicts, insertion.

State is a set of plain arrays so that other compiled code can call these kernels directly:

``pts (V, 3) f8, wts (V,) f8, rank (V,) i8, vstat (V,) i1, vtet (V,) i4, vmark (V,) i8`` --
vertices;
``tv (T, 4) i4, tn (T, 4) i4, alive (T,) bool, mark (T,) i4`` -- tetrahedra;
``meta (16,) i8`` -- scalars (see the ``M_*`` constants);
``rank[v]`` orders the symbolic perturbation (the final vertex id; it differs from ``v`` only
while a batch is inserted in spatial order before relabelling);
``cav (W,) i4, bnd (W2,) i4, newt (W2,) i4, hkey (H,) i8, hval (H,) i4, hstamp (H,) i8`` --
work space of one insertion (``H`` a power of two).

Tetrahedra.  ``tv[t]`` lists four vertex ids, ``-1`` (:data:`INF`) for the infinite vertex;
``tn[t, i]`` is the tetrahedron across the face opposite ``tv[t, i]``.  Finite tetrahedra are
positively oriented (``orient3d > 0``).  An infinite tetrahedron is oriented as if the infinite
vertex were a finite point beyond its hull face: replacing ``INF`` by such a point gives a
positive tetrahedron.  Dead tetrahedra are chained in a free list through ``tn[t, 0]``.

Conflicts.  A point ``p`` conflicts with a finite tetrahedron when the perturbed power test is
positive; with an infinite one when ``p`` lies strictly beyond its hull face, or on the hull
plane and in conflict with the finite tetrahedron across that face (the limit of the orthosphere;
the perturbed value does not depend on that tetrahedron's fourth vertex, so the rule is the
2D perturbed test of Devillers & Teillaud on the hull plane).  Cavities are found by breadth-first
search from the tetrahedron containing ``p`` and re-triangulated by Bowyer-Watson: each boundary
face ``(c, j)`` of the cavity gives ``c`` with vertex ``j`` replaced by ``p``, which keeps the
orientation convention.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._predicates import (
    orient3d,
    orient3d_filter,
    power_test,
    power_test_filter,
    sos_perturbation,
)

INF = -1

# vertex_status values
V_IN = 0
V_HIDDEN = 1
V_DUPLICATE = 2
V_REMOVED = 3
V_PENDING = 4  # stored, waiting for four affinely independent points

# insertion results (negative: retry after growing)
R_INSERTED = 0
R_HIDDEN = 1
R_DUPLICATE = 2
R_NEED_TETS = -1
R_NEED_WORK = -2
R_DEFER = -3  # (split insertion: the point is left to the serial pass)

# meta slots
M_USED = 0  # high-water mark of tetrahedron slots
M_FREE = 1  # head of the free list (-1: empty)
M_NFREE = 2
M_STAMP = 3
M_RNG = 4
M_LAST = 5  # a recently created tetrahedron (location hint)
M_NCAV = 6  # size of the last cavity
M_NNEW = 7  # number of tetrahedra created by the last insertion
M_NHIDDEN = 8
M_WEIGHTED = 9  # 1 once any non-zero weight was inserted
M_NALIVE = 10
M_MARKBASE = 11  # mark[] holds stamp - meta[M_MARKBASE] (int32)
M_NLOG = 12  # tetrahedra recorded in the creation log of insert_many (-1: the log overflowed)
META_SIZE = 16

_LCG_A = 6364136223846793005
_LCG_C = 1442695040888963407


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def new_meta():
    meta = np.zeros(META_SIZE, dtype=np.int64)
    meta[M_FREE] = -1
    meta[M_LAST] = -1
    meta[M_RNG] = 88172645463325252
    return meta


@njit(cache=True, no_cpython_wrapper=True)
def tet_stamp(meta, mark):
    """A fresh stamp: returns ``(stamp, local)``; ``local`` (for ``mark``) stays in int32."""
    stamp = meta[M_STAMP] + 2
    meta[M_STAMP] = stamp
    local = stamp - meta[M_MARKBASE]
    if local > 2000000000:
        mark[:] = 0
        meta[M_MARKBASE] = stamp - 2
        local = 2
    return stamp, local


@njit(cache=True, no_cpython_wrapper=True)
def inf_index(tv, t):
    for i in range(4):
        if tv[t, i] < 0:
            return i
    return -1


@njit(cache=True, no_cpython_wrapper=True)
def is_finite(tv, t):
    return tv[t, 0] >= 0 and tv[t, 1] >= 0 and tv[t, 2] >= 0 and tv[t, 3] >= 0


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _coord(pts, tv, t, i, f, px, py, pz):
    if i == f:
        return px, py, pz
    u = tv[t, i]
    return pts[u, 0], pts[u, 1], pts[u, 2]


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def orient_sub(pts, tv, t, f, px, py, pz):
    """orient3d of tetrahedron ``t`` with its vertex ``f`` replaced by ``p``.

    The other three vertices must be finite. (``np.int64(i)``, not the literal ``i``: one
    compilation of ``_coord`` instead of four.)
    """
    ax, ay, az = _coord(pts, tv, t, np.int64(0), f, px, py, pz)
    bx, by, bz = _coord(pts, tv, t, np.int64(1), f, px, py, pz)
    cx, cy, cz = _coord(pts, tv, t, np.int64(2), f, px, py, pz)
    dx, dy, dz = _coord(pts, tv, t, np.int64(3), f, px, py, pz)
    return orient3d(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz)


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def power_ids(pts, wts, rank, a, b, c, d, px, py, pz, pw, pid):
    """Perturbed power test of point ``p`` (perturbation rank ``pid``) against finite
    ``(a, b, c, d)``; ``rank[v]`` orders the perturbation of vertex ``v`` (read only on ties)."""
    ax, ay, az = pts[a, 0], pts[a, 1], pts[a, 2]
    bx, by, bz = pts[b, 0], pts[b, 1], pts[b, 2]
    cx, cy, cz = pts[c, 0], pts[c, 1], pts[c, 2]
    dx, dy, dz = pts[d, 0], pts[d, 1], pts[d, 2]
    s = power_test(ax, ay, az, wts[a], bx, by, bz, wts[b], cx, cy, cz, wts[c],
                   dx, dy, dz, wts[d], px, py, pz, pw)
    if s != 0:
        return s
    return sos_perturbation(ax, ay, az, rank[a], bx, by, bz, rank[b], cx, cy, cz, rank[c],
                            dx, dy, dz, rank[d], px, py, pz, pid)


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def sos_ids(pts, rank, a, b, c, d, px, py, pz, pid):
    """Perturbation tie-break (the unperturbed power test being zero) for finite tet ids."""
    return sos_perturbation(pts[a, 0], pts[a, 1], pts[a, 2], rank[a],
                            pts[b, 0], pts[b, 1], pts[b, 2], rank[b],
                            pts[c, 0], pts[c, 1], pts[c, 2], rank[c],
                            pts[d, 0], pts[d, 1], pts[d, 2], rank[d], px, py, pz, pid)


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _inf_conflict(pts, wts, rank, tv, tn, t, px, py, pz, pw, pid):
    k = inf_index(tv, t)
    s = orient_sub(pts, tv, t, k, px, py, pz)
    if s != 0:
        return s > 0
    n = tn[t, k]
    return power_ids(pts, wts, rank, tv[n, 0], tv[n, 1], tv[n, 2], tv[n, 3],
                     px, py, pz, pw, pid) > 0


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def in_conflict(pts, wts, rank, tv, tn, t, px, py, pz, pw, pid):
    """Whether point ``p`` (weight ``pw``, perturbation rank ``pid``) conflicts with tet ``t``."""
    a = tv[t, 0]
    b = tv[t, 1]
    c = tv[t, 2]
    d = tv[t, 3]
    if a >= 0 and b >= 0 and c >= 0 and d >= 0:
        return power_ids(pts, wts, rank, a, b, c, d, px, py, pz, pw, pid) > 0
    return _inf_conflict(pts, wts, rank, tv, tn, t, px, py, pz, pw, pid)


@njit(cache=True, no_cpython_wrapper=True)
def any_alive(alive, meta):
    for t in range(meta[M_USED]):
        if alive[t]:
            return t
    return -1


@njit(cache=True, no_cpython_wrapper=True)
def on_side(pts, tv, t, axis, split, side):
    """Whether tet ``t`` lies in half-space ``side`` of the split insertion: four finite
    vertices, each with coordinate ``axis`` below ``split`` (side 0) or at least ``split``
    (side 1)."""
    for i in range(4):
        u = tv[t, i]
        if u < 0:
            return False
        if (pts[u, axis] >= split) != (side == 1):
            return False
    return True


# --------------------------------------------------------------------------------------------
# point location: stochastic visibility walk
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def locate(pts, tv, tn, alive, meta, px, py, pz, hint, axis, split, side):
    """A live tetrahedron whose closure contains ``p``; an infinite one (whose hull face sees
    ``p`` strictly) when ``p`` is outside the convex hull.  ``-1`` if there is no tetrahedron.

    With ``side`` 0 or 1 (the split insertion, :func:`insert_many` with a side) the walk starts from
    ``hint`` or ``meta[M_LAST]`` and stays on tets of that side (:func:`on_side`), and an
    orientation the filter cannot decide is not computed exactly: it returns ``-2`` instead
    (the point is left to the serial pass). ``side`` -1: the whole triangulation."""
    used = meta[M_USED]
    t = hint
    if side >= 0:
        # (the side is checked before ``alive``: a row of the other side may be rewritten)
        if t < 0 or t >= used or not on_side(pts, tv, t, axis, split, side) or not alive[t]:
            t = meta[M_LAST]
            if t < 0 or t >= used or not on_side(pts, tv, t, axis, split, side) or not alive[t]:
                return -2
    elif t < 0 or t >= used or not alive[t]:
        t = meta[M_LAST]
        if t < 0 or t >= used or not alive[t]:
            t = any_alive(alive, meta)
            if t < 0:
                return -1
    k = inf_index(tv, t)
    if k >= 0:
        if orient_sub(pts, tv, t, k, px, py, pz) > 0:
            return t
        t = tn[t, k]
    # Hot loop written out by hand: helpers taking arrays cost reference counting here.
    rng = meta[M_RNG]
    prev = -1
    while True:
        rng = rng * _LCG_A + _LCG_C
        r = (rng >> 40) & 3
        a = tv[t, 0]
        b = tv[t, 1]
        c = tv[t, 2]
        d = tv[t, 3]
        ax, ay, az = pts[a, 0], pts[a, 1], pts[a, 2]
        bx, by, bz = pts[b, 0], pts[b, 1], pts[b, 2]
        cx, cy, cz = pts[c, 0], pts[c, 1], pts[c, 2]
        dx, dy, dz = pts[d, 0], pts[d, 1], pts[d, 2]
        # Cross a face that the filter certifies; only if there is none, settle the
        # uncertain faces exactly (on lattices p often lies on face planes).
        moved = False
        n_unsure = 0
        unsure = 0
        for s in range(4):
            f = (r + s) & 3
            n = tn[t, f]
            if n == prev:
                continue
            if f == 0:
                o = orient3d_filter(px, py, pz, bx, by, bz, cx, cy, cz, dx, dy, dz)
            elif f == 1:
                o = orient3d_filter(ax, ay, az, px, py, pz, cx, cy, cz, dx, dy, dz)
            elif f == 2:
                o = orient3d_filter(ax, ay, az, bx, by, bz, px, py, pz, dx, dy, dz)
            else:
                o = orient3d_filter(ax, ay, az, bx, by, bz, cx, cy, cz, px, py, pz)
            if o == -1:
                prev = t
                t = n
                moved = True
                break
            if o == 2:
                unsure |= 1 << f
                n_unsure += 1
        if side >= 0:
            if not moved and n_unsure > 0:
                meta[M_RNG] = rng
                return -2
            if moved and not on_side(pts, tv, np.int64(t), axis, split, side):
                meta[M_RNG] = rng
                return -2
            if not moved:
                break
            continue
        if not moved and n_unsure > 0:
            for s in range(4):
                f = (r + s) & 3
                if not (unsure >> f) & 1:
                    continue
                if f == 0:
                    o = orient3d(px, py, pz, bx, by, bz, cx, cy, cz, dx, dy, dz)
                elif f == 1:
                    o = orient3d(ax, ay, az, px, py, pz, cx, cy, cz, dx, dy, dz)
                elif f == 2:
                    o = orient3d(ax, ay, az, bx, by, bz, px, py, pz, dx, dy, dz)
                else:
                    o = orient3d(ax, ay, az, bx, by, bz, cx, cy, cz, px, py, pz)
                if o < 0:
                    prev = t
                    t = tn[t, f]
                    moved = True
                    break
        if not moved:
            break
        if tv[t, 0] < 0 or tv[t, 1] < 0 or tv[t, 2] < 0 or tv[t, 3] < 0:
            break
    meta[M_RNG] = rng
    return t


# --------------------------------------------------------------------------------------------
# cavity search (no mutation of the triangulation)
# --------------------------------------------------------------------------------------------
@njit(cache=True, no_cpython_wrapper=True)
def find_cavity(pts, wts, rank, tv, tn, alive, mark, meta, cav, bnd, px, py, pz, pw, pid, t, axis, split, side):
    """Breadth-first conflict search from ``t`` (which must be in conflict).

    Fills ``cav[:ncav]`` with the conflicting tetrahedra and ``bnd[:nb]`` with the boundary faces
    encoded ``4 * tet + face``.  Returns ``(ncav, nb)``, or ``(R_NEED_WORK, 0)`` on overflow.
    With ``side`` 0 or 1 (:func:`insert_many` with a side) every tet the search reaches must lie on that
    side and every power test must be decided by its filter; otherwise ``(R_DEFER, 0)``, with
    the triangulation untouched. ``side`` -1: the whole triangulation.
    """
    stamp, ls = tet_stamp(meta, mark)
    w = cav.shape[0]
    wb = bnd.shape[0]
    cav[0] = t
    mark[t] = ls
    ncav = 1
    nb = 0
    i = 0
    while i < ncav:
        c = cav[i]
        i += 1
        for j in range(4):
            n = tn[c, j]
            if side >= 0 and not on_side(pts, tv, np.int64(n), axis, split, side):
                return R_DEFER, 0
            mn = mark[n]
            if mn == ls:
                continue
            if mn == ls + 1:
                conflict = False
            else:
                va = tv[n, 0]
                vb = tv[n, 1]
                vc = tv[n, 2]
                vd = tv[n, 3]
                if side >= 0:
                    r = power_test_filter(pts[va, 0], pts[va, 1], pts[va, 2], wts[va],
                                          pts[vb, 0], pts[vb, 1], pts[vb, 2], wts[vb],
                                          pts[vc, 0], pts[vc, 1], pts[vc, 2], wts[vc],
                                          pts[vd, 0], pts[vd, 1], pts[vd, 2], wts[vd], px, py, pz, pw)
                    if r == 2:
                        return R_DEFER, 0
                    conflict = r > 0
                elif va >= 0 and vb >= 0 and vc >= 0 and vd >= 0:
                    r = power_test(pts[va, 0], pts[va, 1], pts[va, 2], wts[va],
                                   pts[vb, 0], pts[vb, 1], pts[vb, 2], wts[vb],
                                   pts[vc, 0], pts[vc, 1], pts[vc, 2], wts[vc],
                                   pts[vd, 0], pts[vd, 1], pts[vd, 2], wts[vd], px, py, pz, pw)
                    if r == 0:
                        r = sos_ids(pts, rank, va, vb, vc, vd, px, py, pz, pid)
                    conflict = r > 0
                else:
                    # infinite tet: p beyond its hull face, or on the hull plane and in
                    # conflict with the finite tet across it (written out: see locate)
                    if va < 0:
                        k = 0
                        o = orient3d(px, py, pz, pts[vb, 0], pts[vb, 1], pts[vb, 2],
                                     pts[vc, 0], pts[vc, 1], pts[vc, 2],
                                     pts[vd, 0], pts[vd, 1], pts[vd, 2])
                    elif vb < 0:
                        k = 1
                        o = orient3d(pts[va, 0], pts[va, 1], pts[va, 2], px, py, pz,
                                     pts[vc, 0], pts[vc, 1], pts[vc, 2],
                                     pts[vd, 0], pts[vd, 1], pts[vd, 2])
                    elif vc < 0:
                        k = 2
                        o = orient3d(pts[va, 0], pts[va, 1], pts[va, 2],
                                     pts[vb, 0], pts[vb, 1], pts[vb, 2], px, py, pz,
                                     pts[vd, 0], pts[vd, 1], pts[vd, 2])
                    else:
                        k = 3
                        o = orient3d(pts[va, 0], pts[va, 1], pts[va, 2],
                                     pts[vb, 0], pts[vb, 1], pts[vb, 2],
                                     pts[vc, 0], pts[vc, 1], pts[vc, 2], px, py, pz)
                    if o != 0:
                        conflict = o > 0
                    else:
                        m = tn[n, k]
                        ma = tv[m, 0]
                        mb = tv[m, 1]
                        mc = tv[m, 2]
                        md = tv[m, 3]
                        r = power_test(pts[ma, 0], pts[ma, 1], pts[ma, 2], wts[ma],
                                       pts[mb, 0], pts[mb, 1], pts[mb, 2], wts[mb],
                                       pts[mc, 0], pts[mc, 1], pts[mc, 2], wts[mc],
                                       pts[md, 0], pts[md, 1], pts[md, 2], wts[md],
                                       px, py, pz, pw)
                        if r == 0:
                            r = sos_ids(pts, rank, ma, mb, mc, md, px, py, pz, pid)
                        conflict = r > 0
            if not conflict:
                mark[n] = ls + 1
                if nb >= wb:
                    return R_NEED_WORK, 0
                bnd[nb] = 4 * c + j
                nb += 1
            else:
                mark[n] = ls
                if ncav >= w:
                    return R_NEED_WORK, 0
                cav[ncav] = n
                ncav += 1
    return ncav, nb


@njit(cache=True, no_cpython_wrapper=True)
def _classify(pts, wts, rank, vstat, tv, tn, alive, meta, px, py, pz, pw, pid, hint, axis, split, side):
    """Locate ``p`` and classify it: returns ``(status, t)`` with status ``R_INSERTED`` (``t`` in
    conflict), ``R_DUPLICATE`` (``t`` = the existing vertex) or ``R_HIDDEN``. With ``side`` 0 or
    1 (:func:`insert_many` with a side) the walk stays on that side and the conflict test is the filter's:
    ``(R_DEFER, 0)`` when either cannot decide."""
    t = locate(pts, tv, tn, alive, meta, px, py, pz, hint, axis, split, side)
    if side >= 0 and t < 0:
        return R_DEFER, 0
    if is_finite(tv, t):
        for i in range(4):
            u = tv[t, i]
            if pts[u, 0] == px and pts[u, 1] == py and pts[u, 2] == pz:
                return R_DUPLICATE, u
        if side >= 0:
            a = tv[t, 0]
            b = tv[t, 1]
            c = tv[t, 2]
            d = tv[t, 3]
            if power_test_filter(pts[a, 0], pts[a, 1], pts[a, 2], wts[a], pts[b, 0], pts[b, 1], pts[b, 2], wts[b],
                                 pts[c, 0], pts[c, 1], pts[c, 2], wts[c], pts[d, 0], pts[d, 1], pts[d, 2], wts[d],
                                 px, py, pz, pw) != 1:
                return R_DEFER, 0
        elif not in_conflict(pts, wts, rank, tv, tn, t, px, py, pz, pw, pid):
            return R_HIDDEN, t
    return R_INSERTED, t


@njit(cache=True)
def conflict_region(pts, wts, rank, vstat, tv, tn, alive, mark, meta, cav, bnd,
                    px, py, pz, pw, pid, hint):
    """Tetrahedra that inserting ``p`` would delete: returns ``ncav`` (``cav[:ncav]``), ``0`` for
    duplicate or hidden points, or ``R_NEED_WORK``."""
    st, t = _classify(pts, wts, rank, vstat, tv, tn, alive, meta, px, py, pz, pw, pid, hint,
                      np.int64(0), 0.0, np.int64(-1))
    if st != R_INSERTED:
        return 0
    ncav, nb = find_cavity(pts, wts, rank, tv, tn, alive, mark, meta, cav, bnd,
                           px, py, pz, pw, pid, t, np.int64(0), 0.0, np.int64(-1))
    return ncav


# --------------------------------------------------------------------------------------------
# insertion
# --------------------------------------------------------------------------------------------
@njit(cache=True, no_cpython_wrapper=True)
def alloc_tet(tn, alive, meta):
    f = meta[M_FREE]
    if f >= 0:
        meta[M_FREE] = tn[f, 0]
        meta[M_NFREE] -= 1
        t = f
    else:
        t = meta[M_USED]
        meta[M_USED] = t + 1
    alive[t] = True
    return t


@njit(cache=True, no_cpython_wrapper=True)
def release_tet(tn, alive, meta, t):
    alive[t] = False
    tn[t, 0] = meta[M_FREE]
    meta[M_FREE] = t
    meta[M_NFREE] += 1


@njit(cache=True)
def free_slots(tv, meta):
    return meta[M_NFREE] + tv.shape[0] - meta[M_USED]


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _edge_hash(key, mask):
    return ((key * 0x9E3779B1) ^ (key >> 29)) & mask


@njit(cache=True, no_cpython_wrapper=True)
def fill_cavity(tv, tn, alive, meta, vstat, vtet, vmark, cav, ncav, bnd, nb, newt,
                hkey, hval, hstamp, v):
    """Bowyer-Watson: replace the cavity ``cav[:ncav]`` (boundary ``bnd[:nb]``) by the cone from
    vertex ``v``; new tetrahedra in ``newt[:nb]``.  Capacity must have been checked."""
    stamp = meta[M_STAMP]
    # a table of about 4 * nb slots: small enough to stay in L1
    mask = 15
    while mask + 1 < 4 * nb:
        mask = 2 * mask + 1
    for q in range(nb):
        code = bnd[q]
        c = code >> 2
        j = code & 3
        nt = meta[M_FREE]
        if nt >= 0:
            meta[M_FREE] = tn[nt, 0]
            meta[M_NFREE] -= 1
        else:
            nt = meta[M_USED]
            meta[M_USED] = nt + 1
        alive[nt] = True
        newt[q] = nt
        o = tn[c, j]
        for i in range(4):
            tv[nt, i] = tv[c, i]
        tv[nt, j] = v
        tn[nt, j] = o
        for i in range(4):
            if tn[o, i] == c:
                tn[o, i] = nt
                break
    for q in range(nb):
        nt = newt[q]
        j = bnd[q] & 3
        for k in range(4):
            if k == j:
                continue
            a = -2
            b = -2
            for m in range(4):
                if m != j and m != k:
                    if a == -2:
                        a = tv[nt, m]
                    else:
                        b = tv[nt, m]
            if a > b:
                a, b = b, a
            key = (np.int64(a + 1) << 32) | np.int64(b + 1)
            s = _edge_hash(key, mask)
            while True:
                if hstamp[s] != stamp:
                    hstamp[s] = stamp
                    hkey[s] = key
                    hval[s] = 4 * nt + k
                    break
                if hkey[s] == key:
                    other = hval[s]
                    nt2 = other >> 2
                    tn[nt, k] = nt2
                    tn[nt2, other & 3] = nt
                    break
                s = (s + 1) & mask
    for q in range(nb):
        nt = newt[q]
        for i in range(4):
            u = tv[nt, i]
            if u >= 0:
                vtet[u] = nt
    if meta[M_WEIGHTED] != 0:
        # vertices of the cavity that are not on its boundary are now hidden
        for q in range(nb):
            nt = newt[q]
            for i in range(4):
                u = tv[nt, i]
                if u >= 0:
                    vmark[u] = stamp
        for q in range(ncav):
            c = cav[q]
            for i in range(4):
                u = tv[c, i]
                if u >= 0 and vmark[u] != stamp:
                    vmark[u] = stamp
                    vstat[u] = V_HIDDEN
                    vtet[u] = -1
                    meta[M_NHIDDEN] += 1
    head = meta[M_FREE]
    for q in range(ncav):
        c = cav[q]
        alive[c] = False
        tn[c, 0] = head
        head = c
    meta[M_FREE] = head
    meta[M_NFREE] += ncav
    vstat[v] = V_IN
    meta[M_LAST] = newt[0]
    meta[M_NCAV] = ncav
    meta[M_NNEW] = nb
    meta[M_NALIVE] += nb - ncav


@njit(cache=True, inline="always")
def insert_vertex(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, meta,
                  cav, bnd, newt, hkey, hval, hstamp, v, hint, axis, split, side):
    """Insert vertex ``v`` (coordinates already in ``pts[v]``).

    Returns ``(status, info)``: ``(R_INSERTED, first new tet)``, ``(R_DUPLICATE, existing
    vertex)``, ``(R_HIDDEN, containing tet)``, or ``(R_NEED_TETS | R_NEED_WORK, 0)`` with the
    triangulation unchanged. With ``side`` 0 or 1 (:func:`insert_many` with a side: the point stays on that
    side of the split or is left alone) also ``(R_DEFER, 0)``, unchanged; ``side`` -1: the
    whole triangulation.  Cavity in ``cav[:meta[M_NCAV]]``, new tets in
    ``newt[:meta[M_NNEW]]``; the deleted tets keep their ``tv`` rows until they are reused.
    """
    px = pts[v, 0]
    py = pts[v, 1]
    pz = pts[v, 2]
    pw = wts[v]
    if pw != 0.0:
        meta[M_WEIGHTED] = 1
    meta[M_NCAV] = 0
    meta[M_NNEW] = 0
    pid = rank[v]
    st, t = _classify(pts, wts, rank, vstat, tv, tn, alive, meta, px, py, pz, pw, pid, hint, axis, split, side)
    if st == R_DEFER:
        return R_DEFER, 0
    if st == R_DUPLICATE:
        vstat[v] = V_DUPLICATE
        vtet[v] = -1
        return R_DUPLICATE, t
    if st == R_HIDDEN:
        vstat[v] = V_HIDDEN
        vtet[v] = -1
        meta[M_NHIDDEN] += 1
        return R_HIDDEN, t
    ncav, nb = find_cavity(pts, wts, rank, tv, tn, alive, mark, meta, cav, bnd,
                           px, py, pz, pw, pid, t, axis, split, side)
    if ncav < 0:  # (R_NEED_WORK, or R_DEFER on a side)
        return ncav, 0
    if hkey.shape[0] < 4 * nb or newt.shape[0] < nb:
        return R_NEED_WORK, 0
    if free_slots(tv, meta) < nb:
        return R_NEED_TETS, 0
    fill_cavity(tv, tn, alive, meta, vstat, vtet, vmark, cav, ncav, bnd, nb, newt,
                hkey, hval, hstamp, v)
    return R_INSERTED, newt[0]


@njit(cache=True, no_cpython_wrapper=True)
def log_new(log, meta, newt):
    """Append the last insertion's new tets (``newt[:meta[M_NNEW]]``) to the creation ``log``
    from ``meta[M_NLOG]`` on; once it would overflow, ``meta[M_NLOG]`` becomes -1 for good."""
    n = meta[M_NLOG]
    if n < 0:
        return
    m = meta[M_NNEW]
    if n + m > log.shape[0]:
        meta[M_NLOG] = -1
    else:
        for q in range(m):
            log[n + q] = newt[q]
        meta[M_NLOG] = n + m


@njit(cache=True)
def insert_many(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, meta,
                cav, bnd, newt, hkey, hval, hstamp, order, start, out, log, hints, sides, side, axis, split,
                deferred):
    """Insert ``order[start:]`` one after the other, each located from the previous one, or
    from ``hints[i]`` (int64, a tet near ``order[i]``'s point; -1: the previous one) when
    ``hints`` is not empty.

    ``out[i]`` receives the id of ``order[i]``'s vertex (the existing vertex for duplicates).
    When ``log`` is not empty, the ids of the tetrahedra created are appended to it from
    ``meta[M_NLOG]`` on (some of them may die again within the batch); once it is full,
    ``meta[M_NLOG]`` becomes -1 and logging stops (the caller then scans instead).
    Returns ``(next_index, code)``; ``code < 0`` asks the caller to grow and call again.

    With ``side`` 0 or 1, one side of a split insertion (see the notes below): only the points
    with ``sides[i] == side`` are inserted, each only if it stays on that side (``axis``,
    ``split``), and the others of that side get ``deferred[i] = True`` (off the side, undecided
    by the filters, or beyond the side's pool); it returns ``(order.shape[0], 0)``. ``meta`` is
    then the side's copy of the scalars (:func:`split_pools`: its free list is its pool of rows,
    and the rows its cavities free, ``M_USED`` its capacity, its stamps a range of its own), and
    ``hints`` must hold only tets alive before the split (a row of the other side's pool is
    never a hint: its old contents could pass for a tet of this side while that side rewrites
    it). Unweighted triangulations and points only (no vertex becomes hidden). ``side`` -1 (with ``sides`` and
    ``deferred`` empty): the whole triangulation. (One kernel for both: the insertion inlined
    into it is compiled once.)
    """
    logging = log.shape[0] > 0
    hinted = hints.shape[0] > 0
    for i in range(start, order.shape[0]):
        if side >= 0 and sides[i] != side:
            continue
        v = order[i]
        hint = meta[M_LAST]
        if hinted and hints[i] >= 0:
            hint = hints[i]
        st, info = insert_vertex(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, meta,
                                 cav, bnd, newt, hkey, hval, hstamp, v, hint, axis, split, side)
        if st < 0:
            if side < 0:
                return i, st
            deferred[i] = True  # (left to the serial pass)
            continue
        out[i] = info if st == R_DUPLICATE else v
        if logging and st == R_INSERTED:
            log_new(log, meta, newt)
    return order.shape[0], 0


# --------------------------------------------------------------------------------------------
# split insertion: a batch in two half-spaces, the two inserted side by side
# --------------------------------------------------------------------------------------------
# A batch is split at a plane ``coordinate axis == split``. Side 0 inserts its points (those
# below the plane) one after the other, side 1 the others, each touching only tets whose four
# vertices are on its side (``on_side``): the walk, every tet of the cavity and every tet
# across its boundary. A point whose walk or cavity reaches another tet, or needs an exact
# predicate, is left for the serial pass after both sides (``R_DEFER``). So neither side reads
# anything the other writes (the other side's rows, old or new, hold only vertices of its own
# side, which ``on_side`` rejects before anything else is read from them, and tets across the
# plane are never changed), each side allocates from a pool of rows of its own (taken from the
# free list, then fresh) and uses its own stamps, and the result is the same whether the sides run one after the other or at
# once. The triangulation is the same set of simplices as serial insertion gives (Delaunay
# triangulations in general position are unique; every degenerate test goes to the serial
# pass, which perturbs symbolically by the vertices' ranks).
@njit(cache=True, parallel=True)
def insert_sides_parallel(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, metas, cav, bnd, newt, hkey,
                          hval, hstamp, order, sides, axis, split, hints, out, deferred, logs):
    """Both sides of a split insertion on numba's threads (:func:`insert_many` with ``side`` 0
    and 1; row ``s`` of ``metas``, of the work arrays and of ``logs`` is side ``s``'s): the same
    arrays as the two calls one after the other."""
    for s in prange(2):
        insert_many(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, metas[s], cav[s], bnd[s], newt[s],
                    hkey[s], hval[s], hstamp[s], order, np.int64(0), out, logs[s], hints, sides, np.int64(s),
                    axis, split, deferred)


@njit(cache=True)
def split_pools(tn, alive, meta, metas, sizes, stamp_span):
    """Prepare the two sides of a split insertion: side ``s`` gets ``sizes[s]`` rows of its own
    as its free list (chained through ``tn[:, 0]``): rows of the free list first, then fresh
    rows from ``meta[M_USED]`` on (the caller made room). Each side's ``M_USED`` is the capacity
    (so it takes no other row), its stamps start at ``meta[M_STAMP] + s * stamp_span``, and it
    has its own random walk state, no last tet and an empty log."""
    cap = tn.shape[0]
    for s in range(2):
        for k in range(META_SIZE):
            metas[s, k] = meta[k]
        head = -1
        for q in range(sizes[s]):
            t = alloc_tet(tn, alive, meta)  # (a free row, else a fresh one)
            alive[t] = False
            tn[t, 0] = head
            head = t
        metas[s, M_FREE] = head
        metas[s, M_NFREE] = sizes[s]
        metas[s, M_USED] = cap
        metas[s, M_STAMP] = meta[M_STAMP] + s * stamp_span
        metas[s, M_RNG] = meta[M_RNG] + _LCG_C * (s + 1)
        metas[s, M_LAST] = -1
        metas[s, M_NALIVE] = 0
        metas[s, M_NHIDDEN] = 0
        metas[s, M_NLOG] = 0


@njit(cache=True)
def merge_sides(tn, meta, metas):
    """After a split insertion: the rows left in each side's free list join the free list
    (side 1's, then side 0's in front), the live-tet count and the stamps follow the sides,
    and the last tet is side 0's (side 1's when side 0 made none)."""
    for s in (1, 0):
        head = metas[s, M_FREE]
        if head < 0:
            continue
        tail = head
        while tn[tail, 0] >= 0:
            tail = tn[tail, 0]
        tn[tail, 0] = meta[M_FREE]
        meta[M_FREE] = head
        meta[M_NFREE] += metas[s, M_NFREE]
    meta[M_NALIVE] += metas[0, M_NALIVE] + metas[1, M_NALIVE]
    meta[M_STAMP] = max(metas[0, M_STAMP], metas[1, M_STAMP])
    if metas[0, M_LAST] >= 0:
        meta[M_LAST] = metas[0, M_LAST]
    elif metas[1, M_LAST] >= 0:
        meta[M_LAST] = metas[1, M_LAST]
