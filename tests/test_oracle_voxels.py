"""Single-pass voxel statistics of label images against per-label references (issue 11).

Building an image oracle, seeding it, its label thickness and its component analysis are
single compiled passes over the voxels whatever the number of labels (``oracles/_image.py``,
``oracles._kernels.interface_face_components``). Here every one of them is checked against a
straightforward per-label numpy / scipy reference (a loop over the labels, which is what the
compiled passes replace) on small random many-label images: random label values with gaps,
small and large (beyond the per-label tables, 2**20), and random permutations of the values,
which must permute the results and change nothing else. Integers are compared exactly;
floats are compared exactly where the same operations run in the same order.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.spatial import cKDTree

from oracles import LabeledImage, OracleError
from oracles import _image
from oracles.image import LABEL_TABLE_MAX, label_components, label_statistics, unreached_components
from test_oracle_kernels import components_ref as face_components_ref

SPACING = (0.7, 1.1, 1.9)


# ---------------------------------------------------------------------------- references


def counts_ref(arr):
    """{label: voxels}, a pass per label."""
    return {int(v): int((arr == v).sum()) for v in np.unique(arr) if v != 0}


def faces_ref(arr, value):
    """(3,) faces normal to each axis between ``value`` and another label or the outside."""
    padded = np.pad(arr, 1)
    out = np.zeros(3, np.int64)
    for axis in range(3):
        a = np.take(padded, np.arange(padded.shape[axis] - 1), axis=axis)
        b = np.take(padded, np.arange(1, padded.shape[axis]), axis=axis)
        out[axis] = int((((a == value) | (b == value)) & (a != b)).sum())
    return out


def thickness_ref(arr, spacing):
    """``2 V / A`` per label, a pass per label, the float operations of LabeledImage."""
    voxel = float(np.prod(spacing))
    out = {}
    for v, c in counts_ref(arr).items():
        area = 0.0
        for axis, n in enumerate(faces_ref(arr, v)):
            area += float(np.prod(np.delete(np.asarray(spacing, float), axis))) * n
        out[v] = 2.0 * (float(c) * voxel) / area
    return out


def components_ref(arr, connectivity):
    """{label: component sizes, largest first}: scipy's labelling of each label's mask."""
    structure = ndimage.generate_binary_structure(3, connectivity)
    out = {}
    for v in np.unique(arr):
        if v == 0:
            continue
        lab, n = ndimage.label(arr == v, structure=structure)
        out[int(v)] = np.sort(np.bincount(lab.ravel(), minlength=n + 1)[1:])[::-1]
    return out


def unreached_ref(arr, affine, points, point_labels, radius, min_voxels):
    """The per-label rule of imgmesh.quality before issue 11 (26-connected components, a k-d
    tree of the points of each label)."""
    linear = affine[:3, :3]
    missing, total = [], 0
    for lab in np.unique(arr):
        if lab == 0:
            continue
        comp, _ = ndimage.label(arr == lab, structure=np.ones((3, 3, 3), bool))
        mine = points[point_labels == lab]
        tree = cKDTree(mine) if len(mine) else None
        for k, sl in enumerate(ndimage.find_objects(comp), start=1):
            ijk = np.argwhere(comp[sl] == k) + [s.start for s in sl]
            if len(ijk) < min_voxels:
                continue
            total += 1
            xyz = ijk @ linear.T + affine[:3, 3]
            dist = np.inf if tree is None else tree.query(xyz, distance_upper_bound=radius)[0]
            if not np.isfinite(dist).any():
                missing.append([int(lab), int(len(ijk))])
    return total, missing


def runs_ref(arr):
    """Runs of :func:`oracles._image.label_runs`, row by row with numpy."""
    ni, nj, nk = arr.shape
    starts, k0, k1, lab = [0], [], [], []
    for i in range(ni):
        for j in range(nj):
            row = arr[i, j]
            change = np.flatnonzero(np.diff(row)) + 1
            bounds = np.concatenate(([0], change, [nk]))
            for a, b in zip(bounds[:-1], bounds[1:]):
                if row[a] != 0:
                    k0.append(a)
                    k1.append(b - 1)
                    lab.append(row[a])
            starts.append(len(k0))
    return np.array(starts), np.array(k0), np.array(k1), np.array(lab)


def interface_components_ref(padded):
    """{(a, b): number of interface components} per label pair, from the plain-Python face
    components of ``test_oracle_kernels`` (faces joined across edges with two label arcs)."""
    roots = {}
    for (d, i, j, k), root in face_components_ref(padded).items():
        q = [i, j, k]
        q[d] += 1
        x, y = int(padded[i, j, k]), int(padded[tuple(q)])
        roots.setdefault((min(x, y), max(x, y)), set()).add(root)
    return {pair: len(r) for pair, r in roots.items()}


# ---------------------------------------------------------------------------- images


def _random_image(seed, shape, n_labels, values, background):
    """A random many-label image: blobs of a coarse random field, voxel noise on top."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, n_labels + 1, size=tuple(max(1, s // 3) for s in shape))
    idx = np.kron(coarse, np.ones((3, 3, 3), np.int64))[: shape[0], : shape[1], : shape[2]]
    idx = np.pad(idx, [(0, s - t) for s, t in zip(shape, idx.shape)], mode="edge")
    noise = rng.random(shape) < 0.15
    idx[noise] = rng.integers(0, n_labels + 1, size=int(noise.sum()))
    if not background:
        idx[idx == 0] = 1
    if not idx.any():
        idx[0, 0, 0] = 1
    table = np.concatenate(([0], values[:n_labels]))
    return table[idx].astype(np.int32)


@st.composite
def label_images(draw, max_side=12, max_labels=20):
    shape = tuple(draw(st.integers(1, max_side)) for _ in range(3))
    n = draw(st.integers(1, max_labels))
    pool = draw(st.sampled_from(["small", "gaps", "large", "mixed"]))
    bounds = {"small": (1, n + 2), "gaps": (1, 5000), "large": (LABEL_TABLE_MAX, 2**31 - 1),
              "mixed": (1, 2**31 - 1)}[pool]
    values = draw(st.lists(st.integers(*bounds), min_size=n, max_size=n, unique=True))
    seed = draw(st.integers(0, 2**32 - 1))
    return _random_image(seed, shape, n, np.array(values, np.int64), draw(st.booleans()))


def _permuted(arr, rng, *, monotone=False):
    """``arr`` with its non-zero labels mapped by a random permutation (or an order-preserving
    relabelling with new gaps when ``monotone``), and the mapping."""
    values = np.unique(arr[arr != 0])
    if monotone:
        new = np.cumsum(rng.integers(1, 1000, size=len(values)))
    else:
        new = rng.permutation(values)
    mapping = {int(a): int(b) for a, b in zip(values, new)}
    out = np.zeros_like(arr)
    for a, b in mapping.items():
        out[arr == a] = b
    return out, mapping


FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------- the kernels


@FAST
@given(label_images())
def test_label_faces_kernel_matches_reference(arr):
    values = np.unique(arr)
    values = values[values > 0]
    compact = np.searchsorted(np.concatenate(([0], values)), arr).astype(np.int32)
    counts = np.zeros(len(values) + 1, np.int64)
    faces = np.zeros((3, len(values) + 1), np.int64)
    _image.label_faces(compact, counts, faces)
    for m, v in enumerate(values, start=1):
        assert counts[m] == int((arr == v).sum())
        np.testing.assert_array_equal(faces[:, m], faces_ref(arr, v))
    assert counts.sum() == arr.size


@FAST
@given(label_images())
def test_label_runs_kernel_matches_reference(arr):
    for got, want in zip(_image.label_runs(arr), runs_ref(arr)):
        np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------------------- the oracle


@FAST
@given(label_images(), st.sampled_from([1, 2, 3]))
def test_statistics_and_components_match_per_label_reference(arr, connectivity):
    img = LabeledImage(arr, spacing=SPACING, interpolation="nearest")
    want = counts_ref(arr)
    assert img.voxel_counts() == want
    assert img.label_values.tolist() == sorted(want)
    assert img.label_thickness() == thickness_ref(arr, SPACING)
    got = img.components(connectivity=connectivity)
    ref = components_ref(arr, connectivity)
    assert set(got) == set(ref)
    for v in ref:
        assert got[v].dtype == np.int64
        np.testing.assert_array_equal(got[v], ref[v])
    values, counts, faces = label_statistics(arr)
    assert values.tolist() == sorted(want) and counts.tolist() == [want[v] for v in sorted(want)]
    assert faces.shape == (3, len(values))


@FAST
@given(label_images(), st.sampled_from(["nearest", "linear"]))
def test_seed_components_match_per_pair_reference(arr, interpolation):
    img = LabeledImage(arr, spacing=SPACING, interpolation=interpolation)
    points, pairs = img.seed_points(max_per_component=1)
    # one seed per interface component (never merged): at least the reference's count of
    # every pair, exactly when no component is split at a junction edge
    ref = interface_components_ref(np.pad(arr, 1))
    got = {}
    for a, b in pairs.tolist():
        got[(a, b)] = got.get((a, b), 0) + 1
    assert set(got) == set(ref)
    assert all(got[p] >= ref[p] for p in ref)
    # each seed lies on a voxel face of its pair (half a voxel from both voxel centres)
    idx = img.world_to_index(points)
    near = np.round(idx * 2) / 2
    assert np.abs(idx - near).max() <= 0.5 * 1e-2 + 0.1 + 1e-9  # bisection to 1e-3 + calibration
    for p, (a, b) in zip(near, pairs):
        axis = int(np.argmax(np.abs(p - np.round(p))))
        lo = np.round(p).astype(int)
        lo[axis] = int(np.floor(p[axis]))
        hi = lo.copy()
        hi[axis] += 1
        labs = [int(arr[tuple(v)]) if np.all((v >= 0) & (v < arr.shape)) else 0 for v in (lo, hi)]
        assert sorted(labs) == [a, b]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(label_images(max_side=10, max_labels=12), st.integers(0, 2**32 - 1))
def test_permuting_labels_permutes_the_results(arr, seed):
    rng = np.random.default_rng(seed)
    perm, mapping = _permuted(arr, rng)
    a = LabeledImage(arr, spacing=SPACING, interpolation="nearest")
    b = LabeledImage(perm, spacing=SPACING, interpolation="nearest")
    assert b.voxel_counts() == {mapping[v]: c for v, c in a.voxel_counts().items()}
    assert b.label_thickness() == {mapping[v]: t for v, t in a.label_thickness().items()}
    cb = b.components(connectivity=3)
    for v, sizes in a.components(connectivity=3).items():
        np.testing.assert_array_equal(cb[mapping[v]], sizes)
    # seeding only compares labels for equality: the same points, the pairs mapped
    pa, qa = a.seed_points()
    pb, qb = b.seed_points()
    np.testing.assert_array_equal(pa, pb)
    lut = np.vectorize(lambda v: mapping.get(int(v), 0))
    np.testing.assert_array_equal(np.sort(lut(qa), axis=1), qb)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(label_images(max_side=10, max_labels=12).filter(lambda a: a.max() < LABEL_TABLE_MAX),
       st.integers(0, 2**32 - 1))
def test_calibration_is_invariant_under_relabelling(arr, seed):
    rng = np.random.default_rng(seed)
    a = LabeledImage(arr, spacing=SPACING)
    # an order-preserving relabelling (other gaps, other table sizes): exactly the same
    mono, mapping = _permuted(arr, rng, monotone=True)
    b = LabeledImage(mono, spacing=SPACING)
    oa, ob = a.label_offsets, b.label_offsets
    assert ob == {mapping[v]: o for v, o in oa.items()}
    np.testing.assert_array_equal(a.seed_points()[0], b.seed_points()[0])
    assert a.calibration["samples"] == b.calibration["samples"]
    # any permutation: the same offsets up to rounding and the tie rule (ties go to the
    # smaller label, which jittered samples practically never meet)
    perm, mapping = _permuted(arr, rng)
    c = LabeledImage(perm, spacing=SPACING)
    assert c.calibration["samples"] == a.calibration["samples"]
    oc = c.label_offsets
    for v, o in oa.items():
        assert oc[mapping[v]] == pytest.approx(o, abs=1e-9)


def test_large_label_values_use_compact_tables():
    arr = np.zeros((6, 5, 4), np.int32)
    arr[1:3, 1:4, 1:3] = 2**31 - 1
    arr[3:5, 1:4, 1:3] = LABEL_TABLE_MAX + 5
    arr[0, 0, 0] = 3
    img = LabeledImage(arr, spacing=SPACING)
    assert img.voxel_counts() == counts_ref(arr)
    assert img.label_thickness() == thickness_ref(arr, SPACING)
    assert {v: s.tolist() for v, s in img.components().items()} == {3: [1], LABEL_TABLE_MAX + 5: [12],
                                                                     2**31 - 1: [12]}


@FAST
@given(label_images(max_side=10), st.integers(0, 2**32 - 1), st.sampled_from([1, 3, 8]))
def test_unreached_components_match_the_per_label_rule(arr, seed, min_voxels):
    rng = np.random.default_rng(seed)
    affine = np.diag([*SPACING, 1.0])
    affine[:3, 3] = rng.normal(size=3)
    n = int(rng.integers(0, 60))
    extent = np.array(arr.shape) * SPACING
    points = affine[:3, 3] + rng.random((n, 3)) * extent
    present = np.unique(arr)
    point_labels = rng.choice(present, size=n).astype(np.int32)
    radius = float(rng.uniform(0.5, 3.0))
    got = unreached_components(arr, affine, points, point_labels, radius=radius, min_voxels=min_voxels)
    assert got == unreached_ref(arr, affine, points, point_labels, radius, min_voxels)


def test_components_connectivity_is_checked():
    with pytest.raises(OracleError, match="connectivity"):
        label_components(np.ones((2, 2, 2), np.int32), connectivity=4)


# ---------------------------------------------------------------------------- calibration


def _random_samples(rng, size, m):
    """Stored calibration samples (top-3 labels and weights, best first), some with exact ties."""
    out_l = np.full((m, 3), -1, np.int64)
    out_w = np.full((m, 3), -np.inf)
    coarse = rng.random() < 0.5  # weights and offsets on a coarse grid: many exact ties
    for n in range(m):
        k = 3 if rng.random() < 0.2 else 2
        labs = rng.choice(size, k, replace=False)
        ws = np.sort(rng.random(k))[::-1]
        if coarse:
            ws = np.round(ws * 8) / 8
        out_l[n, :k], out_w[n, :k] = labs, ws
    return out_l, out_w


def counts_by_sample(out_l, out_w, bias, size):
    """The winner of every sample, one by one (the rule of oracles._kernels._sample_winner)."""
    counts = np.zeros(size)
    for labs, ws in zip(out_l, out_w):
        best, bestw = labs[0], ws[0] + bias[labs[0]]
        for lab, w in zip(labs[1:], ws[1:]):
            if lab >= 0 and (w + bias[lab] > bestw or (w + bias[lab] == bestw and lab < best)):
                best, bestw = lab, w + bias[lab]
        counts[best] += 1
    return counts


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_pair_counting_matches_counting_sample_by_sample(seed):
    from oracles import _kernels

    rng = np.random.default_rng(seed)
    size = int(rng.integers(3, 14))
    out_l, out_w = _random_samples(rng, size, int(rng.integers(1, 600)))
    bias = np.zeros(size)
    bias[1:] = rng.uniform(-0.1, 0.1, size - 1)
    if rng.random() < 0.5:
        bias[1:] = np.round(bias[1:] * 40) / 40  # offsets that tie weights exactly
    *pairs, rest_l, rest_w = _image.pair_groups(out_l, out_w, size)
    counts = np.zeros(size)
    total = _image.pair_calibration_counts(*pairs, bias, counts) + _kernels.calibration_counts(rest_l, rest_w, bias,
                                                                                               counts)
    np.testing.assert_array_equal(counts, counts_by_sample(out_l, out_w, bias, size))
    whole = np.zeros(size)
    assert total == pytest.approx(_kernels.calibration_counts(out_l, out_w, bias, whole), rel=1e-12, abs=1e-12)
    index = np.arange(size) - 1  # label 0 (background) is not calibrated
    jac = np.zeros((size - 1, size - 1))
    _image.pair_calibration_jacobian(*pairs[:6], bias, 0.005, index, jac)
    _kernels.calibration_jacobian(rest_l, rest_w, bias, 0.005, index, jac)
    ref = np.zeros_like(jac)
    _kernels.calibration_jacobian(out_l, out_w, bias, 0.005, index, ref)  # itself checked in test_oracle_calibration
    np.testing.assert_array_equal(jac, ref)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_pair_order_is_lexicographic(seed):
    rng = np.random.default_rng(seed)
    m, size = int(rng.integers(0, 3000)), int(rng.integers(1, 40))
    a, b = rng.integers(0, size, m), rng.integers(0, size, m)
    d = np.round((rng.random(m) - 0.5) * rng.choice([4, 1000])) / 7  # with ties, negative numbers
    d[rng.random(m) < 0.1] = -0.0  # equal to 0.0: sorted as ties (in sample order)
    d[rng.random(m) < 0.05] = rng.choice([np.inf, -np.inf, 1e-310, -1e-310, 1e300])
    np.testing.assert_array_equal(_image.pair_order(a, b, d, size), np.lexsort((d, a * size + b)))


@pytest.mark.parametrize("n", [1, 2, 5, 40, 120])
def test_solve_dense_matches_lapack(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(n, n)) + n * np.eye(n)
    b = rng.normal(size=n)
    np.testing.assert_allclose(_image.solve_dense(a, b), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
    pivoting = np.array([[0.0, 1.0], [1.0, 0.0]])  # needs a row exchange
    np.testing.assert_array_equal(_image.solve_dense(pivoting, np.array([2.0, 3.0])), [3.0, 2.0])


def test_smoothing_too_many_labels_is_refused_before_any_work(monkeypatch):
    import oracles.image as image

    arr = np.arange(1, 28, dtype=np.int32).reshape(3, 3, 3)  # 27 labels x 27 voxels
    monkeypatch.setattr(image, "MAX_SMOOTH_BYTES", 4 * 27 * 27 - 1)
    with pytest.raises(OracleError, match="smooth: 27 labels x 27 voxels"):
        LabeledImage(arr, smooth=1.0)
    monkeypatch.setattr(image, "MAX_SMOOTH_BYTES", 4 * 27 * 27)
    assert LabeledImage(arr, smooth=1.0).interpolation == "smooth"


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(label_images(max_side=10, max_labels=12).filter(lambda a: a.max() < LABEL_TABLE_MAX))
def test_calibration_by_label_pair_gives_the_same_offsets(arr):
    import oracles.image as image

    direct = LabeledImage(arr, spacing=SPACING)
    saved = image.PAIR_COUNTING_MIN_SAMPLES
    image.PAIR_COUNTING_MIN_SAMPLES = 0  # the pair counting on every image
    try:
        paired = LabeledImage(arr, spacing=SPACING)
    finally:
        image.PAIR_COUNTING_MIN_SAMPLES = saved
    assert paired.label_offsets == direct.label_offsets
    assert paired.calibration["iterations"] == direct.calibration["iterations"]


@settings(max_examples=30, deadline=None)
@given(shape=st.tuples(st.integers(1, 70), st.integers(1, 5), st.integers(1, 70)),
       dtype=st.sampled_from(["uint8", "int16", "uint16", "int32", "int64", "float32", "bool"]),
       seed=st.integers(0, 2**16))
def test_tiled_copy_to_c_order_is_numpys_copy(shape, dtype, seed):
    """``_image.to_c_order`` (the label volumes' Fortran -> C copy) gives numpy's copy exactly,
    for shapes that are not multiples of the tile and for every dtype a label file holds."""
    src = np.asfortranarray(np.random.default_rng(seed).integers(0, 200, shape).astype(dtype))
    out = np.full(shape, -1, np.int32)
    _image.to_c_order(src, out)
    np.testing.assert_array_equal(out, np.ascontiguousarray(src, dtype=np.int32))


@pytest.mark.parametrize("dtype", ["uint8", "float32"])
def test_parallel_tiled_copy_is_the_serial_one(dtype):
    """``_image.to_c_order_parallel`` (large volumes with several threads) writes the serial
    copy: numpy's, for a shape that is not a multiple of the tile, with 1 and 2 threads."""
    from imgmesh.parallel import limited_threads

    src = np.asfortranarray(np.random.default_rng(5).integers(0, 250, (75, 9, 41)).astype(dtype))
    for threads in (1, 2):
        out = np.full(src.shape, -1, np.int32)
        with limited_threads(threads):
            _image.to_c_order_parallel(src, out)
        np.testing.assert_array_equal(out, np.ascontiguousarray(src, dtype=np.int32))


def test_large_fortran_volumes_take_the_tiled_copy(tmp_path):
    """A volume of TILED_COPY_VOXELS or more in Fortran order (as nibabel reads NIfTI, a memmap
    included) comes out of ``as_label_array`` as the same C-ordered int32 grid; a big-endian
    one (numpy's copy) too."""
    from oracles.base import TILED_COPY_VOXELS, as_label_array

    arr = np.random.default_rng(3).integers(0, 40, (131, 67, 129)).astype(np.uint8)
    assert arr.size >= TILED_COPY_VOXELS
    mapped = np.memmap(tmp_path / "labels.raw", dtype=np.uint8, mode="w+", shape=arr.shape, order="F")
    mapped[...] = arr
    for src in (np.asfortranarray(arr), np.asfortranarray(arr.astype(">i2")), arr.T.copy().T, mapped):
        out = as_label_array(src)
        assert out.dtype == np.int32 and out.flags.c_contiguous
        np.testing.assert_array_equal(out, arr)
