"""benchmarks/compare.py's measuring helpers (the peers themselves are not needed)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import imgmesh
from imgmesh.metrics import is_watertight
from oracles import phantoms

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compare():
    spec = importlib.util.spec_from_file_location("compare", ROOT / "benchmarks" / "compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def spheres():
    ph = phantoms.nested_spheres(radii=(4.0, 8.0, 12.0))
    return ph, ph.rasterize(1.0)


def test_label_surfaces_closed_outward_and_merged_once(compare, spheres):
    _, image = spheres
    surfaces = compare.label_surfaces(np.asarray(image.array), image.affine)
    assert [label for label, _, _ in surfaces] == [1, 2, 3]
    for _, verts, faces in surfaces:
        assert is_watertight(faces)
        a, b, c = (verts[faces[:, k]] for k in range(3))
        assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0
    verts, faces = compare.merged_surface(surfaces)
    # label 1's whole surface is shared with label 2 (and its triangles, the same vertices in
    # complementary marching-cubes cases, are nearly all identical): kept once
    total = sum(len(f) for _, _, f in surfaces)
    assert len(faces) < total - 0.9 * len(surfaces[0][2])
    assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces)
    assert len(np.unique(np.round(verts, 6), axis=0)) == len(verts)


def test_region_seeds_inside_their_label(compare, spheres):
    _, image = spheres
    seeds = compare.region_seeds(np.asarray(image.array), image.affine)
    assert sorted(label for label, _ in seeds) == [1, 2, 3]
    for label, point in seeds:
        assert compare._voxel_labels(point[None], np.asarray(image.array), image.affine)[0] == label


def test_hausdorff_and_measure(compare, spheres, tmp_path):
    ph, image = spheres
    m = imgmesh.mesh(ph, facet_angle=30, facet_size=1.5, facet_distance=0.1, cell_size=1.5, optimize=())
    d = compare.hausdorff(m, ph, samples=5000, mesh_samples=50000)
    assert 0 < d["mesh_to_true"] < 0.3 and 0 < d["true_to_mesh"] < 0.5
    moved = imgmesh.Mesh.from_tets(m.points + [2.0, 0.0, 0.0], m.tets, m.tet_labels)
    assert compare.hausdorff(moved, ph, samples=5000, mesh_samples=50000)["hausdorff"] > 1.9
    np.savez(tmp_path / "m.npz", points=m.points, tets=m.tets, labels=m.tet_labels)
    r = compare.measure(tmp_path / "m.npz", image, ph)
    q = imgmesh.quality(m, image)
    assert (r["vertices"], r["tets"], r["tets_under_10_degrees"]) == (q["vertices"], q["tets"], q["tets_under_10_degrees"])
    assert r["min_dihedral"] == pytest.approx(q["min_dihedral"])
    assert r["min_dihedral"] <= r["mean_min_dihedral"] <= 70.6
    exact = ph.exact_volumes()
    assert r["worst_volume_error"] == pytest.approx(
        max(abs(q["volume_by_label"][k] / v - 1) for k, v in exact.items()))
    assert r["non_manifold_patch_edges"] == 0 and r["missing_components"] == 0
