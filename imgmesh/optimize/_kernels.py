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


@njit(cache=True, inline="always")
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


@njit(cache=True)
def min_dihedral(points, a, b, c, d):
    """Smallest dihedral angle (degrees) of tet ``abcd`` (0 for a degenerate one)."""
    ids = (a, b, c, d)
    best = 1.0  # largest cosine seen, for the smallest angle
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
        p, q, r, s = ids[i], ids[j], ids[k], ids[m]
        cs = _dihedral_cos(points[p, 0], points[p, 1], points[p, 2], points[q, 0], points[q, 1], points[q, 2],
                           points[r, 0], points[r, 1], points[r, 2], points[s, 0], points[s, 1], points[s, 2])
        if e == 0 or cs > best:
            best = cs
    if best > 1.0:
        best = 1.0
    return math.degrees(math.acos(best))


@njit(cache=True)
def _signed6(points, a, b, c, d):
    ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
    bx, by, bz = points[b, 0] - ax, points[b, 1] - ay, points[b, 2] - az
    cx, cy, cz = points[c, 0] - ax, points[c, 1] - ay, points[c, 2] - az
    dx, dy, dz = points[d, 0] - ax, points[d, 1] - ay, points[d, 2] - az
    return bx * (cy * dz - cz * dy) - by * (cx * dz - cz * dx) + bz * (cx * dy - cy * dx)


@njit(cache=True)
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
