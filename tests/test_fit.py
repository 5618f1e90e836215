"""The volume fit (imgmesh.fit): every piece of every label gets the volume of its voxels,
without losing angle or breaking a criterion; and LabeledImage.components_at, its reference."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage as ndi
from hypothesis import given, settings, strategies as st

import imgmesh
from imgmesh.fit import ANGLE_FLOOR, EDGE_FRACTION, LOSS
from imgmesh.geometry import dihedral_angles, signed_volumes
from oracles import LabeledImage

ROOT = Path(__file__).resolve().parents[1]


def _load_blobs_benchmark():
    """benchmarks/blobs.py: its blob image (label 1 filling the box but a two-voxel margin; balls
    of label 2, 3 to 6 voxels across, at least two voxels apart) and its per-blob volume errors."""
    spec = importlib.util.spec_from_file_location("blobs_benchmark", ROOT / "benchmarks" / "blobs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BLOBS = _load_blobs_benchmark()


class _NoVolumes:
    """An oracle that knows no volumes: the label queries of an image, nothing else."""

    def __init__(self, base):
        self._base = base
        self.bbox, self.resolution, self.label_values = base.bbox, base.resolution, base.label_values

    def labels(self, points):
        return self._base.labels(points)

    def intersect(self, a, b, *, relative_error=1e-3):
        return self._base.intersect(a, b, relative_error=relative_error)

    def seed_points(self):
        return self._base.seed_points()


class _LabelsOnly(_NoVolumes):
    """An oracle with label_volumes() but no components_at."""

    def label_volumes(self):
        return self._base.label_volumes()


@pytest.fixture(scope="module")
def blob_meshes():
    vol = BLOBS.blob_image(20, 32, 2)
    image = LabeledImage(vol, spacing=1.0)
    out = {}
    for pipeline, options in (("default", {}), ("refine", {"optimize": ()})):
        # with the fit, the thin-structure sampling leaves alone what the fit mends: the meshes
        # differ before the fit; without the sampling they are the same but for the fit
        out[pipeline] = {"plain": imgmesh.mesh(image, fit_volumes=False, **options),
                         "fitted": imgmesh.mesh(image, **options),
                         "plain_fixed": imgmesh.mesh(image, fit_volumes=False, thin_structures=False, **options),
                         "fitted_fixed": imgmesh.mesh(image, thin_structures=False, **options)}
    return vol, out


@pytest.mark.parametrize("pipeline", ["default", "refine"])
def test_blobs_keep_their_volume_at_the_default_sizes(blob_meshes, pipeline):
    vol, meshes = blob_meshes
    plain, fitted = meshes[pipeline]["plain"], meshes[pipeline]["fitted"]
    before, after = BLOBS.blob_errors(vol, plain)[1], BLOBS.blob_errors(vol, fitted)[1]
    assert len(after) == 20
    assert np.abs(before).max() > 0.1  # the chords of 3-voxel balls lose that much
    assert np.abs(after).max() <= 0.05, after
    report = fitted.info["volume_fit"]
    assert report["fitted"] and report["reference"] == "components"
    assert abs(report["worst_error_after"]) < abs(report["worst_error_before"])
    # every label's volume too
    ref = LabeledImage(vol, spacing=1.0).label_volumes()
    made = {lab: signed_volumes(fitted.points, fitted.tets[fitted.tet_labels == lab]).sum() for lab in ref}
    assert all(abs(made[lab] / ref[lab] - 1.0) <= 0.01 for lab in ref), made


@pytest.mark.parametrize("pipeline", ["default", "refine"])
def test_the_fit_moves_interface_vertices_only_and_keeps_angles_and_criteria(blob_meshes, pipeline):
    _, meshes = blob_meshes
    plain, fitted = meshes[pipeline]["plain_fixed"], meshes[pipeline]["fitted_fixed"]
    assert fitted.info["volume_fit"]["moved"] > 0
    # the same mesh but for the positions (refinement and the optimizers are deterministic)
    for name in ("tets", "tet_labels", "faces", "face_patches", "vertex_dim"):
        assert np.array_equal(getattr(plain, name), getattr(fitted, name)), name
    moved = np.flatnonzero((plain.points != fitted.points).any(axis=1))
    assert len(moved) > 0
    assert np.isin(moved, plain.faces).all()  # interface vertices only
    # each within EDGE_FRACTION of its shortest interface edge
    f = plain.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(plain.points[edges[:, 0]] - plain.points[edges[:, 1]], axis=1)
    shortest = np.full(len(plain.points), np.inf)
    np.minimum.at(shortest, edges.ravel(), np.repeat(length, 2))
    shift = np.linalg.norm(fitted.points - plain.points, axis=1)
    assert np.all(shift[moved] <= EDGE_FRACTION * shortest[moved] * (1 + 1e-9))
    # no tet flips; none loses angle below min(its angle, max(the mesh's smallest, min(floor, LOSS x its angle)))
    assert np.all(signed_volumes(fitted.points, fitted.tets) > 0)
    q0 = np.nanmin(dihedral_angles(plain.points, plain.tets), axis=1)
    q1 = np.nanmin(dihedral_angles(fitted.points, fitted.tets), axis=1)
    floor = np.minimum(q0, np.maximum(q0.min(), np.minimum(ANGLE_FLOOR, LOSS * q0)))
    assert np.all(q1 >= floor - 1e-6)
    assert q1.min() >= q0.min() - 1e-6
    # interface triangles keep min(their smallest angle, facet_angle)
    def tri_angle(p):
        a, b, c = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
        out = []
        for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
            x, y = v - u, w - u
            cos = np.einsum("ij,ij->i", x, y) / np.linalg.norm(x, axis=1) / np.linalg.norm(y, axis=1)
            out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        return np.min(out, axis=0)
    facet_angle = fitted.info["criteria"]["facet_angle"]
    assert np.all(tri_angle(fitted.points) >= np.minimum(tri_angle(plain.points), facet_angle) - 1e-6)
    # no criterion breaks that held before
    for key in ("facet_angle", "facet_size", "cell_size", "cell_radius_edge_ratio"):
        assert fitted.info["criteria_exceptions"][key]["exceptions"] <= \
            plain.info["criteria_exceptions"][key]["exceptions"], key


def test_the_fit_is_off_without_a_reference_and_by_the_switch():
    vol = BLOBS.blob_image(4, 20, 1)
    image = LabeledImage(vol, spacing=1.0)

    plain = imgmesh.mesh(image, optimize=(), fit_volumes=False)
    other = imgmesh.mesh(_NoVolumes(image), optimize=(), thin_structures=False)
    assert other.info["volume_fit"]["fitted"] is False and "reason" in other.info["volume_fit"]
    assert "volume_fit" not in plain.info
    with pytest.raises(imgmesh.MeshingError, match="fit_volumes"):
        imgmesh.mesh(image, fit_volumes="yes")


def test_labels_only_reference_fits_whole_labels():
    """An oracle with label_volumes() but no components_at: each label is one group (two balls
    of label 2 here, fitted together)."""
    vol = np.zeros((28, 28, 28), np.int32)
    vol[2:-2, 2:-2, 2:-2] = 1
    zz, yy, xx = np.mgrid[:28, :28, :28]
    vol[(zz - 9) ** 2 + (yy - 9) ** 2 + (xx - 10) ** 2 <= 16] = 2
    vol[(zz - 18) ** 2 + (yy - 17) ** 2 + (xx - 17) ** 2 <= 25] = 2
    image = LabeledImage(vol, spacing=1.0)

    mesh = imgmesh.mesh(_LabelsOnly(image), optimize=(), thin_structures=False)
    report = mesh.info["volume_fit"]
    assert report["reference"] == "labels" and report["groups"] == 2
    assert abs(report["worst_error_before"]) > 0.01
    ref = image.label_volumes()
    for lab, v in ref.items():
        assert abs(signed_volumes(mesh.points, mesh.tets[mesh.tet_labels == lab]).sum() / v - 1.0) <= 0.01


def _components_at_reference(grid, points, labels, radius):
    """Plain numpy: the face-connected component (numbered as LabeledImage.components_at does,
    compared through the voxel sets) of the voxel each point lies in if it has the point's
    label, else of the nearest voxel centre of that label within radius; -1 if none."""
    out = []
    for p, lab in zip(points, labels):
        ijk = np.floor(p + 0.5).astype(int)
        if np.all(ijk >= 0) and np.all(ijk < grid.shape) and grid[tuple(ijk)] == lab:
            out.append(tuple(ijk))
            continue
        idx = np.argwhere(grid == lab)
        if len(idx) == 0:
            out.append(None)
            continue
        d2 = ((idx - p) ** 2).sum(axis=1)
        k = int(np.argmin(d2))  # argwhere is in C order: ties to the first
        out.append(tuple(idx[k]) if d2[k] < radius ** 2 else None)
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_components_at_against_a_reference(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(x) for x in rng.integers(2, 7, 3))
    grid = rng.integers(0, 4, shape).astype(np.int32)
    grid[rng.random(shape) < 0.3] = 0
    if not grid.any():
        grid[0, 0, 0] = 1
    image = LabeledImage(grid, spacing=1.0)
    points = rng.uniform(-1.0, np.array(shape, float), (30, 3))
    labels = rng.integers(1, 4, 30)
    radius = float(rng.uniform(0.5, 2.5))
    ids, voxels, volumes, comp_labels = image.components_at(points, labels, radius=radius)
    want = _components_at_reference(grid, points, labels, radius)
    # components: ndimage's face-connected labelling of each label, matched through voxel sets
    for p, (cid, voxel) in enumerate(zip(ids, want)):
        if voxel is None:
            assert cid == -1
            continue
        assert cid >= 0
        lab = grid[voxel]
        comp, _ = ndi.label(grid == lab)
        size = int((comp == comp[voxel]).sum())
        assert comp_labels[cid] == lab and voxels[cid] == size and volumes[cid] == size
    # a component's volume is its voxel count (spacing 1); every component of every label listed
    n_total = sum(ndi.label(grid == lab)[1] for lab in np.unique(grid) if lab != 0)
    assert len(volumes) == n_total


def test_a_round_goes_on_from_where_the_last_one_stopped(blob_meshes, monkeypatch):
    """Rounds that add the groups a fit pushed off their volume go on from the offsets and step
    scales the last round reached: with no step of its own, such a round gives the last round's
    points exactly (it does not start over from the unmoved mesh)."""
    import imgmesh.fit as fit
    from imgmesh.criteria import Criteria

    vol, meshes = blob_meshes
    plain = meshes["default"]["plain"]
    image = LabeledImage(vol, spacing=1.0)
    c = plain.info["criteria"]
    criteria = Criteria.build(**{k: c[k] for k in ("facet_angle", "facet_size", "facet_distance",
                                                    "cell_radius_edge_ratio", "cell_size", "min_size")})
    args = (plain.points, plain.tets, plain.tet_labels, plain.faces, plain.face_patches, image, criteria)
    options = dict(neighbours=fit.face_neighbours(np.ascontiguousarray(plain.tets, np.int64)), progress=None,
                   groups=False, only=None, force=None)
    first, report, _, grouping, warm = fit._fit_once(*args, **options)
    assert report["moved"] > 0 and warm[0].any()
    monkeypatch.setattr(fit, "ITERATIONS", 0)
    again, _, _, _, warm_again = fit._fit_once(*args, **options, grouping=grouping, warm=warm)
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(warm_again[0], warm[0])
    monkeypatch.undo()
    # the rounds together (this mesh needs two): every blob within 5%, as the whole mesh call
    points, full = fit.fit_volumes(*args, neighbours=options["neighbours"], groups=True)
    assert full["rounds"] >= 2
    assert np.abs(full["group_table"]["error_after"]).max() <= 0.05


def _component_sweep_reference(rows, neighbours, subset, labels, ids, sweeps):
    """The numpy form of imgmesh._fit.component_sweep (what imgmesh.fit._groups did before)."""
    t = np.repeat(rows, 4)
    s = neighbours[rows].reshape(-1)
    pair = (s >= 0) & (s > t)
    t, s = t[pair], s[pair]
    same = subset[s] & (labels[t] == labels[s])
    t, s = t[same], s[same]
    for _ in range(sweeps):
        a = (ids[t] < 0) & (ids[s] >= 0)
        b = (ids[s] < 0) & (ids[t] >= 0)
        if not a.any() and not b.any():
            break
        ids[t[a]] = ids[s[a]]
        ids[s[b]] = ids[t[b]]
    join = (ids[t] >= 0) & (ids[s] >= 0) & (ids[t] != ids[s])
    return np.stack([ids[t][join], ids[s][join]], axis=1).reshape(-1, 2)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(0, 6))
def test_component_sweep_against_numpy(seed, sweeps):
    """The compiled grouping sweep gives the numpy statements' components (repeated tets in the
    pairs, where the last write wins, included) and the same component pairs, in the same order."""
    from imgmesh import _fit

    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 60))
    neighbours = rng.integers(-1, m, (m, 4)).astype(np.int64)
    labels = rng.integers(1, 3, m).astype(np.int64)
    subset = rng.random(m) < 0.8
    ids = np.where(rng.random(m) < 0.4, rng.integers(0, 5, m), -1).astype(np.int64)
    rows = np.flatnonzero(subset)
    want_ids = ids.copy()
    want = _component_sweep_reference(rows, neighbours, subset, labels, want_ids, sweeps)
    got = _fit.component_sweep(rows, neighbours, subset, labels, ids, sweeps)
    np.testing.assert_array_equal(ids, want_ids)
    np.testing.assert_array_equal(got, want)
