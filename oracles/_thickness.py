"""Numba kernels of the local thickness of a label map (:mod:`oracles.thickness`).

Every kernel takes only arrays and scalars; the plain-numpy references are in
``tests/test_thickness.py``.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def interface_voxels(grid, out):
    """Mark voxels that have a face neighbour of another label (the image's outside counts as
    label 0, so non-zero voxels on the image border are marked too).

    Parameters
    ----------
    grid : (I, J, K) integer labels
    out : (I, J, K) bool, written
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
                out[i, j, k] = edge


@njit(cache=True)
def min_plus(values, axis, width, step2, out):
    """One pass of a bounded squared distance transform: ``out[s] = min over |d| <= width of
    values[s + d] + d^2 step2`` along ``axis`` (Saito and Toriwaki's separable transform, with
    the offsets bounded so that each pass costs ``2 width + 1`` per voxel).

    Parameters
    ----------
    values : (I, J, K) float32
        Squared distances so far (0 on the interface voxels before the first pass).
    axis : int, 0, 1 or 2
    width : int, >= 0
    step2 : float
        Squared voxel spacing along ``axis``.
    out : (I, J, K) float32, written (may not be ``values``)
    """
    n = values.shape
    length = n[axis]
    a1 = 1 if axis == 0 else 0
    a2 = 2 if axis != 2 else 1
    line = np.empty(length, np.float32)
    for p in range(n[a1]):
        for q in range(n[a2]):
            for s in range(length):
                if axis == 0:
                    line[s] = values[s, p, q]
                elif axis == 1:
                    line[s] = values[p, s, q]
                else:
                    line[s] = values[p, q, s]
            for s in range(length):
                best = line[s]
                for d in range(1, width + 1):
                    c = np.float32(d * d * step2)
                    if c >= best:
                        break
                    if s - d >= 0 and line[s - d] + c < best:
                        best = line[s - d] + c
                    if s + d < length and line[s + d] + c < best:
                        best = line[s + d] + c
                if axis == 0:
                    out[s, p, q] = best
                elif axis == 1:
                    out[p, s, q] = best
                else:
                    out[p, q, s] = best


@njit(cache=True)
def run_max(grid, values, axis, width, out):
    """Largest value within ``width`` voxels along ``axis`` among voxels of the same label
    reachable without crossing another label (runs of equal label along the axis).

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
    line_v = np.empty(length, np.float32)
    line_g = np.empty(length, grid.dtype)
    for p in range(n[a1]):
        for q in range(n[a2]):
            for s in range(length):
                if axis == 0:
                    line_v[s] = values[s, p, q]
                    line_g[s] = grid[s, p, q]
                elif axis == 1:
                    line_v[s] = values[p, s, q]
                    line_g[s] = grid[p, s, q]
                else:
                    line_v[s] = values[p, q, s]
                    line_g[s] = grid[p, q, s]
            start = 0
            while start < length:
                stop = start + 1
                while stop < length and line_g[stop] == line_g[start]:
                    stop += 1
                for s in range(start, stop):
                    lo = max(start, s - width)
                    hi = min(stop, s + width + 1)
                    best = line_v[lo]
                    for r in range(lo + 1, hi):
                        if line_v[r] > best:
                            best = line_v[r]
                    if axis == 0:
                        out[s, p, q] = best
                    elif axis == 1:
                        out[p, s, q] = best
                    else:
                        out[p, q, s] = best
                start = stop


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
