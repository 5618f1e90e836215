"""Local thickness (oracles.thickness) and thin-structure sampling (imgmesh.thin).

The kernels are checked against plain numpy/scipy references (exact where the arithmetic is:
squared distances on a unit grid are whole numbers, exact in float32); the sampling against
phantoms whose voxel volumes are the answer.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

import imgmesh
import oracles
from oracles import _thickness as K
from oracles.thickness import local_thickness

from _thin_phantoms import sheets, vessel_tree


# ----------------------------------------------------------------------------- references
def interface_reference(grid):
    padded = np.pad(grid, 1)  # the outside is label 0
    out = np.zeros(grid.shape, bool)
    core = padded[1:-1, 1:-1, 1:-1]
    for axis in range(3):
        for step in (-1, 1):
            out |= np.roll(padded, step, axis=axis)[1:-1, 1:-1, 1:-1] != core
    return out


def run_max_reference(grid, values, axis, width):
    g = np.moveaxis(grid, axis, 0)
    v = np.moveaxis(values, axis, 0)
    out = np.empty_like(v)
    n = g.shape[0]
    for s in range(n):
        best = v[s].copy()
        for direction in (-1, 1):
            same = np.ones(g.shape[1:], bool)
            for d in range(1, width + 1):
                r = s + direction * d
                if not 0 <= r < n:
                    break
                same &= g[r] == g[s]
                best = np.where(same, np.maximum(best, v[r]), best)
        out[s] = best
    return np.moveaxis(out, 0, axis)


small_grids = st.tuples(st.integers(2, 9), st.integers(2, 9), st.integers(2, 9), st.integers(1, 4),
                        st.integers(0, 2**31 - 1))


def random_grid(shape_seed):
    """Noise over blocky structures (2-voxel blocks), labels 0..n."""
    *shape, n_labels, seed = shape_seed
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, n_labels + 1, size=shape)
    coarse = rng.integers(0, n_labels + 1, size=[(s + 1) // 2 for s in shape])
    blocky = coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)[: shape[0], : shape[1], : shape[2]]
    return np.where(rng.random(shape) < 0.3, noise, blocky).astype(np.int32)


# ------------------------------------------------------------------------------- kernels
@settings(max_examples=60, deadline=None)
@given(small_grids)
def test_interface_voxels_match_reference(spec):
    grid = random_grid(spec)
    out = np.empty(grid.shape, bool)
    K.interface_voxels(grid, True, False, out)
    assert np.array_equal(out, interface_reference(grid))


@settings(max_examples=60, deadline=None)
@given(small_grids, st.integers(0, 6))
def test_run_max_matches_reference(spec, width):
    grid = random_grid(spec)
    values = np.random.default_rng(spec[-1]).random(grid.shape).astype(np.float32)
    for axis in range(3):
        out = np.empty_like(values)
        K.run_max(grid, values, axis, width, out)
        assert np.array_equal(out, run_max_reference(grid, values, axis, width))


@settings(max_examples=60, deadline=None)
@given(small_grids, st.sampled_from([1, 4, 1e6]),
       st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 3)))
def test_squared_distance_is_exact(spec, far, spacing):
    """Three passes of the lower envelope give the squared Euclidean distance to the nearest
    interface voxel (against scipy's transform; whole numbers with integer spacings, so exact
    in float32) wherever it is below the start value ``far``, and at least ``far`` elsewhere."""
    grid = random_grid(spec)
    interface = np.empty(grid.shape, bool)
    K.interface_voxels(grid, True, False, interface)
    if not interface.any():
        return
    far = np.float32(far)
    r = np.where(interface, 0.0, far).astype(np.float32)
    out = np.empty_like(r)
    for axis in range(3):
        K.squared_distance(r, axis, float(spacing[axis]) ** 2, out)
        r, out = out, r
    exact = ndimage.distance_transform_edt(~interface, sampling=spacing) ** 2
    near = exact < far
    assert np.array_equal(r[near], np.round(exact[near]).astype(np.float32))
    assert np.all(r[~near] >= far)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 40), st.floats(0.1, 3.0), st.integers(0, 2**31 - 1))
def test_squared_distance_line_against_brute_force(length, step, seed):
    """One pass on random values (not only 0 / far) is the brute-force minimum over the line."""
    rng = np.random.default_rng(seed)
    values = (rng.random((1, 1, length)) * 20).astype(np.float32)
    values[0, 0, rng.random(length) < 0.3] = 0
    out = np.empty_like(values)
    K.squared_distance(values, 2, step * step, out)
    s = np.arange(length)
    brute = (values[0, 0][None, :].astype(np.float64) + (s[:, None] - s[None, :]) ** 2 * (step * step)).min(axis=1)
    assert np.allclose(out[0, 0], brute.astype(np.float32), rtol=1e-6, atol=1e-6)


def test_thickness_of_slabs_and_tubes():
    """A slab w voxels thick has thickness w; a tube of radius R about 2 R; thick places the cap."""
    grid = np.zeros((40, 30, 30), np.int32)
    grid[5:8, 2:28, 2:28] = 1  # a slab 3 voxels thick along i
    grid[20:21, 2:28, 2:28] = 2  # one voxel thick
    grid[25:39, 2:28, 2:28] = 3  # 14 thick: beyond a cap of 8
    t = local_thickness(grid, (1.0, 1.0, 1.0), cap=8.0)
    assert np.allclose(t[grid == 1][:100], 3.0)
    assert np.all(t[grid == 2] == 1.0)
    assert np.all(t[30:34, 10:20, 10:20] == 8.0)
    # anisotropic spacing: the slab along i is 3 x 2 = 6 thick (half a voxel of the smallest
    # spacing is added on each side, so a voxel-thick layer along a coarse axis reads thinner)
    t2 = local_thickness(grid, (2.0, 1.0, 1.0), cap=20.0)
    assert np.all(t2[6, 10:20, 10:20] == pytest.approx(5.0))
    tube = np.zeros((30, 30, 20), np.int32)
    ii, jj = np.meshgrid(np.arange(30), np.arange(30), indexing="ij")
    tube[(ii - 15) ** 2 + (jj - 15) ** 2 <= 9, :] = 1  # radius 3
    tt = local_thickness(tube, (1.0, 1.0, 1.0), cap=12.0)
    assert 5.0 <= np.median(tt[tube == 1]) <= 7.5


def test_thickness_at_reads_the_label_asked_for():
    grid = np.zeros((20, 20, 20), np.int32)
    grid[:, :, :10] = 1
    grid[:, :, 10] = 2  # a sheet on top of a thick block
    image = oracles.LabeledImage(grid)
    field = image.local_thickness(cap=6.0)
    p = np.array([[10.0, 10.0, 9.6], [10.0, 10.0, 9.6], [10.0, 10.0, 9.6], [-5.0, 0.0, 0.0]])
    t = field(p, np.array([1, 2, 0, 1]))
    assert t[0] == 6.0  # the block: thicker than the cap
    assert t[1] == 1.0  # the sheet at the same point
    assert t[3] == 6.0  # outside the image: the cap (nothing known)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10**6), cap=st.sampled_from([2.0, 4.0, 7.0]))
def test_thickness_of_some_labels_is_that_of_the_whole_image(seed, cap):
    """``local_thickness(labels=...)`` works on boxes around those labels' components, or one
    box around them all: at every point of them it reads what the field of the whole image
    reads (anisotropic spacing, random blobs, sheets and speckle: label 2 has hundreds of
    components whose boxes overlap); other labels far from the boxes read the cap."""
    rng = np.random.default_rng(seed)
    shape = (26, 22, 18)
    grid = rng.choice(np.array([1, 2], np.int32), size=shape, p=[0.9, 0.1])
    ii, jj, kk = np.indices(shape)
    for k in range(6):
        c = rng.uniform(0, 22, 3)
        r = rng.uniform(0.8, 3.5)
        grid[(ii - c[0]) ** 2 + (jj - c[1]) ** 2 + (kk - c[2]) ** 2 <= r * r] = 3 + k % 3
    grid[int(rng.integers(0, 26)), 3:12, 2:9] = 6  # a one-voxel sheet
    image = oracles.LabeledImage(grid, spacing=(0.8, 1.0, 1.5))
    whole = image.local_thickness(cap=cap)
    import oracles.image as oi

    limit, ratio = oi.THICKNESS_MAX_BOXES, oi.THICKNESS_BOX_RATIO
    for labels in ([6], [3, 5], [4], [2, 6]):
        sel = np.isin(grid, labels)
        pts = image.index_to_world(np.argwhere(sel).astype(float) + rng.uniform(-0.45, 0.45, (int(sel.sum()), 3)))
        labs = grid[sel]
        try:
            # one box per component (however much they overlap), the box around them all
            for oi.THICKNESS_MAX_BOXES, oi.THICKNESS_BOX_RATIO in ((10**6, np.inf), (0, ratio)):
                part = image.local_thickness(cap=cap, labels=labels)
                assert part.labels == sorted(labels)
                np.testing.assert_array_equal(part(pts, labs), whole(pts, labs))
        finally:
            oi.THICKNESS_MAX_BOXES, oi.THICKNESS_BOX_RATIO = limit, ratio
    far = image.local_thickness(cap=cap, labels=[99])  # not in the image: nothing is thin
    assert np.all(far(image.index_to_world(np.argwhere(grid == 1)[:50].astype(float)), np.ones(50, np.int64)) == cap)


# ------------------------------------------------------------------------- thin sampling
def _volume_errors(mesh, arr):
    p = mesh.points[mesh.tets]
    vol = np.abs(np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])) / 6
    return {int(lab): float(vol[mesh.tet_labels == lab].sum() / np.sum(arr == lab) - 1.0)
            for lab in np.unique(arr[arr > 0])}


def test_one_voxel_sheets_keep_their_volume():
    """Sheets one voxel thick (flat, tilted, wavy) within 10% at the default sizes; without
    the thin-structure sampling the tilted and wavy ones lose about a fifth. The sampling alone
    (no volume fit) keeps them; with the fit too (the default), as well."""
    arr = sheets()
    image = oracles.LabeledImage(arr)
    plain = imgmesh.mesh(image, optimize=(), thin_structures=False, fit_volumes=False)
    thin = imgmesh.mesh(image, optimize=(), fit_volumes=False)
    both = imgmesh.mesh(image, optimize=())
    before, after = _volume_errors(plain, arr), _volume_errors(thin, arr)
    assert min(before.values()) < -0.10  # the case is a real one
    assert all(abs(e) <= 0.10 for e in after.values()), after
    assert all(abs(e) <= 0.10 for e in _volume_errors(both, arr).values())
    assert both.info["thin_structures"]["vertices_added"] <= thin.info["thin_structures"]["vertices_added"]
    report = thin.info["thin_structures"]
    assert report["enabled"] and set(report["labels"]) >= {2, 3}
    # the same refinement up to the volume check, then the added vertices (the meshes leave
    # out the vertices no labelled tet uses)
    added = len(thin.points) - len(plain.points)
    assert report["vertices_added"] > 0 and abs(added - report["vertices_added"]) <= 0.05 * report["vertices_added"]
    assert report["vertices"] > 0 and set(report["by_label"]) <= set(report["labels"])
    lo, hi = image.bbox
    for box in report["bbox_by_label"].values():
        assert np.all(np.asarray(box[0]) >= lo - 1e-9) and np.all(np.asarray(box[1]) <= hi + 1e-9)
    assert not plain.info["thin_structures"]["enabled"]


def test_vessel_tree_keeps_its_volume_at_three_times_the_smallest_radius():
    """Tubes of radius 1 to 3 voxels: within 3% at facet_size 3 (three times the smallest radius)."""
    arr = vessel_tree()
    for fit in (False, True):  # the sampling alone, and with the volume fit (the default)
        mesh = imgmesh.mesh(oracles.LabeledImage(arr), facet_size=3.0, optimize=(), fit_volumes=fit)
        (error,) = _volume_errors(mesh, arr).values()
        assert abs(error) <= 0.03, (fit, error)
    plain = imgmesh.mesh(oracles.LabeledImage(arr), facet_size=3.0, optimize=(), thin_structures=False,
                         fit_volumes=False)
    assert _volume_errors(plain, arr)[1] < -0.05


def test_nothing_changes_where_every_label_keeps_its_volume():
    """Thick structures: the same arrays with and without the thin-structure sampling."""
    g = np.indices((30, 30, 30)).astype(float)
    arr = ((g[0] - 15) ** 2 + (g[1] - 15) ** 2 + (g[2] - 15) ** 2 <= 100).astype(np.int32)
    image = oracles.LabeledImage(arr)
    a = imgmesh.mesh(image, facet_size=3.0, facet_distance=0.5, cell_size=3.0, optimize=())
    b = imgmesh.mesh(image, facet_size=3.0, facet_distance=0.5, cell_size=3.0, optimize=(), thin_structures=False)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.tets, b.tets)
    assert a.info["thin_structures"]["labels"] == [] and a.info["thin_structures"]["vertices_added"] == 0


def test_thin_structures_option_is_checked_before_work():
    with pytest.raises(imgmesh.MeshingError, match="thin_structures"):
        imgmesh.mesh(oracles.LabeledImage(np.ones((4, 4, 4), np.int32)), thin_structures="yes")


def test_thickness_of_some_labels_on_component_boxes(monkeypatch):
    """Small structures far apart: their thickness is computed on one box per component (one
    computation each, none on the whole image) and is the whole image's at every point of
    them; with the boxes refused (``THICKNESS_MAX_BOXES = 0``) the box around them all gives
    the same."""
    import oracles.image as oi
    import oracles.thickness as th

    rng = np.random.default_rng(11)
    shape = (70, 64, 40)
    grid = np.ones(shape, np.int32)
    grid[:, :, 30:] = 2
    ii, jj, kk = np.indices(shape)
    for c in ([8, 8, 10], [60, 10, 12], [35, 55, 20], [10, 50, 8]):
        grid[(ii - c[0]) ** 2 + (jj - c[1]) ** 2 + (kk - c[2]) ** 2 <= 4] = 3
    grid[20:50, 30, 5:9] = 4  # a one-voxel sheet
    image = oracles.LabeledImage(grid, spacing=(0.8, 1.0, 1.5))
    cap = 4.0
    whole = image.local_thickness(cap=cap)
    sizes = []
    real = th.local_thickness

    def counted(g, spacing, *, cap):
        sizes.append(g.size)
        return real(g, spacing, cap=cap)

    monkeypatch.setattr(th, "local_thickness", counted)
    sel = np.isin(grid, [3, 4])
    pts = image.index_to_world(np.argwhere(sel).astype(float) + rng.uniform(-0.45, 0.45, (int(sel.sum()), 3)))
    labs = grid[sel]
    part = image.local_thickness(cap=cap, labels=[3, 4])
    assert len(sizes) == 5 and sum(sizes) < grid.size / 4
    np.testing.assert_array_equal(part(pts, labs), whole(pts, labs))
    assert part.thickness[part.grid == 4].max() < cap  # the sheet is thin
    monkeypatch.setattr(oi, "THICKNESS_MAX_BOXES", 0)
    sizes.clear()
    union = image.local_thickness(cap=cap, labels=[3, 4])
    assert len(sizes) == 1
    np.testing.assert_array_equal(union(pts, labs), whole(pts, labs))


def test_later_volume_checks_fit_only_the_labels_that_changed(monkeypatch):
    """A label a trial fit mended is not fitted again while its volume stays the same: three
    sheets and a bar that the fit mends, and a rod one voxel thick that it cannot, which the
    thin-structure sampling refines over several checks."""
    import imgmesh.api as api

    arr = sheets()
    arr[10, 6:42, 30] = 4  # the rod
    arr[30:32, 6:42, 28:30] = 5  # a bar two voxels thick
    calls = []
    fit, errors_of = api.fitted_volume_errors, api.label_volume_errors

    def recording_fit(cx, oracle, criteria, *, labels=None, **kw):
        out = fit(cx, oracle, criteria, labels=labels, **kw)
        calls.append(("fit", list(labels), out))
        return out

    def recording_errors(cx, oracle):
        out = errors_of(cx, oracle)
        calls.append(("errors", out))
        return out

    monkeypatch.setattr(api, "fitted_volume_errors", recording_fit)
    monkeypatch.setattr(api, "label_volume_errors", recording_errors)
    mesh = imgmesh.mesh(oracles.LabeledImage(arr), optimize=())
    checks = [(calls[k][1], calls[k + 1]) for k in range(len(calls) - 1)
              if calls[k][0] == "errors" and calls[k + 1][0] == "fit"]
    assert len(checks) >= 3
    mended = {}  # the rule: label -> its error when a trial fit mended it
    for errors, (_, asked, (after, uneven)) in checks:
        off = [lab for lab, e in errors.items() if abs(e) > 0.02]
        assert asked == [lab for lab in off if mended.get(lab) != errors[lab]]
        for lab in asked:
            if abs(after[lab]) <= 0.02 and lab not in uneven:
                mended[lab] = errors[lab]
            else:
                mended.pop(lab, None)
    assert set(checks[0][1][1]) == {1, 2, 3, 4, 5}  # every label off at first
    assert all(set(asked) == {4} for _, (_, asked, _) in checks[1:])  # then the rod only
    report = mesh.info["thin_structures"]
    assert report["labels"] == [4] and report["trial_fits"] == len(checks)
    assert report["trial_fitted_labels"] == sum(len(asked) for _, (_, asked, _) in checks)
    # the final fit mends the labels that were not fitted again
    final = _volume_errors(mesh, arr)
    assert all(abs(final[lab]) <= 0.03 for lab in (1, 2, 3, 5)), final


def test_relabelling_after_each_check_reads_what_it_measured_before(monkeypatch):
    """The volume relabelling after each thin-structure check keeps what it measured on tets
    still there (their centroid labels and smallest angles, imgmesh.relabel.RelabelCache): the
    same arrays as measuring every tet each time, with fewer tets measured after the first."""
    import imgmesh.api as api
    import imgmesh.relabel as relabel_module

    arr = sheets()
    arr[10, 6:42, 30] = 4  # a rod one voxel thick: refined over several checks
    measured = []

    class Counting(relabel_module.RelabelCache):
        def centroid_labels(self, tri, tv, rows, oracle):
            measured.append((int((self.label[rows] < 0).sum()), len(rows)))
            return super().centroid_labels(tri, tv, rows, oracle)

    class Forgetting(relabel_module.RelabelCache):
        def sync(self, tri, tv):
            self.triangulation = None  # a new cache at every call: every tet measured
            super().sync(tri, tv)

    image = oracles.LabeledImage(arr)
    monkeypatch.setattr(api, "RelabelCache", Counting)
    kept = imgmesh.mesh(image, optimize=())
    monkeypatch.setattr(api, "RelabelCache", Forgetting)
    fresh = imgmesh.mesh(image, optimize=())
    assert len(measured) >= 3
    assert measured[0][0] == measured[0][1] and all(new < total for new, total in measured[1:])
    for name in ("points", "tets", "tet_labels"):
        assert np.array_equal(getattr(kept, name), getattr(fresh, name)), name
