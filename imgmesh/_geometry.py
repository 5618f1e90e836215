"""Numba kernels of :mod:`imgmesh.geometry`: per-tet circumspheres of triangulation rows and
signed volumes.

:func:`tet_geometry_parallel` runs :func:`tet_geometry` on blocks of ``ids`` in parallel; each
row is computed from its own vertices and written by one block, so the results are identical
whatever the number of threads (:mod:`imgmesh.parallel`).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

#: Tets per block of :func:`tet_geometry_parallel`, and the fewest worth it.
TET_BLOCK = 2048
PARALLEL_TETS = 8192


@njit(cache=True, no_cpython_wrapper=True)
def _circumsphere(points, v0, v1, v2, v3):
    """Circumsphere of tet ``(v0, v1, v2, v3)``: ``(x, y, z, r2, min_edge2, det)``, the
    circumcentre minus ``points[v0]`` (NaN for a flat tet, ``r2`` then infinite), the squared
    circumradius, the squared shortest edge and ``det[p1 - p0, p2 - p0, p3 - p0]``."""
    ax, ay, az = points[v0, 0], points[v0, 1], points[v0, 2]
    bx, by, bz = points[v1, 0] - ax, points[v1, 1] - ay, points[v1, 2] - az
    cx, cy, cz = points[v2, 0] - ax, points[v2, 1] - ay, points[v2, 2] - az
    dx, dy, dz = points[v3, 0] - ax, points[v3, 1] - ay, points[v3, 2] - az
    b2 = bx * bx + by * by + bz * bz
    c2 = cx * cx + cy * cy + cz * cz
    d2 = dx * dx + dy * dy + dz * dz
    # Cramer's rule on [b; c; d] x = 0.5 [b2, c2, d2].
    det = bx * (cy * dz - cz * dy) - by * (cx * dz - cz * dx) + bz * (cx * dy - cy * dx)
    if det == 0.0:
        x = y = z = np.nan
        rr = np.inf
    else:
        inv = 0.5 / det
        x = (b2 * (cy * dz - cz * dy) - by * (c2 * dz - cz * d2) + bz * (c2 * dy - cy * d2)) * inv
        y = (bx * (c2 * dz - cz * d2) - b2 * (cx * dz - cz * dx) + bz * (cx * d2 - c2 * dx)) * inv
        z = (bx * (cy * d2 - c2 * dy) - by * (cx * d2 - c2 * dx) + b2 * (cx * dy - cy * dx)) * inv
        rr = x * x + y * y + z * z
    m = b2
    if c2 < m:
        m = c2
    if d2 < m:
        m = d2
    for p, q in ((v1, v2), (v1, v3), (v2, v3)):
        ex = points[p, 0] - points[q, 0]
        ey = points[p, 1] - points[q, 1]
        ez = points[p, 2] - points[q, 2]
        e2 = ex * ex + ey * ey + ez * ez
        if e2 < m:
            m = e2
    return x, y, z, rr, m, det


@njit(cache=True)
def tet_geometry(tet_vertices, points, ids, cc, r2, min_edge2):
    """Circumcentre, squared circumradius and squared shortest edge of tets ``ids``.

    Infinite tets get ``nan`` centres and infinite radii.
    """
    for k in range(ids.shape[0]):
        t = ids[k]
        v0 = tet_vertices[t, 0]
        v1 = tet_vertices[t, 1]
        v2 = tet_vertices[t, 2]
        v3 = tet_vertices[t, 3]
        if v0 < 0 or v1 < 0 or v2 < 0 or v3 < 0:
            cc[t, 0] = np.nan
            cc[t, 1] = np.nan
            cc[t, 2] = np.nan
            r2[t] = np.inf
            min_edge2[t] = np.inf
            continue
        x, y, z, rr, m, _ = _circumsphere(points, np.int64(v0), np.int64(v1), np.int64(v2), np.int64(v3))
        cc[t, 0] = points[v0, 0] + x  # (NaN for a flat tet)
        cc[t, 1] = points[v0, 1] + y
        cc[t, 2] = points[v0, 2] + z
        r2[t] = rr
        min_edge2[t] = m


@njit(cache=True, parallel=True)
def tet_geometry_parallel(tet_vertices, points, ids, cc, r2, min_edge2):
    """:func:`tet_geometry` on blocks of ``ids``, in parallel (identical results; a row listed
    twice in ``ids`` is written twice with the same values)."""
    total = ids.shape[0]
    for b in prange((total + TET_BLOCK - 1) // TET_BLOCK):
        lo = b * TET_BLOCK
        hi = min(total, lo + TET_BLOCK)
        tet_geometry(tet_vertices, points, ids[lo:hi], cc, r2, min_edge2)


@njit(cache=True)
def signed_volumes(points, tets, out):
    """``out[m] = det[p1 - p0, p2 - p0, p3 - p0] / 6`` of tet ``tets[m]`` (the expression of
    the plain-numpy reference: ``u . (v x w)``, no temporary per corner).

    Parameters
    ----------
    points : (N, 3) float64
    tets : (M, 4) int64
    out : (M,) float64, written
    """
    for m in range(tets.shape[0]):
        a = tets[m, 0]
        b = tets[m, 1]
        c = tets[m, 2]
        d = tets[m, 3]
        ux = points[b, 0] - points[a, 0]
        uy = points[b, 1] - points[a, 1]
        uz = points[b, 2] - points[a, 2]
        vx = points[c, 0] - points[a, 0]
        vy = points[c, 1] - points[a, 1]
        vz = points[c, 2] - points[a, 2]
        wx = points[d, 0] - points[a, 0]
        wy = points[d, 1] - points[a, 1]
        wz = points[d, 2] - points[a, 2]
        out[m] = (ux * (vy * wz - vz * wy) + uy * (vz * wx - vx * wz) + uz * (vx * wy - vy * wx)) / 6.0


@njit(cache=True)
def tet_centroids(tet_vertices, points, ids, out):
    """Centroids of tet rows ``ids`` into ``out[k]``: ``(((p0 + p1) + p2) + p3) / 4`` per
    coordinate, the order numpy's ``points[tets].mean(axis=1)`` adds them in."""
    for k in range(ids.shape[0]):
        t = ids[k]
        for c in range(3):
            acc = points[tet_vertices[t, 0], c]
            acc += points[tet_vertices[t, 1], c]
            acc += points[tet_vertices[t, 2], c]
            acc += points[tet_vertices[t, 3], c]
            out[k, c] = acc / 4.0


@njit(cache=True, parallel=True)
def tet_centroids_parallel(tet_vertices, points, ids, out):
    """:func:`tet_centroids` on blocks of ``ids``, in parallel (identical values)."""
    total = ids.shape[0]
    for b in prange((total + TET_BLOCK - 1) // TET_BLOCK):
        lo = b * TET_BLOCK
        hi = min(total, lo + TET_BLOCK)
        tet_centroids(tet_vertices, points, ids[lo:hi], out[lo:hi])


@njit(cache=True, no_cpython_wrapper=True)
def triangle_shape(ux, uy, uz, vx, vy, vz, wx, wy, wz):
    """Circumcentre offset and smallest angle of a triangle ``(a, b, c)`` from its edge vectors
    ``u = b - a``, ``v = c - a``, ``w = c - b``: returns ``(ox, oy, oz, sin_min, n2)``, the
    circumcentre minus ``a``, ``(|u|^2 (v x n) + |v|^2 (n x u)) / (2 |n|^2)`` with ``n = u x v``,
    the sine of the smallest angle ``|n| / (product of the two longer edges)`` (the angle
    opposite the shortest edge) and ``|n|^2``; a degenerate triangle (``n2 == 0``) gets NaN
    offsets and sine 0. The refinement's facet records and the audit's triangle figures both
    take it from here."""
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    n2 = nx * nx + ny * ny + nz * nz
    if n2 == 0.0:
        return np.nan, np.nan, np.nan, 0.0, n2
    u2 = ux * ux + uy * uy + uz * uz
    v2 = vx * vx + vy * vy + vz * vz
    w2 = wx * wx + wy * wy + wz * wz
    inv = 0.5 / n2
    ox = (u2 * (vy * nz - vz * ny) + v2 * (ny * uz - nz * uy)) * inv
    oy = (u2 * (vz * nx - vx * nz) + v2 * (nz * ux - nx * uz)) * inv
    oz = (u2 * (vx * ny - vy * nx) + v2 * (nx * uy - ny * ux)) * inv
    area2 = np.sqrt(n2)
    if u2 <= v2 and u2 <= w2:
        s = area2 / np.sqrt(v2 * w2)
    elif v2 <= u2 and v2 <= w2:
        s = area2 / np.sqrt(u2 * w2)
    else:
        s = area2 / np.sqrt(u2 * v2)
    return ox, oy, oz, s, n2


@njit(cache=True)
def triangle_figures(points, faces, centres, radius, angle):
    """Circumcentre, circumradius and smallest angle (degrees) of each triangle ``faces[k]``
    (:func:`triangle_shape`; the sine clipped to [0, 1]). A degenerate triangle gets a NaN
    centre and radius and angle 0.

    Parameters
    ----------
    points : (N, 3) float64
    faces : (F, 3) int64
    centres : (F, 3) float64, radius : (F,) float64, angle : (F,) float64, written
    """
    to_degrees = 180.0 / np.pi
    for k in range(faces.shape[0]):
        a = faces[k, 0]
        b = faces[k, 1]
        c = faces[k, 2]
        ox, oy, oz, s, _ = triangle_shape(points[b, 0] - points[a, 0], points[b, 1] - points[a, 1],
                                          points[b, 2] - points[a, 2], points[c, 0] - points[a, 0],
                                          points[c, 1] - points[a, 1], points[c, 2] - points[a, 2],
                                          points[c, 0] - points[b, 0], points[c, 1] - points[b, 1],
                                          points[c, 2] - points[b, 2])
        centres[k, 0] = points[a, 0] + ox
        centres[k, 1] = points[a, 1] + oy
        centres[k, 2] = points[a, 2] + oz
        radius[k] = np.sqrt(ox * ox + oy * oy + oz * oz)
        if not s > 0.0:  # (NaN from a NaN coordinate)
            s = 0.0
        elif s > 1.0:
            s = 1.0
        angle[k] = np.arcsin(s) * to_degrees


@njit(cache=True)
def tet_shapes(points, tets, rows, cc, r2, min_edge2, volume, angle):
    """Circumsphere, signed volume and smallest dihedral angle of tets ``tets[rows]`` in one
    pass, written at ``k`` for ``rows[k]``: ``cc`` (K, 3), ``r2``, ``min_edge2`` as
    :func:`tet_geometry` (the same arithmetic), ``volume`` as :func:`signed_volumes` (the same
    determinant, over 6), ``angle`` in degrees (0 for a flat tet).

    The dihedral angles come from the four face normals, ``n_d = b x c``, ``n_c = d x b``,
    ``n_b = c x d`` and ``n_a = -(n_b + n_c + n_d)`` (with ``b, c, d`` the edges from vertex
    ``a``): the interior angle at the edge of faces ``p`` and ``q`` has cosine
    ``-n_p . n_q / (|n_p| |n_q|)``. It agrees with the optimizers' per-edge formula
    (``imgmesh.optimize``'s ``tets_min_dihedral``) within 1e-9 degrees (tested; about 4e-12 on
    the whole-body mesh).

    Parameters
    ----------
    points : (N, 3) float64
    tets : (M, 4) int64
    rows : (K,) int64
    cc : (K, 3) float64, r2, min_edge2, volume, angle : (K,) float64, written
    """
    to_degrees = 180.0 / np.pi
    for k in range(rows.shape[0]):
        t = rows[k]
        v0, v1, v2, v3 = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
        x, y, z, rr, m, det = _circumsphere(points, v0, v1, v2, v3)
        ax, ay, az = points[v0, 0], points[v0, 1], points[v0, 2]
        cc[k, 0] = ax + x
        cc[k, 1] = ay + y
        cc[k, 2] = az + z
        r2[k] = rr
        min_edge2[k] = m
        volume[k] = det / 6.0
        bx, by, bz = points[v1, 0] - ax, points[v1, 1] - ay, points[v1, 2] - az
        cx, cy, cz = points[v2, 0] - ax, points[v2, 1] - ay, points[v2, 2] - az
        dx, dy, dz = points[v3, 0] - ax, points[v3, 1] - ay, points[v3, 2] - az
        ndx, ndy, ndz = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
        ncx, ncy, ncz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
        nbx, nby, nbz = cy * dz - cz * dy, cz * dx - cx * dz, cx * dy - cy * dx
        nax, nay, naz = -(nbx + ncx + ndx), -(nby + ncy + ndy), -(nbz + ncz + ndz)
        la = np.sqrt(nax * nax + nay * nay + naz * naz)
        lb = np.sqrt(nbx * nbx + nby * nby + nbz * nbz)
        lc = np.sqrt(ncx * ncx + ncy * ncy + ncz * ncz)
        ld = np.sqrt(ndx * ndx + ndy * ndy + ndz * ndz)
        if la == 0.0 or lb == 0.0 or lc == 0.0 or ld == 0.0:
            angle[k] = 0.0
            continue
        best = -(nax * nbx + nay * nby + naz * nbz) / (la * lb)
        best = max(best, -(nax * ncx + nay * ncy + naz * ncz) / (la * lc))
        best = max(best, -(nax * ndx + nay * ndy + naz * ndz) / (la * ld))
        best = max(best, -(nbx * ncx + nby * ncy + nbz * ncz) / (lb * lc))
        best = max(best, -(nbx * ndx + nby * ndy + nbz * ndz) / (lb * ld))
        best = max(best, -(ncx * ndx + ncy * ndy + ncz * ndz) / (lc * ld))
        if best > 1.0:
            best = 1.0
        angle[k] = np.arccos(best) * to_degrees
