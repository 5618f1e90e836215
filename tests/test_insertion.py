"""Sliver-driven point insertion (imgmesh.optimize.insert): the labelled complex kept exactly,
the smallest angle never lowered, slivers removed, time limits honoured."""
from __future__ import annotations

import importlib

import numpy as np
import pytest

import imgmesh
import imgmesh.geometry
from imgmesh.complex import KIND_INTERIOR, KIND_SURFACE, LabelledComplex
from imgmesh.optimize import OPTIMIZERS, insert
from imgmesh.optimize import insertion as I
from imgmesh.topology import manifold_defects
from oracles import phantoms
from test_optimize import _FakeClock, _labelled_triangulation

Q = importlib.import_module("imgmesh.metrics")
CRIT = dict(facet_size=3.0, facet_distance=0.3, cell_size=4.0)


# optimize= plans by name; the exactness tests turn the interface flips off
PLANS = {"plain": (), "perturb": ("perturb",), "perturb+insert": {"perturb": {}, "insert": {"flip": False}},
         "insert": {"insert": {"flip": False}}, "default": ("perturb", "insert", "exude")}


@pytest.fixture(scope="module")
def inserted():
    ph = phantoms.three_junction()
    return ph, {name: imgmesh.mesh(ph, optimize=opt, **CRIT) for name, opt in PLANS.items()}


def _face_key(m):
    return sorted(zip(map(tuple, np.sort(m.faces, axis=1).tolist()), map(tuple, m.face_patches.tolist())))


def test_insertion_keeps_every_region_exactly(inserted):
    ph, meshes = inserted
    for before, after in (("perturb", "perturb+insert"), ("plain", "insert")):
        a, b = meshes[before], meshes[after]
        info = b.info["passes"]["insert"]
        assert info["complete"] and info["points_inserted"] > 0
        n = len(a.points)
        # the old vertices stay where they were, in the same order; the new ones come after them
        assert len(b.points) == n + info["points_inserted"]
        np.testing.assert_array_equal(b.points[:n], a.points)
        # the same interface triangles with the same label pairs: every region is the same polyhedron
        assert _face_key(a) == _face_key(b)
        np.testing.assert_array_equal(b.vertex_dim[:n], a.vertex_dim)
        assert np.all(b.vertex_dim[n:] == 3)  # every inserted point is an interior vertex
        for lab, vol in Q.volume_by_label(a).items():
            assert Q.volume_by_label(b)[lab] == pytest.approx(vol, rel=1e-9)
        assert np.all(Q.signed_volumes(b.points, b.tets) > 0)
        assert Q.faces_in_more_than_two_tets(b.tets) == 0
        assert Q.quality(b)["non_manifold_patch_edges"] == 0
        assert manifold_defects(b.points, b.tets, b.tet_labels) == {"non_manifold_edges": 0, "non_fan_vertices": 0}
        for pair in set(map(tuple, a.face_patches.tolist())):
            assert Q.surface_betti(b.patch(*pair)) == Q.surface_betti(a.patch(*pair)), pair
        # each label's tets form as many connected pieces as before (no component lost)
        assert _label_pieces(b) == _label_pieces(a)


def _label_pieces(m):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    out = {}
    for lab in np.unique(m.tet_labels):
        tets = m.tets[m.tet_labels == lab]
        faces = np.sort(np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]],
                                        tets[:, [0, 1, 2]]]), axis=1)
        owner = np.tile(np.arange(len(tets)), 4)
        _, inv = np.unique(faces, axis=0, return_inverse=True)
        order = np.argsort(inv.ravel(), kind="stable")
        inv = inv.ravel()[order]
        same = np.flatnonzero(inv[1:] == inv[:-1])
        a, b = owner[order][same], owner[order][same + 1]
        g = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(tets), len(tets)))
        out[int(lab)] = connected_components(g, directed=False)[0]
    return out


def test_insertion_removes_slivers_and_never_lowers_the_smallest_angle(inserted):
    _, meshes = inserted
    q = {k: Q.dihedral_angles(m.points, m.tets).min(axis=1) for k, m in meshes.items()}
    assert q["perturb+insert"].min() >= q["perturb"].min()
    assert q["insert"].min() >= q["plain"].min()
    assert q["default"].min() >= q["perturb+insert"].min()
    assert (q["perturb+insert"] < 10).sum() < 0.5 * (q["perturb"] < 10).sum()
    assert (q["insert"] < 10).sum() < 0.5 * (q["plain"] < 10).sum()
    # the default pipeline on this phantom: no tet under 10 degrees
    assert q["default"].min() >= 10.0
    info = meshes["perturb+insert"].info["passes"]["insert"]
    assert info["slivers_after"] < info["slivers_before"]
    assert info["min_dihedral_after"] >= info["min_dihedral_before"]
    assert info["moves_kept"] == info["points_inserted"] <= info["moves_tried"] == info["slivers_tried"]


def test_insertion_keeps_junction_and_surface_vertices(inserted):
    """Insertion moves no vertex: junction vertices stay at their distance from the phantom's
    junction circle, surface vertices on their interface."""
    ph, meshes = inserted
    a, b = meshes["perturb"], meshes["perturb+insert"]
    n = len(a.points)
    for dim in (1, 2):
        sel = np.flatnonzero(a.vertex_dim == dim)
        assert len(sel) > 10
        np.testing.assert_array_equal(b.points[sel], a.points[sel])
    assert np.all(b.vertex_dim[:n] == a.vertex_dim)


def _random_complex(seed=0, n=400):
    """A Delaunay triangulation of random points, labelled 1, 2, 3 by the tets' centroids."""
    tri, lab = _labelled_triangulation(seed, n)
    return LabelledComplex(tri, lab, np.full(n, KIND_SURFACE, np.int8))


def _state(cx):
    tri = cx.triangulation
    rows = np.flatnonzero(cx.finite_mask())
    return sorted(zip(map(tuple, np.sort(tri.tet_vertices[rows], axis=1).tolist()), cx.tet_labels[rows].tolist()))


def test_an_insertion_taken_back_restores_the_triangulation_and_labels(monkeypatch):
    cx = _random_complex()
    before = _state(cx)
    n = cx.triangulation.n_vertices
    # every check after the real insertion fails: the point is removed again
    # (the plans use small local point arrays, the check after insertion the triangulation's)
    monkeypatch.setattr(I, "_min_dihedral", lambda points, quads, _real=I._min_dihedral: (
        -1.0 if len(points) > n else _real(points, quads)))
    ins = I.Inserter(cx)
    tried = 0
    for row in np.flatnonzero(cx.finite_mask())[:40]:
        tried += 1
        ins.try_sliver(int(row))
    assert ins.stats["reverted"] > 0 and ins.stats["points_inserted"] == 0
    assert _state(cx) == before
    cx.check()


def _interface_faces(cx):
    """The complex's interface faces (sorted vertex ids) with their label pairs, sorted."""
    lt = cx.labelled_tets()
    f, p = imgmesh.geometry.interface_faces(lt.tets, lt.labels, neighbours=lt.neighbours)
    return sorted(zip(map(tuple, np.sort(lt.vertex_ids[f], axis=1).tolist()), map(tuple, p.tolist())))


def test_insertion_on_a_random_complex_keeps_labels_and_raises_angles():
    cx = _random_complex(1)
    tri = cx.triangulation

    f0 = _interface_faces(cx)
    q0 = I.labelled_quality(cx)[1]
    report = insert(cx, sliver_bound=15.0, flip=False)
    q1 = I.labelled_quality(cx)[1]
    assert report["points_inserted"] > 0 and report["complete"]
    assert q1.min() >= q0.min() and (q1 < 15).sum() < (q0 < 15).sum()
    assert _interface_faces(cx) == f0
    new = np.arange(400, tri.n_vertices)
    assert np.all(cx.vertex_kind[new][tri.vertex_status[new] == 0] == KIND_INTERIOR)
    cx.check()
    with pytest.raises(ValueError, match="max_iterations"):
        insert(cx, max_iterations=0)


def _patches(cx):
    lt = cx.labelled_tets()
    f, p = imgmesh.geometry.interface_faces(lt.tets, lt.labels, neighbours=lt.neighbours)
    out = {}
    for pair in set(map(tuple, p.tolist())):
        faces = f[(p == pair).all(axis=1)]
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [0, 2]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        # Euler characteristic and how many edges lie in 1, 2, 3, ... triangles of the patch
        euler = len(np.unique(faces)) - len(counts) + len(faces)
        out[pair] = (euler, tuple(np.bincount(counts).tolist()))
    return out


def test_interface_flips_keep_the_partition_topology():
    """``try_flip`` on the slivers of a random two-label complex that carry two interface faces
    against the other label: every patch keeps its Euler characteristic and its count of edges
    in 1, 2, 3... triangles (junction and border edges stay what they were), vertex dims stay,
    volumes move by the slivers' volumes only and the smallest angle does not drop."""
    cx = _random_complex(2, n=500)
    tri = cx.triangulation
    ins = I.Inserter(cx)
    betti, dims = _patches(cx), cx.vertex_dims()
    lt = cx.labelled_tets()
    vol0 = Q.volume_by_label(imgmesh.Mesh.from_tets(lt.points, lt.tets, lt.labels))
    q0 = I.labelled_quality(cx)[1].min()
    flipped = 0
    for row in np.flatnonzero(cx.finite_mask()):
        if not tri.tet_alive[row] or (tri.tet_vertices[row] < 0).any():
            continue
        own = cx.tet_labels[row]
        if (cx.tet_labels[tri.tet_neighbors[row]] != own).sum() != 2:
            continue
        if ins.try_flip(int(row), 0.0):
            flipped += 1
            assert _patches(cx) == betti
            np.testing.assert_array_equal(cx.vertex_dims()[: len(dims)], dims)
    assert ins.stats["flips_with_insertion"] > 0
    assert ins.stats["flips_with_insertion"] + ins.stats["flips_out"] == flipped
    lt = cx.labelled_tets()
    m = imgmesh.Mesh.from_tets(lt.points, lt.tets, lt.labels)
    for lab, vol in vol0.items():
        assert Q.volume_by_label(m)[lab] == pytest.approx(vol, rel=0.05)
    assert I.labelled_quality(cx)[1].min() >= q0
    cx.check()


def test_insertion_time_limit(monkeypatch):
    import imgmesh.api

    ph = phantoms.three_junction()
    clock = _FakeClock()
    monkeypatch.setattr(imgmesh.api, "time", clock)
    monkeypatch.setattr(I, "time", clock)
    cut = imgmesh.mesh(ph, optimize={"insert": {"time_limit": 5.0}}, **CRIT)
    info = cut.info["passes"]["insert"]
    assert not info["complete"] and "time limit" in info["stop_reason"] and 0 < info["slivers_tried"] <= 5
    assert not cut.info["complete"] and "insert: time limit" in cut.info["stop_reason"]
    assert np.all(Q.signed_volumes(cut.points, cut.tets) > 0)
    assert "insert" in OPTIMIZERS


def test_a_flat_fragment_may_stand_for_a_layer_thinner_than_the_sampling(monkeypatch):
    """A fragment of label 2 (attached to label 2 at a vertex) between labels 1 and 3, with an
    oracle that finds only interfaces of label 2 near its faces (its layer thinner than the
    sampling: no 1|3 interface nearby). A fat fragment is refused on the distance; a flat one
    (``FLIP_THICKNESS`` raised so that this tet counts as flat) passes that check, near an
    interface of the labels around it (counted in ``fragments_flat``). Found on a 1 x 1 x 3 mm
    head: flat grey-matter fragments between CSF and white matter, 1.68 degrees."""
    from imgmesh.criteria import Criteria

    cx = _random_complex(3, n=400)
    tri, lab = cx.triangulation, cx.tet_labels

    def touches(row, label):
        return any(((lab[tri.incident_tets(int(v))] == label) & (tri.incident_tets(int(v)) != row)).any()
                   for v in tri.tet_vertices[row])

    rows = [int(r) for r in np.flatnonzero(cx.finite_mask()) if lab[r] == 1
            and (lab[tri.tet_neighbors[r]] == 1).all() and (tri.tet_vertices[tri.tet_neighbors[r]] >= 0).all()
            and touches(r, 2)]
    assert rows
    row = rows[0]
    lab[tri.tet_neighbors[row][:2]] = 3
    lab[row] = 2

    class LayerOracle:  # every segment crosses an interface of label 2 (with label 1) at its middle
        resolution = 1.0

        def intersect(self, a, b, *, relative_error=1e-3):
            n = len(a)
            return 0.5 * (np.asarray(a) + np.asarray(b)), np.full(n, 2), np.full(n, 1)

    crit = Criteria.build(facet_angle=None, facet_size=10.0, facet_distance=1.0, cell_radius_edge_ratio=None,
                          cell_size=None, min_size=1e-3)
    state = _state(cx)
    fat = I.Inserter(cx, oracle=LayerOracle(), criteria=crit)
    assert not fat.try_fragment(row, 0.0)
    assert fat.stats["fragments_refused_distance"] > 0 and fat.stats["fragments_flat"] == 0
    assert _state(cx) == state
    monkeypatch.setattr(I, "FLIP_THICKNESS", 1e9)
    flat = I.Inserter(cx, oracle=LayerOracle(), criteria=crit)
    kept = flat.try_fragment(row, 0.0)
    assert flat.stats["fragments_flat"] >= 1 and flat.stats["fragments_refused_distance"] == 0
    if not kept:  # refused later (topology or insertion): nothing changed
        assert _state(cx) == state
    cx.check()


def test_fragments_take_a_neighbours_label():
    """``try_fragment`` on single tets of label 2 put inside label 1 of a random complex: one
    that touches label 2 at a vertex takes label 1 (then a point is inserted on that side) or
    nothing changes; a lone one (a component of its own) is dropped only when it is below
    ``FRAGMENT_VOLUME`` of a voxel, and nothing else moves."""
    cx = _random_complex(3, n=400)
    tri, lab = cx.triangulation, cx.tet_labels
    inner = [int(r) for r in np.flatnonzero(cx.finite_mask()) if lab[r] == 1
             and (lab[tri.tet_neighbors[r]] == 1).all() and (tri.tet_vertices[tri.tet_neighbors[r]] >= 0).all()]

    def touches(row, label):
        return any(((lab[tri.incident_tets(int(v))] == label) & (tri.incident_tets(int(v)) != row)).any()
                   for v in tri.tet_vertices[row])

    def volume2():
        lt = cx.labelled_tets()
        return Q.volume_by_label(imgmesh.Mesh.from_tets(lt.points, lt.tets, lt.labels)).get(2, 0.0)

    attached = [r for r in inner if touches(r, 2)][:12]
    assert attached
    ins = I.Inserter(cx)
    kept = 0
    for row in attached:
        quad = tri.tet_vertices[row].copy()
        if not tri.tet_alive[row] or _row_of_quad(cx, quad) != row or (lab[tri.tet_neighbors[row]] != 1).any():
            continue
        v0 = volume2()
        lab[row] = 2
        state = _state(cx)
        tet_volume = abs(float(Q.signed_volumes(tri.points, quad[None, :])[0]))
        if ins.try_fragment(row, 0.0):
            kept += 1
            assert volume2() == pytest.approx(v0, rel=1e-9, abs=1e-12)  # its volume went back to label 1
            assert tet_volume > 0
        else:
            assert _state(cx) == state
            lab[_row_of_quad(cx, quad)] = 1
    assert kept > 0 and ins.stats["fragments_with_insertion"] == kept and ins.stats["fragments_dropped"] == 0
    cx.check()

    class Resolution:  # the only oracle member the fragment rule reads when criteria are None
        def __init__(self, h):
            self.resolution = h

    lone = [r for r in np.flatnonzero(cx.finite_mask()) if lab[r] == 1 and (lab[tri.tet_neighbors[r]] == 1).all()
            and (tri.tet_vertices[tri.tet_neighbors[r]] >= 0).all() and not touches(r, 2)]
    row = int(lone[0])
    quad = tri.tet_vertices[row].copy()
    tet_volume = abs(float(Q.signed_volumes(tri.points, quad[None, :])[0]))
    lab[row] = 2
    state = _state(cx)
    v_lone = volume2()
    small = I.Inserter(cx, oracle=Resolution((tet_volume / I.FRAGMENT_VOLUME) ** (1 / 3) * 0.9))
    assert not small.try_fragment(row, 0.0) and small.stats["fragments_refused_component"] == 1
    assert _state(cx) == state
    assert not I.Inserter(cx).try_fragment(row, 0.0)  # no oracle: no voxel to compare with
    large = I.Inserter(cx, oracle=Resolution((tet_volume / I.FRAGMENT_VOLUME) ** (1 / 3) * 1.1))
    assert large.try_fragment(row, 0.0)
    assert large.stats["fragments_dropped"] == 1
    assert large.stats["fragments_dropped_volume"] == pytest.approx(tet_volume)
    assert volume2() == pytest.approx(v_lone - tet_volume, rel=1e-9)
    cx.check()


def _row_of_quad(cx, quad):
    return I._row_of(cx.triangulation, quad)


def test_last_moves_never_lower_the_smallest_angle():
    """With a bound no insertion can reach, the worst slivers left get a last vertex move
    (interior vertices only without an oracle): some move, the smallest angle does not drop,
    interface vertices and every patch's topology stay, and ``flip=False`` moves nothing."""
    cx = _random_complex(4)
    tri = cx.triangulation

    f0, q0, patches = _interface_faces(cx), I.labelled_quality(cx)[1].min(), _patches(cx)
    p0 = tri.points[:400].copy()
    still = insert(cx, sliver_bound=60.0, flip=False, max_iterations=1)
    assert still["last_moves"] == 0
    np.testing.assert_array_equal(tri.points[:400], p0)
    p1 = tri.points[:400].copy()
    report = insert(cx, sliver_bound=60.0, max_iterations=1)
    assert report["last_moves"] > 0
    assert I.labelled_quality(cx)[1].min() >= q0
    interface = np.unique(np.asarray([f for f, _ in f0]))
    np.testing.assert_array_equal(tri.points[interface], p1[interface])  # no oracle: interface vertices stay
    assert _patches(cx) == patches  # (flips may change faces, never a patch's topology)
    cx.check()


def _refined_three_junction():
    from imgmesh.criteria import Criteria
    from imgmesh.api import default_sizes
    from imgmesh.refine import refine

    ph = phantoms.three_junction()
    crit = Criteria.build(min_size=default_sizes(ph, per_label=False)["min_size"], label_values=ph.label_values,
                          facet_angle=25.0, cell_radius_edge_ratio=3.0, **CRIT)
    cx, _ = refine(ph, crit, *ph.seed_points())
    return ph, crit, cx


def test_mixed_insertion_keeps_the_complex_valid_and_raises_angles():
    """``Inserter.try_mixed`` on the interface slivers of a refined three-junction phantom (each
    tried directly, as if nothing else had treated it): some are removed; after each kept
    insertion the smallest angle of the complex has not dropped, every new interface triangle
    keeps the facet angle and lies within facet_distance of its pair's interface (or replaces
    triangles that did not, of at least its area), the new vertex is a vertex of the new
    interface (on the phantom's interface, within the tolerance, when put there), volumes
    move within ``MIXED_VOLUME_BUDGET``, and no component, label or manifold place is lost or
    made; a refused try changes nothing."""
    ph, crit, cx = _refined_three_junction()
    tri, lab = cx.triangulation, cx.tet_labels
    ins = I.Inserter(cx, oracle=ph, criteria=crit)
    m0 = cx.to_mesh()
    assert Q.quality(m0)["non_manifold_patch_edges"] == 0
    pieces, volumes = _label_pieces(m0), Q.volume_by_label(m0)
    ids, q = I.labelled_quality(cx)
    straddling = [int(r) for r in ids[np.argsort(q)] if (lab[tri.tet_neighbors[r]] != lab[r]).any()]
    kept = on_interface = 0
    for quad in [tri.tet_vertices[r].copy() for r in straddling[:30]]:
        row = I._row_of(tri, quad)
        if row < 0:
            continue
        q_before = I.labelled_quality(cx)[1].min()
        state, faces_before = _state(cx), set(_interface_faces(cx))
        alive = set(np.flatnonzero(tri.vertex_status[:tri.n_vertices] == 0).tolist())
        if not ins.try_mixed(row, 25.0):
            assert _state(cx) == state
            continue
        kept += 1
        assert I._row_of(tri, quad) < 0  # the sliver is gone
        assert I.labelled_quality(cx)[1].min() >= q_before - 1e-9
        faces_after = set(_interface_faces(cx))
        new, gone = faces_after - faces_before, faces_before - faces_after
        (v,) = set(np.flatnonzero(tri.vertex_status[:tri.n_vertices] == 0).tolist()) - alive
        assert new and all(v in f for f, _ in new)  # the new interface is the point joined to edges
        floor = min([25.0] + [I.K.triangle_min_angle(tri.points, *g) for g, _ in gone])
        assert min(I.K.triangle_min_angle(tri.points, *f) for f, _ in new) >= floor - 1e-9
        if cx.vertex_kind[v] == KIND_SURFACE:  # put on the interface: the phantom's labels change within the tolerance
            on_interface += 1
            step = 2e-3 * ph.resolution
            around = tri.points[v] + step * np.vstack([np.eye(3), -np.eye(3)])
            assert len(np.unique(ph.labels(around))) > 1
        assert ins._no_farther(np.asarray([f for f, _ in new]), np.asarray([p for _, p in new]),
                               np.asarray([f for f, _ in faces_before - faces_after]).reshape(-1, 3),
                               np.asarray([p for _, p in faces_before - faces_after]).reshape(-1, 2))
        cx.check()
    assert kept > 0 and ins.stats["mixed_inserted"] == kept
    assert 0 < on_interface == ins.stats["mixed_on_interface"]
    m1 = cx.to_mesh()
    assert Q.quality(m1)["non_manifold_patch_edges"] == 0
    assert manifold_defects(m1.points, m1.tets, m1.tet_labels) == {"non_manifold_edges": 0, "non_fan_vertices": 0}
    assert _label_pieces(m1) == pieces
    for label, vol in Q.volume_by_label(m1).items():
        assert abs(vol - volumes[label]) <= I.MIXED_VOLUME_BUDGET * volumes[label] + 1e-12
    assert np.all(Q.signed_volumes(m1.points, m1.tets) > 0)


def test_mixed_insertion_needs_an_oracle_and_takes_back_what_fails(monkeypatch):
    ph, crit, cx = _refined_three_junction()
    tri, lab = cx.triangulation, cx.tet_labels
    ids, q = I.labelled_quality(cx)
    rows = [int(r) for r in ids[np.argsort(q)] if (lab[tri.tet_neighbors[r]] != lab[r]).any()][:20]
    state = _state(cx)
    assert not any(I.Inserter(cx).try_mixed(r, 25.0) for r in rows)  # nothing to judge the faces by
    # every insertion made is taken back when its new faces are farther from the interfaces
    monkeypatch.setattr(I.Inserter, "_no_farther", lambda self, *args: False)
    ins = I.Inserter(cx, oracle=ph, criteria=crit)
    assert not any(ins.try_mixed(r, 25.0) for r in rows if I._row_of(tri, tri.tet_vertices[r]) >= 0)
    assert ins.stats["mixed_refused_distance"] > 0 and ins.stats["reverted"] == ins.stats["mixed_refused_distance"]
    assert _state(cx) == state
    cx.check()
