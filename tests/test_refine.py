"""Restricted Delaunay refinement against phantoms with known answers (issue 4)."""
from __future__ import annotations

import importlib

import numpy as np
import pytest
from scipy import ndimage as ndi

import imgmesh
from imgmesh._topology import fan_problems
from imgmesh.errors import MeshingError
from imgmesh.errors import CriteriaError
from oracles import LabeledImage, phantoms

Q = importlib.import_module("imgmesh.metrics")

SPHERE_SIZES = {1: 10 / 8, 2: 20 / 8, 3: 30 / 8}  # facet_size = R/8 for each sphere's inside label


@pytest.fixture(scope="module")
def spheres():
    ph = phantoms.nested_spheres()  # radii 10, 20, 30
    # the refinement's own contract: the optimizers trade cell criteria for angles
    m = imgmesh.mesh(ph, facet_angle=25, facet_size=SPHERE_SIZES, facet_distance={1: 0.1, 2: 0.2, 3: 0.3},
                     cell_size=SPHERE_SIZES, optimize=())
    return ph, m


def _triangle_figures(points, faces):
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    e = np.sort(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - a, axis=1),
                          np.linalg.norm(c - b, axis=1)], axis=1), axis=1)
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    circumradius = e[:, 0] * e[:, 1] * e[:, 2] / (4 * area)
    min_angle = np.degrees(np.arcsin(np.clip(2 * area / (e[:, 1] * e[:, 2]), 0, 1)))
    return circumradius, min_angle, area


def _facet_bound(pairs, sizes):
    return np.array([min(sizes.get(int(a), np.inf), sizes.get(int(b), np.inf)) for a, b in pairs])


def test_mesh_meets_its_criteria(spheres):
    _, m = spheres
    circumradius, min_angle, _ = _triangle_figures(m.points, m.faces)
    assert np.all(circumradius <= _facet_bound(m.face_patches, SPHERE_SIZES) * 1.001)
    assert np.all(min_angle >= 25 * 0.999)
    cell_bound = np.array([SPHERE_SIZES[int(lab)] for lab in m.tet_labels])
    assert np.all(Q.circumradius(m.points, m.tets) <= cell_bound * 1.001)
    assert np.all(Q.radius_edge_ratio(m.points, m.tets) <= 3.0 * 1.001)
    assert np.all(Q.signed_volumes(m.points, m.tets) > 0)


def test_nested_spheres_volumes_areas_topology(spheres):
    ph, m = spheres
    volumes = Q.volume_by_label(m)
    for label, exact in ph.exact_volumes().items():
        assert abs(volumes[label] / exact - 1) < 0.01, (label, volumes[label], exact)
    for pair, exact in ph.exact_areas().items():
        faces = m.patch(*pair)
        area = _triangle_figures(m.points, faces)[2].sum()
        assert abs(area / exact - 1) < 0.02, (pair, area, exact)
        assert Q.surface_betti(faces) == (1, 0, 1)
        assert Q.is_watertight(faces)
    assert len(Q.non_manifold_patch_edges(m.faces, m.face_patches)) == 0
    assert Q.faces_in_more_than_two_tets(m.tets) == 0


def test_hausdorff_distance_to_the_true_interfaces(spheres):
    ph, m = spheres
    on_surface = m.vertex_dim < 3
    # facet_distance is 0.1 on the innermost interface and larger outside
    assert ph.distance_to_interface(m.points[on_surface]).max() <= 0.1
    samples, pairs = ph.sample_interface(3000, seed=1)
    for pair in map(tuple, np.unique(pairs, axis=0)):
        faces = m.patch(*pair)
        pts = samples[(pairs == pair).all(axis=1)]
        dist = _distance_to_triangles(pts, m.points, faces)
        bound = {(1, 2): 0.1, (2, 3): 0.2, (0, 3): 0.3}[pair]
        assert dist.max() <= 2 * bound, (pair, dist.max())


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _distance_to_triangles(query, points, faces, k=16):
    """Exact distance from each query point to the nearest of the triangles having one of its
    ``k`` nearest mesh vertices (an upper bound of the distance to the whole surface)."""
    from scipy.spatial import cKDTree

    used = np.unique(faces)
    _, near = cKDTree(points[used]).query(query, k=k)
    near = used[near]
    out = np.full(len(query), np.inf)
    face_of_vertex = {}
    for f, tri in enumerate(faces):
        for v in tri:
            face_of_vertex.setdefault(int(v), []).append(f)
    for q in range(len(query)):
        cand = sorted({f for v in near[q] for f in face_of_vertex[int(v)]})
        tri = points[faces[cand]]
        p = np.repeat(query[q][None, :], len(cand), axis=0)
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n, axis=1)[:, None]
        d_plane = np.einsum("ij,ij->i", p - a, n)
        proj = p - d_plane[:, None] * n
        inside = np.ones(len(cand), bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("ij,ij->i", np.cross(v - u, proj - u), n) >= 0
        d = np.where(inside, np.abs(d_plane), np.inf)
        d = np.minimum(d, np.minimum.reduce([_segment_distance(p, a, b), _segment_distance(p, b, c),
                                             _segment_distance(p, c, a)]))
        out[q] = d.min()
    return out


def test_torus_has_genus_one():
    ph = phantoms.torus()  # R = 20, r = 8
    m = imgmesh.mesh(ph, facet_size=2.0, facet_distance=0.2, cell_size=3.0)
    faces = m.patch(0, 1)
    assert Q.surface_betti(faces) == (1, 2, 1)
    assert Q.is_watertight(faces)
    assert abs(Q.volume_by_label(m)[1] / ph.exact_volumes()[1] - 1) < 0.02


def _junction_graph(m):
    """Edges shared by faces of two or more patches."""
    _, patch = np.unique(m.face_patches, axis=0, return_inverse=True)
    patch = patch.reshape(-1)
    edges = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    edges = np.sort(edges, axis=1)
    rows = np.unique(np.column_stack([edges, np.tile(patch, 3)]), axis=0)
    e, n_patches = np.unique(rows[:, :2], axis=0, return_counts=True)
    return e[n_patches >= 2]


def test_three_junction_meets_along_one_closed_curve():
    ph = phantoms.three_junction()
    m = imgmesh.mesh(ph, facet_size=3.0, facet_distance=0.3, cell_size=4.0)
    assert Q.faces_in_more_than_two_tets(m.tets) == 0
    assert len(Q.non_manifold_patch_edges(m.faces, m.face_patches)) == 0
    junction = _junction_graph(m)
    assert len(junction) > 10
    verts, degree = np.unique(junction, return_counts=True)
    assert np.all(degree == 2), "junction vertices must lie on a simple curve"
    # one connected closed curve
    remap = {v: k for k, v in enumerate(verts)}
    parent = list(range(len(verts)))

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for a, b in junction:
        ra, rb = find(remap[a]), find(remap[b])
        if ra != rb:
            parent[rb] = ra
    assert len({find(k) for k in range(len(verts))}) == 1
    # each of the three patches between the three labels exists and touches the curve
    pairs = {tuple(p) for p in np.unique(m.face_patches, axis=0)}
    assert {(1, 2), (1, 3), (2, 3)} <= pairs
    fans = fan_problems(m.faces.astype(np.int64), np.unique(m.face_patches, axis=0, return_inverse=True)[1]
                        .reshape(-1).astype(np.int64), m.n_points)
    assert np.all(fans < 0)


def _blob_volume(seed=3):
    rng = np.random.default_rng(seed)
    vol = np.zeros((40, 40, 40), np.int32)
    vol[4:36, 4:36, 4:36] = 1  # a background tissue
    for k in range(24):
        size = rng.integers(2, 4, size=3)
        corner = rng.integers(6, 34 - 4, size=3)
        vol[corner[0]:corner[0] + size[0], corner[1]:corner[1] + size[1], corner[2]:corner[2] + size[2]] = \
            2 + k % 3
    return vol


def _missing_components(image, m, min_voxels=8):
    arr = np.asarray(image.array)
    centroids = m.points[m.tets].mean(axis=1)
    from scipy.spatial import cKDTree

    missing = []
    total = 0
    for lab in image.label_values:
        comp, n = ndi.label(arr == lab, structure=np.ones((3, 3, 3)))
        mine = centroids[m.tet_labels == lab]
        tree = cKDTree(mine) if len(mine) else None
        for k in range(1, n + 1):
            ijk = np.argwhere(comp == k)
            if len(ijk) < min_voxels:
                continue
            total += 1
            xyz = ijk @ image.affine[:3, :3].T + image.affine[:3, 3]
            if tree is None or not np.isfinite(tree.query(xyz, distance_upper_bound=1.5)[0]).any():
                missing.append((int(lab), len(ijk)))
    return total, missing


def test_every_component_of_eight_voxels_or_more_is_meshed():
    image = LabeledImage(_blob_volume(), spacing=1.0)
    m = imgmesh.mesh(image, facet_size=3.0, facet_distance=0.5, cell_size=3.0)
    total, missing = _missing_components(image, m)
    assert total >= 20
    assert missing == []


def test_meshing_is_deterministic():
    """Nothing random: two runs from fresh oracles give identical arrays (there is no seed)."""
    crit = dict(facet_size=2.0, facet_distance=0.5, cell_size=3.0, optimize="exude")
    a = imgmesh.mesh(phantoms.nested_spheres(radii=(5.0, 10.0, 15.0)), **crit)
    b = imgmesh.mesh(phantoms.nested_spheres(radii=(5.0, 10.0, 15.0)), **crit)
    assert len(a.tets) > 1000
    for name in ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(TypeError, match="seed"):
        imgmesh.mesh(phantoms.nested_spheres(), seed=7)


def test_progress_time_limit_and_label_selection():
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    seen = []
    m = imgmesh.mesh(ph, facet_size=2.0, facet_distance=0.5, cell_size=3.0, progress=seen.append)
    stages = [s["stage"] for s in seen]
    assert {"vertices", "round"} <= set(seen[0])
    # refinement's rounds, its "done", then each optimizer's reports, in the order run
    done = stages.index("done")
    assert set(stages[:done]) <= {"seeds", "facets", "cells", "manifold"} and stages[-1] == "exude"
    assert "perturb" in stages[done:] and stages.index("perturb") < stages.index("exude")
    assert m.info["complete"]
    only = imgmesh.mesh(ph, labels=[1, 2], facet_size=2.0, facet_distance=0.5, cell_size=3.0)
    assert set(np.unique(only.tet_labels)) == {1, 2}
    assert set(map(tuple, np.unique(only.face_patches, axis=0))) == {(0, 2), (1, 2)}
    cut = imgmesh.mesh(ph, facet_size=0.5, facet_distance=0.05, cell_size=0.5, time_limit=0.5)
    assert not cut.info["complete"] and "time limit" in cut.info["stop_reason"]


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"optimize": ("polish",)}, MeshingError),
        ({"facet_angle": 35}, CriteriaError),
        ({"cell_radius_edge_ratio": 1.5}, CriteriaError),
        ({"facet_size": -1.0}, CriteriaError),
        ({"cell_size": {7: 2.0}}, CriteriaError),
        ({"labels": [9]}, MeshingError),
        ({"facet_topology": "weird"}, MeshingError),
        ({"labeling": "centroid"}, MeshingError),
        ({"relative_error": 2.0}, MeshingError),
        ({"time_limit": -1}, MeshingError),
    ],
)
def test_bad_options_raise_before_work(kwargs, error):
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    with pytest.raises(error):
        imgmesh.mesh(ph, **kwargs)


def test_non_oracle_is_a_type_error():
    with pytest.raises(TypeError, match="not a label oracle"):
        imgmesh.mesh(np.zeros((4, 4, 4)))


# ------------------------------------------------------------------ volume labeling


def relabel_ref(order, new_label, max_r, tv, tn, points, label, sin_bound, touching, n_labels, sliver):
    """Plain-Python reference of imgmesh._relabel.relabel_by_centroid."""
    from imgmesh._relabel import FACE_VERTICES

    label = label.copy()
    touching = set(int(k) for k in touching)
    for k, t in enumerate(order):
        new, old = int(new_label[k]), int(label[t])
        if new == old or sliver[t] or any(int(v) * n_labels + new not in touching for v in tv[t]):
            continue
        ok = True
        for i in range(4):
            n = tn[t, i]
            ln = label[n] if n >= 0 else 0
            if ln == old and n >= 0 and sliver[n]:
                ok = False
                break
            if ln == new:
                continue
            tri = points[tv[t, FACE_VERTICES[i]]]
            edges = [np.linalg.norm(tri[1] - tri[2]), np.linalg.norm(tri[0] - tri[2]), np.linalg.norm(tri[0] - tri[1])]
            area2 = np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
            r = np.prod(edges) / (2 * area2)
            if r > max_r[k, i] * (1 + 1e-12) or min(edges) / (2 * r) < sin_bound * (1 - 1e-12):
                ok = False
                break
        if ok:
            label[t] = new
    return label


def test_relabel_kernel_matches_reference():
    from scipy.spatial import Delaunay

    from imgmesh._relabel import relabel_by_centroid

    rng = np.random.default_rng(8)
    for trial in range(4):
        points = rng.uniform(0, 10, (300, 3))
        d = Delaunay(points)
        tv = d.simplices.astype(np.int32)
        tn = d.neighbors.astype(np.int32)
        label = (points[tv].mean(axis=1)[:, 0] > 5).astype(np.int32) + rng.integers(0, 2, len(tv)).astype(np.int32)
        cand = rng.permutation(len(tv))[: len(tv) // 3].astype(np.int64)
        new = rng.integers(0, 3, len(cand)).astype(np.int32)
        max_r = rng.uniform(1.0, 6.0, (len(cand), 4))
        n_labels = 3
        touching = np.unique((tv.astype(np.int64) * n_labels + label[:, None]).ravel())
        sin_bound = np.sin(np.radians(15.0 + 5 * trial))
        sliver = rng.random(len(tv)) < 0.1
        ref = relabel_ref(cand, new, max_r, tv, tn, points, label, sin_bound, touching, n_labels, sliver)
        work = label.copy()
        dense = np.zeros(len(points) * n_labels, np.bool_)
        dense[touching] = True
        n = relabel_by_centroid(cand, new, max_r, tv, tn, points, work, sin_bound, dense, np.zeros(0, np.int64),
                                n_labels, sliver)
        np.testing.assert_array_equal(work, ref)
        # the same with the sorted keys instead of the dense table (the binary search of _touches)
        by_keys = label.copy()
        relabel_by_centroid(cand, new, max_r, tv, tn, points, by_keys, sin_bound, np.zeros(0, np.bool_), touching,
                            n_labels, sliver)
        np.testing.assert_array_equal(by_keys, ref)
        sparse = label.copy()  # the sorted-keys lookup gives the same
        relabel_by_centroid(cand, new, max_r, tv, tn, points, sparse, sin_bound, np.zeros(0, np.bool_), touching,
                            n_labels, sliver)
        np.testing.assert_array_equal(sparse, ref)
        assert n == int((work != label).sum()) and n > 0


@pytest.fixture(scope="module")
def thin_shell():
    """Label 2 is a shell 1 thick between spheres of radius 10 and 11: three times thinner than
    the facet size, as the CSF layer of the 2 mm sample head."""
    ph = phantoms.nested_spheres(radii=(10.0, 11.0, 16.0), resolution=0.25)
    crit = dict(facet_angle=25, facet_size=3.0, facet_distance=0.5, cell_size=3.0)
    return ph, {lab: imgmesh.mesh(ph, labeling=lab, optimize=(), **crit) for lab in ("circumcenter", "volume")}


def test_volume_labeling_keeps_a_thin_layer(thin_shell):
    ph, meshes = thin_shell
    exact = ph.exact_volumes()
    err = {lab: {k: v / exact[k] - 1 for k, v in Q.volume_by_label(m).items()} for lab, m in meshes.items()}
    assert meshes["circumcenter"].info["volume_relabelled"] == 0
    assert meshes["volume"].info["volume_relabelled"] > 0
    # the shell loses volume to circumcentre labels; the volume labeling gives most of it back
    assert err["circumcenter"][2] < -0.02
    assert abs(err["volume"][2]) < abs(err["circumcenter"][2]) / 2, err
    for k in (1, 3):  # the other labels: chordal error of facet_distance either way
        assert abs(err["volume"][k]) < abs(err["circumcenter"][k]) + 0.01, err
    m = meshes["volume"]
    # still three closed spheres, watertight and manifold, meeting the facet criteria
    for (a, b), row in ((tuple(r["patch"]), r) for r in Q.quality(m)["patches"]):
        assert row["watertight"] and row["betti"] == [1, 0, 1], row
    assert Q.quality(m)["non_manifold_patch_edges"] == 0
    radius, angle, _ = _triangle_figures(m.points, m.faces)
    assert radius.max() <= 3.0 * 1.001 and angle.min() >= 25 * 0.999
    # tets that joined a tissue meet its cell criteria too
    assert Q.circumradius(m.points, m.tets).max() <= 3.0 * 1.001
    assert Q.radius_edge_ratio(m.points, m.tets).max() <= 3.0 * 1.001


# ------------------------------------------------------------------ default sizes


def test_label_thickness_of_a_slab():
    k, n = 2, 20
    arr = np.full((n, n, n), 2, np.uint8)
    arr[:, :, 5:5 + k] = 1
    spacing = (1.0, 2.0, 3.0)
    img = LabeledImage(arr, spacing=spacing)
    t = img.label_thickness()
    volume = n * n * k * 6.0
    # label 1: top and bottom faces (n x n faces of 1 x 2), sides against the outside
    area = 2 * n * n * 2.0 + 2 * n * k * (2.0 * 3.0) + 2 * n * k * (1.0 * 3.0)
    assert t[1] == pytest.approx(2 * volume / area, rel=1e-12)
    assert set(t) == {1, 2} and t[2] > t[1]


def test_default_sizes_refine_thin_labels_only():
    arr = np.full((100, 100, 24), 2, np.uint8)
    arr[:, :, 12:13] = 1  # a layer one voxel thick
    arr[:3], arr[-3:] = 0, 0
    img = LabeledImage(arr, spacing=1.0)
    sizes = imgmesh.api.default_sizes(img)
    lo, hi = img.bbox
    d = float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
    coarse = max(d / 40, 2.0)
    assert set(sizes["facet_size"]) == {1, "default"}
    assert sizes["facet_size"]["default"] == pytest.approx(coarse)
    assert sizes["facet_size"][1] == pytest.approx(2.0)  # the layer: floored at 2 voxels
    assert sizes["facet_distance"][1] == pytest.approx(0.5) and sizes["cell_size"] == sizes["facet_size"]
    # an oracle that cannot tell thickness keeps the bounding-box sizes
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    assert isinstance(imgmesh.api.default_sizes(ph)["facet_size"], float)
    # label selection keeps the thickness of the labels it keeps
    from imgmesh.api import _RemappedOracle

    remapped = _RemappedOracle(img, {1: 1, 2: 0})
    assert set(remapped.label_thickness()) == {1}
    # (max_vertices also refuses criteria estimated beyond it: these make about 6,400)
    m = imgmesh.mesh(img, labels=[1], max_vertices=10_000, optimize=())
    assert m.info["criteria"]["facet_size"][1] == pytest.approx(2.0)


def test_space_seeds_defers_seeds_near_an_earlier_kept_one():
    from imgmesh.criteria import Criteria, make_sizing
    from imgmesh.refine import SEED_SPACING, _space_seeds

    crit = Criteria(facet_angle=30.0, facet_size=make_sizing("facet_size", 4.0), facet_distance=make_sizing(
        "facet_distance", 1.0), cell_radius_edge_ratio=3.0, cell_size=make_sizing("cell_size", 4.0), min_size=0.1)
    radius = SEED_SPACING * 4.0
    seeds = np.array([[x, 0.0, 0.0] for x in range(8)] + [[0.0, 10.0, 0.0]])
    pairs = np.array([[0, 1]] * 8 + [[1, 2]])
    keep, anchor = _space_seeds(seeds, pairs, crit)
    # greedy in the given order: a kept seed defers every later one within its radius
    expected_keep = []
    for i, p in enumerate(seeds):
        near = [j for j in expected_keep if np.linalg.norm(seeds[j] - p) <= radius]
        expected_keep.append(i) if not near else None
        if near:
            assert anchor[i] == near[0]
    assert np.flatnonzero(keep).tolist() == expected_keep == [0, 3, 6, 8]
    assert (anchor[keep] == -1).all()
    # an unbounded facet_size defers nothing
    free = Criteria(facet_angle=30.0, facet_size=make_sizing("facet_size", None), facet_distance=crit.facet_distance,
                    cell_radius_edge_ratio=3.0, cell_size=crit.cell_size, min_size=0.1)
    keep, anchor = _space_seeds(seeds, pairs, free)
    assert keep.all() and (anchor == -1).all()


def test_a_deferred_seed_whose_component_is_not_seen_is_inserted(monkeypatch):
    """A 2-voxel blob whose only seed lies within the seed spacing of a seed of the cube next to
    it, and comes after it: the blob's seed is deferred, not seen at its anchor, inserted; the
    blob is meshed. Without the release the blob is lost."""
    import imgmesh.refine as R

    a = np.zeros((40, 40, 40), np.int32)
    a[6:30, 6:34, 6:34] = 1
    a[32:34, 18:20, 18:20] = 2  # 2 x 2 x 2 voxels, 2 voxels off the cube's face

    class FaceSeedFirst(LabeledImage):
        def seed_points(self, **kw):
            pts, pairs = super().seed_points(**kw)
            face, _, _ = self.intersect(np.array([[29.0, 18.5, 18.5]]), np.array([[30.0, 18.5, 18.5]]))
            blob = (pairs == 2).any(axis=1)
            assert blob.sum() == 1 and np.linalg.norm(pts[blob] - face) < R.SEED_SPACING * 8.0
            order = np.r_[np.flatnonzero(blob), np.flatnonzero(~blob)]
            return np.r_[face, pts[order]], np.r_[[[0, 1]], pairs[order]].astype(np.int32)

    image = FaceSeedFirst(a)
    m = imgmesh.mesh(image, facet_size=8, facet_distance=2, cell_size=8, optimize=())
    assert m.info["seeds_deferred"] >= 1 and m.info["deferred_seeds_inserted"] >= 1
    volumes = Q.volume_by_label(m)
    assert abs(volumes[2] / 8.0 - 1) < 0.05, volumes
    # without the release the blob is lost, and said so (the thin-structure check's trial fit
    # of a label with no tets left once raised a numpy ValueError here)
    monkeypatch.setattr(R._Refiner, "_release_deferred", lambda self: 0)
    with pytest.raises(MeshingError, match="no tetrahedron of label 2"):
        imgmesh.mesh(image, facet_size=8, facet_distance=2, cell_size=8, optimize=())


def test_coverage_check_skips_only_seeds_still_covered(monkeypatch):
    """The coverage check re-reads only seeds whose link has changed since the last check. At
    every check, each seed it takes as unchanged has the same star, the same face neighbours of
    it, restricted facets and labels as at the check before, and the mesh is the one the full
    check at every round gives."""
    import imgmesh.refine as R

    rng = np.random.default_rng(7)
    a = np.zeros((36, 36, 36), np.int32)
    a[4:32, 4:32, 4:20] = 1
    a[4:32, 4:32, 20:32] = 2
    for lab in (3, 4, 5):  # small blobs, on the interface and inside each side
        for _ in range(4):
            i, j, k = rng.integers(6, 28, 3)
            a[i:i + 2, j:j + 2, k:k + rng.integers(1, 3)] = lab
    image = LabeledImage(a)
    kw = dict(facet_size=5, facet_distance=1, cell_size=5, optimize=(), thin_structures=False)

    def signature(ref, v):  # what the check reads at vertex v
        tri = ref.tri
        out = []
        for t in tri.incident_tets(int(v)):
            row = [tuple(sorted(tri.tet_vertices[t])), int(ref.label[t])]
            for i in range(4):
                n = tri.tet_neighbors[t, i]
                row.append((bool(ref.restricted[t, i]), tuple(sorted(tri.tet_vertices[n])) if n >= 0 else None,
                            int(ref.label[n]) if n >= 0 else None))
            out.append(tuple(row))
        return sorted(out)

    original = R._Refiner._seed_candidates
    seen = {"taken": 0}

    def checked(self):
        if "before" in seen:
            same = self._in_cache(self.seed_ids, self._unchanged_links(self._judged_vertices()))  # as the check
            for v in np.unique(self.seed_ids[same]):
                assert signature(self, v) == seen["before"][int(v)]
                seen["taken"] += 1
        out = original(self)
        seen["before"] = {int(v): signature(self, v) for v in np.unique(self.seed_ids)}
        return out

    monkeypatch.setattr(R._Refiner, "_seed_candidates", checked)
    m = imgmesh.mesh(image, **kw)
    assert seen["taken"] > 0  # the shortcut was taken
    monkeypatch.setattr(R._Refiner, "_seed_candidates", original)
    monkeypatch.setattr(R._Refiner, "_in_cache", lambda self, vertices, unchanged: np.zeros(len(vertices), np.bool_))
    full = imgmesh.mesh(image, **kw)
    assert np.array_equal(m.points, full.points) and np.array_equal(m.tets, full.tets)
    assert np.array_equal(m.tet_labels, full.tet_labels)
