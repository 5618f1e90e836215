"""The labelled complex (imgmesh.complex): refinement builds it, every pass leaves it valid,
``to_mesh`` is the one way to plain arrays, and ``imgmesh.mesh`` is exactly the passes in order."""
from __future__ import annotations

import numpy as np
import pytest

import imgmesh
import imgmesh.geometry
from imgmesh.api import default_sizes
from imgmesh.complex import KIND_FAR, LabelledComplex
from imgmesh.criteria import Criteria
from imgmesh.metrics import volume_by_label
from imgmesh.optimize import exude
from imgmesh.refine import refine
from imgmesh.relabel import relabel
from imgmesh.topology import repair
from oracles import phantoms

ARRAYS = ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim")
CRIT = dict(facet_angle=25.0, facet_size=3.0, facet_distance=0.3, cell_radius_edge_ratio=3.0, cell_size=4.0)


def _criteria(ph):
    return Criteria.build(min_size=default_sizes(ph, per_label=False)["min_size"], label_values=ph.label_values,
                          **CRIT)


def _face_set(faces, pairs):
    return sorted(zip(map(tuple, np.sort(faces, axis=1).tolist()), map(tuple, pairs.tolist())))


@pytest.fixture(scope="module")
def refined():
    ph = phantoms.three_junction()
    crit = _criteria(ph)
    cx, report = refine(ph, crit, *ph.seed_points())
    return ph, crit, cx, report


def test_refinement_builds_a_valid_complex(refined):
    ph, _, cx, report = refined
    assert isinstance(cx, LabelledComplex) and report["complete"] and report["rounds"] > 0
    cx.check()
    tri = cx.triangulation
    assert len(cx.tet_labels) == tri.tet_vertices.shape[0] and len(cx.vertex_kind) == tri.n_vertices
    assert (cx.vertex_kind == KIND_FAR).sum() == 8  # the corners of the enlarged box
    lt = cx.labelled_tets()
    # circumcentre labels: each labelled tet carries the oracle's label at its circumcentre
    cc = tri.circumcenters(lt.ids)
    np.testing.assert_array_equal(lt.labels, ph.labels(cc))
    # the neighbour table is that of the compact mesh
    for t in range(0, len(lt.tets), 97):
        for k in range(4):
            n = lt.neighbours[t, k]
            face = set(np.delete(lt.tets[t], k).tolist())
            if n >= 0:
                assert face <= set(lt.tets[n].tolist())


def test_to_mesh_is_the_mesh_of_the_plain_pipeline(refined):
    ph, _, cx, _ = refined
    m = cx.to_mesh(info={"x": 1})
    ref = imgmesh.mesh(ph, labeling="circumcenter", facet_topology="any", optimize=(), **CRIT)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(m, name), getattr(ref, name), err_msg=name)
    assert m.info == {"x": 1}
    # interface faces and vertex dimensions in triangulation ids are those of the mesh
    faces, pairs = cx.interface_faces()
    used = np.flatnonzero(cx.vertex_dims() >= 0)
    assert _face_set(faces, pairs) == _face_set(used[m.faces], m.face_patches)
    np.testing.assert_array_equal(cx.vertex_dims()[used], m.vertex_dim)
    assert np.all(cx.vertex_dims()[cx.far_vertices()] == -1)


def test_passes_in_order_give_the_mesh_of_imgmesh_mesh():
    ph = phantoms.three_junction()
    crit = _criteria(ph)
    cx, _ = refine(ph, crit, *ph.seed_points())
    rel = relabel(cx, ph, crit)
    cx.check()
    assert rel["relabelled"] >= 0 and rel["candidates"] >= rel["relabelled"]
    rep = repair(cx)
    cx.check()
    assert rep["remaining_edges"] == 0 and rep["remaining_vertices"] == 0
    before = cx.to_mesh()
    ex = exude(cx)
    cx.check()
    after = cx.to_mesh()
    assert ex["complete"] and ex["weights_changed"] > 0
    # exudation keeps the labelled complex: same vertices, interface faces, volumes
    np.testing.assert_array_equal(before.points, after.points)
    assert _face_set(before.faces, before.face_patches) == _face_set(after.faces, after.face_patches)
    for lab, v in volume_by_label(before).items():
        assert volume_by_label(after)[lab] == pytest.approx(v, rel=1e-12)
    ref = imgmesh.mesh(ph, optimize=("exude",), **CRIT)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(after, name), getattr(ref, name), err_msg=name)
    assert list(ref.info["passes"]) == ["refine", "relabel", "repair", "exude"]
    assert ref.info["volume_relabelled"] == rel["relabelled"]


def test_repair_grows_the_mesh_only_where_it_must(refined):
    """Two lone tets sharing only an edge: no relabelling of the mesh's own tets makes that
    boundary a manifold (each is a whole component), so the repair's second attempt gives some
    outside tets at their vertices their label; the margin holds those and no far corner."""
    _, _, cx0, _ = refined
    tri = cx0.triangulation
    cx = LabelledComplex(tri, np.zeros_like(cx0.tet_labels), cx0.vertex_kind)
    finite = np.flatnonzero(cx.finite_mask() & ~cx.far_vertices()[np.maximum(tri.tet_vertices[:cx.n_rows], 0)].any(axis=1))
    a = finite[len(finite) // 2]
    tv = tri.tet_vertices
    share = (np.isin(tv[finite], tv[a]).sum(axis=1) == 2) & ~np.isin(finite, tri.tet_neighbors[a])
    b = finite[np.flatnonzero(share)[0]]
    cx.tet_labels[[a, b]] = 1
    lt = cx.labelled_tets(margin=True)
    on = np.isin(tv[lt.ids], tv[[a, b]]).any(axis=1)
    assert on.all() and set(lt.ids[lt.labels == 1]) == {a, b}
    assert not cx.far_vertices()[lt.vertex_ids].any()
    assert len(cx.labelled_tets().ids) == 2
    labels_before = cx.tet_labels.copy()
    rep = repair(cx)
    cx.check()
    # the report counts both attempts together, against the labels before the first
    changed = np.flatnonzero(cx.tet_labels != labels_before)
    assert rep["relabelled_tets"] == len(changed)
    assert rep["relabelled_volume"] == pytest.approx(
        np.abs(imgmesh.geometry.signed_volumes(tri.points, tri.tet_vertices[changed])).sum())
    assert rep["remaining_edges"] == 0 and rep["remaining_vertices"] == 0
    assert rep["grown_tets"] > 0 and rep["grown_volume"] > 0
    assert cx.tet_labels[a] == 1 and cx.tet_labels[b] == 1
    grown = np.flatnonzero(cx.tet_labels[:cx.n_rows] == 1)
    assert len(grown) == 2 + rep["grown_tets"] and set(grown) <= set(lt.ids)
    # a complex the first attempt repairs does not grow (the three-junction phantom's)
    cx1 = LabelledComplex(tri, cx0.tet_labels.copy(), cx0.vertex_kind)
    assert repair(cx1)["grown_tets"] == 0


def test_check_finds_a_broken_complex(refined):
    _, _, cx, _ = refined
    tri = cx.triangulation
    broken = LabelledComplex(tri, cx.tet_labels.copy(), cx.vertex_kind)
    infinite = np.flatnonzero(tri.tet_alive & (tri.tet_vertices < 0).any(axis=1))
    broken.tet_labels[infinite[0]] = 1
    with pytest.raises(ValueError, match="infinite tet"):
        broken.check()
    far = LabelledComplex(tri, cx.tet_labels.copy(), cx.vertex_kind)
    corner = np.flatnonzero(far.far_vertices())[0]
    touching = np.flatnonzero(tri.tet_alive & (tri.tet_vertices == corner).any(axis=1)
                              & (tri.tet_vertices >= 0).all(axis=1))
    far.tet_labels[touching[0]] = 2
    with pytest.raises(ValueError, match="corner of the enlarged"):
        far.check()
    with pytest.raises(ValueError, match="vertex_kind"):
        LabelledComplex(tri, cx.tet_labels, cx.vertex_kind[:3])
