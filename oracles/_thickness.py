"""Numba kernels of the local thickness of a label map (:mod:`oracles.thickness`).

Every kernel takes only arrays and scalars; the plain-numpy references are in
``tests/test_thickness.py``.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def interface_voxels(grid, on, off, out):
    """Mark voxels that have a face neighbour of another label (the image's outside counts as
    label 0, so non-zero voxels on the image border are marked too): ``out`` is ``on`` there
    and ``off`` elsewhere.

    Parameters
    ----------
    grid : (I, J, K) integer labels
    on, off : scalars of ``out``'s type
    out : (I, J, K) array (bool, float32, ...), written
    """
    ni, nj, nk = grid.shape
    for i in range(ni):
        for j in range(nj):
            for k in range(nk):
                g = grid[i, j, k]
                edge = False
                if i == 0 or i == ni - 1 or j == 0 or j == nj - 1 or k == 0 or k == nk - 1:
                    edge = g != 0
                if not edge:
                    edge = ((i > 0 and grid[i - 1, j, k] != g) or (i < ni - 1 and grid[i + 1, j, k] != g)
                            or (j > 0 and grid[i, j - 1, k] != g) or (j < nj - 1 and grid[i, j + 1, k] != g)
                            or (k > 0 and grid[i, j, k - 1] != g) or (k < nk - 1 and grid[i, j, k + 1] != g))
                out[i, j, k] = on if edge else off


#: Lines processed together by the line kernels: they are read and written a tile at a time
#: along the image's last (contiguous) axis, so that lines across the other axes do not cost a
#: cache miss per voxel.
TILE = 16


@njit(cache=True, no_cpython_wrapper=True)
def _load_tile(values, axis, p, q0, m, buf):
    """``buf[t, s]`` = the value at position ``s`` of line ``(p, q0 + t)`` along ``axis``,
    ``t < m``; lines are indexed by the two other axes in order, the second one contiguous
    (the image's last axis, or its middle one for lines along the last)."""
    length = values.shape[axis]
    if axis == 0:
        for s in range(length):
            for t in range(m):
                buf[t, s] = values[s, p, q0 + t]
    elif axis == 1:
        for s in range(length):
            for t in range(m):
                buf[t, s] = values[p, s, q0 + t]
    else:
        for t in range(m):
            for s in range(length):
                buf[t, s] = values[p, q0 + t, s]


@njit(cache=True, no_cpython_wrapper=True)
def _load_label_tile(grid, axis, p, q0, m, buf):
    """:func:`_load_tile` for the label grid (its own kernel, so that each compiles for one
    array type only)."""
    length = grid.shape[axis]
    if axis == 2:
        for t in range(m):
            for s in range(length):
                buf[t, s] = grid[p, q0 + t, s]
        return
    for s in range(length):
        for t in range(m):
            buf[t, s] = grid[s, p, q0 + t] if axis == 0 else grid[p, s, q0 + t]


@njit(cache=True, no_cpython_wrapper=True)
def _store_tile(out, axis, p, q0, m, buf):
    """The inverse of :func:`_load_tile`: writes ``buf`` into ``out``."""
    length = out.shape[axis]
    if axis == 0:
        for s in range(length):
            for t in range(m):
                out[s, p, q0 + t] = buf[t, s]
    elif axis == 1:
        for s in range(length):
            for t in range(m):
                out[p, s, q0 + t] = buf[t, s]
    else:
        for t in range(m):
            for s in range(length):
                out[p, q0 + t, s] = buf[t, s]


@njit(cache=True)
def squared_distance(values, axis, step2, out):
    """One pass of the separable squared Euclidean distance transform along ``axis``:
    ``out[s] = min over r of values[r] + (s - r)^2 step2`` on each line (Saito and Toriwaki's
    decomposition; each pass is the lower envelope of parabolas of Felzenszwalb and
    Huttenlocher 2012, so it costs a few operations per voxel whatever the distances). Three
    passes, starting from 0 on the interface voxels and a large value elsewhere, give the
    squared distance to the nearest interface voxel centre.

    Parameters
    ----------
    values : (I, J, K) float32
        Squared distances so far (0 on the interface voxels before the first pass).
    axis : int, 0, 1 or 2
    step2 : float
        Squared voxel spacing along ``axis``.
    out : (I, J, K) float32, written (may not be ``values``)
    """
    n = values.shape
    length = n[axis]
    a1 = 1 if axis == 0 else 0
    a2 = 2 if axis != 2 else 1
    tile = np.empty((TILE, length), np.float32)
    f = np.empty(length, np.float64)
    hull = np.empty(length, np.int64)  # abscissae of the parabolas of the lower envelope
    cut = np.empty(length + 1, np.float64)  # where each envelope parabola starts
    c = float(step2)
    for p in range(n[a1]):
        for q0 in range(0, n[a2], TILE):
            m = min(TILE, n[a2] - q0)
            _load_tile(values, axis, p, q0, m, tile)
            for t in range(m):
                for s in range(length):
                    f[s] = tile[t, s]
                k = 0
                hull[0] = 0
                cut[0] = -np.inf
                cut[1] = np.inf
                for r in range(1, length):
                    fr = f[r] + c * r * r
                    # drop the parabolas that the new one is below from where they start (the
                    # first starts at -inf, so the loop ends there)
                    v = hull[k]
                    x = (fr - (f[v] + c * v * v)) / (2.0 * c * (r - v))
                    while x <= cut[k]:
                        k -= 1
                        v = hull[k]
                        x = (fr - (f[v] + c * v * v)) / (2.0 * c * (r - v))
                    k += 1
                    hull[k] = r
                    cut[k] = x
                    cut[k + 1] = np.inf
                k = 0
                for s in range(length):
                    while cut[k + 1] < s:
                        k += 1
                    v = hull[k]
                    tile[t, s] = np.float32(f[v] + c * (s - v) * (s - v))
            _store_tile(out, axis, p, q0, m, tile)


@njit(cache=True)
def run_max(grid, values, axis, width, out):
    """Largest value within ``width`` voxels along ``axis`` among voxels of the same label
    reachable without crossing another label (runs of equal label along the axis).

    Each run is cut into blocks of the window's length ``2 width + 1`` with running maxima
    from each block's start and towards its end (van Herk 1992; Gil and Werman 1993): every
    window then spans at most two blocks and its maximum is that of two of them, so the pass
    costs a few operations per voxel whatever the width.

    Parameters
    ----------
    grid : (I, J, K) integer labels
    values : (I, J, K) float32
    axis : int, 0, 1 or 2
    width : int, >= 0
    out : (I, J, K) float32, written (may not be ``values``)
    """
    n = grid.shape
    length = n[axis]
    a1 = 1 if axis == 0 else 0
    a2 = 2 if axis != 2 else 1
    tile_v = np.empty((TILE, length), np.float32)
    tile_g = np.empty((TILE, length), grid.dtype)
    ahead = np.empty(length, np.float32)  # max from the block's start to here
    behind = np.empty(length, np.float32)  # max from here to the block's end
    block = 2 * width + 1
    for p in range(n[a1]):
        for q0 in range(0, n[a2], TILE):
            m = min(TILE, n[a2] - q0)
            _load_tile(values, axis, p, q0, m, tile_v)
            _load_label_tile(grid, axis, p, q0, m, tile_g)
            for t in range(m):
                line_v = tile_v[t]
                line_g = tile_g[t]
                start = 0
                while start < length:
                    stop = start + 1
                    while stop < length and line_g[stop] == line_g[start]:
                        stop += 1
                    b0 = start
                    while b0 < stop:
                        b1 = min(b0 + block, stop)
                        ahead[b0] = line_v[b0]
                        for s in range(b0 + 1, b1):
                            ahead[s] = max(ahead[s - 1], line_v[s])
                        behind[b1 - 1] = line_v[b1 - 1]
                        for s in range(b1 - 2, b0 - 1, -1):
                            behind[s] = max(behind[s + 1], line_v[s])
                        b0 = b1
                    for s in range(start, stop):
                        lo = max(start, s - width)
                        hi = min(stop - 1, s + width)
                        # blocks are counted from the run's start; the window is at most one
                        # block long, so lo and hi lie in the same block or in two adjacent ones
                        blo = (lo - start) // block
                        if blo != (hi - start) // block:
                            line_v[s] = max(behind[lo], ahead[hi])
                        elif lo == start + blo * block:
                            line_v[s] = ahead[hi]  # from the block's start
                        else:
                            line_v[s] = behind[lo]  # to the block's end (the run's end)
                    start = stop
            _store_tile(out, axis, p, q0, m, tile_v)


@njit(cache=True)
def thickness_at(grid, thick, minv, t, points, labels, default, out):
    """Local thickness of region ``labels[n]`` near ``points[n]``.

    The smallest thickness among the voxel centres of that label at the corners of the
    interpolation cell around the point; when none of them has the label, among the 27 voxels
    around the nearest voxel centre; ``default`` when none of those has it either (or the point
    is outside the image, or NaN).

    Parameters
    ----------
    grid : (I, J, K) integer labels
    thick : (I, J, K) float32 thickness per voxel
    minv : (3, 3) float64, t : (3,) float64
        World to continuous voxel index: ``v = minv @ (p - t)``.
    points : (N, 3) float64
    labels : (N,) integer
    default : float
    out : (N,) float64, written
    """
    ni, nj, nk = grid.shape
    for n in range(points.shape[0]):
        dx = points[n, 0] - t[0]
        dy = points[n, 1] - t[1]
        dz = points[n, 2] - t[2]
        v0 = minv[0, 0] * dx + minv[0, 1] * dy + minv[0, 2] * dz
        v1 = minv[1, 0] * dx + minv[1, 1] * dy + minv[1, 2] * dz
        v2 = minv[2, 0] * dx + minv[2, 1] * dy + minv[2, 2] * dz
        out[n] = default
        if not (v0 > -1.0 and v0 < ni and v1 > -1.0 and v1 < nj and v2 > -1.0 and v2 < nk):
            continue
        lab = labels[n]
        i0 = int(np.floor(v0))
        j0 = int(np.floor(v1))
        k0 = int(np.floor(v2))
        best = np.inf
        for di in range(2):
            i = i0 + di
            if i < 0 or i >= ni:
                continue
            for dj in range(2):
                j = j0 + dj
                if j < 0 or j >= nj:
                    continue
                for dk in range(2):
                    k = k0 + dk
                    if k < 0 or k >= nk:
                        continue
                    if grid[i, j, k] == lab and thick[i, j, k] < best:
                        best = thick[i, j, k]
        if best == np.inf:
            ic = int(np.floor(v0 + 0.5))
            jc = int(np.floor(v1 + 0.5))
            kc = int(np.floor(v2 + 0.5))
            for i in range(max(ic - 1, 0), min(ic + 2, ni)):
                for j in range(max(jc - 1, 0), min(jc + 2, nj)):
                    for k in range(max(kc - 1, 0), min(kc + 2, nk)):
                        if grid[i, j, k] == lab and thick[i, j, k] < best:
                            best = thick[i, j, k]
        if best < np.inf:
            out[n] = best
