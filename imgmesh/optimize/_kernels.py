"""Numba kernels of :mod:`imgmesh.optimize`.

They read a regular triangulation's arrays (``tet_vertices`` with -1 for the infinite vertex,
``tet_neighbors``, ``points``, ``weights``) and a label per tet id. Geometry is floating point:
it predicts what a weight change would do; the exact triangulation makes the change and the
caller checks the prediction. Face ``i`` of a tet is the face opposite its local vertex ``i``.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# status codes of plan_weight
PLAN_OK = 0
PLAN_HULL = 1  # the region reaches the infinite vertex
PLAN_OVERFLOW = 2  # the region is larger than the buffers
PLAN_HIDDEN = 3  # a vertex would disappear
PLAN_SHAPE = 4  # the predicted star is not a proper cone (inverted tet, open link)
PLAN_INTERFACE = 5  # an interface face would change


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _dihedral_cos(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """Cosine of the dihedral angle at edge ab between faces abc and abd."""
    ex, ey, ez = bx - ax, by - ay, bz - az
    ux, uy, uz = cx - ax, cy - ay, cz - az
    vx, vy, vz = dx - ax, dy - ay, dz - az
    n1x, n1y, n1z = ey * uz - ez * uy, ez * ux - ex * uz, ex * uy - ey * ux
    n2x, n2y, n2z = ey * vz - ez * vy, ez * vx - ex * vz, ex * vy - ey * vx
    den = math.sqrt((n1x * n1x + n1y * n1y + n1z * n1z) * (n2x * n2x + n2y * n2y + n2z * n2z))
    if den == 0.0:
        return 1.0
    return (n1x * n2x + n1y * n2y + n1z * n2z) / den


@njit(cache=True, no_cpython_wrapper=True)
def _min_dihedral_xyz(P):
    best = 1.0
    for e in range(6):
        if e == 0:
            i, j, k, m = 0, 1, 2, 3
        elif e == 1:
            i, j, k, m = 0, 2, 1, 3
        elif e == 2:
            i, j, k, m = 0, 3, 1, 2
        elif e == 3:
            i, j, k, m = 1, 2, 0, 3
        elif e == 4:
            i, j, k, m = 1, 3, 0, 2
        else:
            i, j, k, m = 2, 3, 0, 1
        cs = _dihedral_cos(P[i, 0], P[i, 1], P[i, 2], P[j, 0], P[j, 1], P[j, 2],
                           P[k, 0], P[k, 1], P[k, 2], P[m, 0], P[m, 1], P[m, 2])
        if e == 0 or cs > best:
            best = cs
    if best > 1.0:
        best = 1.0
    return math.degrees(math.acos(best))


@njit(cache=True)
def min_dihedral(points, a, b, c, d):
    """Smallest dihedral angle (degrees) of tet ``abcd`` (0 for a degenerate one)."""
    P = np.empty((4, 3), np.float64)
    for i, u in enumerate((a, b, c, d)):
        P[i, 0], P[i, 1], P[i, 2] = points[u, 0], points[u, 1], points[u, 2]
    return _min_dihedral_xyz(P)


@njit(cache=True, no_cpython_wrapper=True)
def _signed6(points, a, b, c, d):
    ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
    bx, by, bz = points[b, 0] - ax, points[b, 1] - ay, points[b, 2] - az
    cx, cy, cz = points[c, 0] - ax, points[c, 1] - ay, points[c, 2] - az
    dx, dy, dz = points[d, 0] - ax, points[d, 1] - ay, points[d, 2] - az
    return bx * (cy * dz - cz * dy) - by * (cx * dz - cz * dx) + bz * (cx * dy - cy * dx)


@njit(cache=True, no_cpython_wrapper=True)
def _power_to_orthosphere(points, weights, tv, t, px, py, pz, w):
    """Power distance of the weighted point ``(p, w)`` to the orthosphere of tet ``t``
    (negative: in conflict); +inf for a flat tet."""
    a, b, c, d = tv[t, 0], tv[t, 1], tv[t, 2], tv[t, 3]
    ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
    ux, uy, uz = points[b, 0] - ax, points[b, 1] - ay, points[b, 2] - az
    vx, vy, vz = points[c, 0] - ax, points[c, 1] - ay, points[c, 2] - az
    wx, wy, wz = points[d, 0] - ax, points[d, 1] - ay, points[d, 2] - az
    ru = ux * ux + uy * uy + uz * uz - (weights[b] - weights[a])
    rv = vx * vx + vy * vy + vz * vz - (weights[c] - weights[a])
    rw = wx * wx + wy * wy + wz * wz - (weights[d] - weights[a])
    vwx, vwy, vwz = vy * wz - vz * wy, vz * wx - vx * wz, vx * wy - vy * wx
    wux, wuy, wuz = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    uvx, uvy, uvz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    det = 2.0 * (ux * vwx + uy * vwy + uz * vwz)
    if det == 0.0:
        return np.inf
    ox = (ru * vwx + rv * wux + rw * uvx) / det
    oy = (ru * vwy + rv * wuy + rw * uvy) / det
    oz = (ru * vwz + rv * wuz + rw * uvz) / det
    r2 = ox * ox + oy * oy + oz * oz - weights[a]  # |a - c|^2 - w_a
    qx, qy, qz = px - (ax + ox), py - (ay + oy), pz - (az + oz)
    return qx * qx + qy * qy + qz * qz - r2 - w


@njit(cache=True)
def plan_weight(v, w, star, tv, tn, points, weights, lab, tmark, vmark, stamp, reg, new_quads, new_lab,
                entries_old, entries_new, n_labels):
    """Predict the star of vertex ``v`` once its weight is ``w`` (larger than now).

    ``star`` holds the tets incident to ``v``; ``tmark`` (per tet id) and ``vmark`` (per vertex)
    are scratch marks compared with ``stamp`` (the caller increases it per call); ``reg``,
    ``new_quads (B, 4)``, ``new_lab``, ``entries_old/new (B, 2)`` are buffers.

    Returns ``(status, n_region, n_new, old_q, new_q)``: the region ``reg[:n_region]`` of tets
    that would be replaced, the new tets ``new_quads[:n_new]`` (positively oriented) with labels
    ``new_lab`` (each the label of the old tet across its face opposite ``v``), and the smallest
    dihedral angle of the mesh tets (label != 0) among the old and among the new ones.
    ``status`` is one of the ``PLAN_*`` codes; only ``PLAN_OK`` plans keep the labelled
    complex (the same interface faces with the same label pairs, no vertex lost).
    """
    cap = reg.shape[0]
    px, py, pz = points[v, 0], points[v, 1], points[v, 2]
    n = 0
    for k in range(star.shape[0]):
        t = star[k]
        for j in range(4):
            if tv[t, j] < 0:
                return PLAN_HULL, 0, 0, 0.0, 0.0
        tmark[t] = stamp
        reg[n] = t
        n += 1
    head = 0
    while head < n:
        t = reg[head]
        head += 1
        for i in range(4):
            nb = tn[t, i]
            if nb < 0 or tmark[nb] == stamp:
                continue
            infinite = False
            for j in range(4):
                if tv[nb, j] < 0:
                    infinite = True
            if infinite:
                return PLAN_HULL, 0, 0, 0.0, 0.0
            if _power_to_orthosphere(points, weights, tv, nb, px, py, pz, w) < 0.0:
                if n >= cap:
                    return PLAN_OVERFLOW, 0, 0, 0.0, 0.0
                tmark[nb] = stamp
                reg[n] = nb
                n += 1
    # the cone from v over the region's boundary
    m = 0
    for r in range(n):
        t = reg[r]
        has_v = tv[t, 0] == v or tv[t, 1] == v or tv[t, 2] == v or tv[t, 3] == v
        for i in range(4):
            nb = tn[t, i]
            if nb >= 0 and tmark[nb] == stamp:
                continue
            if tv[t, i] != v and has_v:
                return PLAN_SHAPE, 0, 0, 0.0, 0.0  # a boundary face through v
            if m >= cap:
                return PLAN_OVERFLOW, 0, 0, 0.0, 0.0
            for j in range(4):
                new_quads[m, j] = tv[t, j]
            new_quads[m, i] = v
            new_lab[m] = lab[t]
            if _signed6(points, new_quads[m, 0], new_quads[m, 1], new_quads[m, 2], new_quads[m, 3]) <= 0.0:
                return PLAN_SHAPE, 0, 0, 0.0, 0.0
            m += 1
    # no vertex may disappear
    for k in range(m):
        for j in range(4):
            vmark[new_quads[k, j]] = stamp
    for r in range(n):
        for j in range(4):
            if vmark[tv[reg[r], j]] != stamp:
                return PLAN_HIDDEN, 0, 0, 0.0, 0.0
    # interface faces inside the region: old ones (all must contain v) ...
    n_old = 0
    nv = points.shape[0]
    for r in range(n):
        t = reg[r]
        for i in range(4):
            nb = tn[t, i]
            if nb < 0 or tmark[nb] != stamp or nb <= t or lab[t] == lab[nb]:
                continue
            if tv[t, i] == v:
                return PLAN_INTERFACE, 0, 0, 0.0, 0.0  # an interface face not through v
            a = -1
            b = -1
            for j in range(4):
                x = tv[t, j]
                if j != i and x != v:
                    if a < 0:
                        a = x
                    else:
                        b = x
            lo, hi = min(a, b), max(a, b)
            la, lb = min(lab[t], lab[nb]), max(lab[t], lab[nb])
            entries_old[n_old, 0] = lo * nv + hi
            entries_old[n_old, 1] = la * n_labels + lb
            n_old += 1
    # ... and new ones, between new tets sharing a link edge
    keys = np.empty(3 * m, np.int64)
    owner = np.empty(3 * m, np.int64)
    e = 0
    for k in range(m):
        o0 = -1
        o1 = -1
        o2 = -1
        for j in range(4):
            x = new_quads[k, j]
            if x != v:
                if o0 < 0:
                    o0 = x
                elif o1 < 0:
                    o1 = x
                else:
                    o2 = x
        keys[e] = min(o0, o1) * nv + max(o0, o1)
        owner[e] = k
        keys[e + 1] = min(o0, o2) * nv + max(o0, o2)
        owner[e + 1] = k
        keys[e + 2] = min(o1, o2) * nv + max(o1, o2)
        owner[e + 2] = k
        e += 3
    order = np.argsort(keys, kind="mergesort")
    n_new_if = 0
    q = 0
    while q < e:
        if q + 1 >= e or keys[order[q + 1]] != keys[order[q]]:
            return PLAN_SHAPE, 0, 0, 0.0, 0.0  # open link
        if q + 2 < e and keys[order[q + 2]] == keys[order[q]]:
            return PLAN_SHAPE, 0, 0, 0.0, 0.0
        k1 = owner[order[q]]
        k2 = owner[order[q + 1]]
        if new_lab[k1] != new_lab[k2]:
            la, lb = min(new_lab[k1], new_lab[k2]), max(new_lab[k1], new_lab[k2])
            entries_new[n_new_if, 0] = keys[order[q]]
            entries_new[n_new_if, 1] = la * n_labels + lb
            n_new_if += 1
        q += 2
    if n_new_if != n_old:
        return PLAN_INTERFACE, 0, 0, 0.0, 0.0
    if n_old:
        # an interior face through v is fixed by its link edge: the edge keys are unique
        so = np.argsort(entries_old[:n_old, 0])
        sn = np.argsort(entries_new[:n_old, 0])
        for r in range(n_old):
            if entries_old[so[r], 0] != entries_new[sn[r], 0] or entries_old[so[r], 1] != entries_new[sn[r], 1]:
                return PLAN_INTERFACE, 0, 0, 0.0, 0.0
    old_q = 180.0
    for r in range(n):
        t = reg[r]
        if lab[t] != 0:
            old_q = min(old_q, min_dihedral(points, tv[t, 0], tv[t, 1], tv[t, 2], tv[t, 3]))
    new_q = 180.0
    for k in range(m):
        if new_lab[k] != 0:
            new_q = min(new_q, min_dihedral(points, new_quads[k, 0], new_quads[k, 1], new_quads[k, 2],
                                            new_quads[k, 3]))
    return PLAN_OK, n, m, old_q, new_q


# ------------------------------------------------------------------------------ perturbation

RELABEL_OK = 0
RELABEL_BOUNDARY = 1  # a face of the changed region's boundary is not a face before the move
RELABEL_CONFLICT = 2  # the interface faces cannot be kept: two constraints disagree
RELABEL_LOST = 3  # an interface face inside the region is gone
RELABEL_OVERFLOW = 4  # the region is larger than the work space
RELABEL_ANGLE = 5  # a new interface triangle would have a smaller angle than allowed
RELABEL_SIZE = 6  # a new interface triangle would be larger than allowed


@njit(cache=True)
def move_candidates(points, v, quads, a, b, c, centre, g, fractions, normal, surface):
    """Candidate positions of vertex ``v`` of the sliver ``(v, a, b, c)``, for the perturbation.

    Directions, in this order: the unit normal of ``abc`` towards ``v`` and its opposite (none
    for a flat ``abc``); away from and towards the circumcentre of ``(v, a, b, c)`` (none when it
    is not finite or is ``v``); the rows of ``g`` (K, 3) normalised. With ``surface``, each
    direction is projected on the plane of the unit ``normal`` and normalised again, and
    directions shorter than 1e-6 after the projection are dropped. Each direction is taken at
    the steps ``fractions * shortest`` (``shortest``: the shortest edge of ``v`` among the
    vertices of ``quads``, its star (M, 4), all finite).

    Returns
    -------
    cand : (C, 3) float64
        ``p + step * direction``, direction by direction, steps in the order given.
    base : (C,) float64
        The step of each candidate.
    """
    px, py, pz = points[v, 0], points[v, 1], points[v, 2]
    best = np.inf
    for t in range(quads.shape[0]):
        for j in range(4):
            u = quads[t, j]
            if u != v:
                ex, ey, ez = points[u, 0] - px, points[u, 1] - py, points[u, 2] - pz
                d2 = ex * ex + ey * ey + ez * ez
                if d2 < best:
                    best = d2
    shortest = math.sqrt(best)
    dirs = np.empty((4 + g.shape[0], 3), np.float64)
    nd = 0
    ux, uy, uz = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1], points[b, 2] - points[a, 2]
    wx, wy, wz = points[c, 0] - points[a, 0], points[c, 1] - points[a, 1], points[c, 2] - points[a, 2]
    nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
    if nx * (px - points[a, 0]) + ny * (py - points[a, 1]) + nz * (pz - points[a, 2]) < 0.0:
        nx, ny, nz = -nx, -ny, -nz
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if norm > 0.0:
        for sign in (1.0, -1.0):
            dirs[nd, 0] = sign * nx / norm
            dirs[nd, 1] = sign * ny / norm
            dirs[nd, 2] = sign * nz / norm
            nd += 1
    # away from and towards the circumcentre of (v, a, b, c): out of the sliver's circumsphere,
    # which flips it away (CGAL's squared-radius perturbation)
    ox, oy, oz = centre[0] - px, centre[1] - py, centre[2] - pz
    ol = math.sqrt(ox * ox + oy * oy + oz * oz)
    if np.isfinite(ol) and ol > 0.0:
        for sign in (-1.0, 1.0):
            dirs[nd, 0] = sign * ox / ol
            dirs[nd, 1] = sign * oy / ol
            dirs[nd, 2] = sign * oz / ol
            nd += 1
    for r in range(g.shape[0]):
        gl = math.sqrt(g[r, 0] * g[r, 0] + g[r, 1] * g[r, 1] + g[r, 2] * g[r, 2])
        dirs[nd, 0] = g[r, 0] / gl
        dirs[nd, 1] = g[r, 1] / gl
        dirs[nd, 2] = g[r, 2] / gl
        nd += 1
    if surface:
        kept = 0
        for r in range(nd):
            dot = dirs[r, 0] * normal[0] + dirs[r, 1] * normal[1] + dirs[r, 2] * normal[2]
            tx = dirs[r, 0] - dot * normal[0]
            ty = dirs[r, 1] - dot * normal[1]
            tz = dirs[r, 2] - dot * normal[2]
            length = math.sqrt(tx * tx + ty * ty + tz * tz)
            if length > 1e-6:
                dirs[kept, 0] = tx / length
                dirs[kept, 1] = ty / length
                dirs[kept, 2] = tz / length
                kept += 1
        nd = kept
    ns = fractions.shape[0]
    cand = np.empty((nd * ns, 3), np.float64)
    base = np.empty(nd * ns, np.float64)
    for r in range(nd):
        for k in range(ns):
            step = fractions[k] * shortest
            cand[r * ns + k, 0] = px + step * dirs[r, 0]
            cand[r * ns + k, 1] = py + step * dirs[r, 1]
            cand[r * ns + k, 2] = pz + step * dirs[r, 2]
            base[r * ns + k] = step
    return cand, base


@njit(cache=True, no_cpython_wrapper=True)
def _add_volumes(points, quads, labels, v, vx, vy, vz, sums):
    """``sums[min(label, len - 1)] +=`` the signed volume (the expression of
    ``imgmesh.geometry.signed_volumes``) of each tet of ``quads`` with a non-zero label, in
    order, vertex ``v`` read at ``(vx, vy, vz)``."""
    top = sums.shape[0] - 1
    c = np.empty((4, 3), np.float64)
    for m in range(quads.shape[0]):
        lab = labels[m]
        if lab == 0:
            continue
        for i in range(4):
            u = quads[m, i]
            if u == v:
                c[i, 0], c[i, 1], c[i, 2] = vx, vy, vz
            else:
                c[i, 0], c[i, 1], c[i, 2] = points[u, 0], points[u, 1], points[u, 2]
        ux, uy, uz = c[1, 0] - c[0, 0], c[1, 1] - c[0, 1], c[1, 2] - c[0, 2]
        wx1, wy1, wz1 = c[2, 0] - c[0, 0], c[2, 1] - c[0, 1], c[2, 2] - c[0, 2]
        wx, wy, wz = c[3, 0] - c[0, 0], c[3, 1] - c[0, 1], c[3, 2] - c[0, 2]
        vol = (ux * (wy1 * wz - wz1 * wy) + uy * (wz1 * wx - wx1 * wz) + uz * (wx1 * wy - wy1 * wx)) / 6.0
        sums[min(lab, top)] += vol


@njit(cache=True)
def volume_change(points, new_quads, new_labels, old_quads, old_labels, v, old_point, n_labels):
    """Per-label volume ``(n_labels,)`` of the tets ``new_quads`` minus that of ``old_quads``
    (vertex ``v`` at ``old_point`` in the old ones): what a move of ``v`` adds to each label.
    Tets labelled 0 count nowhere; labels from ``n_labels - 1`` up count to the last entry."""
    new = np.zeros(n_labels, np.float64)
    old = np.zeros(n_labels, np.float64)
    _add_volumes(points, new_quads, new_labels, -1, 0.0, 0.0, 0.0, new)
    _add_volumes(points, old_quads, old_labels, v, old_point[0], old_point[1], old_point[2], old)
    return new - old


@njit(cache=True)
def star_quality(points, quads, labels, v, cand, keep):
    """For each candidate position ``cand[k]`` of vertex ``v``: the smallest dihedral angle of
    the labelled tets of ``quads`` (its star, ``labels != 0``) with ``v`` moved there and the
    star's combinatorics kept; -1 when a tet of the star would be inverted or flat.

    With ``keep > 0`` only the ``keep`` best candidates are wanted: a candidate whose smallest
    angle so far is already below the ``keep``-th best score of the candidates before it stops
    there and gets that partial value, which is below every one of the ``keep`` best. So the
    ``keep`` best candidates, their scores and their order (ties to the lower index) are the
    same as with ``keep = 0`` (every score exact)."""
    n = quads.shape[0]
    out = np.empty(cand.shape[0], np.float64)
    P = np.empty((4, 3), np.float64)
    top = np.full(max(keep, 1), -np.inf)  # the best scores so far, descending
    for c in range(cand.shape[0]):
        q_min = 180.0
        ok = True
        for t in range(n):
            for i in range(4):
                u = quads[t, i]
                for d in range(3):
                    P[i, d] = cand[c, d] if u == v else points[u, d]
            bx, by, bz = P[1, 0] - P[0, 0], P[1, 1] - P[0, 1], P[1, 2] - P[0, 2]
            cx, cy, cz = P[2, 0] - P[0, 0], P[2, 1] - P[0, 1], P[2, 2] - P[0, 2]
            dx, dy, dz = P[3, 0] - P[0, 0], P[3, 1] - P[0, 1], P[3, 2] - P[0, 2]
            det = bx * (cy * dz - cz * dy) - by * (cx * dz - cz * dx) + bz * (cx * dy - cy * dx)
            if not det > 0.0:
                ok = False
                break
            if labels[t] != 0:
                q = _min_dihedral_xyz(P)
                if q < q_min:
                    q_min = q
                    if keep > 0 and q_min < top[keep - 1]:
                        break
        score = q_min if ok else -1.0
        out[c] = score
        if keep > 0 and score > top[keep - 1]:
            j = keep - 1
            while j > 0 and top[j - 1] < score:
                top[j] = top[j - 1]
                j -= 1
            top[j] = score
    return out


@njit(cache=True)
def region_min_dihedral(points, quads, labels):
    """Smallest dihedral angle of the labelled tets among ``quads`` (180 if none)."""
    q_min = 180.0
    for t in range(quads.shape[0]):
        if labels[t] != 0:
            q = min_dihedral(points, quads[t, 0], quads[t, 1], quads[t, 2], quads[t, 3])
            if q < q_min:
                q_min = q
    return q_min


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _sorted3(a, b, c):
    if a > b:
        a, b = b, a
    if b > c:
        b, c = c, b
    if a > b:
        a, b = b, a
    return a, b, c


@njit(cache=True, no_cpython_wrapper=True)
def _find_face(keys, n, a, b, c):
    for k in range(n):
        if keys[k, 0] == a and keys[k, 1] == b and keys[k, 2] == c:
            return k
    return -1


@njit(cache=True, no_cpython_wrapper=True)
def _position(ids, x):
    """Index of ``x`` in the short array ``ids`` (-1 if absent)."""
    for q in range(ids.shape[0]):
        if ids[q] == x:
            return q
    return -1


@njit(cache=True, no_cpython_wrapper=True)
def _old_faces(removed, removed_labels):
    """Faces of the removed tets: sorted triples, the label on one side (and the other side's
    when two removed tets share the face), and how many removed tets have it; ``n`` used rows."""
    nd = removed.shape[0]
    nf = 4 * nd
    keys = np.empty((nf, 3), np.int64)
    lab1 = np.empty(nf, np.int64)
    lab2 = np.empty(nf, np.int64)
    count = np.zeros(nf, np.int64)
    n = 0
    for d in range(nd):
        for j in range(4):
            a, b, c = _sorted3(removed[d, (j + 1) % 4], removed[d, (j + 2) % 4], removed[d, (j + 3) % 4])
            k = _find_face(keys, n, a, b, c)
            if k < 0:
                keys[n, 0], keys[n, 1], keys[n, 2] = a, b, c
                lab1[n] = removed_labels[d]
                count[n] = 1
                n += 1
            else:
                lab2[k] = removed_labels[d]
                count[k] += 1
    return keys, lab1, lab2, count, n


@njit(cache=True)
def relabel_region(tv, tn, tet_labels, created, removed, removed_labels, mark, stamp, out):
    """Labels of the tets ``created`` by a move that keep every interface face.

    The removed tets (``removed``, their quads before the move, with ``removed_labels``) and
    the created ones cover the same region R. Each created tet gets a label such that every
    face of R's boundary keeps the label on its inner side, every interface face inside R
    before the move exists after it with the same label pair, and no new interface face
    appears. ``out[k]`` receives the label of ``created[k]``. ``mark`` (per tet row) is a work
    array stamped with ``stamp``. Returns a ``RELABEL_*`` code.
    """
    keys, lab1, lab2, count, n = _old_faces(removed, removed_labels)
    used = np.zeros(keys.shape[0], np.bool_)
    nc = created.shape[0]
    for k in range(nc):
        mark[created[k]] = stamp
        out[k] = -1
    # constraint graph between created tets: (k, other, face index or -1 for "equal")
    adj_other = np.full((nc, 4), -1, np.int64)
    adj_face = np.full((nc, 4), -1, np.int64)
    for k in range(nc):
        t = created[k]
        for j in range(4):
            a, b, c = _sorted3(tv[t, (j + 1) % 4], tv[t, (j + 2) % 4], tv[t, (j + 3) % 4])
            f = _find_face(keys, n, a, b, c)
            s = tn[t, j]
            if mark[s] != stamp:
                # a face of R's boundary: the same face before, one removed tet inside
                if f < 0 or count[f] != 1:
                    return RELABEL_BOUNDARY
                want = lab1[f]
                if out[k] >= 0 and out[k] != want:
                    return RELABEL_CONFLICT
                out[k] = want
                used[f] = True
            else:
                adj_other[k, j] = _position(created, s)
                if f >= 0:
                    if count[f] != 2:
                        return RELABEL_BOUNDARY
                    used[f] = True
                    if lab1[f] != lab2[f]:
                        adj_face[k, j] = f
    for f in range(n):
        if count[f] == 2 and lab1[f] != lab2[f] and not used[f]:
            return RELABEL_LOST
    # propagate: across a face that was an interface (a, b) the labels are a and b, else equal
    stack = np.empty(nc * 4 + 4, np.int64)
    top = 0
    for k in range(nc):
        if out[k] >= 0:
            stack[top] = k
            top += 1
    while top > 0:
        top -= 1
        k = stack[top]
        for j in range(4):
            o = adj_other[k, j]
            if o < 0:
                continue
            f = adj_face[k, j]
            if f >= 0:
                if out[k] == lab1[f]:
                    want = lab2[f]
                elif out[k] == lab2[f]:
                    want = lab1[f]
                else:
                    return RELABEL_CONFLICT
            else:
                want = out[k]
            if out[o] < 0:
                out[o] = want
                if top >= stack.shape[0]:
                    return RELABEL_OVERFLOW
                stack[top] = o
                top += 1
            elif out[o] != want:
                return RELABEL_CONFLICT
    for k in range(nc):
        if out[k] < 0:
            return RELABEL_CONFLICT
    return RELABEL_OK


@njit(cache=True)
def triangle_min_angle(points, a, b, c):
    best = 180.0
    for r in range(3):
        if r == 0:
            p, q, s = a, b, c
        elif r == 1:
            p, q, s = b, c, a
        else:
            p, q, s = c, a, b
        ux, uy, uz = points[q, 0] - points[p, 0], points[q, 1] - points[p, 1], points[q, 2] - points[p, 2]
        wx, wy, wz = points[s, 0] - points[p, 0], points[s, 1] - points[p, 1], points[s, 2] - points[p, 2]
        nu = math.sqrt(ux * ux + uy * uy + uz * uz)
        nw = math.sqrt(wx * wx + wy * wy + wz * wz)
        if nu == 0.0 or nw == 0.0:
            return 0.0
        cs = (ux * wx + uy * wy + uz * wz) / (nu * nw)
        cs = min(1.0, max(-1.0, cs))
        ang = math.degrees(math.acos(cs))
        if ang < best:
            best = ang
    return best


@njit(cache=True)
def vertex_interface(v, star, tv, tn, tet_labels, points, normal):
    """The interface faces of ``v``'s star that contain ``v``.

    Returns ``(n, lo, hi, min_angle)``: their number, the label pair of the first (``lo < hi``;
    ``lo = -1`` when there are none or they belong to more than one pair), and their smallest
    angle (180 if none); ``normal[:3]`` receives their area-weighted normal, pointing from the
    smaller label to the larger.
    """
    normal[0] = 0.0
    normal[1] = 0.0
    normal[2] = 0.0
    n = 0
    lo = -1
    hi = -1
    mixed = False
    best = 180.0
    for k in range(star.shape[0]):
        t = star[k]
        mine = tet_labels[t]
        for j in range(4):
            if tv[t, j] == v:
                continue
            other = tet_labels[tn[t, j]]
            if other <= mine:
                continue  # each face once, from the side of the smaller label
            a = tv[t, (j + 1) % 4]
            b = tv[t, (j + 2) % 4]
            c = tv[t, (j + 3) % 4]
            d = tv[t, j]
            ux, uy, uz = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1], points[b, 2] - points[a, 2]
            wx, wy, wz = points[c, 0] - points[a, 0], points[c, 1] - points[a, 1], points[c, 2] - points[a, 2]
            nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            # outward from the tet of the smaller label: away from its opposite vertex, or, for
            # an infinite tet (a hull face), towards the opposite vertex of the finite tet across
            if d >= 0:
                sx, sy, sz = points[a, 0] - points[d, 0], points[a, 1] - points[d, 1], points[a, 2] - points[d, 2]
            else:
                s = tn[t, j]
                e = tv[s, 0] + tv[s, 1] + tv[s, 2] + tv[s, 3] - a - b - c
                sx, sy, sz = points[e, 0] - points[a, 0], points[e, 1] - points[a, 1], points[e, 2] - points[a, 2]
            if nx * sx + ny * sy + nz * sz < 0:
                nx, ny, nz = -nx, -ny, -nz
            normal[0] += nx
            normal[1] += ny
            normal[2] += nz
            if n == 0:
                lo, hi = mine, other
            elif lo != mine or hi != other:
                mixed = True
            n += 1
            ang = triangle_min_angle(points, a, b, c)
            if ang < best:
                best = ang
    if mixed:
        lo = -1
        hi = -1
    return n, lo, hi, best


@njit(cache=True, no_cpython_wrapper=True)
def _orient(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    bx, by, bz = bx - ax, by - ay, bz - az
    cx, cy, cz = cx - ax, cy - ay, cz - az
    dx, dy, dz = dx - ax, dy - ay, dz - az
    return bx * (cy * dz - cz * dy) - by * (cx * dz - cz * dx) + bz * (cx * dy - cy * dx)


@njit(cache=True, no_cpython_wrapper=True)
def _coord(points, u, v, old, d):
    return old[d] if u == v else points[u, d]


@njit(cache=True, no_cpython_wrapper=True)
def _triangle_circumradius(points, a, b, c):
    ux, uy, uz = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1], points[b, 2] - points[a, 2]
    wx, wy, wz = points[c, 0] - points[a, 0], points[c, 1] - points[a, 1], points[c, 2] - points[a, 2]
    ex, ey, ez = points[c, 0] - points[b, 0], points[c, 1] - points[b, 1], points[c, 2] - points[b, 2]
    nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
    area2 = math.sqrt(nx * nx + ny * ny + nz * nz)
    if area2 == 0.0:
        return math.inf
    return math.sqrt((ux * ux + uy * uy + uz * uz) * (wx * wx + wy * wy + wz * wz)
                     * (ex * ex + ey * ey + ez * ez)) / (2.0 * area2)


@njit(cache=True)
def relabel_region_flexible(tv, tn, tet_labels, created, removed, removed_labels, points, v, old_point,
                            dims, facet_floor, mark, stamp, out):
    """Labels of the tets ``created`` by a move of ``v`` (from ``old_point``) that keep the
    label partition's topology while its interface triangles inside the changed region R may
    change (a surface sliver flipped to the other diagonal).

    Created tets with faces on R's boundary keep the label inside those faces when they agree;
    the others take the label of the removed tet (old geometry) that contains their centroid,
    so R's boundary faces may change their label pair too. The result is
    accepted when, per label pair, the interface triangles of R keep the same vertices; every
    edge of an interface triangle keeps its count of that pair's triangles where the edge lies
    on R's boundary faces or where either count is other than 0 or 2 (junctions, borders);
    the Euler characteristic is the same; and new interface triangles join interface vertices
    only (``dims <= 2``), with a smallest angle of at least ``min(facet_floor, the smallest
    angle of R's interface triangles before)`` and a circumradius of at most 1.5 times the
    largest before. Returns a ``RELABEL_*`` code.
    """
    nd = removed.shape[0]
    keys, lab1, lab2, count, n = _old_faces(removed, removed_labels)
    nf = keys.shape[0]
    outer = np.full(nf, -1, np.int64)
    nc = created.shape[0]
    for k in range(nc):
        mark[created[k]] = stamp
        out[k] = -1
    # 1. labels fixed by R's boundary
    for k in range(nc):
        t = created[k]
        for j in range(4):
            s = tn[t, j]
            if mark[s] == stamp:
                continue
            a, b, c = _sorted3(tv[t, (j + 1) % 4], tv[t, (j + 2) % 4], tv[t, (j + 3) % 4])
            f = _find_face(keys, n, a, b, c)
            if f < 0 or count[f] != 1:
                return RELABEL_BOUNDARY
            outer[f] = tet_labels[s]
            if out[k] == -2:
                continue
            if out[k] >= 0 and out[k] != lab1[f]:
                out[k] = -2  # boundary faces of two labels: its label comes from step 2
                continue
            out[k] = lab1[f]
    for k in range(nc):
        if out[k] == -2:
            out[k] = -1
    # 2. the others: the label of the removed tet containing their centroid (old geometry)
    for k in range(nc):
        if out[k] >= 0:
            continue
        t = created[k]
        cx = 0.25 * (points[tv[t, 0], 0] + points[tv[t, 1], 0] + points[tv[t, 2], 0] + points[tv[t, 3], 0])
        cy = 0.25 * (points[tv[t, 0], 1] + points[tv[t, 1], 1] + points[tv[t, 2], 1] + points[tv[t, 3], 1])
        cz = 0.25 * (points[tv[t, 0], 2] + points[tv[t, 1], 2] + points[tv[t, 2], 2] + points[tv[t, 3], 2])
        best = -math.inf
        pick = -1
        for d in range(nd):
            q0, q1, q2, q3 = removed[d, 0], removed[d, 1], removed[d, 2], removed[d, 3]
            if q0 < 0 or q1 < 0 or q2 < 0 or q3 < 0:
                continue
            P = np.empty((4, 3), np.float64)
            for i in range(4):
                for dd in range(3):
                    P[i, dd] = _coord(points, removed[d, i], v, old_point, dd)
            vol = _orient(P[0, 0], P[0, 1], P[0, 2], P[1, 0], P[1, 1], P[1, 2], P[2, 0], P[2, 1], P[2, 2],
                          P[3, 0], P[3, 1], P[3, 2])
            if not vol > 0.0:
                continue
            worst = math.inf
            for i in range(4):
                Q = P.copy()
                Q[i, 0], Q[i, 1], Q[i, 2] = cx, cy, cz
                w = _orient(Q[0, 0], Q[0, 1], Q[0, 2], Q[1, 0], Q[1, 1], Q[1, 2], Q[2, 0], Q[2, 1], Q[2, 2],
                            Q[3, 0], Q[3, 1], Q[3, 2]) / vol
                if w < worst:
                    worst = w
            if worst > best:
                best = worst
                pick = d
        if pick < 0:
            return RELABEL_CONFLICT
        out[k] = removed_labels[pick]
    # 3. interface triangles before (removed tets and R's boundary) and after (created tets)
    max_e = 3 * 8 * (nf + 4 * nc)
    ekeys = np.empty((max_e, 4), np.int64)
    ecount = np.zeros((max_e, 3), np.int64)  # old count, new count, on R's boundary
    ne = 0
    max_v = 3 * (nf + 4 * nc)
    vkeys = np.empty((max_v, 3), np.int64)
    vflag = np.zeros((max_v, 2), np.int64)
    nv = 0
    # per pair Euler characteristic, accumulated as (pair, F_old, F_new) plus edges and vertices later
    old_max_r = 0.0
    old_min_angle = 180.0
    for side in range(2):
        nfaces = n if side == 0 else nc * 4
        for idx in range(nfaces):
            if side == 0:
                f = idx
                if count[f] == 2:
                    la, lb = lab1[f], lab2[f]
                    boundary = False
                else:
                    la, lb = lab1[f], outer[f]
                    boundary = True
                a, b, c = keys[f, 0], keys[f, 1], keys[f, 2]
            else:
                k = idx // 4
                j = idx % 4
                t = created[k]
                s = tn[t, j]
                if mark[s] != stamp:
                    a, b, c = _sorted3(tv[t, (j + 1) % 4], tv[t, (j + 2) % 4], tv[t, (j + 3) % 4])
                    f = _find_face(keys, n, a, b, c)
                    la, lb = out[k], outer[f]
                    boundary = True
                else:
                    if s < t:
                        continue  # each interior face once
                    la, lb = out[k], out[_position(created, s)]
                    a, b, c = _sorted3(tv[t, (j + 1) % 4], tv[t, (j + 2) % 4], tv[t, (j + 3) % 4])
                    boundary = False
            if la == lb:
                continue
            lo, hi = (la, lb) if la < lb else (lb, la)
            if side == 0:
                # old geometry: v at its old point
                T = np.empty((3, 3), np.float64)
                for i in range(3):
                    u = a if i == 0 else (b if i == 1 else c)
                    for dd in range(3):
                        T[i, dd] = _coord(points, u, v, old_point, dd)
                r = _triangle_circumradius(T, 0, 1, 2)
                ang = triangle_min_angle(T, 0, 1, 2)
                if r > old_max_r:
                    old_max_r = r
                if ang < old_min_angle:
                    old_min_angle = ang
            if side == 1:
                f = _find_face(keys, n, a, b, c)
                other = lab2[f] if count[f] == 2 else outer[f]
                is_old = f >= 0 and ((lab1[f] == lo and other == hi) or (lab1[f] == hi and other == lo))
                if not is_old:
                    if dims[a] > 2 or dims[b] > 2 or dims[c] > 2 or dims[a] < 0 or dims[b] < 0 or dims[c] < 0:
                        return RELABEL_LOST
                    if triangle_min_angle(points, a, b, c) < min(facet_floor, old_min_angle) - 1e-9:
                        return RELABEL_ANGLE
                    if _triangle_circumradius(points, a, b, c) > 1.5 * old_max_r + 1e-300:
                        return RELABEL_SIZE
            # edges
            for r in range(3):
                if r == 0:
                    p, q = a, b
                elif r == 1:
                    p, q = b, c
                else:
                    p, q = a, c
                found = -1
                for e in range(ne):
                    if ekeys[e, 0] == p and ekeys[e, 1] == q and ekeys[e, 2] == lo and ekeys[e, 3] == hi:
                        found = e
                        break
                if found < 0:
                    if ne >= max_e:
                        return RELABEL_OVERFLOW
                    ekeys[ne, 0], ekeys[ne, 1], ekeys[ne, 2], ekeys[ne, 3] = p, q, lo, hi
                    ecount[ne, 0] = 0
                    ecount[ne, 1] = 0
                    ecount[ne, 2] = 0
                    found = ne
                    ne += 1
                ecount[found, side] += 1
                if boundary:
                    ecount[found, 2] = 1
            for w in (a, b, c):
                found = -1
                for e in range(nv):
                    if vkeys[e, 0] == w and vkeys[e, 1] == lo and vkeys[e, 2] == hi:
                        found = e
                        break
                if found < 0:
                    if nv >= max_v:
                        return RELABEL_OVERFLOW
                    vkeys[nv, 0], vkeys[nv, 1], vkeys[nv, 2] = w, lo, hi
                    vflag[nv, 0] = 0
                    vflag[nv, 1] = 0
                    found = nv
                    nv += 1
                vflag[found, side] += 1
    # 4. the checks
    for e in range(ne):
        co, cn = ecount[e, 0], ecount[e, 1]
        if co == cn:
            continue
        if ecount[e, 2] == 1:
            return RELABEL_LOST
        if not ((co == 0 or co == 2) and (cn == 0 or cn == 2)):
            return RELABEL_LOST
    for e in range(nv):
        if (vflag[e, 0] > 0) != (vflag[e, 1] > 0):
            return RELABEL_LOST
    # Euler characteristic per pair: V - E + F, with F = sum over faces = (sum of vertex counts) / 3
    for e in range(nv):
        lo, hi = vkeys[e, 1], vkeys[e, 2]
        # first vertex entry of this pair does the whole pair
        first = True
        for g in range(e):
            if vkeys[g, 1] == lo and vkeys[g, 2] == hi:
                first = False
                break
        if not first:
            continue
        chi_old = 0
        chi_new = 0
        s_old = 0
        s_new = 0
        for g in range(nv):
            if vkeys[g, 1] == lo and vkeys[g, 2] == hi:
                chi_old += 1 if vflag[g, 0] > 0 else 0
                chi_new += 1 if vflag[g, 1] > 0 else 0
                s_old += vflag[g, 0]
                s_new += vflag[g, 1]
        for g in range(ne):
            if ekeys[g, 2] == lo and ekeys[g, 3] == hi:
                chi_old -= 1 if ecount[g, 0] > 0 else 0
                chi_new -= 1 if ecount[g, 1] > 0 else 0
        chi_old += s_old // 3
        chi_new += s_new // 3
        if chi_old != chi_new:
            return RELABEL_LOST
    return RELABEL_OK


@njit(cache=True)
def tets_min_dihedral(points, tv, ids):
    """Smallest dihedral angle (degrees) of each tet row ``ids`` of ``tv``."""
    out = np.empty(ids.shape[0], np.float64)
    P = np.empty((4, 3), np.float64)  # (min_dihedral's corner table, allocated once)
    for k in range(ids.shape[0]):
        t = ids[k]
        for i in range(4):
            u = tv[t, i]
            P[i, 0] = points[u, 0]
            P[i, 1] = points[u, 1]
            P[i, 2] = points[u, 2]
        out[k] = _min_dihedral_xyz(P)
    return out


# status codes of insertion_plan
INSERT_OK = 0
INSERT_LABELS = 1  # the conflict region has an infinite tet or a tet of another label


@njit(cache=True)
def insertion_plan(points, tv, tn, tet_labels, region, label, px, py, pz, mark, stamp):
    """What inserting the point ``(px, py, pz)`` would do to the tets of its conflict region
    ``region`` (tet ids, from the exact triangulation).

    The new tets are the point joined to the region's boundary faces (the faces of region
    tets whose neighbour across is outside the region). ``mark`` (per tet row) is a work
    array stamped with ``stamp``. Returns ``(code, q_new, q_old, n_new)``: ``INSERT_LABELS``
    when a region tet is infinite or not of ``label`` (then the rest is 0), else
    ``INSERT_OK``, the smallest dihedral angle (degrees) of the new tets and of the region's
    tets, and the number of new tets.
    """
    n = region.shape[0]
    for k in range(n):
        t = region[k]
        if tv[t, 0] < 0 or tv[t, 1] < 0 or tv[t, 2] < 0 or tv[t, 3] < 0 or tet_labels[t] != label:
            return INSERT_LABELS, 0.0, 0.0, 0
        mark[t] = stamp
    q_old = 180.0
    q_new = 180.0
    m = 0
    P = np.empty((4, 3), np.float64)
    for k in range(n):
        t = region[k]
        q = min_dihedral(points, tv[t, 0], tv[t, 1], tv[t, 2], tv[t, 3])
        if q < q_old:
            q_old = q
        for j in range(4):
            s = tn[t, j]
            if s >= 0 and mark[s] == stamp:
                continue
            for i in range(4):
                if i == j:
                    P[i, 0], P[i, 1], P[i, 2] = px, py, pz
                else:
                    u = tv[t, i]
                    P[i, 0], P[i, 1], P[i, 2] = points[u, 0], points[u, 1], points[u, 2]
            q = _min_dihedral_xyz(P)
            if q < q_new:
                q_new = q
            m += 1
    return INSERT_OK, q_new, q_old, m
