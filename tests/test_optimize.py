"""Sliver exudation (imgmesh.optimize): kernels against references, and the labelled complex
kept exactly."""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

import imgmesh
from imgmesh.optimize import _kernels as K
from imgmesh.errors import MeshingError
from imgmesh.delaunay import Triangulation
from imgmesh.optimize.exudation import Exuder
from oracles import LabeledImage, phantoms

Q = importlib.import_module("imgmesh.metrics")


def test_min_dihedral_kernel_matches_quality():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(60, 3))
    tets = np.array([rng.choice(60, 4, replace=False) for _ in range(200)])
    want = Q.dihedral_angles(points, tets).min(axis=1)
    got = np.array([K.min_dihedral(points, *t) for t in tets])
    np.testing.assert_allclose(got, want, atol=1e-9)


def _labelled_triangulation(seed, n=300):
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 10, (n, 3))
    tri = Triangulation.from_points(points)
    tv = tri.tet_vertices
    lab = np.zeros(tv.shape[0], np.int64)
    finite = tri.tet_alive & (tv >= 0).all(axis=1)
    centroids = points[np.where(finite[:, None], tv, 0)].mean(axis=1)
    lab[finite] = 1 + (centroids[finite, 0] > 5) + (centroids[finite, 1] > 6)
    return tri, lab


def test_plans_equal_the_exact_triangulation_after_the_weight_change():
    """The predicted star (kernel, floating point) against the star the exact triangulation
    builds for the same weight; and every accepted plan keeps the interface faces."""
    checked = 0
    for seed in range(3):
        tri, lab = _labelled_triangulation(seed)
        ex = Exuder(tri, lab, np.zeros(tri.n_vertices, bool))
        for v in range(0, tri.n_vertices, 7):
            star = tri.incident_tets(v)
            if (tri.tet_vertices[star] < 0).any():
                continue
            quads = tri.tet_vertices[star].astype(np.int64)
            others = np.setdiff1d(np.unique(quads), [v])
            w = 0.2 * ((tri.points[others] - tri.points[v]) ** 2).sum(axis=1).min()
            plan = ex._evaluate(v, w, star)
            if plan is None:
                continue
            exact = Triangulation.from_points(tri.points.copy())
            exact.set_weight(v, w)
            want = sorted(tuple(sorted(q)) for q in exact.tet_vertices[exact.incident_tets(v)].tolist())
            got = sorted(tuple(sorted(q)) for q in plan["new_quads"].tolist())
            assert got == want
            # interface faces inside the region are unchanged: the same set before and after
            old = _interfaces(plan["quads"], lab[plan["ids"]])
            new = _interfaces(plan["new_quads"], plan["new_lab"])
            assert old == new
            checked += 1
    assert checked > 30


def _interfaces(quads, labels):
    faces = {}
    for q, lab in zip(quads.tolist(), labels.tolist()):
        for i in range(4):
            f = tuple(sorted(q[:i] + q[i + 1:]))
            faces.setdefault(f, []).append(lab)
    return {(f, tuple(sorted(ls))) for f, ls in faces.items() if len(ls) == 2 and ls[0] != ls[1]}


@pytest.fixture(scope="module")
def junction_meshes():
    image = LabeledImage.from_file(Path(__file__).resolve().parents[1] / "sample_volumes"
                                   / "phantom_three_junction_1mm.nii.gz")
    # without the volume fit, which moves interface vertices after the optimizers
    return {opt: imgmesh.mesh(image, optimize=opt, fit_volumes=False) for opt in ((), ("exude",))}


def test_exudation_keeps_the_labelled_complex_and_removes_slivers(junction_meshes):
    plain, exuded = junction_meshes[()], junction_meshes[("exude",)]
    np.testing.assert_array_equal(plain.points, exuded.points)
    # the same interface faces with the same pairs, so every region is the same polyhedron
    key = lambda m: sorted(zip(map(tuple, np.sort(m.faces, axis=1).tolist()), map(tuple, m.face_patches.tolist())))  # noqa: E731
    assert key(plain) == key(exuded)
    np.testing.assert_array_equal(plain.vertex_dim, exuded.vertex_dim)
    for lab, vol in Q.volume_by_label(plain).items():
        assert Q.volume_by_label(exuded)[lab] == pytest.approx(vol, rel=1e-12)
    assert np.all(Q.signed_volumes(exuded.points, exuded.tets) > 0)
    assert Q.faces_in_more_than_two_tets(exuded.tets) == 0
    assert Q.quality(exuded)["non_manifold_patch_edges"] == 0
    before = Q.dihedral_angles(plain.points, plain.tets).min(axis=1)
    after = Q.dihedral_angles(exuded.points, exuded.tets).min(axis=1)
    assert after.min() >= before.min()
    assert (after < 10).sum() < 0.7 * (before < 10).sum()
    info = exuded.info["exudation"]
    assert info["weights_changed"] > 0 and info["slivers_after"] == int((after < 10).sum())
    assert plain.info["exudation"] is None


def test_optimize_options():
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    with pytest.raises(MeshingError, match="polish"):
        imgmesh.mesh(ph, optimize=("exude", "polish"))
    seen = []
    m = imgmesh.mesh(ph, optimize="exude", facet_size=3.0, cell_size=3.0, progress=seen.append)
    ex = m.info["exudation"]
    assert ex is m.info["passes"]["exude"] and list(m.info["passes"]) == ["refine", "relabel", "repair", "exude"]
    # every vertex of a tet under the bound is tried in the first pass; some weights change
    assert ex["slivers_before"] > 0 and ex["vertices_tried"] >= 4
    assert 0 < ex["weights_changed"] <= ex["vertices_tried"] and ex["complete"] and m.info["complete"]
    passes = [info for info in seen if info["stage"] == "exude" and "slivers" in info]
    assert len(passes) == ex["iterations"]
    assert passes[-1]["slivers"] == ex["slivers_after"]
    # options per optimizer, checked before any work
    with pytest.raises(MeshingError, match="unknown option"):
        imgmesh.mesh(ph, optimize={"exude": {"sliver_angle": 5}})
    with pytest.raises(MeshingError, match="time_limit"):
        imgmesh.mesh(ph, optimize={"exude": {"time_limit": 0}})
    with pytest.raises(MeshingError, match="twice"):
        imgmesh.mesh(ph, optimize=("exude", "exude"))
    # the default pipeline: perturbation, sliver-driven insertion, then exudation
    d = imgmesh.mesh(ph, facet_size=3.0, cell_size=3.0)
    assert list(d.info["passes"]) == ["refine", "relabel", "repair", "perturb", "insert", "exude"]
    assert d.info["criteria"]["optimize"] == ["perturb", "insert", "exude"]
    none = imgmesh.mesh(ph, facet_size=3.0, cell_size=3.0, optimize=())
    assert list(none.info["passes"]) == ["refine", "relabel", "repair"] and none.info["exudation"] is None


class _FakeClock:
    """A clock that advances one second at every reading, shared by the driver and the exuder,
    so that time limits are tested without depending on the machine's speed."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        self.now += 1.0
        return self.now


def _with_fake_clock(monkeypatch):
    import imgmesh.api
    import imgmesh.optimize.exudation

    clock = _FakeClock()
    monkeypatch.setattr(imgmesh.api, "time", clock)
    monkeypatch.setattr(imgmesh.optimize.exudation, "time", clock)
    return clock


def test_the_exuder_stops_within_the_time_left(monkeypatch):
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    crit = dict(facet_size=3.0, cell_size=3.0)
    full = imgmesh.mesh(ph, optimize="exude", **crit)
    tried = full.info["exudation"]["vertices_tried"]
    assert tried > 60
    _with_fake_clock(monkeypatch)
    # refinement's own clock is the real one (it gets the fake seconds left: plenty); the
    # exuder reads the fake clock once per vertex and gets what is left of the limit
    limit = float(tried // 2)
    cut = imgmesh.mesh(ph, optimize="exude", time_limit=limit, **crit)
    ex = cut.info["exudation"]
    assert not ex["complete"] and "time limit" in ex["stop_reason"]
    assert not cut.info["complete"] and "exude: time limit" in cut.info["stop_reason"]
    assert cut.info["passes"]["refine"]["complete"]
    assert 0 < ex["vertices_tried"] <= limit < tried
    # the same vertices get the same weights as in the full run, up to where it stopped: the
    # labelled complex is valid and its regions are those of the run without exudation
    plain = imgmesh.mesh(ph, optimize=(), **crit)
    for lab, vol in Q.volume_by_label(plain).items():
        assert Q.volume_by_label(cut)[lab] == pytest.approx(vol, rel=1e-12)
    assert np.all(Q.signed_volumes(cut.points, cut.tets) > 0)
    # its own limit, lower than what is left, wins
    own = imgmesh.mesh(ph, optimize={"exude": {"time_limit": 10.0}}, time_limit=limit, **crit)
    assert 0 < own.info["exudation"]["vertices_tried"] <= 10 and not own.info["complete"]


def test_an_optimizer_with_no_time_left_is_skipped(monkeypatch):
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    _with_fake_clock(monkeypatch)
    m = imgmesh.mesh(ph, optimize="exude", facet_size=3.0, cell_size=3.0, time_limit=3.0)
    assert m.info["exudation"]["skipped"] and not m.info["complete"]
    assert "before exude started" in m.info["stop_reason"]
    assert len(m.tets) > 0 and np.all(Q.signed_volumes(m.points, m.tets) > 0)


# ------------------------------------------------------------------------------ perturbation


@pytest.fixture(scope="module")
def perturbed():
    ph = phantoms.three_junction()
    crit = dict(facet_size=3.0, facet_distance=0.3, cell_size=4.0)
    return ph, {opt: imgmesh.mesh(ph, optimize=opt, **crit) for opt in ((), ("perturb",), ("perturb", "exude"))}


def test_perturbation_removes_slivers_and_keeps_the_partition(perturbed):
    ph, meshes = perturbed
    plain, pert, both = meshes[()], meshes[("perturb",)], meshes[("perturb", "exude")]
    q = {k: Q.dihedral_angles(m.points, m.tets).min(axis=1) for k, m in meshes.items()}
    info = pert.info["passes"]["perturb"]
    assert info["complete"] and info["moves_kept"] > 0 and info["slivers_after"] < info["slivers_before"]
    # no optimizer lowers the smallest angle; the pair removes every tet under 5 degrees here
    assert q[("perturb",)].min() > q[()].min() and q[("perturb", "exude")].min() >= q[("perturb",)].min()
    assert (q[("perturb",)] < 10).sum() < 0.5 * (q[()] < 10).sum()
    assert q[("perturb", "exude")].min() > 5.0
    exact = ph.exact_volumes()
    for m in (pert, both):
        assert np.all(Q.signed_volumes(m.points, m.tets) > 0)
        assert Q.faces_in_more_than_two_tets(m.tets) == 0
        assert Q.quality(m)["non_manifold_patch_edges"] == 0
        from imgmesh.topology import manifold_defects

        assert manifold_defects(m.points, m.tets, m.tet_labels) == {"non_manifold_edges": 0, "non_fan_vertices": 0}
        # the same patches with the same topology, volumes within 0.2% of the refined mesh's
        assert sorted(set(map(tuple, m.face_patches.tolist()))) == sorted(set(map(tuple, plain.face_patches.tolist())))
        for pair in set(map(tuple, plain.face_patches.tolist())):
            assert Q.surface_betti(m.patch(*pair)) == Q.surface_betti(plain.patch(*pair)), pair
        for lab, vol in Q.volume_by_label(plain).items():
            assert Q.volume_by_label(m)[lab] == pytest.approx(vol, rel=2e-3)
            assert Q.volume_by_label(m)[lab] == pytest.approx(exact[lab], rel=0.03)
        # vertices keep their dimension; corners never move
        np.testing.assert_array_equal(m.vertex_dim, plain.vertex_dim)
        moved = np.flatnonzero((m.points != plain.points).any(axis=1))
        assert len(moved) > 0 and set(np.unique(plain.vertex_dim[moved]).tolist()) <= {1, 2, 3}


def _junction_distance(points, radius=20.0, cut=4.0):
    """Distance to the three-junction phantom's junction circle (radius sqrt(R^2 - h^2) in z = h)."""
    rho = np.hypot(points[:, 0], points[:, 1])
    return np.hypot(rho - np.sqrt(radius**2 - cut**2), points[:, 2] - cut)


def test_perturbed_junction_vertices_stay_near_the_junction(perturbed):
    _, meshes = perturbed
    plain = meshes[()]
    junction = np.flatnonzero(plain.vertex_dim == 1)
    assert len(junction) > 20
    facet_distance = 0.3
    before = _junction_distance(plain.points[junction])
    for opt in (("perturb",), ("perturb", "exude")):
        after = _junction_distance(meshes[opt].points[junction])
        assert np.all(after <= np.maximum(before, facet_distance) + 1e-9), opt


def test_perturbed_surface_vertices_stay_on_their_interface(perturbed):
    ph, meshes = perturbed
    plain, pert = meshes[()], meshes[("perturb",)]
    moved = np.flatnonzero((pert.points != plain.points).any(axis=1) & (pert.vertex_dim == 2))
    assert len(moved) > 10
    # the bisection stops within relative_error * resolution; the analytic distance says where
    tol = 1e-3 * ph.resolution
    before = ph.distance_to_interface(plain.points[moved])
    after = ph.distance_to_interface(pert.points[moved])
    assert np.all(after <= np.maximum(2 * tol, before + tol))


def _check_own_time_limit(monkeypatch, ph, crit, name, module):
    """Optimizer ``name`` (its clock in ``module``) with its own time_limit of 5 fake seconds
    (one per vertex): stopped, saying why, after at most 5 vertices, with a valid mesh."""
    clock = _with_fake_clock(monkeypatch)
    monkeypatch.setattr(importlib.import_module(module), "time", clock)
    cut = imgmesh.mesh(ph, optimize={name: {"time_limit": 5.0}}, **crit)
    info = cut.info["passes"][name]
    assert not info["complete"] and "time limit" in info["stop_reason"] and info["vertices_tried"] <= 5
    assert np.all(Q.signed_volumes(cut.points, cut.tets) > 0)


def test_perturbation_seed_and_time_limit(monkeypatch):
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    crit = dict(facet_size=3.0, cell_size=3.0)
    a = imgmesh.mesh(ph, optimize={"perturb": {"seed": 1}}, **crit)
    b = imgmesh.mesh(ph, optimize={"perturb": {"seed": 1}}, **crit)
    c = imgmesh.mesh(ph, optimize={"perturb": {"seed": 2}}, **crit)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.tets, b.tets)
    assert not np.array_equal(a.points, c.points)  # the random directions differ
    _check_own_time_limit(monkeypatch, ph, crit, "perturb", "imgmesh.optimize.perturbation")


def test_perturbation_survives_moves_that_cannot_be_tracked(monkeypatch):
    """A vertex whose star is degenerate for removal cannot be relocated (``relocate`` returns
    None, nothing changed): the vertex is left where it is, and the moves that were made are
    undone exactly (``undo_relocate``, which needs no removal) when they fail a check."""
    from imgmesh.delaunay import Triangulation
    from imgmesh.topology import manifold_defects

    real = Triangulation.relocate
    calls = {"n": 0}

    def relocate(self, vertex, new_point):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            return None  # as remove_vertex does on a degenerate star: nothing changed
        return real(self, vertex, new_point)

    monkeypatch.setattr(Triangulation, "relocate", relocate)
    ph = phantoms.three_junction()
    crit = dict(facet_size=3.0, facet_distance=0.3, cell_size=4.0)
    m = imgmesh.mesh(ph, optimize=("perturb",), **crit)
    info = m.info["passes"]["perturb"]
    assert calls["n"] >= 3 and info["moves_kept"] > 0 and info["reverted"] > 0
    monkeypatch.setattr(Triangulation, "relocate", real)
    plain = imgmesh.mesh(ph, optimize=(), **crit)
    assert np.all(Q.signed_volumes(m.points, m.tets) > 0)
    assert Q.quality(m)["non_manifold_patch_edges"] == 0
    assert manifold_defects(m.points, m.tets, m.tet_labels) == {"non_manifold_edges": 0, "non_fan_vertices": 0}
    for pair in set(map(tuple, plain.face_patches.tolist())):
        assert Q.surface_betti(m.patch(*pair)) == Q.surface_betti(plain.patch(*pair)), pair
    for lab, vol in Q.volume_by_label(plain).items():
        assert Q.volume_by_label(m)[lab] == pytest.approx(vol, rel=2e-3)


# ------------------------------------------------------------------------------------ odt


@pytest.fixture(scope="module")
def smoothed():
    ph = phantoms.three_junction()
    crit = dict(facet_size=3.0, facet_distance=0.3, cell_size=4.0)
    one = {"odt": {"max_iterations": 1}}
    return {name: imgmesh.mesh(ph, optimize=opt, **crit)
            for name, opt in (("plain", ()), ("odt", one), ("odt+perturb", {**one, "perturb": {}}),
                              ("lloyd", {"lloyd": {"max_iterations": 1}}))}


def test_voronoi_centroid_matches_scipy():
    """The centroid and volume of each bounded Voronoi cell, from the star's circumcentres,
    against the convex hull of scipy's Voronoi vertices of the same points."""
    from scipy.spatial import ConvexHull, Voronoi

    from imgmesh.optimize.smoothing import voronoi_centroid

    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 10, (200, 3))
    tri = Triangulation.from_points(pts)
    vor = Voronoi(pts)
    checked = 0
    for v in range(len(pts)):
        region = vor.regions[vor.point_region[v]]
        if -1 in region or not region:
            continue  # a hull vertex: its cell is unbounded
        centroid, volume = voronoi_centroid(tri, v)
        hull = ConvexHull(vor.vertices[region])
        c0 = hull.points[hull.vertices].mean(axis=0)
        corners = hull.points[hull.simplices]  # (F, 3, 3)
        vols = np.abs(np.einsum("ij,ij->i", corners[:, 0] - c0, np.cross(corners[:, 1] - c0, corners[:, 2] - c0))) / 6
        ref = (vols[:, None] * (corners.sum(axis=1) + c0) / 4).sum(axis=0) / vols.sum()
        assert volume == pytest.approx(vols.sum(), rel=1e-9)
        np.testing.assert_allclose(centroid, ref, rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked > 20


@pytest.mark.parametrize("name", ["odt", "lloyd"])
def test_smoothing_moves_interior_vertices_only_and_keeps_every_region(smoothed, name):
    plain, odt = smoothed["plain"], smoothed[name]
    info = odt.info["passes"][name]
    assert info["complete"] and info["moves_kept"] > 0.2 * info["interior_vertices"]
    # interface, junction and corner vertices stay exactly; interior ones move
    np.testing.assert_array_equal(odt.vertex_dim, plain.vertex_dim)
    fixed = plain.vertex_dim < 3
    np.testing.assert_array_equal(odt.points[fixed], plain.points[fixed])
    assert (odt.points[~fixed] != plain.points[~fixed]).any(axis=1).sum() > 0.2 * info["interior_vertices"]
    # the same interface triangles (by vertex), so the same regions: volumes equal up to rounding
    key = lambda m: sorted(map(tuple, np.sort(m.faces, axis=1).tolist()))
    assert key(odt) == key(plain)
    for lab, vol in Q.volume_by_label(plain).items():
        assert Q.volume_by_label(odt)[lab] == pytest.approx(vol, rel=1e-9)
    assert np.all(Q.signed_volumes(odt.points, odt.tets) > 0)
    # the smallest angle never decreases; the average shape improves
    q0 = Q.dihedral_angles(plain.points, plain.tets).min(axis=1)
    q1 = Q.dihedral_angles(odt.points, odt.tets).min(axis=1)
    assert q1.min() >= q0.min() - 1e-9
    assert q1.mean() > q0.mean() + (0.5 if name == "odt" else 0.0)
    assert info["mean_min_dihedral_after"] > info["mean_min_dihedral_before"]


def test_odt_before_perturbation_keeps_the_partition(smoothed):
    plain, both = smoothed["plain"], smoothed["odt+perturb"]
    assert list(both.info["passes"])[-2:] == ["odt", "perturb"]
    q = Q.dihedral_angles(both.points, both.tets).min(axis=1)
    assert q.min() > Q.dihedral_angles(plain.points, plain.tets).min()
    assert Q.quality(both)["non_manifold_patch_edges"] == 0
    for lab, vol in Q.volume_by_label(plain).items():
        assert Q.volume_by_label(both)[lab] == pytest.approx(vol, rel=2e-3)


def test_odt_time_limit_and_options(monkeypatch):
    ph = phantoms.nested_spheres(radii=(5.0, 10.0, 15.0))
    crit = dict(facet_size=3.0, cell_size=3.0)
    with pytest.raises(Exception, match="max_iterations"):
        imgmesh.mesh(ph, optimize={"odt": {"max_iterations": 0}}, **crit)
    _check_own_time_limit(monkeypatch, ph, crit, "odt", "imgmesh.optimize.smoothing")
    _check_own_time_limit(monkeypatch, ph, crit, "lloyd", "imgmesh.optimize.smoothing")
    with pytest.raises(Exception, match="max_iterations"):
        imgmesh.mesh(ph, optimize={"lloyd": {"max_iterations": 0}}, **crit)
