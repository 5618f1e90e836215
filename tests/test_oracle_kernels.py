"""The numba kernels of oracles._kernels against plain-numpy reference implementations."""
from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from oracles import LabeledImage, Oracle
from oracles import _kernels as K
from oracles.base import make_affine

# ----------------------------------------------------------------------------------------
# references (same floating-point operation order as the kernels, so results are identical)


def to_index_ref(minv, t, pts):
    d = pts - t
    return d[:, 0:1] * minv[:, 0] + d[:, 1:2] * minv[:, 1] + d[:, 2:3] * minv[:, 2]


def nearest_ref(grid, minv, t, pts):
    v = to_index_ref(minv, t, pts) + 0.5
    n = np.array(grid.shape)
    inside = np.all((v >= 0) & (v < n), axis=1)
    out = np.zeros(len(pts), dtype=np.int32)
    idx = np.floor(v[inside]).astype(int)
    out[inside] = grid[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out


def _corners(grid, v):
    """Labels (N, 8) and trilinear weights (N, 8) of the 8 corners, kernel order."""
    n = np.array(grid.shape)
    f = np.floor(v)
    frac = v - f
    base = f.astype(np.int64)
    labs = np.zeros((len(v), 8), dtype=np.int64)
    wts = np.zeros((len(v), 8))
    c = 0
    for di in range(2):
        wx = frac[:, 0] if di else 1.0 - frac[:, 0]
        for dj in range(2):
            wy = frac[:, 1] if dj else 1.0 - frac[:, 1]
            for dk in range(2):
                wz = frac[:, 2] if dk else 1.0 - frac[:, 2]
                wts[:, c] = (wx * wy) * wz
                idx = base + np.array([di, dj, dk])
                ok = np.all((idx >= 0) & (idx < n), axis=1)
                labs[ok, c] = grid[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
                c += 1
    return labs, wts


def linear_ref(grid, minv, t, pts, bias=None):
    """Labelled trilinear; ``bias`` is the per-label offset table of a calibrated image."""
    v = to_index_ref(minv, t, pts)
    n = np.array(grid.shape)
    f = np.floor(v)
    valid = np.all((f >= -1) & (f <= n - 1), axis=1) & np.all((v >= -0.5) & (v < n - 0.5), axis=1)
    out = np.zeros(len(pts), dtype=np.int32)
    labs, wts = _corners(grid, v[valid])
    sums = np.zeros_like(wts)
    for c in range(8):
        acc = np.zeros(len(labs))
        for c2 in range(8):
            acc = acc + np.where(labs[:, c2] == labs[:, c], wts[:, c2], 0.0)
        sums[:, c] = acc if bias is None else acc + bias[labs[:, c]]
    best = sums.max(axis=1, keepdims=True)
    cand = np.where(sums == best, labs, np.iinfo(np.int64).max)
    out[valid] = cand.min(axis=1)
    return out


def smooth_ref(smoothed, label_ids, minv, t, pts):
    v = to_index_ref(minv, t, pts)
    n = np.array(smoothed.shape[:3])
    valid = np.all((v >= -0.5) & (v < n - 0.5), axis=1)
    out = np.zeros(len(pts), dtype=np.int32)
    vv = v[valid]
    f = np.floor(vv)
    frac = vv - f
    base = f.astype(np.int64)
    nl = smoothed.shape[3]
    vals = np.zeros((len(vv), nl))
    for di in range(2):
        wx = frac[:, 0] if di else 1.0 - frac[:, 0]
        for dj in range(2):
            wy = frac[:, 1] if dj else 1.0 - frac[:, 1]
            for dk in range(2):
                wz = frac[:, 2] if dk else 1.0 - frac[:, 2]
                w = (wx * wy) * wz
                idx = base + np.array([di, dj, dk])
                ok = np.all((idx >= 0) & (idx < n), axis=1)
                s = np.zeros((len(vv), nl))
                s[ok] = smoothed[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
                vals = vals + np.where(ok[:, None], w[:, None] * s.astype(np.float64), 0.0)
    total = np.zeros(len(vv))
    for m in range(nl):
        total = total + vals[:, m]
    best = np.zeros(len(vv), dtype=np.int32)
    bestw = 1.0 - total
    for m in range(nl):
        better = vals[:, m] > bestw
        best[better] = label_ids[m]
        bestw = np.where(better, vals[:, m], bestw)
    out[valid] = best
    return out


# ----------------------------------------------------------------------------------------


def _rotated_affine(spacing=(0.8, 1.3, 2.1), origin=(-10.0, 5.5, 3.25)):
    a, b = 0.4, -0.7
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return make_affine(spacing, origin, rz @ rx)


def _volume(rng, shape=(9, 11, 7), labels=(0, 1, 2, 3, 300)):
    return rng.choice(np.asarray(labels), size=shape, p=None).astype(np.int32)


def _query_points(image, rng, n=20000):
    lo, hi = image.bbox
    pad = 0.2 * (hi - lo)
    pts = rng.uniform(lo - pad, hi + pad, (n, 3))
    # add voxel centres, faces, edges and corners: exact ties of the labelled-trilinear rule
    shape = np.array(image.shape)
    ijk = rng.integers(-1, shape + 1, size=(n // 4, 3)).astype(float)
    half = rng.integers(0, 2, size=ijk.shape) * 0.5
    special = image.index_to_world(ijk + half)
    return np.concatenate([pts, special, [[np.nan, 0.0, 0.0]]])


@pytest.mark.parametrize("labels", [(0, 1, 2, 3), (0, 1, 2, 3, 300)], ids=["uint8-grid", "int32-grid"])
def test_label_kernels_match_numpy_reference(labels):
    rng = np.random.default_rng(1)
    arr = _volume(rng, labels=labels)
    aff = _rotated_affine()
    for interp, preserve in (("nearest", None), ("linear", False), ("linear", True)):
        img = LabeledImage(arr, aff, interpolation=interp, preserve_volumes=preserve)
        pts = _query_points(img, rng)
        got = img.labels(pts)
        if interp == "nearest":
            ref = nearest_ref(arr, img._minv, img._t, pts)
        else:
            ref = linear_ref(arr, img._minv, img._t, pts, img._bias if preserve else None)
            assert (len(img._bias) > 0 and np.any(img._bias != 0)) == preserve
        np.testing.assert_array_equal(got, ref)
    img = LabeledImage(arr, aff, smooth=0.8)
    pts = _query_points(img, rng)
    ref = smooth_ref(img._smoothed, img.label_values, img._minv, img._t, pts)
    np.testing.assert_array_equal(img.labels(pts), ref)


def test_smoothed_indicators_are_scipy_gaussians():
    from scipy import ndimage

    rng = np.random.default_rng(2)
    arr = _volume(rng, labels=(0, 2, 5))
    img = LabeledImage(arr, smooth=1.2)
    for m, lab in enumerate(img.label_values):
        ref = ndimage.gaussian_filter((arr == lab).astype(np.float32), 1.2, mode="constant", cval=0.0)
        np.testing.assert_allclose(img._smoothed[..., m], ref, rtol=0, atol=1e-6)


def test_labelled_trilinear_hand_cases():
    arr = np.zeros((2, 2, 2), dtype=np.int32)
    arr[0] = 1
    arr[1] = 2
    img = LabeledImage(arr, interpolation="linear", preserve_volumes=False)
    # halfway between the two slabs: tie, goes to the smaller label
    assert img.labels([[0.5, 0.5, 0.5]]).tolist() == [1]
    assert img.labels([[0.5000001, 0.5, 0.5]]).tolist() == [2]
    # one voxel of label 3 at a corner: its weight is 1 at its centre
    arr[1, 1, 1] = 3
    img = LabeledImage(arr, interpolation="linear", preserve_volumes=False)
    assert img.labels([[1.0, 1.0, 1.0], [0.9, 0.9, 0.9]]).tolist() == [3, 3]
    # at the cell centre: label 2 has 3/8, label 3 1/8, label 1 4/8
    assert img.labels([[0.5, 0.5, 0.5]]).tolist() == [1]
    # half a voxel outside: background weight 1/2 ties label 1 -> background (smaller)
    assert img.labels([[-0.5, 0.0, 0.0], [-0.49, 0.0, 0.0]]).tolist() == [0, 1]


@pytest.mark.parametrize("interp", ["nearest", "linear", "linear-uncalibrated", "smooth"])
def test_compiled_bisection_equals_generic(interp):
    rng = np.random.default_rng(3)
    arr = _volume(rng, shape=(12, 10, 9), labels=(0, 1, 2, 7))
    if interp == "linear-uncalibrated":
        img = LabeledImage(arr, _rotated_affine(), preserve_volumes=False)
    else:
        img = LabeledImage(arr, _rotated_affine(), interpolation=interp)
    lo, hi = img.bbox
    a = rng.uniform(lo, hi, (3000, 3))
    b = a + rng.normal(scale=3.0, size=a.shape)
    for rel in (1e-3, 0.3):
        got = img.intersect(a, b, relative_error=rel)
        ref = Oracle.intersect(img, a, b, relative_error=rel)
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g, r)
    pts, la, lb = got
    differ = img.labels(a) != img.labels(b)
    assert differ.any() and (~differ).any()
    assert np.all(np.isnan(pts[~differ])) and np.all(la[~differ] == lb[~differ])
    assert np.all(la[differ] != lb[differ])


def components_ref(grid):
    """Plain-Python face components: faces joined across edges with exactly two label arcs."""
    ni, nj, nk = grid.shape
    n = grid.shape
    faces = {}
    for i in range(ni):
        for j in range(nj):
            for k in range(nk):
                for d in range(3):
                    q = [i, j, k]
                    q[d] += 1
                    if q[d] < n[d] and grid[i, j, k] != grid[tuple(q)]:
                        faces[(d, i, j, k)] = len(faces)
    parent = list(range(len(faces)))

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for e in range(3):
        u, w = (e + 1) % 3, (e + 2) % 3
        for i in range(ni):
            for j in range(nj):
                for k in range(nk):
                    p = np.array([i, j, k])
                    if p[u] + 1 >= n[u] or p[w] + 1 >= n[w]:
                        continue
                    du = np.eye(3, dtype=int)[u]
                    dw = np.eye(3, dtype=int)[w]
                    vox = [p, p + du, p + du + dw, p + dw]
                    labs = [grid[tuple(v)] for v in vox]
                    cyc = [(vox[0], u), (vox[1], w), (vox[3], u), (vox[0], w)]
                    changed = [cyc[m] for m in range(4) if labs[m] != labs[(m + 1) % 4]]
                    if len(changed) == 2:
                        f1 = faces[(changed[0][1], *changed[0][0])]
                        f2 = faces[(changed[1][1], *changed[1][0])]
                        parent[find(f1)] = find(f2)
    keys = sorted(faces, key=lambda key: (np.ravel_multi_index(key[1:], n), key[0]))
    return {key: find(faces[key]) for key in keys}


def test_interface_components_match_reference():
    """Padded grids, and grids whose labels reach the sides (edges along the sides, faces of
    the first and last slabs), thin ones included."""
    rng = np.random.default_rng(4)
    grids = [np.pad(rng.choice([0, 1, 2], size=(5, 6, 4), p=[0.5, 0.3, 0.2]).astype(np.int32), 1)
             for _ in range(6)]
    grids += [rng.choice([0, 1, 2, 3], size=shape).astype(np.int32)
              for shape in ((4, 5, 6), (1, 5, 4), (5, 1, 3), (3, 4, 1), (2, 2, 2), (6, 3, 5))]
    for grid in grids:
        axis, lower, comp, ncomp = K.interface_face_components(grid)
        ref = components_ref(grid)
        got = {(int(a), *np.unravel_index(int(lo), grid.shape)): int(c) for a, lo, c in zip(axis, lower, comp)}
        assert set(got) == set(ref)
        # same partition up to renaming
        pairs = {(got[key], ref[key]) for key in got}
        assert len(pairs) == ncomp == len(set(ref.values()))


def test_interface_components_simple_counts():
    grid = np.zeros((7, 7, 7), dtype=np.int32)
    grid[1:6, 1:6, 1:6] = 1
    axis, lower, comp, ncomp = K.interface_face_components(grid)
    assert ncomp == 1 and comp.size == 6 * 25
    grid[3, 3, 3] = 2  # one voxel inside: a second interface (1, 2)
    grid[1, 1, 1] = 0  # a dent keeps the outer surface one component
    assert K.interface_face_components(grid)[3] == 2
    # two blocks of label 1 touching only along an edge: never merged
    grid = np.zeros((6, 6, 4), dtype=np.int32)
    grid[1:3, 1:3, 1:3] = 1
    grid[3:5, 3:5, 1:3] = 1
    assert K.interface_face_components(grid)[3] == 2


def test_segment_steps_are_the_generic_bisection_steps():
    """The compiled step counts of ``LabeledImage.intersect`` are ``bisection_steps``' (numpy),
    and both are the smallest ``n`` with ``2**n > length / tolerance`` exactly: checked with
    integers at powers of two and their neighbours, where a rounded log2 can be off by one."""
    from oracles.base import MAX_BISECTION_STEPS, bisection_steps

    rng = np.random.default_rng(5)
    for scale in (1e-3, 1.0, 1e3):
        a = rng.normal(size=(20_000, 3)) * scale
        b = a + rng.normal(size=a.shape) * 10.0 ** rng.uniform(-6, 3, size=(len(a), 1))
        for tol in (1e-6, 1e-3, 0.7):
            got = np.empty(len(a), np.int32)
            K.segment_steps(a, b, tol, MAX_BISECTION_STEPS, got)
            np.testing.assert_array_equal(got, bisection_steps(a, b, tol))
    # lengths 2**k and the doubles next to them, tolerance 1: 2**n > length exactly
    lengths = [0.0, 0.5, np.nextafter(1.0, 0.0), 1.0]
    for k in range(1, 140):
        x = 2.0 ** k
        lengths += [np.nextafter(x, 0.0), x, np.nextafter(x, np.inf)]
    lengths += [1e300 * 10]  # (overflows to inf: the most steps)
    lengths = np.array(lengths)
    a = np.zeros((len(lengths), 3))
    b = np.zeros_like(a)
    b[:, 0] = lengths
    want = []
    for x in lengths:
        if not np.isfinite(x):
            want.append(MAX_BISECTION_STEPS)
            continue
        n = 0  # (exact rationals: 2**n > x decides it)
        while x >= 1.0 and Fraction(2) ** n <= Fraction(float(x)):
            n += 1
        want.append(min(n, MAX_BISECTION_STEPS))
    got = np.empty(len(a), np.int32)
    K.segment_steps(a, b, 1.0, MAX_BISECTION_STEPS, got)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(bisection_steps(a, b, 1.0), want)
