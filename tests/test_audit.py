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
