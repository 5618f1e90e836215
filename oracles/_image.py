"""Numba kernels of :mod:`oracles.image`: single passes over the voxels of a label grid.

Every kernel reads the grid once, whatever the number of labels (a whole-body segmentation
has 100+ labels and 10^8 voxels: a pass per label is not affordable there), and keeps its
memory bounded by the interfaces or by a table indexed by label value, never by labels x
voxels. ``grid`` is a C-contiguous ``(I, J, K) int32`` label volume (0 = background) whose
values index the tables (callers with label values too large for a table pass a grid of
compact indices instead, see :func:`oracles.image.label_statistics`).

- :func:`label_faces`: voxel count of every label and, per axis, the number of voxel faces
  between it and another label (the outside of the image counts as label 0).
- :func:`label_runs` / :func:`run_components`: connected components of every label at once,
  by union-find over runs (maximal stretches of one label along the last axis) of
  face-, edge- or corner-adjacent voxels with the same label; memory grows with the number of
  runs, i.e. with the interfaces.
- :func:`reached_components`: which components have a given point of their label within a
  distance of one of their voxel centres (the mesh check of :func:`imgmesh.quality`).
- :func:`pair_order`, :func:`pair_calibration_counts`, :func:`pair_calibration_jacobian`: the
  volume calibration's two-label samples counted by label pair with binary searches (the same
  counts as ``oracles._kernels.calibration_counts`` sample by sample), and :func:`solve_dense`
  for its Newton systems.
- :func:`to_c_order`: a Fortran-ordered volume (NIfTI's order) copied into a C-ordered int32
  grid by tiles, several times faster than numpy's strided copy on large volumes;
  :func:`to_c_order_parallel` the same by planes on numba's threads.

The plain-numpy references are in ``tests/test_oracle_voxels.py``.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

#: Side of the square tiles of :func:`to_c_order` (its reads and writes stay within cache).
COPY_TILE = 32


@njit(cache=True)
def label_faces(grid, counts, faces):
    """Voxel counts and interface face counts of every label, in one pass.

    Parameters
    ----------
    grid : (I, J, K) int32
    counts : (T,) int64
        ``counts[l]`` is increased by the number of voxels of label ``l`` (``T`` > max label).
    faces : (3, T) int64
        ``faces[d, l]`` is increased by the number of voxel faces normal to axis ``d`` between a
        voxel of label ``l`` and a voxel of another label or the outside of the image (label 0);
        each such face counts once for each of its two labels.
    """
    ni, nj, nk = grid.shape
    for i in range(ni):
        for j in range(nj):
            for k in range(nk):
                lab = grid[i, j, k]
                counts[lab] += 1
                # faces towards the lower neighbour (the outside below index 0)
                other = grid[i - 1, j, k] if i > 0 else 0
                if other != lab:
                    faces[0, lab] += 1
                    faces[0, other] += 1
                other = grid[i, j - 1, k] if j > 0 else 0
                if other != lab:
                    faces[1, lab] += 1
                    faces[1, other] += 1
                other = grid[i, j, k - 1] if k > 0 else 0
                if other != lab:
                    faces[2, lab] += 1
                    faces[2, other] += 1
                # the image's upper border
                if i == ni - 1 and lab != 0:
                    faces[0, lab] += 1
                    faces[0, 0] += 1
                if j == nj - 1 and lab != 0:
                    faces[1, lab] += 1
                    faces[1, 0] += 1
                if k == nk - 1 and lab != 0:
                    faces[2, lab] += 1
                    faces[2, 0] += 1


@njit(cache=True)
def label_runs(grid):
    """Runs of the non-zero labels along the last axis.

    A run is a maximal stretch ``k0 .. k1`` (inclusive) of one non-zero label in the row
    ``(i, j)``. Runs are numbered row by row (``r = i * J + j``), then by ``k``.

    Returns
    -------
    row_start : (I * J + 1,) int64
        Runs of row ``r`` are ``row_start[r] .. row_start[r + 1] - 1``.
    k0, k1 : (R,) int32
        First and last index of each run along the last axis.
    lab : (R,) int32
        Label of each run.
    """
    ni, nj, nk = grid.shape
    row_start = np.zeros(ni * nj + 1, np.int64)
    nrun = 0
    for i in range(ni):
        for j in range(nj):
            prev = 0
            for k in range(nk):
                v = grid[i, j, k]
                if v != 0 and v != prev:
                    nrun += 1
                prev = v
            row_start[i * nj + j + 1] = nrun
    k0 = np.empty(nrun, np.int32)
    k1 = np.empty(nrun, np.int32)
    lab = np.empty(nrun, np.int32)
    r = 0
    for i in range(ni):
        for j in range(nj):
            prev = 0
            for k in range(nk):
                v = grid[i, j, k]
                if v != prev:
                    if prev != 0:
                        k1[r - 1] = k - 1
                    if v != 0:
                        k0[r] = k
                        lab[r] = v
                        r += 1
                prev = v
            if prev != 0:
                k1[r - 1] = nk - 1
    return row_start, k0, k1, lab


@njit(cache=True, no_cpython_wrapper=True)
def find_root(parent, x):
    """Root of ``x`` in the union-find forest ``parent`` (path halving)."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True, no_cpython_wrapper=True)
def union_roots(parent, x, y):
    """Join the sets of ``x`` and ``y``; the smaller root becomes the root."""
    rx = find_root(parent, x)
    ry = find_root(parent, y)
    if rx < ry:
        parent[ry] = rx
    elif ry < rx:
        parent[rx] = ry


@njit(cache=True, no_cpython_wrapper=True)
def number_sets(parent):
    """Set of every element of a union-find forest, numbered by first appearance.

    Returns
    -------
    comp : (N,) int32
    n : int
        Number of sets.
    """
    size = parent.shape[0]
    comp = np.empty(size, np.int32)
    remap = np.full(size, -1, np.int32)
    n = 0
    for x in range(size):
        r = find_root(parent, x)
        if remap[r] < 0:
            remap[r] = n
            n += 1
        comp[x] = remap[r]
    return comp, n


@njit(cache=True, no_cpython_wrapper=True)
def _join_rows(parent, k0, k1, lab, sa, ea, sb, eb, ext):
    """Union the runs of rows ``sa..ea-1`` and ``sb..eb-1`` (each sorted along k) that carry
    the same label and overlap once their ends are extended by ``ext`` (0 or 1)."""
    b = sb
    for a in range(sa, ea):
        while b < eb and k1[b] + ext < k0[a]:
            b += 1
        bb = b
        while bb < eb and k0[bb] <= k1[a] + ext:
            if lab[bb] == lab[a]:
                union_roots(parent, a, bb)
            bb += 1


@njit(cache=True)
def run_components(row_start, k0, k1, lab, nj, connectivity):
    """Connected components of the runs of :func:`label_runs`.

    Two voxels of the same label are adjacent when they share a face (``connectivity`` 1),
    also an edge (2), also a corner (3).

    Parameters
    ----------
    row_start, k0, k1, lab
        The runs (:func:`label_runs`).
    nj : int
        Rows per slab (``J`` of the grid).
    connectivity : {1, 2, 3}

    Returns
    -------
    comp : (R,) int32
        Component of each run, numbered by first appearance in run order.
    ncomp : int
    """
    nrow = row_start.shape[0] - 1
    ni = nrow // nj
    nrun = k0.shape[0]
    parent = np.arange(nrun).astype(np.int32)
    face_ext = 0 if connectivity == 1 else 1
    diag = connectivity >= 2
    diag_ext = 1 if connectivity == 3 else 0
    for i in range(ni):
        for j in range(nj):
            r = i * nj + j
            sa, ea = row_start[r], row_start[r + 1]
            if sa == ea:
                continue
            if j > 0:
                _join_rows(parent, k0, k1, lab, sa, ea, row_start[r - 1], row_start[r], face_ext)
            if i > 0:
                q = r - nj
                _join_rows(parent, k0, k1, lab, sa, ea, row_start[q], row_start[q + 1], face_ext)
                if diag:
                    if j > 0:
                        _join_rows(parent, k0, k1, lab, sa, ea, row_start[q - 1], row_start[q], diag_ext)
                    if j + 1 < nj:
                        _join_rows(parent, k0, k1, lab, sa, ea, row_start[q + 1], row_start[q + 2], diag_ext)
    return number_sets(parent)


@njit(cache=True, no_cpython_wrapper=True)
def _half_box(minv, radius):
    """Half widths, in index units along each axis, of the box around a ball of ``radius``."""
    half = np.empty(3, np.float64)
    for d in range(3):
        half[d] = radius * np.sqrt(minv[d, 0] ** 2 + minv[d, 1] ** 2 + minv[d, 2] ** 2)
    return half


@njit(cache=True, no_cpython_wrapper=True)
def _index_box(x, y, z, t, minv, half, ni, nj, nk):
    """Continuous voxel index ``(v0, v1, v2)`` of world point ``(x, y, z)`` and the index box
    ``i_lo, i_hi, j_lo, j_hi, k_lo, k_hi`` (inclusive, clipped to the grid) of the voxels
    whose centres may lie within the ball of half widths ``half`` around it."""
    dx, dy, dz = x - t[0], y - t[1], z - t[2]
    v0 = minv[0, 0] * dx + minv[0, 1] * dy + minv[0, 2] * dz
    v1 = minv[1, 0] * dx + minv[1, 1] * dy + minv[1, 2] * dz
    v2 = minv[2, 0] * dx + minv[2, 1] * dy + minv[2, 2] * dz
    i_lo = max(0, int(np.ceil(v0 - half[0])) - 1)
    i_hi = min(ni - 1, int(np.floor(v0 + half[0])) + 1)
    j_lo = max(0, int(np.ceil(v1 - half[1])) - 1)
    j_hi = min(nj - 1, int(np.floor(v1 + half[1])) + 1)
    k_lo = max(0, int(np.ceil(v2 - half[2])) - 1)
    k_hi = min(nk - 1, int(np.floor(v2 + half[2])) + 1)
    return v0, v1, v2, i_lo, i_hi, j_lo, j_hi, k_lo, k_hi


@njit(cache=True, no_cpython_wrapper=True)
def _centre_d2(linear, t, i, j, k, x, y, z):
    """Squared world distance from the centre of voxel ``(i, j, k)`` to ``(x, y, z)``."""
    wx = linear[0, 0] * i + linear[0, 1] * j + linear[0, 2] * k + t[0] - x
    wy = linear[1, 0] * i + linear[1, 1] * j + linear[1, 2] * k + t[1] - y
    wz = linear[2, 0] * i + linear[2, 1] * j + linear[2, 2] * k + t[2] - z
    return wx * wx + wy * wy + wz * wz


@njit(cache=True)
def reached_components(row_start, k0, k1, lab, comp, nj, nk, linear, t, minv, points, point_labels,
                       radius, reached):
    """Mark the components that some point of their own label comes near.

    A component is reached when one of ``points`` whose label (``point_labels``) is the
    component's lies closer than ``radius`` (world units, Euclidean) to the centre of one of
    its voxels.

    Parameters
    ----------
    row_start, k0, k1, lab, comp
        Runs (:func:`label_runs`) and their components (:func:`run_components`).
    nj, nk : int
        The grid's second and third dimensions.
    linear : (3, 3) float64
        Voxel index to world (linear part of the affine); ``t`` (3,) its translation.
    minv : (3, 3) float64
        Inverse of ``linear``.
    points : (P, 3) float64
    point_labels : (P,) int32
    radius : float
    reached : (C,) bool
        Set to True for every component reached (others are left as they are).
    """
    nrow = row_start.shape[0] - 1
    ni = nrow // nj
    r2 = radius * radius
    half = _half_box(minv, radius)
    for p in range(points.shape[0]):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        want = point_labels[p]
        v0, v1, v2, i_lo, i_hi, j_lo, j_hi, k_lo, k_hi = _index_box(x, y, z, t, minv, half, ni, nj, nk)
        for i in range(i_lo, i_hi + 1):
            for j in range(j_lo, j_hi + 1):
                row = i * nj + j
                for r in range(row_start[row], row_start[row + 1]):
                    if k0[r] > k_hi:
                        break
                    if k1[r] < k_lo or lab[r] != want or reached[comp[r]]:
                        continue
                    for k in range(max(k0[r], k_lo), min(k1[r], k_hi) + 1):
                        if _centre_d2(linear, t, i, j, k, x, y, z) < r2:
                            reached[comp[r]] = True
                            break



@njit(cache=True)
def components_near(row_start, k0, k1, lab, comp, nj, nk, linear, t, minv, points, point_labels, radius, out):
    """The component of its own label that each point lies in or next to.

    ``out[p]`` is the component (:func:`run_components`) of the voxel that ``points[p]`` lies in
    when that voxel has the label ``point_labels[p]``; otherwise of the voxel of that label whose
    centre is nearest among those closer than ``radius`` (world units, Euclidean; ties to the
    first in C order); -1 when there is none.
    The arguments are those of :func:`reached_components`; ``out`` is (P,) int64.
    """
    nrow = row_start.shape[0] - 1
    ni = nrow // nj
    r2 = radius * radius
    half = _half_box(minv, radius)
    for p in range(points.shape[0]):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        want = point_labels[p]
        v0, v1, v2, i_lo, i_hi, j_lo, j_hi, k_lo, k_hi = _index_box(x, y, z, t, minv, half, ni, nj, nk)
        best = r2
        found = -1
        # the voxel the point lies in, when it has the point's label (the usual case)
        ci, cj, ck = int(np.floor(v0 + 0.5)), int(np.floor(v1 + 0.5)), int(np.floor(v2 + 0.5))
        if 0 <= ci < ni and 0 <= cj < nj and 0 <= ck < nk:
            row = ci * nj + cj
            lo, hi = row_start[row], row_start[row + 1]
            while lo < hi:  # the first run ending at or after ck
                mid = (lo + hi) // 2
                if k1[mid] < ck:
                    lo = mid + 1
                else:
                    hi = mid
            if lo < row_start[row + 1] and k0[lo] <= ck and lab[lo] == want:
                out[p] = comp[lo]
                continue
        for i in range(i_lo, i_hi + 1):
            for j in range(j_lo, j_hi + 1):
                row = i * nj + j
                for r in range(row_start[row], row_start[row + 1]):
                    if k0[r] > k_hi:
                        break
                    if k1[r] < k_lo or lab[r] != want:
                        continue
                    for k in range(max(k0[r], k_lo), min(k1[r], k_hi) + 1):
                        d2 = _centre_d2(linear, t, i, j, k, x, y, z)
                        if d2 < best:
                            best = d2
                            found = comp[r]
        out[p] = found


# Volume calibration (oracles.image._calibrate_linear): the stored samples whose three best
# labels are only two, grouped by their ordered label pair (a, b) (a the better without offsets)
# and sorted by d = w_a - w_b within each group. With offsets B, b wins a sample iff
# w_b + B_b > w_a + B_a (ties to the smaller label), i.e. iff d < B_b - B_a up to rounding:
# each group is split by two binary searches, and only the samples within PAIR_SLACK of the
# threshold are decided one by one with exactly the comparison of ``oracles._kernels`` (same
# counts, same Jacobian; the sum of the winning weights is added in another order). The values
# compared are at most 1 + CALIBRATION_LIMIT: rounding moves them by less than 1e-15.
PAIR_SLACK = 1e-12


@njit(cache=True, no_cpython_wrapper=True)
def _first_at_least(d, lo, hi, x):
    """First index in ``lo..hi`` (``d`` sorted there) with ``d[m] >= x``."""
    while lo < hi:
        mid = (lo + hi) // 2
        if d[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, no_cpython_wrapper=True)
def _first_above(d, lo, hi, x):
    """First index in ``lo..hi`` (``d`` sorted there) with ``d[m] > x``."""
    while lo < hi:
        mid = (lo + hi) // 2
        if d[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, no_cpython_wrapper=True)
def _split_group(gstart, ga, gb, d, bias, g):
    """Group ``g``'s labels ``a, b``, their offsets, the threshold ``theta = B_b - B_a``, its
    samples ``g0 .. g1 - 1`` and ``lo .. hi - 1``, those within ``PAIR_SLACK`` of ``theta``
    (below ``lo`` b wins, from ``hi`` on a wins)."""
    a = ga[g]
    b = gb[g]
    ba = bias[a]
    bb = bias[b]
    theta = bb - ba
    g0 = gstart[g]
    g1 = gstart[g + 1]
    lo = _first_at_least(d, g0, g1, theta - PAIR_SLACK)
    hi = _first_above(d, lo, g1, theta + PAIR_SLACK)
    return a, b, ba, bb, theta, g0, g1, lo, hi


@njit(cache=True, inline="always", no_cpython_wrapper=True)
def _b_wins(wa, wb, ba, bb, a, b):
    """Whether label b wins a two-label sample (the comparison of ``_sample_winner``)."""
    x = wa + ba
    y = wb + bb
    return y > x or (y == x and b < a)


@njit(cache=True)
def pair_calibration_counts(gstart, ga, gb, d, wa, wb, sa, sb, bias, counts):
    """:func:`oracles._kernels.calibration_counts` of the two-label samples, by group.

    Parameters
    ----------
    gstart : (G + 1,) int64
        Samples of group ``g`` are ``gstart[g] .. gstart[g + 1] - 1``.
    ga, gb : (G,) int64
        The group's labels: ``a`` wins without offsets, ``b`` is the runner-up.
    d, wa, wb : (M,) float64
        ``wa - wb``, sorted within each group, and the two summed weights.
    sa, sb : (M + 1,) float64
        Prefix sums of ``wa`` and ``wb``.
    bias : (T,) float64
        Offsets by label value.
    counts : (T,) float64
        Receives the number of samples each label wins.

    Returns
    -------
    float
        The sum over the samples of the winning weight plus offset.
    """
    total = 0.0
    for g in range(ga.shape[0]):
        a, b, ba, bb, theta, g0, g1, lo, hi = _split_group(gstart, ga, gb, d, bias, g)
        nb = lo - g0
        na = g1 - hi
        total += (sb[lo] - sb[g0]) + nb * bb + (sa[g1] - sa[hi]) + na * ba
        for m in range(lo, hi):
            if _b_wins(wa[m], wb[m], ba, bb, a, b):
                nb += 1
                total += wb[m] + bb
            else:
                na += 1
                total += wa[m] + ba
        counts[a] += na
        counts[b] += nb
    return total


@njit(cache=True)
def pair_calibration_jacobian(gstart, ga, gb, d, wa, wb, bias, delta, index, jac):
    """:func:`oracles._kernels.calibration_jacobian` of the two-label samples, by group
    (arguments as :func:`pair_calibration_counts`; ``delta``, ``index`` and ``jac`` as there)."""
    for g in range(ga.shape[0]):
        a, b, ba, bb, theta, g0, g1, lo, hi = _split_group(gstart, ga, gb, d, bias, g)
        n_ab = 0  # samples a wins that b would win with its offset raised by delta
        n_ba = 0  # samples b wins that a would win with its offset raised by delta
        for m in range(lo, hi):
            x = wa[m] + ba
            y = wb[m] + bb
            if y > x or (y == x and b < a):
                s = x + delta
                if s > y or (s == y and a < b):
                    n_ba += 1
            else:
                s = y + delta
                if s > x or (s == x and b < a):
                    n_ab += 1
        # a wins on hi .. g1: b takes those with d below theta + delta
        sure = max(hi, _first_at_least(d, hi, g1, theta + delta - PAIR_SLACK))
        edge = _first_above(d, sure, g1, theta + delta + PAIR_SLACK)
        n_ab += sure - hi
        for m in range(sure, edge):
            x = wa[m] + ba
            s = (wb[m] + bb) + delta
            if s > x or (s == x and b < a):
                n_ab += 1
        # b wins on g0 .. lo: a takes those with d above theta - delta
        edge = _first_at_least(d, g0, lo, theta - delta - PAIR_SLACK)
        sure = max(edge, _first_above(d, edge, lo, theta - delta + PAIR_SLACK))
        n_ba += lo - sure
        for m in range(edge, sure):
            y = wb[m] + bb
            s = (wa[m] + ba) + delta
            if s > y or (s == y and a < b):
                n_ba += 1
        ia = index[a]
        ib = index[b]
        if ib >= 0 and n_ab:
            jac[ib, ib] += n_ab
            if ia >= 0:
                jac[ia, ib] -= n_ab
        if ia >= 0 and n_ba:
            jac[ia, ia] += n_ba
            if ib >= 0:
                jac[ib, ia] -= n_ba


_DIGIT_BITS = 8  # pair_order's radix digits: eight passes over 64-bit keys (11 bits measured slower)
_DIGIT_VALUES = 1 << _DIGIT_BITS


@njit(cache=True)
def pair_order(a, b, d, size):
    """Order of the two-label samples by label pair ``(a, b)``, then by ``d``, ties in sample
    order (``np.lexsort((d, a * size + b))``): a stable radix sort of ``d`` (its float64 bits
    turned into unsigned keys that sort as the numbers do, ``-0.0`` as ``0.0``; passes of 8
    bits, keys moved with the samples, a pass skipped where every key has the same digit), then
    stable counting sorts by ``b`` and by ``a`` (labels below ``size``).

    Returns
    -------
    order : (M,) int64
    """
    m = a.shape[0]
    keys = (d + 0.0).view(np.uint64)  # a new array (+ 0.0 makes -0.0 into 0.0), its bits
    top = np.uint64(1) << np.uint64(63)
    for n in range(m):
        u = keys[n]
        keys[n] = ~u if u & top else u | top
    order = np.arange(m)
    tmp = np.empty(m, np.int64)
    tmp_keys = np.empty(m, np.uint64)
    count = np.empty(_DIGIT_VALUES + 1, np.int64)
    mask = np.uint64(_DIGIT_VALUES - 1)
    for shift in range(0, 64, _DIGIT_BITS):
        sh = np.uint64(shift)
        count[:] = 0
        for n in range(m):
            count[np.int64((keys[n] >> sh) & mask) + 1] += 1
        if m == 0 or count[np.int64((keys[0] >> sh) & mask) + 1] == m:
            continue  # every key has this digit: the order stays
        for v in range(_DIGIT_VALUES):
            count[v + 1] += count[v]
        for n in range(m):
            c = np.int64((keys[n] >> sh) & mask)
            tmp[count[c]] = order[n]
            tmp_keys[count[c]] = keys[n]
            count[c] += 1
        order, tmp = tmp, order
        keys, tmp_keys = tmp_keys, keys
    start = np.zeros(size + 1, np.int64)
    lab = np.empty(m, np.int64)
    for labels in (b, a):
        for n in range(m):
            lab[n] = labels[order[n]]
        start[:] = 0
        for n in range(m):
            start[lab[n] + 1] += 1
        for v in range(size):
            start[v + 1] += start[v]
        for n in range(m):
            tmp[start[lab[n]]] = order[n]
            start[lab[n]] += 1
        order, tmp = tmp, order
    return order


@njit(cache=True)
def solve_dense(a, b):
    """``x`` with ``a @ x = b``: Gaussian elimination with partial pivoting (``a`` (n, n)
    float64, ``b`` (n,) float64; both left unchanged). The calibration's Newton systems are at
    most labels x labels; solving them here keeps BLAS threads from fighting numba's workers
    for the cores right after the parallel sampling."""
    n = b.shape[0]
    m = a.copy()
    x = b.copy()
    for c in range(n):
        p = c
        big = abs(m[c, c])
        for r in range(c + 1, n):
            if abs(m[r, c]) > big:
                big = abs(m[r, c])
                p = r
        if p != c:
            for k in range(n):
                t = m[c, k]
                m[c, k] = m[p, k]
                m[p, k] = t
            t = x[c]
            x[c] = x[p]
            x[p] = t
        pivot = m[c, c]
        for r in range(c + 1, n):
            f = m[r, c] / pivot
            if f != 0.0:
                for k in range(c + 1, n):
                    m[r, k] -= f * m[c, k]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for k in range(c + 1, n):
            s -= m[c, k] * x[k]
        x[c] = s / m[c, c]
    return x


@njit(cache=True)
def pair_groups(out_l, out_w, size):
    """Split the stored calibration samples (``(M, 3)`` labels and weights, best first) into
    the two-label ones, grouped for :func:`pair_calibration_counts`, and the others.

    Returns
    -------
    gstart, ga, gb, d, wa, wb, sa, sb
        The groups (see :func:`pair_calibration_counts`), ordered by ``(a, b)``, then ``d``.
    rest_l : (R, 3) int64
    rest_w : (R, 3) float64
        The samples with three labels, in their order.
    """
    m = out_l.shape[0]
    n2 = 0
    for n in range(m):
        if out_l[n, 2] < 0:
            n2 += 1
    a = np.empty(n2, np.int64)
    b = np.empty(n2, np.int64)
    d = np.empty(n2, np.float64)
    w0 = np.empty(n2, np.float64)  # the two weights, compact (the gathers below read these, not out_w)
    w1 = np.empty(n2, np.float64)
    rest_l = np.empty((m - n2, 3), np.int64)
    rest_w = np.empty((m - n2, 3), np.float64)
    p = 0
    r = 0
    for n in range(m):
        if out_l[n, 2] < 0:
            a[p] = out_l[n, 0]
            b[p] = out_l[n, 1]
            w0[p] = out_w[n, 0]
            w1[p] = out_w[n, 1]
            d[p] = out_w[n, 0] - out_w[n, 1]
            p += 1
        else:
            for c in range(3):
                rest_l[r, c] = out_l[n, c]
                rest_w[r, c] = out_w[n, c]
            r += 1
    order = pair_order(a, b, d, size)
    ds = np.empty(n2, np.float64)
    wa = np.empty(n2, np.float64)
    wb = np.empty(n2, np.float64)
    sa = np.zeros(n2 + 1, np.float64)
    sb = np.zeros(n2 + 1, np.float64)
    first = np.zeros(n2, np.bool_)  # where a pair's group starts
    ngroup = 0
    last_a = -1
    last_b = -1
    for p in range(n2):
        o = order[p]
        ds[p] = d[o]
        wa[p] = w0[o]
        wb[p] = w1[o]
        sa[p + 1] = sa[p] + wa[p]
        sb[p + 1] = sb[p] + wb[p]
        if p == 0 or a[o] != last_a or b[o] != last_b:
            first[p] = True
            ngroup += 1
        last_a = a[o]
        last_b = b[o]
    gstart = np.empty(ngroup + 1, np.int64)
    ga = np.empty(ngroup, np.int64)
    gb = np.empty(ngroup, np.int64)
    g = 0
    for p in range(n2):
        if first[p]:
            o = order[p]
            gstart[g] = p
            ga[g] = a[o]
            gb[g] = b[o]
            g += 1
    gstart[ngroup] = n2
    return gstart, ga, gb, ds, wa, wb, sa, sb, rest_l, rest_w


@njit(cache=True)
def to_c_order(src, out):
    """``out[...] = src`` for a Fortran-ordered ``src``, by tiles.

    Parameters
    ----------
    src : (I, J, K) integer, boolean or float array, Fortran-ordered (the first index fastest)
        Float values must be whole numbers in the int32 range (they are truncated).
    out : (I, J, K) int32, C-ordered, written

    Notes
    -----
    A direct copy between the two orders reads or writes one element per cache line; here,
    for each ``j``, square tiles of ``(i, k)`` are copied with both runs (``src`` along
    ``i``, ``out`` along ``k``) inside the tile. On the 2-core machine: a 512 x 512 x 200
    uint8 volume in 0.30 s against 0.9 s for ``np.ascontiguousarray(src, dtype=np.int32)``.
    """
    for j in range(src.shape[1]):
        _copy_plane(src, out, j)


@njit(cache=True, parallel=True)
def to_c_order_parallel(src, out):
    """:func:`to_c_order` with the planes ``j`` on numba's threads (the same copy: each plane is
    written by one thread). Used for large volumes when there are several threads: the copy into a
    fresh grid is mostly page faults, which the threads take in parallel."""
    for j in prange(src.shape[1]):
        _copy_plane(src, out, j)


@njit(cache=True, no_cpython_wrapper=True)
def _copy_plane(src, out, j):
    """``out[:, j, :] = src[:, j, :]`` by square tiles of ``(i, k)`` (see :func:`to_c_order`)."""
    ni, nk = src.shape[0], src.shape[2]
    for i0 in range(0, ni, COPY_TILE):
        i1 = min(ni, i0 + COPY_TILE)
        for k0 in range(0, nk, COPY_TILE):
            k1 = min(nk, k0 + COPY_TILE)
            for i in range(i0, i1):
                for k in range(k0, k1):
                    out[i, j, k] = src[i, j, k]
