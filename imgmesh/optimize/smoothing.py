"""ODT and Lloyd smoothing: optimizer passes over the labelled complex (:func:`odt`, :func:`lloyd`).

Optimal Delaunay triangulation (Chen and Xu 2004; Alliez, Cohen-Steiner, Yvinec and Desbrun
2005, "Variational tetrahedral meshing"; seeds/000 and seeds/002; CGAL Mesh_3's ``odt``):
each interior vertex moves to the volume-weighted mean of the circumcentres of its incident
tets, the minimiser of the interpolation error of ``|x|^2`` over its star. It improves the
average shape of the tets (fewer poorly shaped ones) rather than the worst one, which is why
it runs on request before perturbation (``optimize=("odt", "perturb", "exude")``).

Lloyd smoothing (centroidal Voronoi tessellation, Du, Faber and Gunzburger 1999; seeds/000;
CGAL Mesh_3's ``lloyd``) moves each interior vertex to the centroid of its Voronoi cell
instead, the minimiser of the CVT energy over the cell: it evens out the vertex spacing.
The cell's centroid is exact (:func:`voronoi_centroid`, from the star's circumcentres).

Only interior vertices (``vertex_dim`` 3) move: interface, junction and corner vertices stay,
so every label's region, interface and volume is exactly kept. Each move is made by the exact
triangulation (:meth:`imgmesh.delaunay.Triangulation.relocate`, which flips tets around it)
and kept under the perturber's checks (:meth:`VertexMover.try_vertex`): the labels of the
changed region are those before, the smallest dihedral angle of the tets it changes does not
decrease (so the mesh's smallest angle never does), and no labelled tet exceeds its cell
criteria by more than the perturber's ``CELL_SLACK``. Otherwise the vertex goes back.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from ..complex import KIND_FAR, LabelledComplex
from ..geometry import circumspheres_into, signed_volumes, triangle_circumcentres
from .perturbation import DIM_INTERIOR, labelled_quality, VertexMover

logger = logging.getLogger(__name__)

__all__ = ["lloyd", "odt", "voronoi_centroid"]

# Positions tried per vertex: the ODT point and the point half-way to it.
RELAXATIONS = (1.0, 0.5)
# Stop when an iteration keeps fewer moves than this fraction of the interior vertices.
CONVERGED_FRACTION = 0.01


def _odt_target(tri, v) -> np.ndarray | None:
    """The volume-weighted mean of the circumcentres of ``v``'s finite star, or None."""
    star = tri.incident_tets(v)
    quads = tri.tet_vertices[star]
    if len(star) == 0 or (quads < 0).any():
        return None
    n = len(star)
    cc, r2, me2 = np.empty((n, 3)), np.empty(n), np.empty(n)
    circumspheres_into(np.ascontiguousarray(quads, dtype=np.int32), tri.points, np.arange(n, dtype=np.int64),
                       cc, r2, me2)
    vol = np.abs(signed_volumes(tri.points, quads))
    if not np.isfinite(cc).all() or vol.sum() <= 0:
        return None
    return (vol[:, None] * cc).sum(axis=0) / vol.sum()


def voronoi_centroid(tri, v):
    """``(centroid, volume)`` of the Voronoi cell of vertex ``v`` (its finite star's dual), or
    None when the star is not finite or degenerate.

    Each star tet ``(v, x, y, z)`` (positively oriented) holds the part of the cell nearest to
    its corner ``v``: the signed sum, over its three edges ``v x`` at ``v`` and the two faces
    through each, of the tets ``(v, midpoint of v x, circumcentre of the face, circumcentre of
    the tet)`` with the sign of the face's side. The signs make the sum exact for tets that do
    not hold their circumcentre too (the parts outside cancel between neighbours), so the sum
    over the star is the cell's volume and first moment (the test compares with
    :class:`scipy.spatial.Voronoi`).
    """
    star = tri.incident_tets(v)
    quads = tri.tet_vertices[star].astype(np.int64)
    if len(star) == 0 or (quads < 0).any():
        return None
    pts = tri.points
    others = np.array([q[q != v] for q in quads])  # (n, 3)
    if others.shape[1] != 3:
        return None
    n = len(star)
    full = np.column_stack([np.full(n, v), others])
    flip = signed_volumes(pts, full) < 0
    full[flip] = full[flip][:, [0, 1, 3, 2]]
    others = full[:, 1:]
    cc, r2, me2 = np.empty((n, 3)), np.empty(n), np.empty(n)
    circumspheres_into(np.ascontiguousarray(full, dtype=np.int32), pts, np.arange(n, dtype=np.int64), cc, r2, me2)
    p = pts[v]
    P = np.broadcast_to(p, (n, 3))
    volume, moment = 0.0, np.zeros(3)
    for x, y, z in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        px, py, pz = pts[others[:, x]], pts[others[:, y]], pts[others[:, z]]
        m = 0.5 * (P + px)
        for face_other, sign in ((py, 1.0), (pz, -1.0)):
            cf = triangle_circumcentres(P, px, face_other)
            e1, e2, e3 = m - P, cf - P, cc - P
            vol = sign * np.einsum("ij,ij->i", e1, np.cross(e2, e3)) / 6.0
            volume += vol.sum()
            moment += (vol[:, None] * (P + m + cf + cc) / 4.0).sum(axis=0)
    if not np.isfinite(volume) or not np.isfinite(moment).all() or volume <= 0:
        return None
    return moment / volume, volume


def _lloyd_target(tri, v) -> np.ndarray | None:
    """The centroid of ``v``'s Voronoi cell, or None."""
    out = voronoi_centroid(tri, v)
    return None if out is None else out[0]


def odt(complex_: LabelledComplex, oracle=None, *, max_iterations: int = 3, facet_angle: float = 25.0,
        relative_error: float = 1e-3, criteria=None, time_limit=None, progress=None) -> dict:
    """ODT smoothing of the interior vertices of a labelled complex, in place (module notes):
    each moves towards the volume-weighted mean of its star's circumcentres.

    Parameters
    ----------
    complex_ : LabelledComplex
    oracle : LabelOracle, optional
        Not used (interface vertices do not move); accepted like every optimizer's.
    max_iterations : int
        Sweeps over the interior vertices; fewer when a sweep keeps under
        ``CONVERGED_FRACTION`` of them.
    facet_angle, relative_error : float
        Passed to the perturber's checks (no interface vertex moves, so they do not bind).
    criteria : imgmesh.criteria.Criteria, optional
        The refinement's criteria: a move may not make a labelled tet exceed its cell criteria
        by more than the perturber's ``CELL_SLACK``.
    time_limit : float, optional
        Seconds after which smoothing stops (between two vertices).
    progress : callable, optional
        Called with a dict (``iteration``, ``done``, ``of``) every 1000 vertices and after each sweep.

    Returns
    -------
    dict
        ``complete``, ``stop_reason``, ``iterations``, ``vertices_tried``, ``moves_tried``,
        ``moves_kept``, ``reverted``, rejection counts, ``seconds``, ``min_dihedral_before`` /
        ``after``, ``mean_min_dihedral_before`` / ``after`` (over labelled tets).
    """
    return _sweep(complex_, oracle, _odt_target, "odt", max_iterations=max_iterations, facet_angle=facet_angle,
                  relative_error=relative_error, criteria=criteria, time_limit=time_limit, progress=progress)


def lloyd(complex_: LabelledComplex, oracle=None, *, max_iterations: int = 3, facet_angle: float = 25.0,
          relative_error: float = 1e-3, criteria=None, time_limit=None, progress=None) -> dict:
    """Lloyd (CVT) smoothing of the interior vertices of a labelled complex, in place: each
    moves towards the centroid of its Voronoi cell (:func:`voronoi_centroid`), under the same
    checks as :func:`odt` (same parameters and report)."""
    return _sweep(complex_, oracle, _lloyd_target, "lloyd", max_iterations=max_iterations,
                  facet_angle=facet_angle, relative_error=relative_error, criteria=criteria,
                  time_limit=time_limit, progress=progress)


def _sweep(complex_, oracle, target_of, name, *, max_iterations, facet_angle, relative_error, criteria,
           time_limit, progress) -> dict:
    """Sweeps moving each interior vertex towards ``target_of(tri, v)`` (and half-way), each move
    kept under the perturber's checks."""
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise ValueError(f"max_iterations: expected a positive integer, got {max_iterations!r}")
    start = time.perf_counter()
    pt = VertexMover(complex_, oracle, facet_angle=facet_angle, relative_error=relative_error,
                    rng=np.random.default_rng(0), criteria=criteria)
    tri = complex_.triangulation
    _, q = labelled_quality(complex_)
    before = (float(q.min(initial=180.0)), float(q.mean()) if len(q) else 180.0)
    n = tri.n_vertices
    interior = np.flatnonzero((pt.dims[:n] == DIM_INTERIOR) & (complex_.vertex_kind[:n] != KIND_FAR)
                              & (tri.vertex_status[:n] == 0))
    stopped = False
    it = 0
    for it in range(1, max_iterations + 1):
        kept = 0
        for k, v in enumerate(interior):
            if time_limit is not None and time.perf_counter() - start > time_limit:
                stopped = True
                break
            if progress is not None and k % 1000 == 999:
                progress({"iteration": it, "done": k + 1, "of": len(interior)})
            target = target_of(tri, int(v))
            if target is None:
                continue
            p = tri.points[v]
            cand = np.array([p + r * (target - p) for r in RELAXATIONS])
            if pt.try_vertex(int(v), None, ((), 0, len(RELAXATIONS)), candidates=cand, strict=False):
                kept += 1
        if progress is not None:
            progress({"iteration": it, "done": len(interior), "of": len(interior)})
        logger.info("%s sweep %d: %d of %d interior vertices moved", name, it, kept, len(interior))
        if stopped or kept < CONVERGED_FRACTION * max(len(interior), 1):
            break
    _, q = labelled_quality(complex_)
    stats = {"complete": not stopped,
             "stop_reason": f"time limit of {time_limit:.1f} s reached" if stopped else "",
             "iterations": it, "interior_vertices": int(len(interior))}
    stats.update(pt.stats)
    stats.update({"seconds": time.perf_counter() - start, "min_dihedral_before": before[0],
                  "mean_min_dihedral_before": before[1], "min_dihedral_after": float(q.min(initial=180.0)),
                  "mean_min_dihedral_after": float(q.mean()) if len(q) else 180.0})
    if stopped:
        logger.warning("%s stopped: %s", name, stats["stop_reason"])
    return stats
