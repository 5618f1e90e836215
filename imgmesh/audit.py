"""Which elements of a mesh break the refinement criteria, and why (:func:`audit`).

Refinement stops when every restricted facet and every labelled tet meets the criteria, but
it has a floor (``min_size``: elements whose Delaunay ball is smaller are not refined), it may
be stopped (``time_limit``, ``max_vertices``), and the passes after it change elements: the
volume relabelling and the manifold repair make interface faces that were not restricted
facets, and the optimizers move vertices and change weights. :func:`imgmesh.mesh` audits the
refined complex and the final mesh with the same function and reports both in
``mesh.info["criteria_exceptions"]``, so that a user sees every exception with its cause
instead of trusting that "the criteria hold".

Measures, for interface triangles: the smallest angle (``facet_angle``) and the circumradius
(``facet_size``: a lower bound of the surface Delaunay ball's radius, which refinement bounds,
so a triangle over it certainly breaks the criterion); for labelled tets: the circumradius
(``cell_size``) and the radius-edge ratio. ``facet_distance`` is defined by the surface
Delaunay ball of a restricted facet, which only refinement knows: it is not audited (every
restricted facet meets it when refinement completes). A value counts as an exception when it
exceeds its bound by more than ``TOLERANCE`` (relative). No oracle call: the audit costs a few
vectorised passes over the elements.
"""
from __future__ import annotations

import numpy as np

from .criteria import Criteria
from . import _geometry
from .geometry import circumspheres_into

__all__ = ["audit", "element_figures", "TOLERANCE"]

# Relative slack before a value counts as breaking its bound (floating-point noise of the
# criteria's own evaluation).
TOLERANCE = 1e-3


def _triangle_figures(points: np.ndarray, faces: np.ndarray):
    """Circumcentres (F, 3), circumradii (F,) and smallest angles (degrees, (F,)) of
    triangles, in one compiled pass (:func:`imgmesh._geometry.triangle_figures`); degenerate
    ones get NaN (or infinite) centres and a 0 angle."""
    n = len(faces)
    centres, radius, angle = np.empty((n, 3)), np.empty(n), np.empty(n)
    if n:
        _geometry.triangle_figures(np.ascontiguousarray(points, dtype=np.float64),
                                   np.ascontiguousarray(faces, dtype=np.int64), centres, radius, angle)
    return centres, radius, angle


def _entry(values: np.ndarray, bounds: np.ndarray, floor: np.ndarray) -> dict:
    """Exceptions among ``values`` > ``bounds`` (relative TOLERANCE): count, worst ratio,
    and how many are at the refinement floor."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = values / bounds
    bad = np.isfinite(ratio) & (ratio > 1.0 + TOLERANCE)
    return {"exceptions": int(bad.sum()),
            "at_min_size": int((bad & floor).sum()),
            "worst_ratio": float(ratio[bad].max()) if bad.any() else None}


def element_figures(points, tets, tet_labels, faces, face_patches, criteria: Criteria, *, tet_rows=None,
                    face_rows=None) -> dict:
    """What the criteria measure on each element, as ratios to their bounds.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (T, 4) int array
        Every tet given is measured (the caller leaves out tets labelled 0).
    tet_labels : (T,) int array
    faces : (F, 3) int array
        Interface triangles.
    face_patches : (F, 2) int array
        The two labels on either side of each face.
    criteria : Criteria
    tet_rows : (K,) int array, optional
        Measure only the tets ``tets[tet_rows]`` (labels ``tet_labels[tet_rows]``), in one
        compiled pass (:func:`imgmesh._geometry.tet_shapes`) that also gives their ``volume``
        (signed) and ``angle`` (smallest dihedral angle, degrees; 0 for a flat tet).
    face_rows : (L,) int array, optional
        Measure only the faces ``faces[face_rows]``.

    Returns
    -------
    dict of arrays
        ``facet_size`` (F,) circumradius over the facet_size bound (the smaller of the two
        sides'), ``facet_angle`` (F,) smallest angle in degrees (0 for a degenerate triangle),
        ``facet_radius`` (F,) circumradius; ``cell_size`` (T,) circumradius over the cell_size
        bound, ``cell_radius_edge_ratio`` (T,) radius-edge ratio over its bound (0 when
        unbounded), ``cell_radius`` (T,) circumradius; with ``tet_rows``, ``volume`` and
        ``angle`` (T,) too. ``F`` and ``T`` are the faces and tets measured.
    """
    points = np.asarray(points, np.float64)
    tets = np.asarray(tets, np.int64).reshape(-1, 4)
    labels = np.asarray(tet_labels, np.int64).reshape(-1)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    pairs = np.asarray(face_patches, np.int64).reshape(-1, 2)
    if face_rows is not None:
        faces, pairs = faces[face_rows], pairs[face_rows]
    centres, radius, angle = _triangle_figures(points, faces)
    if len(faces):
        size_bound = np.minimum(criteria.facet_size.evaluate_sides(centres, pairs[:, 0]),
                                criteria.facet_size.evaluate_sides(centres, pairs[:, 1]))
    else:
        size_bound = np.zeros(0)
    out = {"facet_radius": radius, "facet_angle": angle}
    with np.errstate(divide="ignore", invalid="ignore"):
        out["facet_size"] = radius / size_bound
    if tet_rows is None:
        n = len(tets)
        cc, r2, me2 = np.empty((n, 3)), np.empty(n), np.empty(n)
        if n:
            circumspheres_into(np.ascontiguousarray(tets, dtype=np.int32), points, np.arange(n, dtype=np.int64),
                               cc, r2, me2)  # one compiled pass
    else:
        rows = np.ascontiguousarray(tet_rows, dtype=np.int64)
        n = len(rows)
        cc, r2, me2, volume, angle = np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        if n:
            _geometry.tet_shapes(np.ascontiguousarray(points), np.ascontiguousarray(tets), rows, cc, r2, me2,
                                 volume, angle)
        out["volume"], out["angle"] = volume, angle
        labels = labels[rows]
    rc = np.sqrt(r2)
    out["cell_radius"] = rc
    with np.errstate(divide="ignore", invalid="ignore"):
        out["cell_size"] = rc / criteria.cell_size.evaluate(cc, labels) if n else np.zeros(0)
        if np.isfinite(criteria.cell_radius_edge_ratio):
            out["cell_radius_edge_ratio"] = np.sqrt(r2 / me2) / criteria.cell_radius_edge_ratio
        else:
            out["cell_radius_edge_ratio"] = np.zeros(n)
    return out


def audit(points, tets, tet_labels, faces, face_patches, criteria: Criteria) -> dict:
    """Elements that break ``criteria``.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (T, 4) int array
    tet_labels : (T,) int array
        Tets labelled 0 are not audited.
    faces : (F, 3) int array
        Interface triangles.
    face_patches : (F, 2) int array
        The two labels on either side of each face.
    criteria : Criteria

    Returns
    -------
    dict
        One entry per audited criterion (``facet_angle``, ``facet_size``, ``cell_size``,
        ``cell_radius_edge_ratio``): ``exceptions`` (count), ``at_min_size`` (of those,
        elements whose circumradius is at most ``min_size``: refinement's floor forbids
        refining them), ``worst_ratio`` (value over bound; for ``facet_angle`` bound over
        value). Plus ``faces`` and ``tets`` (how many were audited).
    """
    tets = np.asarray(tets, np.int64).reshape(-1, 4)
    labels = np.asarray(tet_labels, np.int64).reshape(-1)
    keep = labels != 0
    tets, labels = tets[keep], labels[keep]
    floor = criteria.min_size * (1.0 + TOLERANCE)
    fig = element_figures(points, tets, labels, faces, face_patches, criteria)
    n_faces = len(fig["facet_angle"])
    out: dict = {"faces": int(n_faces), "tets": int(len(tets))}
    at_floor = fig["facet_radius"] <= floor
    out["facet_size"] = _entry(fig["facet_size"], np.ones(n_faces), at_floor)
    if criteria.facet_angle > 0:
        angle = fig["facet_angle"]
        with np.errstate(divide="ignore"):
            inverse = np.where(angle > 0, criteria.facet_angle / angle, np.inf)
        entry = _entry(inverse, np.ones(n_faces), at_floor)
        # an angle of 0 (a degenerate triangle) is an exception too
        zero = angle <= 0
        entry["exceptions"] += int(zero.sum())
        entry["at_min_size"] += int((zero & at_floor).sum())
        out["facet_angle"] = entry
    else:
        out["facet_angle"] = {"exceptions": 0, "at_min_size": 0, "worst_ratio": None}
    if len(tets):
        cell_floor = fig["cell_radius"] <= floor
        ones = np.ones(len(tets))
        out["cell_size"] = _entry(fig["cell_size"], ones, cell_floor)
        if np.isfinite(criteria.cell_radius_edge_ratio):
            out["cell_radius_edge_ratio"] = _entry(fig["cell_radius_edge_ratio"], ones, cell_floor)
        else:
            out["cell_radius_edge_ratio"] = {"exceptions": 0, "at_min_size": 0, "worst_ratio": None}
    else:
        for key in ("cell_size", "cell_radius_edge_ratio"):
            out[key] = {"exceptions": 0, "at_min_size": 0, "worst_ratio": None}
    return out
