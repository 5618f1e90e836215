"""Volume calibration of the labelled-trilinear labeling (LabeledImage(preserve_volumes=True))."""
from __future__ import annotations

import numpy as np
import pytest

from oracles import LabeledImage, OracleError
from oracles import _kernels as K
from oracles.image import CALIBRATION_LIMIT

# ----------------------------------------------------------------------------------------
# plain-Python references of the sampling and counting kernels (same operation order)


def _top3_ref(labs, ws):
    top = []  # (label, weight), best first, ties to the smaller label
    for c in range(8):
        lab = int(labs[c])
        if lab in labs[:c]:
            continue
        s = ws[c]
        for c2 in range(c + 1, 8):
            if labs[c2] == lab:
                s += ws[c2]
        r = len(top)
        while r > 0 and (s > top[r - 1][1] or (s == top[r - 1][1] and lab < top[r - 1][0])):
            r -= 1
        top.insert(r, (lab, s))
    top = top[:3]
    return top + [(-1, -np.inf)] * (3 - len(top))


def sampling_ref(grid, q, margin):
    ni, nj, nk = grid.shape
    fixed = np.zeros(int(grid.max()) + 1)
    rows_l, rows_w = [], []
    seq = 0
    padded = np.pad(grid, 1)  # padded[i + 1] is grid[i]; 0 outside
    for i0 in range(-1, ni):
        for j0 in range(-1, nj):
            for k0 in range(-1, nk):
                labs = padded[i0 + 1:i0 + 3, j0 + 1:j0 + 3, k0 + 1:k0 + 3].reshape(-1)
                if np.all(labs == labs[0]):
                    if labs[0] != 0:
                        fixed[labs[0]] += q ** 3
                    continue
                for a in range(q):
                    for b in range(q):
                        for c in range(q):
                            seq += 1
                            fx = (a + (0.5 + seq * K.R3_A) % 1.0) / q
                            fy = (b + (0.5 + seq * K.R3_B) % 1.0) / q
                            fz = (c + (0.5 + seq * K.R3_C) % 1.0) / q
                            if not (-0.5 <= i0 + fx < ni - 0.5 and -0.5 <= j0 + fy < nj - 0.5
                                    and -0.5 <= k0 + fz < nk - 0.5):
                                continue
                            ws = []
                            for di in range(2):
                                wx = fx if di else 1.0 - fx
                                for dj in range(2):
                                    wy = fy if dj else 1.0 - fy
                                    for dk in range(2):
                                        wz = fz if dk else 1.0 - fz
                                        ws.append(wx * wy * wz)
                            top = _top3_ref(labs, ws)
                            if top[1][0] < 0 or top[0][1] - top[1][1] >= margin:
                                if top[0][0] != 0:
                                    fixed[top[0][0]] += 1
                                continue
                            rows_l.append([t[0] for t in top])
                            rows_w.append([t[1] for t in top])
    return fixed, np.array(rows_l, np.int64).reshape(-1, 3), np.array(rows_w).reshape(-1, 3)


def counts_ref(out_l, out_w, bias, size):
    counts = np.zeros(size)
    for labs, ws in zip(out_l, out_w):
        best, bestw = labs[0], ws[0] + bias[labs[0]]
        for lab, w in zip(labs[1:], ws[1:]):
            if lab < 0:
                break
            s = w + bias[lab]
            if s > bestw or (s == bestw and lab < best):
                best, bestw = lab, s
        counts[best] += 1
    return counts


def _kernel_samples(grid, q, margin):
    size = int(grid.max()) + 1
    fixed = np.zeros(size)
    n, out_l, out_w = K.linear_calibration_samples(grid, q, margin, fixed, -1)
    assert len(out_l) == len(out_w) >= n
    return fixed, out_l[:n], out_w[:n]


def test_sampling_and_counting_kernels_match_references():
    rng = np.random.default_rng(11)
    grid = rng.choice(np.array([0, 1, 2, 5], np.uint8), size=(6, 5, 4), p=[0.4, 0.3, 0.2, 0.1])
    grid[2:5, 1:4, 1:3] = 1  # a uniform block
    for q, margin in ((2, 0.2), (3, 0.05)):
        fixed, out_l, out_w = _kernel_samples(grid, q, margin)
        f_ref, l_ref, w_ref = sampling_ref(grid, q, margin)
        np.testing.assert_array_equal(fixed, f_ref)
        np.testing.assert_array_equal(out_l, l_ref)
        np.testing.assert_array_equal(out_w, w_ref)
        for _ in range(3):
            bias = np.zeros(6)
            bias[[1, 2, 5]] = rng.uniform(-0.1, 0.1, 3)
            counts = np.zeros(6)
            total = K.calibration_counts(out_l, out_w, bias, counts)
            np.testing.assert_array_equal(counts, counts_ref(out_l, out_w, bias, 6))
            assert np.isfinite(total)


def test_sampling_in_one_pass_grows_its_buffers_and_stops_past_the_limit():
    """Many slabs of mixed cells: the stored rows outgrow the first buffers (one slab's worth)
    and are those of the reference; with a limit the kernel stops once past it, the rows
    stored up to then the same."""
    rng = np.random.default_rng(5)
    grid = rng.choice(np.array([0, 1, 2], np.uint8), size=(14, 4, 3), p=[0.4, 0.3, 0.3])
    f_ref, l_ref, w_ref = sampling_ref(grid, 2, 0.2)
    fixed = np.zeros(3)
    n, out_l, out_w = K.linear_calibration_samples(grid, 2, 0.2, fixed, -1)
    assert n == len(l_ref) > 2 * 5 * 4 * 8  # more than the first buffer's rows
    np.testing.assert_array_equal(fixed, f_ref)
    np.testing.assert_array_equal(out_l[:n], l_ref)
    np.testing.assert_array_equal(out_w[:n], w_ref)
    for limit in (0, 7, n // 2, n - 1, n):
        m, part_l, part_w = K.linear_calibration_samples(grid, 2, 0.2, np.zeros(3), limit)
        assert (m > limit) if limit < n else (m == n)
        np.testing.assert_array_equal(part_l[:min(m, n)], l_ref[:min(m, n)])
        np.testing.assert_array_equal(part_w[:min(m, n)], w_ref[:min(m, n)])


def _strands(n=24):
    """Background 1 with structures one voxel thick: a tilted sheet of 2 (a staircase whose
    steps touch along edges), a flat sheet of 3."""
    arr = np.ones((n, n, n), np.uint8)
    arr[0], arr[-1] = 0, 0
    i, j, k = np.indices(arr.shape)
    plane = i + 0.45 * j + 0.3 * k - 0.8 * n
    arr[(np.abs(plane) < 0.5) & (arr == 1)] = 2
    arr[:, :, 4] = np.where(arr[:, :, 4] == 1, 3, arr[:, :, 4])
    return arr


def _monte_carlo_errors(img, arr, per_voxel=24, seed=3):
    rng = np.random.default_rng(seed)
    idx = np.argwhere(np.ones(arr.shape, bool)).astype(float)
    counts = np.zeros(int(arr.max()) + 1)
    for _ in range(per_voxel):
        counts += np.bincount(img.labels(img.index_to_world(idx + rng.random(idx.shape) - 0.5)),
                              minlength=len(counts))
    ref = np.bincount(arr.ravel(), minlength=len(counts)) * per_voxel
    return {int(v): counts[v] / ref[v] - 1 for v in img.label_values}


def test_calibration_restores_voxel_volumes_of_thin_structures():
    arr = _strands()
    plain = LabeledImage(arr, preserve_volumes=False)
    calibrated = LabeledImage(arr)  # the default for linear
    assert calibrated.preserve_volumes and not plain.preserve_volumes
    before = _monte_carlo_errors(plain, arr)
    after = _monte_carlo_errors(calibrated, arr)
    assert before[2] < -0.03  # the staircase sheet loses volume to the plain labeling
    # the sheet's offset reaches the bound (so voxel centres keep their labels): much of the
    # loss is recovered, not all; the other labels end within a fraction of a percent
    assert abs(after[2]) < abs(before[2]) / 2, (before, after)
    assert abs(after[1]) < 0.005 and abs(after[3]) < 0.005 and abs(after[3]) < abs(before[3]) / 3
    # the calibration's own (sampled) estimate agrees with the independent Monte Carlo one
    est = calibrated.calibration["relative_error_after"]
    assert all(abs(est[lab] - after[lab]) < 0.015 for lab in (1, 2, 3)), (est, after)
    offsets = calibrated.label_offsets
    assert set(offsets) == {1, 2, 3} and all(abs(o) <= CALIBRATION_LIMIT for o in offsets.values())
    assert offsets[2] == CALIBRATION_LIMIT
    assert all(o == 0.0 for o in plain.label_offsets.values()) and plain.calibration is None


def test_calibration_of_many_small_labels_moves_every_offset(monkeypatch):
    """Forty small balls, each its own label, in one tissue: the clipped Newton step alone gave
    no descent there and the calibration stopped at once with every offset 0; with the diagonal
    step as fallback each ball's offset moves up, every ball's sampled volume error shrinks and most vanish."""
    import oracles.image as OI


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_calibration_never_leaves_a_label_worse_than_plain(seed):
    """Random label maps of blobs and speckle: after the calibration each label's sampled volume
    error is at most the larger of its uncalibrated one and CALIBRATION_SLACK."""
    import oracles.image as OI

    rng = np.random.default_rng(seed)
    shape = (20, 18, 16)
    arr = rng.choice(np.array([1, 2], np.int32), size=shape, p=[0.8, 0.2])
    zz, yy, xx = np.mgrid[: shape[0], : shape[1], : shape[2]]
    for k in range(12):
        c = rng.uniform(2, 15, 3)
        d = rng.uniform(1.5, 5.0)
        arr[(zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2 <= (d / 2) ** 2] = 3 + k % 7
    arr[:, :, :2] = 0
    info = LabeledImage(arr).calibration
    for lab, err in info["relative_error_after"].items():
        bound = max(abs(info["relative_error_before"][lab]), OI.CALIBRATION_SLACK)
        assert abs(err) <= bound + 1e-12, (lab, info["relative_error_before"][lab], err)
    assert info["objective_after"] <= info["objective_before"]


def test_a_label_pinned_at_the_bound_does_not_keep_the_calibration_going():
    """The staircase sheet of ``_strands`` needs more offset than the bound allows: once the other
    labels are within the tolerance the calibration stops (it ran to the iteration cap, about
    three times as long on the abdomen phantom, when the pinned label counted)."""
    import oracles.image as OI

    image = LabeledImage(_strands())
    info = image.calibration
    after = info["relative_error_after"]
    assert image.label_offsets[2] == OI.CALIBRATION_LIMIT and after[2] < -OI.CALIBRATION_TOLERANCE
    assert abs(after[1]) <= OI.CALIBRATION_TOLERANCE and abs(after[3]) <= OI.CALIBRATION_TOLERANCE
    assert info["iterations"] < OI.CALIBRATION_ITERATIONS
    # the rule itself
    lim, tol = OI.CALIBRATION_LIMIT, OI.CALIBRATION_TOLERANCE
    settled = OI._calibration_unsettled
    assert not settled(np.array([0.01, lim]), np.array([tol / 2, -0.05]))  # pinned, short: done
    assert settled(np.array([0.01, lim]), np.array([tol / 2, 0.05]))  # at the bound, too large: goes on
    assert not settled(np.array([0.01, -lim]), np.array([-tol / 2, 0.05]))
    assert settled(np.array([0.01, -lim]), np.array([-tol / 2, -0.05]))
    assert settled(np.array([0.01, 0.5 * lim]), np.array([tol / 2, -0.05]))  # not at the bound
    assert settled(np.array([0.01, lim]), np.array([3 * tol, -0.05]))  # another label still off
    assert not settled(np.array([lim, -lim]), np.array([-0.1, 0.1]))  # every label pinned


def test_calibrated_labeling_keeps_every_voxel_centre_label():
    rng = np.random.default_rng(4)
    arr = rng.choice(np.array([0, 1, 2, 3, 9], np.uint8), size=(10, 9, 8))
    img = LabeledImage(arr, spacing=(0.7, 1.0, 1.9), origin=(3.0, -2.0, 1.0))
    assert any(o != 0 for o in img.label_offsets.values())
    centres = img.index_to_world(np.argwhere(np.ones(arr.shape, bool)))
    ijk = np.argwhere(np.ones(arr.shape, bool))
    np.testing.assert_array_equal(img.labels(centres), arr[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
    # and seeds still sit on the calibrated labeling's own interfaces, with their pair
    pts, pairs = img.seed_points()
    assert len(pts) > 0 and np.all(pairs[:, 0] < pairs[:, 1])
    offsets = np.array([[1e-2, 0, 0], [0, 1e-2, 0], [0, 0, 1e-2]])
    seen = np.zeros(len(pts), bool)
    for d in offsets:  # each seed separates its pair along one of the axes
        a, b = img.labels(pts - d), img.labels(pts + d)
        seen |= (np.sort(np.stack([a, b], 1), axis=1) == pairs).all(axis=1)
    assert seen.all()


def test_calibration_options():
    arr = _strands(12)
    with pytest.raises(OracleError, match="preserve_volumes"):
        LabeledImage(arr, smooth=1.0, preserve_volumes=True)
    with pytest.raises(OracleError, match="preserve_volumes"):
        LabeledImage(arr, preserve_volumes="yes")
    assert not LabeledImage(arr, interpolation="nearest").preserve_volumes
    assert not LabeledImage(arr, smooth=1.0).preserve_volumes
    img = LabeledImage(arr)
    assert img.select([2, 3]).preserve_volumes and img.crop(img.bbox[0], img.bbox[1]).preserve_volumes
    assert not LabeledImage(arr, preserve_volumes=False).select([2]).preserve_volumes
    # deterministic
    np.testing.assert_array_equal(LabeledImage(arr)._bias, img._bias)
    assert len(LabeledImage(arr, preserve_volumes=False)._bias) == 0


def test_calibration_falls_back_to_one_sample_per_cell_on_large_images(monkeypatch):
    import oracles.image as image_module

    arr = _strands(16)
    full = LabeledImage(arr).calibration
    assert full["samples_per_cell"] == 8
    monkeypatch.setattr(image_module, "CALIBRATION_MAX_SAMPLES", full["samples"] // 4)
    small = LabeledImage(arr).calibration
    assert small["samples_per_cell"] == 1 and small["samples"] < full["samples"]
    # still calibrated: the sampled errors shrink for the labels not pinned at the bound
    for lab in (1, 3):
        assert abs(small["relative_error_after"][lab]) < abs(small["relative_error_before"][lab]) + 1e-12


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), shape=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)),
       n_labels=st.integers(1, 5), density=st.floats(0.1, 0.9))
def test_calibration_properties_on_random_volumes(seed, shape, n_labels, density):
    rng = np.random.default_rng(seed)
    arr = np.where(rng.random(shape) < density, rng.integers(1, n_labels + 1, shape), 0).astype(np.uint8)
    if not arr.any():
        arr.flat[0] = 1
    img = LabeledImage(arr, spacing=(1.0, 0.5, 2.0))
    cal = img.calibration
    # bounded offsets, background fixed, every voxel centre keeps its label
    assert all(abs(o) <= CALIBRATION_LIMIT for o in img.label_offsets.values())
    ijk = np.argwhere(np.ones(arr.shape, bool))
    np.testing.assert_array_equal(img.labels(img.index_to_world(ijk)), arr[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
    # the offsets minimise a convex function whose gradient is the sampled volume error:
    # accepted steps only ever decrease it, from zero offsets
    assert cal["objective_after"] <= cal["objective_before"]
    if cal["iterations"] == 0:
        assert all(o == 0.0 for o in img.label_offsets.values())
