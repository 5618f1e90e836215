"""LabeledImage: geometry, labelings, seeds, statistics, selection."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from oracles.image import CALIBRATION_LIMIT
from oracles import LabeledImage, LabelOracle, OracleError
from oracles.base import make_affine

ROOT = Path(__file__).resolve().parents[1]
HEAD_2MM = ROOT / "sample_volumes" / "mni_head_labels_2mm.nii.gz"


def rotated_affine(spacing=(0.7, 1.1, 1.9), origin=(12.0, -30.5, 7.25)):
    a, b = 0.5, 0.9
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    return make_affine(spacing, origin, rz @ ry)


def test_protocol_and_geometry():
    arr = np.zeros((4, 5, 6), dtype=np.int16)
    arr[1:3, 1:4, 2:5] = 7
    arr[0, 0, 0] = 2
    aff = rotated_affine()
    img = LabeledImage(arr, aff)
    assert isinstance(img, LabelOracle)
    assert img.array.dtype == np.int32 and img.array.flags.c_contiguous
    assert img.label_values.tolist() == [2, 7]
    np.testing.assert_allclose(img.spacing, [0.7, 1.1, 1.9])
    assert img.resolution == pytest.approx(0.7)
    np.testing.assert_allclose(img.affine, aff)
    # bbox: the world box of the voxels' full extent
    lo, hi = img.bbox
    corners = np.array([[x, y, z] for x in (-0.5, 3.5) for y in (-0.5, 4.5) for z in (-0.5, 5.5)])
    world = img.index_to_world(corners)
    np.testing.assert_allclose(lo, world.min(axis=0))
    np.testing.assert_allclose(hi, world.max(axis=0))
    # voxel centres keep their labels, and the affine maps them
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in arr.shape], indexing="ij"), -1).reshape(-1, 3)
    centres = ijk @ aff[:3, :3].T + aff[:3, 3]
    for interp in ("nearest", "linear"):
        img = LabeledImage(arr, aff, interpolation=interp)
        np.testing.assert_array_equal(img.labels(centres), arr.reshape(-1))
    # same geometry from spacing/origin/direction
    alt = LabeledImage(arr, spacing=(0.7, 1.1, 1.9), origin=aff[:3, 3], direction=aff[:3, :3] / img.spacing)
    np.testing.assert_allclose(alt.affine, aff, atol=1e-12)


@pytest.mark.parametrize("interp", ["nearest", "linear", "smooth"])
def test_zero_outside_the_image(interp):
    rng = np.random.default_rng(0)
    arr = rng.integers(1, 4, size=(5, 6, 4)).astype(np.int32)  # no background inside at all
    img = LabeledImage(arr, rotated_affine(), interpolation=interp)
    idx = rng.uniform(-3, 9, size=(20000, 3))
    outside = np.any((idx < -0.5) | (idx >= np.array(arr.shape) - 0.5), axis=1)
    labs = img.labels(img.index_to_world(idx))
    assert np.all(labs[outside] == 0)
    lo, hi = img.bbox
    far = rng.uniform(lo - 10, hi + 10, size=(5000, 3))
    out_box = np.any((far < lo) | (far > hi), axis=1)
    assert np.all(img.labels(far)[out_box] == 0)
    assert img.labels(np.array([[np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0]])).tolist() == [0, 0]


@pytest.mark.parametrize("interp", ["nearest", "linear", "smooth"])
def test_answers_meet_the_checks_that_checked_oracle_skips(interp):
    """CheckedOracle passes LabeledImage's labels and crossings on unchecked (answers_checked):
    they must be what its checks require (int32, 0 or among label_values, finite crossings
    where the end labels differ, shapes), here on points inside, outside and on NaN; a subclass
    does not inherit the trust, and the checked and unchecked answers are the same."""
    from oracles.base import CheckedOracle

    rng = np.random.default_rng(3)
    arr = rng.integers(0, 4, (9, 8, 7)) * 5
    img = LabeledImage(arr, affine=rotated_affine(), interpolation=interp)
    lo, hi = img.bbox
    pts = lo + rng.random((400, 3)) * (hi - lo) * 1.2 - 0.1 * (hi - lo)
    pts[:5] = np.nan
    values = set(img.label_values.tolist()) | {0}
    lab = img.labels(pts)
    assert lab.dtype == np.int32 and lab.shape == (400,) and set(lab.tolist()) <= values
    a, b = pts[5:200], pts[205:]
    on, la, lb = img.intersect(a, b)
    assert on.shape == (195, 3) and la.dtype == lb.dtype == np.int32
    assert set(la.tolist()) | set(lb.tolist()) <= values
    assert np.isfinite(on[la != lb]).all() and (la != lb).any()
    trusted = CheckedOracle(img)
    assert trusted._trusted
    np.testing.assert_array_equal(trusted.labels(pts), lab)
    got = trusted.intersect(a, b)
    for x, y in zip(got, (on, la, lb)):
        np.testing.assert_array_equal(x, y)

    class Mine(LabeledImage):
        pass

    assert not CheckedOracle(Mine(arr, interpolation=interp))._trusted


def test_nearest_is_exact_voxel_partition():
    arr = np.zeros((3, 3, 3), dtype=np.int32)
    arr[1, 1, 1] = 5
    img = LabeledImage(arr, interpolation="nearest")
    # voxel (1,1,1) covers [0.5, 1.5)^3 in index space
    assert img.labels([[0.5, 1.0, 1.0], [1.49, 1.0, 1.0], [1.5, 1.0, 1.0], [0.49, 1.0, 1.0]]).tolist() == [5, 5, 0, 0]


def test_intersect_contract():
    arr = np.zeros((6, 6, 6), dtype=np.int32)
    arr[2:4, 2:4, 2:4] = 3
    img = LabeledImage(arr, spacing=0.5, interpolation="nearest")
    a = np.array([[1.25, 1.25, 1.25], [0.0, 0.0, 0.0], [1.25, 1.25, 1.25]])
    b = np.array([[1.25, 1.25, 10.0], [0.1, 0.0, 0.0], [1.25, 1.25, 1.3]])
    pts, la, lb = img.intersect(a, b, relative_error=1e-4)
    # the face of the block is at index 3.5 -> world 1.75
    assert pts[0, 2] == pytest.approx(1.75, abs=0.5e-4 * 0.5)
    assert (la[0], lb[0]) == (3, 0)
    assert np.all(np.isnan(pts[1])) and la[1] == lb[1] == 0
    assert np.all(np.isnan(pts[2])) and la[2] == lb[2] == 3
    with pytest.raises(OracleError, match="relative_error"):
        img.intersect(a, b, relative_error=0)
    with pytest.raises(OracleError, match="a, b"):
        img.intersect(a, b[:2])
    with pytest.raises(OracleError, match="points"):
        img.labels(np.zeros((4, 2)))


def _region_components(padded):
    """(label, component mask) of every 6-connected region of the padded volume."""
    out = []
    for lab in np.unique(padded):
        comp, n = ndimage.label(padded == lab)
        for c in range(1, n + 1):
            out.append((int(lab), comp == c))
    return out


def check_seed_coverage(arr, affine, interpolation, max_per_component=8):
    img = LabeledImage(arr, affine, interpolation=interpolation)
    points, pairs = img.seed_points(max_per_component=max_per_component)
    assert points.shape == (len(pairs), 3) and pairs.dtype == np.int32
    assert np.all(pairs[:, 0] < pairs[:, 1])
    assert np.all(np.isfinite(points))
    # every seed lies on an interface of the oracle's own labeling, with that pair: both
    # labels occur within a few bisection tolerances (near image corners the linear labeling
    # leaves a label only a wedge, hence many directions)
    dirs = np.random.default_rng(0).normal(size=(256, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    for k in range(len(points)):
        ring = np.concatenate([points[k] + r * img.resolution * dirs for r in (2e-3, 5e-3)])
        around = img.labels(ring)
        assert pairs[k, 0] in around and pairs[k, 1] in around
    # every region component has, for every label it touches, a seed within half a voxel
    padded = np.pad(arr, 1)
    seed_idx = img.world_to_index(points) + 1.0  # index in the padded volume
    # the calibration's offsets move a crossing along its segment by up to half their difference
    half = 0.5 * (1 + 1e-6) + 2e-3 + (CALIBRATION_LIMIT if img.preserve_volumes else 0.0)
    for lab, mask in _region_components(padded):
        grown = ndimage.binary_dilation(mask) & ~mask
        for other in np.unique(padded[grown]):
            pair = (min(lab, other), max(lab, other))
            sel = (pairs[:, 0] == pair[0]) & (pairs[:, 1] == pair[1])
            assert sel.any(), f"no seed for pair {pair}"
            # the mask's faces towards `other`: voxels of the component adjacent to it
            border = mask & ndimage.binary_dilation(padded == other)
            centres = np.argwhere(border).astype(float)
            d = np.abs(seed_idx[sel][:, None, :] - centres[None, :, :]).max(axis=2)
            assert d.min() <= half, f"component of label {lab} against {other} has no seed"
    return points, pairs


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    shape=st.tuples(st.integers(1, 7), st.integers(1, 7), st.integers(1, 6)),
    density=st.floats(0.05, 0.6),
    interpolation=st.sampled_from(["nearest", "linear"]),
    rotated=st.booleans(),
)
def test_seeds_cover_every_component(data, shape, density, interpolation, rotated):
    seed = data.draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    arr = np.where(rng.uniform(size=shape) < density, rng.integers(1, 5, size=shape), 0).astype(np.int32)
    if not arr.any():
        arr[tuple(rng.integers(0, s) for s in shape)] = 1
    affine = rotated_affine() if rotated else make_affine((1.0, 2.0, 0.5), (3.0, 4.0, 5.0))
    # one seed per component is the hardest case for coverage
    check_seed_coverage(arr, affine, interpolation, max_per_component=1)


def test_seeds_single_voxels_and_nested_shells():
    arr = np.zeros((12, 12, 12), dtype=np.int32)
    arr[1:11, 1:11, 1:11] = 1
    arr[3:9, 3:9, 3:9] = 2
    arr[5, 5, 5] = 3  # a 1-voxel component inside label 2
    arr[1, 1, 1] = 4  # 1-voxel component at the edge of label 1
    arr[0, 11, 0] = 5  # 1-voxel component touching the image corner (against outside 0)
    points, pairs = check_seed_coverage(arr, None, "linear")
    got = {tuple(p) for p in pairs.tolist()}
    assert got == {(0, 1), (1, 2), (2, 3), (0, 4), (1, 4), (0, 5)}


def test_seeds_smooth_drop_hidden_components():
    arr = np.zeros((15, 15, 15), dtype=np.int32)
    arr[2:13, 2:13, 2:13] = 1
    arr[7, 7, 7] = 2  # vanishes under smoothing
    img = LabeledImage(arr, smooth=1.5)
    assert img.labels(img.index_to_world([[7.0, 7.0, 7.0]])).tolist() == [1]
    points, pairs = img.seed_points()
    assert {tuple(p) for p in pairs.tolist()} == {(0, 1)}
    lab = LabeledImage(arr, interpolation="linear").seed_points()[1]
    assert {tuple(p) for p in lab.tolist()} == {(0, 1), (1, 2)}


def test_seeds_smooth_fall_back_to_a_visible_crossing():
    arr = np.zeros((72, 15, 15), dtype=np.int32)
    arr[1:71, 1:14, 1:14] = 1
    arr[2:7, 5:10, 5:10] = 2  # a blob that survives smoothing ...
    arr[7:67, 7, 7] = 2  # ... with a long 1-voxel rod that does not
    img = LabeledImage(arr, smooth=1.5)
    rod = img.index_to_world([[40.0, 7.0, 7.0]])
    assert img.labels(rod).tolist() == [1]
    # with one seed per component the chosen crossing lies on the (hidden) rod
    points, pairs = img.seed_points(max_per_component=1)
    sel = (pairs[:, 0] == 1) & (pairs[:, 1] == 2)
    assert sel.sum() == 1
    assert img.world_to_index(points[sel])[0, 0] < 8.0


def test_head_2mm_seeds_cover_all_label_pairs():
    img = LabeledImage.from_file(HEAD_2MM)
    points, pairs = img.seed_points()
    arr = np.pad(img.array, 1)
    expected = set()
    for d in range(3):
        a = np.moveaxis(arr, d, 0)
        lo, hi = a[:-1], a[1:]
        diff = lo != hi
        expected |= {tuple(sorted(p)) for p in np.unique(np.stack([lo[diff], hi[diff]], 1), axis=0).tolist()}
    assert {tuple(p) for p in pairs.tolist()} == expected
    assert len(points) < 20000


def test_volumes_components_select_merge_crop():
    arr = np.zeros((10, 8, 6), dtype=np.int32)
    arr[1:4, 1:4, 1:4] = 1
    arr[6:8, 5:7, 2:4] = 1
    arr[5, 1, 1] = 2
    arr[8, 1, 4] = 3
    img = LabeledImage(arr, spacing=(0.5, 2.0, 1.0), origin=(1.0, 2.0, 3.0))
    assert img.label_volumes() == pytest.approx({1: 35.0, 2: 1.0, 3: 1.0})
    comps = img.components()
    assert comps[1].tolist() == [27, 8] and comps[2].tolist() == [1]
    sel = img.select([1, 3])
    assert sel.label_values.tolist() == [1, 3] and sel.interpolation == "linear"
    assert img.exclude([1]).label_values.tolist() == [2, 3]
    merged = img.merge({2: 1, 3: 0})
    assert merged.label_values.tolist() == [1] and merged.label_volumes()[1] == pytest.approx(36.0)
    cropped = img.crop((1.0, 2.0, 3.0), (3.0, 10.0, 8.0))  # i 0..4, j 0..4, k 0..5
    assert cropped.shape == (5, 5, 6)
    np.testing.assert_array_equal(cropped.array, arr[:5, :5, :6])
    np.testing.assert_allclose(cropped.origin, img.origin)
    cropped = img.crop((3.5, 4.0, 4.0), (20.0, 20.0, 20.0))
    np.testing.assert_array_equal(cropped.array, arr[5:, 1:, 1:])
    np.testing.assert_allclose(cropped.index_to_world([[0, 0, 0]]), img.index_to_world([[5, 1, 1]]))
    with pytest.raises(OracleError, match="labels"):
        img.select([9])
    with pytest.raises(OracleError, match="background"):
        img.exclude([1, 2, 3])
    with pytest.raises(OracleError, match="lo, hi"):
        img.crop((100.0, 100.0, 100.0), (200.0, 200.0, 200.0))
    with pytest.raises(OracleError, match="mapping"):
        img.merge({1: -1})
    # rotated crop: voxel centres outside the box become background
    rot = LabeledImage(np.ones((6, 6, 6), dtype=np.int32), rotated_affine())
    lo, hi = rot.bbox
    mid = 0.5 * (lo + hi)
    part = rot.crop(lo, mid)
    centres = part.index_to_world(np.argwhere(part.array > 0).astype(float))
    assert np.all(centres <= mid + 1e-9) and part.array.sum() < part.array.size


def test_background_value():
    arr = np.full((4, 4, 4), 9, dtype=np.int32)
    arr[1:3, 1:3, 1:3] = 4
    img = LabeledImage(arr, background=9)
    assert img.label_values.tolist() == [4]
    with pytest.raises(OracleError, match="background"):
        LabeledImage(np.where(arr == 4, 0, arr), background=9)
    with pytest.raises(OracleError, match="background"):
        LabeledImage(arr, background=-1)
