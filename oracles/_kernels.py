"""Numba kernels of the oracles: voxel lookup, batched bisection, interface components.

Every kernel takes only arrays and scalars. Conventions shared by all of them:

- ``grid`` is a C-contiguous ``(I, J, K) int32`` label volume.
- ``minv`` ``(3, 3)`` and ``t`` ``(3,)`` map world to continuous voxel index:
  ``v = minv @ (p - t)`` (``t`` is the world position of voxel centre ``(0, 0, 0)``).
- Index-space box of the image: ``-0.5 <= v < n - 0.5``; outside it every labeling is 0.
- Comparisons are done in floating point before any cast to int, so NaN points fall outside.

The label queries and bisections also have ``_parallel`` forms (``parallel=True``) for large
batches: they cut the points (segments) into blocks that numba's threads take in any order and
run the serial kernel on each block's rows. Every point's result is computed from that point
alone and written once, so the results are identical to the serial kernel's whatever the thread
count (:mod:`imgmesh.parallel`). Small batches stay serial: starting the threads costs more than
they save there, and much more on a loaded machine (``oracles.image`` chooses by
``PARALLEL_POINTS`` / ``PARALLEL_SEGMENTS``). The volume calibration's sampling has a parallel
form over slabs of the grid, :func:`linear_calibration_samples_parallel`, with the same samples.

The plain-numpy reference implementations are in ``tests/test_oracle_kernels.py``.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._image import number_sets, union_roots

#: Rows per block of the parallel forms.
POINT_BLOCK = 2048
SEGMENT_BLOCK = 512
#: Smallest batches worth the parallel forms (label queries; bisection segments). Refinement's
#: rounds on the 1 mm head judge about 9,000 tets each: a threshold above that kept their label
#: queries serial.
PARALLEL_POINTS = 8192
PARALLEL_SEGMENTS = 4096

@njit(cache=True, no_cpython_wrapper=True)
def _to_index(minv, t, x, y, z):
    dx = x - t[0]
    dy = y - t[1]
    dz = z - t[2]
    v0 = minv[0, 0] * dx + minv[0, 1] * dy + minv[0, 2] * dz
    v1 = minv[1, 0] * dx + minv[1, 1] * dy + minv[1, 2] * dz
    v2 = minv[2, 0] * dx + minv[2, 1] * dy + minv[2, 2] * dz
    return v0, v1, v2


@njit(cache=True, no_cpython_wrapper=True)
def _nearest_at(grid, v0, v1, v2):
    ni, nj, nk = grid.shape
    w0 = v0 + 0.5
    w1 = v1 + 0.5
    w2 = v2 + 0.5
    # truncation equals floor once the value is known to be >= 0 (NaN fails the test)
    if w0 >= 0.0 and w0 < ni and w1 >= 0.0 and w1 < nj and w2 >= 0.0 and w2 < nk:
        return grid[int(w0), int(w1), int(w2)]
    return 0


@njit(cache=True, no_cpython_wrapper=True)
def _in_box(v0, v1, v2, ni, nj, nk):
    """The image's box ``-0.5 <= v < n - 0.5`` (False for NaN). Outside it every labeling is 0;
    the labelled-trilinear rule alone gives that only without offsets (half a voxel out, the
    background's weight ties the voxel's and wins the tie)."""
    return v0 >= -0.5 and v0 < ni - 0.5 and v1 >= -0.5 and v1 < nj - 0.5 and v2 >= -0.5 and v2 < nk - 0.5


@njit(cache=True, no_cpython_wrapper=True)
def _linear_cell(v0, v1, v2, ni, nj, nk):
    """Lower corner ``(i0, j0, k0)`` and fractions of the interpolation cell; ``ok`` is False
    when all 8 corners are outside the image (or a coordinate is NaN)."""
    f0 = np.floor(v0)
    f1 = np.floor(v1)
    f2 = np.floor(v2)
    ok = f0 >= -1.0 and f0 <= ni - 1 and f1 >= -1.0 and f1 <= nj - 1 and f2 >= -1.0 and f2 <= nk - 1
    if not ok:
        return False, 0, 0, 0, 0.0, 0.0, 0.0
    return True, int(f0), int(f1), int(f2), v0 - f0, v1 - f1, v2 - f2


@njit(cache=True, no_cpython_wrapper=True)
def _load_cell(grid, i0, j0, k0, labs):
    """The 8 corner labels of a cell in corner order ``c = 4 di + 2 dj + dk`` (0 outside the
    image); returns True when all 8 are equal."""
    ni, nj, nk = grid.shape
    inside = i0 >= 0 and i0 + 1 < ni and j0 >= 0 and j0 + 1 < nj and k0 >= 0 and k0 + 1 < nk
    c = 0
    for di in range(2):
        ii = i0 + di
        for dj in range(2):
            jj = j0 + dj
            for dk in range(2):
                kk = k0 + dk
                if inside or (ii >= 0 and ii < ni and jj >= 0 and jj < nj and kk >= 0 and kk < nk):
                    labs[c] = grid[ii, jj, kk]
                else:
                    labs[c] = 0
                c += 1
    for c in range(1, 8):
        if labs[c] != labs[0]:
            return False
    return True


@njit(cache=True, no_cpython_wrapper=True)
def _column_labels(grid, i0, j0, col):
    """For the cells of row ``(i0, j0)`` (lower corners ``k0 = -1 .. nk - 1``): ``col[k + 1]``
    is the label of the 4 voxels ``(i0 + di, j0 + dj, k)``, ``k = -1 .. nk``, when they are one
    label (0 outside the image), else -1. A cell ``k0`` is uniform exactly when
    ``col[k0 + 1] == col[k0 + 2] >= 0``: one pass of 4 reads per voxel column instead of 8 per
    cell."""
    ni, nj, nk = grid.shape
    col[0] = 0
    col[nk + 1] = 0
    ii0 = i0 >= 0
    ii1 = i0 + 1 < ni
    jj0 = j0 >= 0
    jj1 = j0 + 1 < nj
    for k in range(nk):
        a = np.int64(grid[i0, j0, k]) if ii0 and jj0 else 0
        b = np.int64(grid[i0, j0 + 1, k]) if ii0 and jj1 else 0
        c = np.int64(grid[i0 + 1, j0, k]) if ii1 and jj0 else 0
        d = np.int64(grid[i0 + 1, j0 + 1, k]) if ii1 and jj1 else 0
        col[k + 1] = a if (a == b and a == c and a == d) else -1


@njit(cache=True, no_cpython_wrapper=True)
def _summed_weight(labs, ws, c):
    """The summed weight of the corners holding ``labs[c]`` (added in corner order), or -inf
    when that label already occurs at an earlier corner (it was counted there)."""
    lab = labs[c]
    for c2 in range(c):
        if labs[c2] == lab:
            return -np.inf
    s = ws[c]
    for c2 in range(c + 1, 8):
        if labs[c2] == lab:
            s += ws[c2]
    return s


@njit(cache=True, no_cpython_wrapper=True)
def _decide(labs, fx, fy, fz, ws, bias):
    """Labelled-trilinear decision in a cell with corner labels ``labs``: each label's weight
    is the sum of its corners' trilinear weights (added in corner order) plus its offset
    ``bias[label]`` (an empty ``bias`` means no offsets: the image is not volume-calibrated),
    the largest wins, ties go to the smaller label."""
    c = 0
    for di in range(2):
        wx = fx if di == 1 else 1.0 - fx
        for dj in range(2):
            wy = fy if dj == 1 else 1.0 - fy
            wxy = wx * wy
            for dk in range(2):
                wz = fz if dk == 1 else 1.0 - fz
                ws[c] = wxy * wz
                c += 1
    # two labels: the common case at an interface
    l0 = labs[0]
    s0 = ws[0]
    l1 = -1
    s1 = 0.0
    more = False
    for c in range(1, 8):
        lab = labs[c]
        if lab == l0:
            s0 += ws[c]
        elif l1 < 0 or lab == l1:
            l1 = lab
            s1 += ws[c]
        else:
            more = True
            break
    if l1 < 0:
        return l0
    offsets = bias.shape[0] > 0
    if not more:
        if offsets:
            s0 += bias[l0]
            s1 += bias[l1]
        if s0 > s1 or (s0 == s1 and l0 < l1):
            return l0
        return l1
    best = l0
    bestw = -np.inf
    for c in range(8):
        s = _summed_weight(labs, ws, c)
        if s == -np.inf:
            continue
        lab = labs[c]
        if offsets:
            s += bias[lab]
        if s > bestw or (s == bestw and lab < best):
            best = lab
            bestw = s
    return best


@njit(cache=True, no_cpython_wrapper=True)
def _linear_at(grid, v0, v1, v2, labs, ws, bias):
    """Labelled trilinear: the label with the largest summed corner weight (plus its offset),
    ties to the smaller."""
    ni, nj, nk = grid.shape
    if not _in_box(v0, v1, v2, ni, nj, nk):
        return 0
    ok, i0, j0, k0, fx, fy, fz = _linear_cell(v0, v1, v2, ni, nj, nk)
    if not ok:
        return 0
    if _load_cell(grid, i0, j0, k0, labs):
        return labs[0]
    return _decide(labs, fx, fy, fz, ws, bias)


@njit(cache=True, no_cpython_wrapper=True)
def _smooth_at(smoothed, label_ids, v0, v1, v2, vals):
    """Argmax of trilinearly interpolated smoothed indicators; background = 1 - sum."""
    ni, nj, nk, nl = smoothed.shape
    if not (v0 >= -0.5 and v0 < ni - 0.5 and v1 >= -0.5 and v1 < nj - 0.5 and v2 >= -0.5 and v2 < nk - 0.5):
        return 0
    f0 = np.floor(v0)
    f1 = np.floor(v1)
    f2 = np.floor(v2)
    i0 = int(f0)
    j0 = int(f1)
    k0 = int(f2)
    fx = v0 - f0
    fy = v1 - f1
    fz = v2 - f2
    for m in range(nl):
        vals[m] = 0.0
    for di in range(2):
        ii = i0 + di
        wx = fx if di == 1 else 1.0 - fx
        for dj in range(2):
            jj = j0 + dj
            wy = fy if dj == 1 else 1.0 - fy
            wxy = wx * wy
            for dk in range(2):
                kk = k0 + dk
                wz = fz if dk == 1 else 1.0 - fz
                w = wxy * wz
                if ii >= 0 and ii < ni and jj >= 0 and jj < nj and kk >= 0 and kk < nk:
                    for m in range(nl):
                        vals[m] += w * smoothed[ii, jj, kk, m]
    total = 0.0
    for m in range(nl):
        total += vals[m]
    best = 0
    bestw = 1.0 - total
    for m in range(nl):
        if vals[m] > bestw:
            best = label_ids[m]
            bestw = vals[m]
    return best


@njit(cache=True)
def labels_nearest(grid, minv, t, points, out):
    """Nearest-voxel labels of ``points (N, 3)`` into ``out (N,) int32``."""
    for n in range(points.shape[0]):
        v0, v1, v2 = _to_index(minv, t, points[n, 0], points[n, 1], points[n, 2])
        out[n] = _nearest_at(grid, v0, v1, v2)


@njit(cache=True)
def labels_linear(grid, minv, t, bias, points, out):
    """Labelled-trilinear labels of ``points (N, 3)`` into ``out (N,) int32``; ``bias`` is the
    per-label offset table (indexed by label value)."""
    labs = np.empty(8, np.int64)
    ws = np.empty(8, np.float64)
    for n in range(points.shape[0]):
        v0, v1, v2 = _to_index(minv, t, points[n, 0], points[n, 1], points[n, 2])
        out[n] = _linear_at(grid, v0, v1, v2, labs, ws, bias)


@njit(cache=True)
def labels_smooth(smoothed, label_ids, minv, t, points, out):
    """Smoothed-indicator labels; ``smoothed`` is ``(I, J, K, L) float32`` for ``label_ids (L,)``."""
    vals = np.empty(smoothed.shape[3], np.float64)
    for n in range(points.shape[0]):
        v0, v1, v2 = _to_index(minv, t, points[n, 0], points[n, 1], points[n, 2])
        out[n] = _smooth_at(smoothed, label_ids, v0, v1, v2, vals)


# Bisection, one kernel per labeling (a run-time switch inside the loop costs 2-3x).
# Rule shared with Oracle.intersect: the end labels ``la``/``lb`` are computed first (into
# the output arrays); segments whose end labels are equal are left alone; otherwise the
# midpoint replaces the a-end when its label equals the a-end label, else it replaces the
# b-end and its label becomes the b-end label. ``lo``/``hi`` are updated in place;
# ``steps[k]`` halvings for segment k.


@njit(cache=True)
def bisect_nearest(grid, minv, t, lo, hi, la, lb, steps):
    for n in range(lo.shape[0]):
        a0, a1, a2 = lo[n, 0], lo[n, 1], lo[n, 2]
        b0, b1, b2 = hi[n, 0], hi[n, 1], hi[n, 2]
        v0, v1, v2 = _to_index(minv, t, a0, a1, a2)
        lab_a = _nearest_at(grid, v0, v1, v2)
        v0, v1, v2 = _to_index(minv, t, b0, b1, b2)
        lab_b = _nearest_at(grid, v0, v1, v2)
        la[n] = lab_a
        lb[n] = lab_b
        if lab_a == lab_b:
            continue
        for _ in range(steps[n]):
            m0 = 0.5 * (a0 + b0)
            m1 = 0.5 * (a1 + b1)
            m2 = 0.5 * (a2 + b2)
            v0, v1, v2 = _to_index(minv, t, m0, m1, m2)
            lm = _nearest_at(grid, v0, v1, v2)
            if lm == lab_a:
                a0, a1, a2 = m0, m1, m2
            else:
                b0, b1, b2 = m0, m1, m2
                lab_b = lm
        lo[n, 0], lo[n, 1], lo[n, 2] = a0, a1, a2
        hi[n, 0], hi[n, 1], hi[n, 2] = b0, b1, b2
        lb[n] = lab_b


@njit(cache=True)
def segment_steps(a, b, tolerance, max_steps, steps):
    """:func:`oracles.base.bisection_steps` in one compiled pass (the same numbers: the length
    summed in the same order, the exponent read exactly), into ``steps`` (K,) int32. For the
    many small batches of the optimizers, where the numpy form's dozen calls cost more than
    the bisection."""
    for n in range(a.shape[0]):
        d0 = b[n, 0] - a[n, 0]
        d1 = b[n, 1] - a[n, 1]
        d2 = b[n, 2] - a[n, 2]
        ratio = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / tolerance
        if ratio >= 1.0:
            if ratio == math.inf:  # (a length beyond the largest double)
                steps[n] = max_steps
            else:
                _, e = math.frexp(ratio)
                steps[n] = min(e, max_steps)
        else:
            steps[n] = 0


@njit(cache=True)
def bisect_linear(grid, minv, t, bias, lo, hi, la, lb, steps):
    # Successive midpoints mostly fall in the same interpolation cell: its corner labels are
    # loaded once (same arithmetic as _linear_at, so the labels are identical).
    ni, nj, nk = grid.shape
    labs = np.empty(8, np.int64)
    ws = np.empty(8, np.float64)
    for n in range(lo.shape[0]):
        a0, a1, a2 = lo[n, 0], lo[n, 1], lo[n, 2]
        b0, b1, b2 = hi[n, 0], hi[n, 1], hi[n, 2]
        v0, v1, v2 = _to_index(minv, t, a0, a1, a2)
        lab_a = _linear_at(grid, v0, v1, v2, labs, ws, bias)
        v0, v1, v2 = _to_index(minv, t, b0, b1, b2)
        lab_b = _linear_at(grid, v0, v1, v2, labs, ws, bias)
        la[n] = lab_a
        lb[n] = lab_b
        if lab_a == lab_b:
            continue
        ci = -(1 << 40)
        cj = 0
        ck = 0
        uniform = False
        for _ in range(steps[n]):
            m0 = 0.5 * (a0 + b0)
            m1 = 0.5 * (a1 + b1)
            m2 = 0.5 * (a2 + b2)
            v0, v1, v2 = _to_index(minv, t, m0, m1, m2)
            ok, i0, j0, k0, fx, fy, fz = _linear_cell(v0, v1, v2, ni, nj, nk)
            if not ok or not _in_box(v0, v1, v2, ni, nj, nk):
                lm = 0
            else:
                if i0 != ci or j0 != cj or k0 != ck:
                    uniform = _load_cell(grid, i0, j0, k0, labs)
                    ci, cj, ck = i0, j0, k0
                lm = labs[0] if uniform else _decide(labs, fx, fy, fz, ws, bias)
            if lm == lab_a:
                a0, a1, a2 = m0, m1, m2
            else:
                b0, b1, b2 = m0, m1, m2
                lab_b = lm
        lo[n, 0], lo[n, 1], lo[n, 2] = a0, a1, a2
        hi[n, 0], hi[n, 1], hi[n, 2] = b0, b1, b2
        lb[n] = lab_b


@njit(cache=True)
def bisect_smooth(smoothed, label_ids, minv, t, lo, hi, la, lb, steps):
    vals = np.empty(smoothed.shape[3], np.float64)
    for n in range(lo.shape[0]):
        a0, a1, a2 = lo[n, 0], lo[n, 1], lo[n, 2]
        b0, b1, b2 = hi[n, 0], hi[n, 1], hi[n, 2]
        v0, v1, v2 = _to_index(minv, t, a0, a1, a2)
        lab_a = _smooth_at(smoothed, label_ids, v0, v1, v2, vals)
        v0, v1, v2 = _to_index(minv, t, b0, b1, b2)
        lab_b = _smooth_at(smoothed, label_ids, v0, v1, v2, vals)
        la[n] = lab_a
        lb[n] = lab_b
        if lab_a == lab_b:
            continue
        for _ in range(steps[n]):
            m0 = 0.5 * (a0 + b0)
            m1 = 0.5 * (a1 + b1)
            m2 = 0.5 * (a2 + b2)
            v0, v1, v2 = _to_index(minv, t, m0, m1, m2)
            lm = _smooth_at(smoothed, label_ids, v0, v1, v2, vals)
            if lm == lab_a:
                a0, a1, a2 = m0, m1, m2
            else:
                b0, b1, b2 = m0, m1, m2
                lab_b = lm
        lo[n, 0], lo[n, 1], lo[n, 2] = a0, a1, a2
        hi[n, 0], hi[n, 1], hi[n, 2] = b0, b1, b2
        lb[n] = lab_b


@njit(cache=True, no_cpython_wrapper=True)
def _block(b, size, total):
    lo = b * size
    return lo, min(total, lo + size)


@njit(cache=True, parallel=True)
def labels_nearest_parallel(grid, minv, t, points, out):
    """:func:`labels_nearest` on blocks of rows, in parallel (identical results)."""
    total = points.shape[0]
    for b in prange((total + POINT_BLOCK - 1) // POINT_BLOCK):
        lo, hi = _block(b, POINT_BLOCK, total)
        labels_nearest(grid, minv, t, points[lo:hi], out[lo:hi])


@njit(cache=True, parallel=True)
def labels_linear_parallel(grid, minv, t, bias, points, out):
    """:func:`labels_linear` on blocks of rows, in parallel (identical results)."""
    total = points.shape[0]
    for b in prange((total + POINT_BLOCK - 1) // POINT_BLOCK):
        lo, hi = _block(b, POINT_BLOCK, total)
        labels_linear(grid, minv, t, bias, points[lo:hi], out[lo:hi])


@njit(cache=True, parallel=True)
def labels_smooth_parallel(smoothed, label_ids, minv, t, points, out):
    """:func:`labels_smooth` on blocks of rows, in parallel (identical results)."""
    total = points.shape[0]
    for b in prange((total + POINT_BLOCK - 1) // POINT_BLOCK):
        lo, hi = _block(b, POINT_BLOCK, total)
        labels_smooth(smoothed, label_ids, minv, t, points[lo:hi], out[lo:hi])


@njit(cache=True, parallel=True)
def bisect_nearest_parallel(grid, minv, t, lo, hi, la, lb, steps):
    """:func:`bisect_nearest` on blocks of segments, in parallel (identical results)."""
    total = lo.shape[0]
    for b in prange((total + SEGMENT_BLOCK - 1) // SEGMENT_BLOCK):
        i, j = _block(b, SEGMENT_BLOCK, total)
        bisect_nearest(grid, minv, t, lo[i:j], hi[i:j], la[i:j], lb[i:j], steps[i:j])


@njit(cache=True, parallel=True)
def bisect_linear_parallel(grid, minv, t, bias, lo, hi, la, lb, steps):
    """:func:`bisect_linear` on blocks of segments, in parallel (identical results)."""
    total = lo.shape[0]
    for b in prange((total + SEGMENT_BLOCK - 1) // SEGMENT_BLOCK):
        i, j = _block(b, SEGMENT_BLOCK, total)
        bisect_linear(grid, minv, t, bias, lo[i:j], hi[i:j], la[i:j], lb[i:j], steps[i:j])


@njit(cache=True, parallel=True)
def bisect_smooth_parallel(smoothed, label_ids, minv, t, lo, hi, la, lb, steps):
    """:func:`bisect_smooth` on blocks of segments, in parallel (identical results)."""
    total = lo.shape[0]
    for b in prange((total + SEGMENT_BLOCK - 1) // SEGMENT_BLOCK):
        i, j = _block(b, SEGMENT_BLOCK, total)
        bisect_smooth(smoothed, label_ids, minv, t, lo[i:j], hi[i:j], la[i:j], lb[i:j], steps[i:j])


@njit(cache=True, no_cpython_wrapper=True)
def _slab_faces(grid, i, axis, lower, index, f):
    """Number the faces whose lower voxel lies in slab ``i`` (from face ``f``, in linear order
    of the lower voxel, then axis) into ``axis``/``lower`` and ``index[i % 3, d, j, k]``;
    returns the next face number. Only the entries of faces that exist are written: an entry
    is read only where a label change says that its face exists."""
    ni, nj, nk = grid.shape
    slot = i % 3
    for j in range(nj):
        for k in range(nk):
            lab = grid[i, j, k]
            lin = (i * nj + j) * nk + k
            if i + 1 < ni and grid[i + 1, j, k] != lab:
                axis[f] = 0
                lower[f] = lin
                index[slot, 0, j, k] = f
                f += 1
            if j + 1 < nj and grid[i, j + 1, k] != lab:
                axis[f] = 1
                lower[f] = lin
                index[slot, 1, j, k] = f
                f += 1
            if k + 1 < nk and grid[i, j, k + 1] != lab:
                axis[f] = 2
                lower[f] = lin
                index[slot, 2, j, k] = f
                f += 1
    return f


@njit(cache=True, no_cpython_wrapper=True)
def _face_at(index, d, i, j, k):
    """Face number of the face normal to ``d`` whose lower voxel is ``(i, j, k)`` (slab ``i - 1``,
    ``i`` or ``i + 1`` of the rolling index; the face must exist)."""
    return index[i % 3, d, j, k]


@njit(cache=True, no_cpython_wrapper=True)
def _join_at_edge(grid, index, parent, e, i, j, k, role):
    """Join the two faces around the grid edge along ``e`` at voxel ``v0 = (i, j, k)`` when the
    four voxels around it, ``v0``, ``v1 = v0 + u``, ``v2 = v0 + u + w`` and ``v3 = v0 + w``
    (``u = e + 1``, ``w = e + 2`` mod 3), form exactly two arcs of labels.

    ``role`` says which of the edge's faces asks: 0 the face normal to ``u`` at ``v0``, 1 the
    face normal to ``w`` at ``v0``, 2 the face normal to ``w`` at ``v1``. The edge is joined
    from the first of these that it has, so once whatever the faces that ask."""
    ni, nj, nk = grid.shape
    u = (e + 1) % 3
    w = (e + 2) % 3
    cu = i if u == 0 else (j if u == 1 else k)
    cw = i if w == 0 else (j if w == 1 else k)
    nu = ni if u == 0 else (nj if u == 1 else nk)
    nw = ni if w == 0 else (nj if w == 1 else nk)
    if cu + 1 >= nu or cw + 1 >= nw:
        return
    i1 = i + (1 if u == 0 else 0)
    j1 = j + (1 if u == 1 else 0)
    k1 = k + (1 if u == 2 else 0)
    i3 = i + (1 if w == 0 else 0)
    j3 = j + (1 if w == 1 else 0)
    k3 = k + (1 if w == 2 else 0)
    l0 = grid[i, j, k]
    l1 = grid[i1, j1, k1]
    l2 = grid[i1 + i3 - i, j1 + j3 - j, k1 + k3 - k]
    l3 = grid[i3, j3, k3]
    c01 = l0 != l1
    c12 = l1 != l2
    c23 = l2 != l3
    c30 = l3 != l0
    if int(c01) + int(c12) + int(c23) + int(c30) != 2:
        return
    if (role >= 1 and c01) or (role == 2 and c30):
        return  # joined from the face that has the earlier role
    first = -1
    second = -1
    if c01:
        first = _face_at(index, u, i, j, k)
    if c12:
        g = _face_at(index, w, i1, j1, k1)
        if first < 0:
            first = g
        else:
            second = g
    if c23:
        g = _face_at(index, u, i3, j3, k3)
        if first < 0:
            first = g
        else:
            second = g
    if c30:
        second = _face_at(index, w, i, j, k)
    union_roots(parent, first, second)


@njit(cache=True)
def interface_face_components(grid):
    """Faces between face-adjacent voxels of different labels, grouped into components.

    A face is identified by its axis ``d`` and its lower voxel (linear index); it separates
    that voxel from the next one along ``d``. Two faces are joined when they share a grid
    edge around which the four voxels form exactly two arcs of labels (one label change on
    each side of the edge: a manifold edge of a two-label interface). Junction edges (three
    or four arcs) join nothing, which can only split a component, never merge two.

    One pass over the voxels to count the faces and one to number them, whatever the number
    of labels; the edges are then looked at from the faces, not from every voxel: an edge
    with two label changes around it has two of its four faces, and among them the face
    normal to ``u`` or to ``w`` at ``v0`` or the face normal to ``w`` at ``v0 + u`` (see
    :func:`_join_at_edge`), so the three edges each face is such a face of cover them all
    (each joined once, from the first of those faces it has). Besides the faces,
    memory is a rolling index of three slabs (the faces of slab ``i`` meet, through their
    edges, faces of slabs ``i - 1`` to ``i + 1`` only).

    Returns
    -------
    axis : (F,) int8
    lower : (F,) int64
        Linear (C-order) index of the lower voxel of each face.
    comp : (F,) int32
        Component id, numbered by first appearance.
    ncomp : int
    """
    ni, nj, nk = grid.shape
    nf = 0
    for i in range(ni):
        for j in range(nj):
            for k in range(nk):
                lab = grid[i, j, k]
                if i + 1 < ni and grid[i + 1, j, k] != lab:
                    nf += 1
                if j + 1 < nj and grid[i, j + 1, k] != lab:
                    nf += 1
                if k + 1 < nk and grid[i, j, k + 1] != lab:
                    nf += 1
    axis = np.empty(nf, np.int8)
    lower = np.empty(nf, np.int64)
    index = np.empty((3, 3, nj, nk), np.int32)
    parent = np.arange(nf).astype(np.int32)
    f = _slab_faces(grid, np.int64(0), axis, lower, index, np.int64(0))  # (literals would compile it twice)
    first = 0  # the faces of slab i are first .. last - 1
    for i in range(ni):
        last = f
        if i + 1 < ni:
            f = _slab_faces(grid, i + 1, axis, lower, index, f)
        for x in range(first, last):
            d = np.int64(axis[x])
            r = lower[x] // nk
            k = lower[x] - r * nk
            j = r % nj
            # the face is the face normal to u at v0 of the edge along d - 1, the face normal
            # to w at v0 of the edge along d + 1, and the face normal to w at v0 + u of the
            # edge along d + 1 at v0 = its voxel - e_u (u = d + 2)
            u = (d + 2) % 3
            for role in range(3):  # (one call site, the role a variable: one compilation)
                e = (d + 2) % 3 if role == 0 else (d + 1) % 3
                i0, j0, k0 = i, j, k
                if role == 2:
                    if u == 0:
                        i0 -= 1
                    elif u == 1:
                        j0 -= 1
                    else:
                        k0 -= 1
                    if i0 < 0 or j0 < 0 or k0 < 0:
                        continue
                _join_at_edge(grid, index, parent, e, i0, j0, k0, role)
        first = last
    comp, ncomp = number_sets(parent)
    return axis, lower, comp, ncomp


# Volume calibration of the labelled-trilinear labeling (see LabeledImage, preserve_volumes).
# The interpolation cells are the cubes between 8 voxel centres, lower corners -1 .. n-1 on each
# axis (cells that stick out of the image read label 0 there). A uniform cell is all one label;
# every other cell is sampled at one jittered point in each of its q x q x q sub-cubes (points outside the
# image's box -0.5 <= v < n - 0.5 are skipped: they are label 0 by definition). A sample whose
# best label leads the runner-up by at least ``margin`` cannot change label under offsets that
# differ by less than ``margin``: it is counted at once; the others keep their three best labels
# and weights, so that the volumes for any offsets can be recounted without the grid.


R3_A = 0.8191725133961645  # 1 / g, 1 / g^2, 1 / g^3 with g the plastic number's 3-D analogue
R3_B = 0.6710436067037893
R3_C = 0.5497004779019703


@njit(cache=True, no_cpython_wrapper=True)
def _cell_table(labs, dl, idx):
    """The distinct labels of a cell's corners in first-corner order (``dl[:nd]``) and each
    corner's place among them (``idx[c]``); returns ``nd``."""
    nd = 0
    for c in range(8):
        lab = labs[c]
        r = 0
        while r < nd and dl[r] != lab:
            r += 1
        if r == nd:
            dl[nd] = lab
            nd += 1
        idx[c] = r
    return nd


@njit(cache=True, no_cpython_wrapper=True)
def _top3(dl, idx, nd, ws, sums, out_l, out_w):
    """The three best distinct labels of a cell sample and their summed weights (label -1,
    weight -inf when fewer), best first, ties to the smaller label. Each label's weight is
    the sum of its corners' weights added in corner order (as ``_summed_weight`` adds them),
    its labels taken in first-corner order (``_cell_table``)."""
    for r in range(nd):
        sums[r] = 0.0
    for c in range(8):
        sums[idx[c]] += ws[c]
    for r in range(3):
        out_l[r] = -1
        out_w[r] = -np.inf
    for k in range(nd):
        s = sums[k]
        lab = dl[k]
        # insert (lab, s) into the sorted top three
        r = 3
        while r > 0 and (s > out_w[r - 1] or (s == out_w[r - 1] and lab < out_l[r - 1])):
            r -= 1
        if r < 3:
            for r2 in range(2, r, -1):
                out_l[r2] = out_l[r2 - 1]
                out_w[r2] = out_w[r2 - 1]
            out_l[r] = lab
            out_w[r] = s


@njit(cache=True, no_cpython_wrapper=True)
def _calibration_slab(grid, q, margin, i0, seq, m, fixed, count, store, out_l, out_w, labs, ws, tl, tw, dl, idx,
                      sums, col):
    """The cells of slab ``i0`` (all j0, k0) of :func:`linear_calibration_samples`, from sample
    number ``seq`` and stored row ``m``; returns both after the slab. With ``count`` the samples
    no offset can change are added to ``fixed``; with ``store`` the others are written to
    ``out_l``/``out_w`` (which must have room for them)."""
    ni, nj, nk = grid.shape
    q3 = q * q * q
    for j0 in range(-1, nj):
        _column_labels(grid, i0, j0, col)
        for k0 in range(-1, nk):
            u = col[k0 + 1]
            if u >= 0 and u == col[k0 + 2]:
                if u != 0 and count:
                    fixed[u] += q3
                continue
            _load_cell(grid, i0, j0, k0, labs)
            nd = _cell_table(labs, dl, idx)
            for a in range(q):
                for b in range(q):
                    for c in range(q):
                        # jittered sub-cube sample (the R3 low-discrepancy sequence): on
                        # the regular sub-grid the summed weights take few values, and the
                        # volumes would jump in steps of the offsets instead of varying
                        seq += 1
                        # (x - floor(x) is x % 1.0 exactly for these positive x, and cheaper)
                        ux = 0.5 + seq * R3_A
                        uy = 0.5 + seq * R3_B
                        uz = 0.5 + seq * R3_C
                        fx = (a + (ux - np.floor(ux))) / q
                        fy = (b + (uy - np.floor(uy))) / q
                        fz = (c + (uz - np.floor(uz))) / q
                        if (i0 + fx < -0.5 or i0 + fx >= ni - 0.5 or j0 + fy < -0.5
                                or j0 + fy >= nj - 0.5 or k0 + fz < -0.5 or k0 + fz >= nk - 0.5):
                            continue
                        cc = 0
                        for di in range(2):
                            wx = fx if di == 1 else 1.0 - fx
                            for dj in range(2):
                                wxy = wx * (fy if dj == 1 else 1.0 - fy)
                                ws[cc] = wxy * (1.0 - fz)
                                ws[cc + 1] = wxy * fz
                                cc += 2
                        _top3(dl, idx, nd, ws, sums, tl, tw)
                        if tl[1] < 0 or tw[0] - tw[1] >= margin:
                            if count and tl[0] != 0:
                                fixed[tl[0]] += 1.0
                            continue
                        if store:
                            for r in range(3):
                                out_l[m, r] = tl[r]
                                out_w[m, r] = tw[r]
                        m += 1
    return seq, m


@njit(cache=True, no_cpython_wrapper=True)
def _copy_rows(src_l, src_w, start, count, dst_l, dst_w, at):
    """``dst[at:at + count] = src[start:start + count]`` for the (R, 3) sample rows (loops: a
    slice assignment compiles numba's shape-error message)."""
    for r in range(count):
        for c in range(3):
            dst_l[at + r, c] = src_l[start + r, c]
            dst_w[at + r, c] = src_w[start + r, c]


@njit(cache=True, no_cpython_wrapper=True)
def _room_for(out_l, out_w, m, more, max_rows):
    """The sample buffers (rows ``[:m]`` kept) with room for ``more`` rows after ``m``: the
    same ones when they have it, else grown to twice their size or to what is needed, but not
    beyond ``max_rows`` (when not negative) and the ``more`` rows that pass it."""
    if m + more <= out_l.shape[0]:
        return out_l, out_w
    size = max(2 * out_l.shape[0], m + more)
    if max_rows >= 0:
        size = min(size, max(max_rows + 1 + more, m + more))
    grown_l = np.empty((size, 3), np.int64)
    grown_w = np.empty((size, 3), np.float64)
    zero = np.int64(0)  # (not the literal 0: one compilation of _copy_rows)
    _copy_rows(out_l, out_w, zero, m, grown_l, grown_w, zero)
    return grown_l, grown_w


@njit(cache=True)
def linear_calibration_samples(grid, q, margin, fixed, max_rows):
    """Sample the mixed interpolation cells of ``grid`` for the volume calibration, in one pass.

    ``fixed`` (max label + 1,) float64 receives, per label, the number of samples (in units of
    1 / q^3 cell) that no offsets smaller than ``margin`` can change, uniform cells included.
    The other samples are stored: their three best labels and weights (best first; label -1
    where fewer).

    Parameters
    ----------
    max_rows : int
        Stop once more than this many samples are stored (negative: no limit); ``fixed`` is then
        incomplete.

    Returns
    -------
    m : int
        The number of samples stored (more than ``max_rows`` when stopped).
    out_l : (R, 3) int64
    out_w : (R, 3) float64
        Rows ``[:m]`` are the samples (``R >= m``: the buffers grow by slabs while they fill).
    """
    ni, nj, nk = grid.shape
    labs = np.empty(8, np.int64)
    ws = np.empty(8, np.float64)
    tl = np.empty(3, np.int64)
    tw = np.empty(3, np.float64)
    dl = np.empty(8, np.int64)
    idx = np.empty(8, np.int64)
    sums = np.empty(8, np.float64)
    col = np.empty(nk + 2, np.int64)
    slab = (nj + 1) * (nk + 1) * q * q * q  # the most samples one slab can store
    out_l = np.empty((slab, 3), np.int64)
    out_w = np.empty((slab, 3), np.float64)
    m = np.int64(0)  # (a literal 0 would compile _room_for and _calibration_slab once more)
    seq = np.int64(0)
    for i0 in range(-1, ni):
        out_l, out_w = _room_for(out_l, out_w, m, slab, max_rows)
        seq, m = _calibration_slab(grid, q, margin, i0, seq, m, fixed, True, True, out_l, out_w, labs, ws, tl, tw,
                                   dl, idx, sums, col)
        if 0 <= max_rows < m:
            break
    return m, out_l, out_w


@njit(cache=True, parallel=True, no_cpython_wrapper=True)
def _mixed_cells_per_slab(grid):
    """Number of interpolation cells holding several labels in each slab ``i0 = -1 .. ni - 1``."""
    ni, nj, nk = grid.shape
    mixed = np.zeros(ni + 1, np.int64)
    for s in prange(ni + 1):
        col = np.empty(nk + 2, np.int64)
        count = 0
        for j0 in range(-1, nj):
            _column_labels(grid, s - 1, j0, col)
            for k0 in range(-1, nk):
                u = col[k0 + 1]
                if not (u >= 0 and u == col[k0 + 2]):
                    count += 1
        mixed[s] = count
    return mixed


#: Largest (chunks x labels) table of per-chunk counts in the parallel calibration sampling.
CALIBRATION_CHUNK_TABLE = 1 << 22
#: Rows of the parallel calibration sampling's window: the slabs sampled together in parallel
#: write into a buffer with room for every sample of their mixed cells (48 bytes a row).
CALIBRATION_WINDOW_ROWS = 1 << 20


@njit(cache=True, parallel=True)
def linear_calibration_samples_parallel(grid, q, margin, fixed, max_rows, window_rows=CALIBRATION_WINDOW_ROWS):
    """:func:`linear_calibration_samples` on slabs in parallel, in one pass, with identical
    results (the same arguments and returns; stopped past ``max_rows``, at the end of a window
    instead of a slab: ``m`` and ``fixed`` are then those of more slabs).

    The slabs are taken in windows of about ``window_rows`` possible samples (``q^3``
    per mixed cell; at least one slab). The slabs of a window are sampled in parallel, each into
    its own rows of the window's buffer and from the sample number the serial kernel would give
    it (``q^3`` per mixed cell before it); then the window's rows are appended in slab order, so
    the stored rows are the serial kernel's. The counts of ``fixed`` are whole numbers summed
    per slab, exact in any order. Memory beyond the output: the window's buffer.
    """
    ni, nj, nk = grid.shape
    q3 = q * q * q
    nslab = ni + 1
    mixed = _mixed_cells_per_slab(grid)
    seq0 = np.zeros(nslab + 1, np.int64)
    for s in range(nslab):
        seq0[s + 1] = seq0[s] + q3 * mixed[s]
    nlab = fixed.shape[0]
    per_window = max(1, min(nslab, CALIBRATION_CHUNK_TABLE // nlab))  # slabs a window may hold
    slab = (nj + 1) * (nk + 1) * q3  # the most samples one slab can store
    out_l = np.empty((slab, 3), np.int64)
    out_w = np.empty((slab, 3), np.float64)
    m = np.int64(0)  # (a literal 0 would compile _room_for once more)
    s = 0
    while s < nslab:
        e = s + 1
        while e < nslab and e - s < per_window and seq0[e + 1] - seq0[s] <= window_rows:
            e += 1
        nw = e - s
        rows = seq0[e] - seq0[s]
        win_l = np.empty((rows, 3), np.int64)
        win_w = np.empty((rows, 3), np.float64)
        counts = np.zeros(nw, np.int64)
        table = np.zeros((nw, nlab), np.float64)
        for i in prange(nw):
            labs = np.empty(8, np.int64)
            ws = np.empty(8, np.float64)
            tl = np.empty(3, np.int64)
            tw = np.empty(3, np.float64)
            dl = np.empty(8, np.int64)
            idx = np.empty(8, np.int64)
            sums = np.empty(8, np.float64)
            col = np.empty(nk + 2, np.int64)
            first = seq0[s + i] - seq0[s]
            _, mm = _calibration_slab(grid, q, margin, s + i - 1, seq0[s + i], first, table[i], True, True,
                                      win_l, win_w, labs, ws, tl, tw, dl, idx, sums, col)
            counts[i] = mm - first
        for i in range(nw):
            for lab in range(nlab):
                fixed[lab] += table[i, lab]
        stored = 0
        for i in range(nw):
            stored += counts[i]
        out_l, out_w = _room_for(out_l, out_w, m, stored, max_rows)
        for i in range(nw):
            _copy_rows(win_l, win_w, seq0[s + i] - seq0[s], counts[i], out_l, out_w, m)
            m += counts[i]
        s = e
        if 0 <= max_rows < m:
            break
    return m, out_l, out_w


@njit(cache=True, no_cpython_wrapper=True)
def _sample_winner(out_l, out_w, bias, m):
    """Label and weight plus offset that win stored sample ``m`` (ties to the smaller label)."""
    best = out_l[m, 0]
    bestw = out_w[m, 0] + bias[best]
    for r in range(1, 3):
        lab = out_l[m, r]
        if lab < 0:
            break
        s = out_w[m, r] + bias[lab]
        if s > bestw or (s == bestw and lab < best):
            best = lab
            bestw = s
    return best, bestw


@njit(cache=True)
def calibration_counts(out_l, out_w, bias, counts):
    """Add to ``counts[label]`` the number of stored samples that ``label`` wins with offsets
    ``bias`` (same rule as ``_decide``: largest weight plus offset, ties to the smaller label);
    returns the sum over the samples of the winning weight plus offset."""
    total = 0.0
    for m in range(out_l.shape[0]):
        best, bestw = _sample_winner(out_l, out_w, bias, m)
        counts[best] += 1.0
        total += bestw
    return total


@njit(cache=True)
def calibration_jacobian(out_l, out_w, bias, delta, index, jac):
    """Finite-difference Jacobian of the stored samples' label counts: for each sample and
    each label ``l`` of its three that would win if its offset alone grew by ``delta``,
    ``jac[index[l], index[l]] += 1`` and ``jac[index[w], index[l]] -= 1`` for the current
    winner ``w``. ``index`` maps label values to rows (-1: not calibrated, e.g. background)."""
    for m in range(out_l.shape[0]):
        best, bestw = _sample_winner(out_l, out_w, bias, m)
        for r in range(3):
            lab = out_l[m, r]
            if lab < 0:
                break
            if lab == best:
                continue
            s = out_w[m, r] + bias[lab] + delta
            if s > bestw or (s == bestw and lab < best):
                il = index[lab]
                if il < 0:
                    continue
                jac[il, il] += 1.0
                iw = index[best]
                if iw >= 0:
                    jac[iw, il] -= 1.0
