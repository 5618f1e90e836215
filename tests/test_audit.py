"""The criteria audit (imgmesh.audit): exceptions counted against exact figures."""
from __future__ import annotations

import math

import numpy as np
import pytest

import imgmesh
from imgmesh.audit import audit
from imgmesh.criteria import Criteria
from oracles import phantoms


def _criteria(**kw):
    base = dict(facet_angle=30.0, facet_size=1.0, facet_distance=1.0, cell_radius_edge_ratio=2.0,
                cell_size=1.0, min_size=0.01)
    base.update(kw)
    return Criteria.build(**base)


def test_a_regular_tet_and_its_faces():
    # regular tet of edge 2 sqrt(2): circumradius sqrt(3) = 1.732, radius-edge sqrt(6)/4 = 0.612,
    # faces equilateral (60 degrees), face circumradius 2 sqrt(2) / sqrt(3) = 1.633
    p = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    tets = np.array([[0, 1, 2, 3]])
    faces = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    pairs = np.tile([0, 1], (4, 1))
    out = audit(p, tets, [1], faces, pairs, _criteria(cell_size=1.7, facet_size=1.7))
    assert out["cell_size"]["exceptions"] == 1
    assert out["cell_size"]["worst_ratio"] == pytest.approx(math.sqrt(3) / 1.7)
    assert out["cell_radius_edge_ratio"]["exceptions"] == 0
    assert out["facet_size"]["exceptions"] == 0  # 1.633 < 1.7
    assert out["facet_angle"]["exceptions"] == 0
    out = audit(p, tets, [1], faces, pairs, _criteria(cell_size=1.8, facet_size=1.6, cell_radius_edge_ratio=2.0))
    assert out["cell_size"]["exceptions"] == 0
    assert out["facet_size"]["exceptions"] == 4
    assert out["facet_size"]["worst_ratio"] == pytest.approx(2 * math.sqrt(2) / math.sqrt(3) / 1.6)
    # label 0 is not audited; min_size marks the floor
    assert audit(p, tets, [0], faces, pairs, _criteria())["tets"] == 0
    out = audit(p, tets, [1], faces, pairs, _criteria(cell_size=1.0, min_size=1.8))
    assert out["cell_size"]["at_min_size"] == 1


def test_a_thin_triangle_breaks_facet_angle():
    # angles 90, 80, 10 degrees (rounded to exact values by the construction)
    p = np.array([[0, 0, 0], [1, 0, 0], [0, math.tan(math.radians(80)), 0], [0, 0, 1]], float)
    faces = np.array([[0, 1, 2]])
    out = audit(p, np.zeros((0, 4), int), np.zeros(0, int), faces, [[0, 1]], _criteria(facet_size=100.0))
    assert out["facet_angle"]["exceptions"] == 1
    assert out["facet_angle"]["worst_ratio"] == pytest.approx(30.0 / 10.0)


def test_mesh_reports_exceptions_and_refinement_alone_has_none():
    image = phantoms.nested_spheres(radii=(6.0, 12.0, 18.0)).rasterize(1.5)
    m = imgmesh.mesh(image, facet_size=5.0, facet_distance=1.0, cell_size=5.0, facet_angle=25,
                     labeling="circumcenter", optimize=())
    report = m.info["criteria_exceptions"]
    assert report["audited"]["tets"] == m.n_tets
    for key in ("facet_angle", "facet_size", "cell_size", "cell_radius_edge_ratio"):
        entry = report[key]
        assert entry["exceptions"] == sum(entry["causes"].values())
    # circumcentre labels after a completed refinement: only the manifold repair can make exceptions
    if m.info["passes"]["repair"]["relabelled_tets"] == 0:
        assert all(report[k]["exceptions"] == 0 for k in ("facet_angle", "facet_size", "cell_size",
                                                          "cell_radius_edge_ratio"))
    # independently: the audit of the written arrays agrees with the report
    crit = _criteria(facet_angle=25.0, facet_size=5.0, cell_size=5.0, cell_radius_edge_ratio=3.0,
                     min_size=m.info["criteria"]["min_size"])
    again = audit(m.points, m.tets, m.tet_labels, m.faces, m.face_patches, crit)
    for key in ("facet_angle", "facet_size", "cell_size", "cell_radius_edge_ratio"):
        assert again[key]["exceptions"] == report[key]["exceptions"]


def _triangle_figures_reference(points, faces):
    """Plain-numpy circumcentres, circumradii and smallest angles (degrees) of triangles."""
    a, b, c = (points[faces[:, k]] for k in range(3))
    u, w = b - a, c - a
    n = np.cross(u, w)
    n2 = np.einsum("ij,ij->i", n, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        centres = a + (np.einsum("ij,ij->i", u, u)[:, None] * np.cross(w, n)
                       + np.einsum("ij,ij->i", w, w)[:, None] * np.cross(n, u)) / (2.0 * n2[:, None])
        radius = np.linalg.norm(centres - a, axis=1)
        edges = np.sort(np.stack([np.linalg.norm(u, axis=1), np.linalg.norm(w, axis=1),
                                  np.linalg.norm(c - b, axis=1)], axis=1), axis=1)
        sin_min = np.clip(np.sqrt(n2) / (edges[:, 1] * edges[:, 2]), 0.0, 1.0)
    return centres, radius, np.degrees(np.arcsin(np.nan_to_num(sin_min)))


def test_triangle_figures_kernel_matches_the_numpy_reference():
    from imgmesh import _geometry

    rng = np.random.default_rng(7)
    points = rng.normal(size=(60, 3))
    points[50:] = points[40:50] * 1.0  # coincident corners: degenerate triangles
    faces = rng.integers(0, 60, size=(400, 3))
    faces[:5] = [[1, 1, 2], [3, 3, 3], [40, 50, 4], [5, 6, 7], [8, 9, 10]]
    points[7] = 0.5 * (points[5] + points[6])  # collinear
    n = len(faces)
    centres, radius, angle = np.empty((n, 3)), np.empty(n), np.empty(n)
    _geometry.triangle_figures(points, faces, centres, radius, angle)
    rc, rr, ra = _triangle_figures_reference(points, faces)
    fine = np.isfinite(rr) & (rr < 1e6)
    assert fine.sum() > 350
    np.testing.assert_allclose(centres[fine], rc[fine], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(radius[fine], rr[fine], rtol=1e-9)
    np.testing.assert_allclose(angle, ra, rtol=1e-9, atol=1e-9)
    assert angle[0] == 0.0 and angle[1] == 0.0 and angle[2] == 0.0 and angle[3] < 1e-6
    assert not np.isfinite(radius[1])


def test_rows_touching_matches_numpy():
    from imgmesh._topology import rows_touching

    rng = np.random.default_rng(3)
    for k in (3, 4):
        rows = rng.integers(0, 200, size=(500, k))
        mark = rng.random(200) < 0.05
        np.testing.assert_array_equal(rows_touching(rows, mark), np.flatnonzero(mark[rows].any(axis=1)))
    assert len(rows_touching(np.zeros((0, 3), np.int64), np.zeros(4, np.bool_))) == 0


def _tet_shapes_reference(points, tets):
    """Plain numpy: circumcentres and squared radii (solving the 3x3 systems), squared shortest
    edges, signed volumes and smallest dihedral angles (the angles between face normals)."""
    p = points[tets]
    e = p[:, 1:] - p[:, :1]
    rhs = 0.5 * (e ** 2).sum(axis=2)
    det = np.linalg.det(e)
    flat = det == 0.0
    sol = np.full((len(tets), 3), np.nan)
    sol[~flat] = np.linalg.solve(e[~flat], rhs[~flat][..., None])[..., 0]
    r2 = np.where(flat, np.inf, (sol ** 2).sum(axis=1))
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    me2 = np.min([((p[:, i] - p[:, j]) ** 2).sum(axis=1) for i, j in pairs], axis=0)
    angles = []
    for i, j in pairs:  # the edge ij, between the faces opposite the two other corners
        k, m = [c for c in range(4) if c not in (i, j)]
        edge = p[:, j] - p[:, i]
        n1 = np.cross(edge, p[:, k] - p[:, i])
        n2 = np.cross(edge, p[:, m] - p[:, i])
        den = np.linalg.norm(n1, axis=1) * np.linalg.norm(n2, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.where(den > 0, (n1 * n2).sum(axis=1) / den, 1.0)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return p[:, 0] + sol, r2, me2, det / 6.0, np.min(angles, axis=0)


def test_tet_shapes_kernel_matches_the_numpy_reference():
    """imgmesh._geometry.tet_shapes (the volume fit's one pass) against plain numpy on random
    tets of both orientations, a flat one and one with coincident corners; the same
    circumspheres and volumes as the kernels they share arithmetic with, bit for bit."""
    from imgmesh import _geometry
    from imgmesh.optimize.perturbation import min_dihedral_of

    rng = np.random.default_rng(11)
    points = rng.normal(size=(80, 3))
    tets = np.array([rng.choice(80, 4, replace=False) for _ in range(500)], np.int64)
    points[79] = (points[0] + points[1] + points[2]) / 3.0  # on the plane of 0, 1, 2 (nearly flat)
    points[78] = points[3]  # coincident with 3
    tets[:3] = [[0, 1, 2, 79], [3, 78, 5, 6], [0, 1, 2, 3]]
    rows = np.r_[np.arange(500), [0, 2, 499]].astype(np.int64)
    k = len(rows)
    cc, r2, me2, vol, ang = np.empty((k, 3)), np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    _geometry.tet_shapes(points, tets, rows, cc, r2, me2, vol, ang)
    rc, rr2, rme2, rvol, rang = (a[rows] for a in _tet_shapes_reference(points, tets))
    fine = np.isfinite(rr2) & np.isfinite(r2) & (rr2 < 1e6)  # (the nearly flat one is left out)
    assert fine.sum() > 480 and (rvol > 0).any() and (rvol < 0).any()
    assert np.isnan(cc[1]).all() and r2[1] == np.inf
    np.testing.assert_allclose(cc[fine], rc[fine], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(r2[fine], rr2[fine], rtol=1e-7)
    np.testing.assert_allclose(me2, rme2, rtol=1e-12)
    np.testing.assert_allclose(vol, rvol, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(ang, rang, atol=1e-6)
    assert ang[1] == 0.0  # coincident corners
    np.testing.assert_allclose(ang, min_dihedral_of(points, tets, rows), atol=1e-9)
    # bit for bit: circumspheres as imgmesh.geometry's kernel, volumes as signed_volumes
    from imgmesh.geometry import circumspheres_into, signed_volumes

    gc, g2, gm = np.empty((500, 3)), np.empty(500), np.empty(500)
    circumspheres_into(tets.astype(np.int32), points, np.arange(500, dtype=np.int64), gc, g2, gm)
    np.testing.assert_array_equal(cc, gc[rows])
    np.testing.assert_array_equal(r2, g2[rows])
    np.testing.assert_array_equal(me2, gm[rows])
    np.testing.assert_array_equal(vol, signed_volumes(points, tets[rows]))
