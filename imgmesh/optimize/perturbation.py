"""Sliver perturbation: an optimizer pass over the labelled complex (:func:`perturb`).

After Tournois, Srinivasan and Alliez (2009, "Perturbing slivers in 3D Delaunay meshes"; the
perturber of CGAL Mesh_3) and seeds/003 §4.2. Slivers (tets with a small dihedral angle) are
taken worst first under a rising bound; for each, its vertices are tried one after the other:

- candidate positions: the vertex moved along the gradient of the sliver's volume (both ways),
  along the gradient of its smallest dihedral angle, and in a few random directions, by steps
  of a fraction of the vertex's shortest edge;
- interior vertices move freely; a vertex on one interface patch (``vertex_dim`` 2) moves in
  the patch's tangent plane and is then put back on the interface by the oracle's bisection
  along the patch normal, between the patch's two labels; junction vertices and corners stay;
- each candidate is scored by the smallest dihedral angle of the vertex's star with the star's
  combinatorics kept (cheap, compiled), and the best one is made by the exact triangulation
  (:meth:`imgmesh.delaunay.Triangulation.relocate`), which may flip tets around it;
- the move is kept only when the labelled complex is unchanged (every interface face of the
  changed region exists after the move with the same label pair, no new one appears, the
  region's boundary keeps its labels: :func:`imgmesh.optimize._kernels.relabel_region`), the
  smallest dihedral angle of the labelled tets it changes increases, and, for an interface
  vertex, the smallest angle of its interface triangles stays at least
  ``min(facet_angle, its value before)``. Otherwise the vertex goes back, which restores the
  same tets (the regular triangulation of given points is unique).

So every label keeps its interfaces face for face: the same patches, junctions, components
and manifoldness; only the positions of moved vertices change, interface vertices staying on
their interface (within the oracle's bisection tolerance). Volumes change by the small
displacement of interface vertices along their surfaces.
"""
from __future__ import annotations

import logging
import math
import sys
import time

import numpy as np

from ..complex import KIND_FAR, LabelledComplex
from ..geometry import circumspheres_into, group_rows, signed_volumes
from . import _kernels as K

logger = logging.getLogger(__name__)

__all__ = ["perturb"]

# Steps of a move, as fractions of the vertex's shortest edge.
STEP_FRACTIONS = (0.05, 0.1, 0.2, 0.35)
# Random directions tried besides the gradients.
RANDOM_DIRECTIONS = 4
# The rising bound on the smallest dihedral angle: slivers below bound * k / STAGES, k = 1..STAGES.
STAGES = 4
# Half-lengths of the segments along the normal that put a moved interface vertex back on its
# interface, in units of the move's step (plus 5% of the resolution), shortest first.
PROJECTION_REACH = (0.5, 1.5, 4.0)
# A move may not make a labelled tet worse than this factor of its cell criteria (circumradius
# over cell_size, radius-edge ratio over cell_radius_edge_ratio), nor worse than the star was.
# Measured on the 2 mm head without the bound: 1,914 tets above cell_size 4, up to 12.1.
CELL_SLACK = 1.5
# The moves kept may change no label's volume by more than this fraction in all (signed sum).
VOLUME_BUDGET = 1e-3
# Real moves tried per vertex (best estimated candidates first).
TRIES_PER_VERTEX = 2
# The last stages search harder around the worst tets still below HARD_FRACTION of the bound:
# more random directions, more steps, more real moves per vertex.
HARD_FRACTION = 0.75
HARD_EFFORT = ((0.02, 0.05, 0.1, 0.2, 0.35, 0.5), 16, 4)
HARD_STAGES = 3
HARD_MAX = 200  # the worst ones only
#: ``vertex_dim`` of junction, interface and interior vertices.
DIM_JUNCTION, DIM_SURFACE, DIM_INTERIOR = 1, 2, 3
_FLIP_REFUSALS = {K.RELABEL_BOUNDARY: "boundary", K.RELABEL_CONFLICT: "labels", K.RELABEL_LOST: "topology",
                  K.RELABEL_OVERFLOW: "overflow", K.RELABEL_ANGLE: "angle", K.RELABEL_SIZE: "size"}


class VertexMover:
    """Checked moves of single vertices of a labelled complex (:meth:`try_vertex`), shared by
    the perturbation and the ODT smoothing: each move is made by the exact triangulation and
    kept only when the labelled complex, the angles, the cell criteria and the volumes pass."""

    def __init__(self, cx: LabelledComplex, oracle, *, facet_angle: float, relative_error: float, rng,
                 criteria=None):
        self.cx = cx
        self.tri = cx.triangulation
        self.oracle = oracle
        self.facet_angle = float(facet_angle)
        self.relative_error = float(relative_error)
        self.rng = rng
        self.criteria = criteria
        # every label's volume, and how far the moves kept so far have changed it
        lt = cx.labelled_tets()
        self.volume = volumes_by_label(lt.points, lt.tets, lt.labels, int(cx.tet_labels.max(initial=0)) + 1)
        self.drift = np.zeros_like(self.volume)
        self.dims = cx.vertex_dims()
        self.mark = np.zeros(self.tri.tet_vertices.shape[0], np.int64)
        self.stamp = 0
        self.stats = {"vertices_tried": 0, "moves_tried": 0, "moves_kept": 0, "reverted": 0,
                      "interface_flips": 0, "rejected_cells": 0, "rejected_volume": 0, "rejected_labels": 0,
                      "rejected_quality": 0, "rejected_facets": 0, "projection_failed": 0}

    # ----------------------------------------------------------------- geometry
    def _star(self, v):
        star = self.tri.incident_tets(v)
        quads = self.tri.tet_vertices[star].astype(np.int64)
        return star, quads

    def _interface_at(self, v, star):
        """``(pair, normal, min_angle)`` of the interface faces at ``v`` (compiled); ``pair`` is
        None when there are none or more than one label pair meets there."""
        normal = np.zeros(3)
        n, lo, hi, angle = K.vertex_interface(v, star.astype(np.int64), self.tri.tet_vertices,
                                              self.tri.tet_neighbors, self.cx.tet_labels, self.tri.points, normal)
        return (None if lo < 0 else (int(lo), int(hi))), normal, angle

    def _junction_neighbours(self, v, star, quads, labels):
        """The two vertices next to ``v`` along its junction curve (edges of interface
        triangles of two or more label pairs), or None."""
        nb = self.tri.tet_neighbors[star]
        pairs = {}
        for t in range(len(star)):
            mine = int(labels[t])
            for j in range(4):
                if quads[t, j] == v:
                    continue
                other = int(self.cx.tet_labels[nb[t, j]])
                if other == mine:
                    continue
                pair = (min(mine, other), max(mine, other))
                for u in quads[t]:
                    if u != v and u != quads[t, j]:
                        pairs.setdefault(int(u), set()).add(pair)
        along = [u for u, ps in pairs.items() if len(ps) >= 2]
        return along if len(along) == 2 else None

    def _candidates(self, v, star, quads, labels, sliver_quad, effort):
        """Candidate positions of ``v``: (C, 3), or an empty array."""
        pts = self.tri.points
        p = pts[v]
        if self.dims[v] == DIM_JUNCTION:
            # along the junction polyline, towards either neighbour on it: the vertex stays on
            # the curve's chords, within the facet distance of the curve
            along = self._junction_neighbours(v, star, quads, labels)
            if along is None:
                return np.zeros((0, 3)), None
            steps = np.asarray(effort[0])
            cand = np.concatenate([p + steps[:, None] * (pts[u] - p) for u in along])
            return cand, (self._interface_at(v, star)[2], None)
        a, b, c = [int(x) for x in sliver_quad if x != v]
        g = self.rng.normal(size=(effort[1], 3))
        surface = self.dims[v] == DIM_SURFACE
        normal = np.zeros(3)
        if surface:
            pair, fn, face_angle = self._interface_at(v, star)
            if pair is None:
                return np.zeros((0, 3)), None
            fl = math.sqrt(float(fn @ fn))
            if fl == 0:
                return np.zeros((0, 3)), None
            normal = fn / fl
        cc, r2, me2 = np.empty((1, 3)), np.empty(1), np.empty(1)
        circumspheres_into(np.array([[v, a, b, c]], np.int32), pts, np.zeros(1, np.int64), cc, r2, me2)
        cand, base = K.move_candidates(pts, v, quads, a, b, c, cc[0], g, np.asarray(effort[0], np.float64), normal,
                                       surface)
        if not surface:
            return cand, None
        # back onto the interface: bisection along the normal, from the smaller label's side,
        # over a short segment first (a thin layer's other interface is near), then longer
        out = np.full_like(cand, np.nan)
        todo = np.arange(len(cand))
        for reach in PROJECTION_REACH:
            h = reach * base + 0.05 * self.oracle.resolution
            seg = todo
            on, la, lb = self.oracle.intersect(cand[seg] - h[seg, None] * normal, cand[seg] + h[seg, None] * normal,
                                               relative_error=self.relative_error)
            on = np.asarray(on, np.float64)
            good = np.isfinite(on).all(axis=1) & (np.asarray(la) == pair[0]) & (np.asarray(lb) == pair[1])
            out[seg[good]] = on[good]
            todo = seg[~good]
            if len(todo) == 0:
                break
        good = np.isfinite(out).all(axis=1)
        if not good.any():
            self.stats["projection_failed"] += 1
        return out[good], (face_angle, pair)

    # --------------------------------------------------------------------- moves
    def _relabel(self, res, flexible=None):
        cx = self.cx
        cx.fit()
        if len(self.mark) < self.tri.tet_vertices.shape[0]:
            grown = np.zeros(self.tri.tet_vertices.shape[0], np.int64)
            grown[: len(self.mark)] = self.mark
            self.mark = grown
        self.stamp += 1
        out = np.empty(len(res.created), np.int64)
        removed_labels = self.old_labels
        args = (self.tri.tet_vertices, self.tri.tet_neighbors, cx.tet_labels, res.created.astype(np.int64),
                res.removed.astype(np.int64), removed_labels.astype(np.int64))
        if flexible is None:
            code = K.relabel_region(*args, self.mark, self.stamp, out)
        else:
            v, old_point = flexible
            code = K.relabel_region_flexible(*args, self.tri.points, v, old_point, self.dims, self.facet_angle,
                                             self.mark, self.stamp, out)
        return code, out

    def _restore(self, v, old_point, res_forward):
        """Move ``v`` back: the tets before the move take rows again, with their labels (the
        move is undone, not made backwards: no predicate, and the same tets)."""
        rows = self.tri.undo_relocate(res_forward, v, old_point)
        self.cx.fit()
        self.cx.tet_labels[rows] = self.old_labels
        self.stats["reverted"] += 1

    def try_vertex(self, v, sliver_quad, effort=(STEP_FRACTIONS, RANDOM_DIRECTIONS, TRIES_PER_VERTEX), *,
                   candidates=None, strict: bool = True) -> bool:
        """Try moving ``v`` out of ``sliver_quad``'s way; keep the first move that passes every
        check. ``candidates`` (C, 3) replaces the generated positions (interior vertices only:
        smoothing); ``strict=False`` keeps a move that leaves the smallest angle of the tets it
        changes unchanged instead of requiring it to increase."""
        tri, cx = self.tri, self.cx
        star, quads = self._star(v)
        if len(star) == 0 or (quads < 0).any():
            return False
        labels = cx.tet_labels[star].astype(np.int64)  # (one specialisation of the kernels below)
        if candidates is None:
            cand, surf = self._candidates(v, star, quads, labels, sliver_quad, effort)
        else:
            cand, surf = np.ascontiguousarray(candidates, dtype=np.float64).reshape(-1, 3), None
        self.stats["vertices_tried"] += 1
        if len(cand) == 0:
            return False
        old_star_q = K.region_min_dihedral(tri.points, quads, labels)
        # (only the effort[2] best are tried: the others' scores may be partial)
        score = K.star_quality(tri.points, quads, labels, v, np.ascontiguousarray(cand),
                               int(effort[2]))
        order = np.argsort(-score, kind="stable")
        old_point = tri.points[v].copy()
        old_cell = self._cell_badness(tri.points, quads, labels) if self.criteria is not None else 0.0
        old_face_angle = surf[0] if surf is not None else 180.0
        face_floor = min(self.facet_angle, old_face_angle)
        # the estimate keeps the star's combinatorics, so a move that flips the sliver away scores
        # low: the best valid candidates are all made, the exact move decides
        for k in order[:effort[2]]:
            if score[k] < 0:
                break
            res = tri.relocate(v, cand[k])
            if res is None:
                return False
            self.stats["moves_tried"] += 1
            cx.fit()
            self.old_labels = cx.tet_labels[res.removed_rows].copy()
            if not res.moved:
                self._restore_same(res)
                continue
            code, new_labels = self._relabel(res)
            if code != K.RELABEL_OK and surf is not None:
                # the interface triangles may change inside the region (a surface sliver flipped)
                code, new_labels = self._relabel(res, flexible=(v, old_point))
                if code == K.RELABEL_OK:
                    self.stats["interface_flips"] += 1
                else:
                    key = "flips_refused_" + _FLIP_REFUSALS.get(code, str(code))
                    self.stats[key] = self.stats.get(key, 0) + 1
            ok = code == K.RELABEL_OK
            if not ok:
                self.stats["rejected_labels"] += 1
            else:
                new_quads = tri.tet_vertices[res.created]
                far = (cx.vertex_kind[new_quads] == KIND_FAR).any(axis=1) & (new_labels != 0)
                # the tets removed: v's star before the move (judged then) and tets without v
                outer = ~(res.removed == v).any(axis=1)
                q_old = min(old_star_q, K.region_min_dihedral(tri.points, res.removed[outer].astype(np.int64),
                                                              self.old_labels[outer].astype(np.int64)))
                q_new = K.region_min_dihedral(tri.points, tri.tet_vertices[res.created].astype(np.int64), new_labels)
                ok = (q_new > q_old + 1e-9 if strict else q_new >= q_old) and not far.any()
                if not ok:
                    self.stats["rejected_quality"] += 1
            if ok and surf is not None:
                cx.tet_labels[res.created] = new_labels
                ok = self._interface_at(v, tri.incident_tets(v))[2] >= face_floor - 1e-9
                if not ok:
                    self.stats["rejected_facets"] += 1
            if ok and self.criteria is not None:
                ok = self._cell_badness(tri.points, tri.tet_vertices[res.created], new_labels) <= \
                    max(CELL_SLACK, old_cell) + 1e-9
                if not ok:
                    self.stats["rejected_cells"] += 1
            if ok:
                delta = self._volume_change(res, new_labels, v, old_point)
                drift = self.drift + delta
                ok = bool(np.all(np.abs(drift) <= VOLUME_BUDGET * self.volume + 1e-12))
                if not ok:
                    self.stats["rejected_volume"] += 1
            if ok:
                self.drift = drift
                cx.tet_labels[res.created] = new_labels
                self.stats["moves_kept"] += 1
                return True
            self._restore(v, old_point, res)
        return False

    def _cell_badness(self, points, quads, labels) -> float:
        """The largest cell-criteria badness among the labelled tets of ``quads`` (0 if none)."""
        sel = np.asarray(labels) != 0
        if not sel.any():
            return 0.0
        q = np.ascontiguousarray(np.asarray(quads)[sel], dtype=np.int32)
        lab = np.asarray(labels)[sel]
        n = len(q)
        cc, r2, me2 = np.empty((n, 3)), np.empty(n), np.empty(n)
        circumspheres_into(q, points, np.arange(n, dtype=np.int64), cc, r2, me2)
        worst = float(self.criteria.cell_badness(cc, r2, me2, lab)[1].max())
        # np.nan_to_num(bad, nan=inf).max(), without its copies: a NaN counts as inf, an inf as
        # the largest float
        return math.inf if worst != worst else min(worst, sys.float_info.max)

    def _volume_change(self, res, new_labels, v, old_point) -> np.ndarray:
        """Per-label volume the move adds (created tets) minus what it removes (old geometry)."""
        return K.volume_change(self.tri.points, self.tri.tet_vertices[res.created], new_labels, res.removed,
                               self.old_labels, v, old_point, len(self.volume))

    def _restore_same(self, res):
        """A relocation that did not move (duplicate point): labels back by quad."""
        self.cx.tet_labels[res.created] = labels_by_quad(res.removed, self.old_labels,
                                                          self.tri.tet_vertices[res.created])


def labels_by_quad(quads, labels, wanted):
    """Labels of the tets ``wanted`` (K, 4) found by vertex set among ``quads`` (M, 4); where a
    vertex set stands more than once in ``quads``, its first row's label."""
    rows = np.sort(np.concatenate([quads, wanted]).astype(np.int64), axis=1)
    order, starts, counts = group_rows(rows)  # stable: each group's first index is its smallest
    group = np.empty(len(rows), np.int64)
    group[order] = np.repeat(np.arange(len(starts)), counts)
    first = order[starts]
    table = np.where(first < len(quads), np.append(np.asarray(labels, np.int64), -1)[np.minimum(first, len(quads))], -1)
    out = table[group[len(quads):]]
    if np.any(out < 0):
        raise RuntimeError("labels_by_quad: a tet asked for is not one of the quads given")
    return out.astype(np.int32)


def volumes_by_label(points, quads, labels, n_labels) -> np.ndarray:
    """Volume of the tets ``quads`` with a non-zero label, summed per label (``n_labels``
    entries)."""
    labels = np.asarray(labels)
    sel = labels != 0
    if not sel.any():
        return np.zeros(n_labels)
    used, local = np.unique(np.asarray(quads)[sel], return_inverse=True)
    corners = points[used]
    vol = signed_volumes(corners, local.reshape(-1, 4))
    return np.bincount(np.minimum(labels[sel], n_labels - 1), weights=vol, minlength=n_labels)[:n_labels]


def min_dihedral_of(points, tets, ids) -> np.ndarray:
    """Smallest dihedral angle in degrees ``(K,)`` of the tets ``tets[ids]`` (``tets`` (M, 4)
    int64, ``ids`` (K,) int64), one compiled pass; 0 for a degenerate tet (an inverted tet has
    the angles of its mirror image: check the orientation apart)."""
    return K.tets_min_dihedral(points, tets, ids)


def labelled_quality(cx):
    tri = cx.triangulation
    ids = np.flatnonzero(cx.labelled_mask())
    return ids, K.tets_min_dihedral(tri.points, tri.tet_vertices, ids.astype(np.int64))


def perturb(complex_: LabelledComplex, oracle, *, sliver_bound: float = 12.0, max_iterations: int = STAGES,
            facet_angle: float = 25.0, relative_error: float = 1e-3, criteria=None, seed: int = 0,
            time_limit=None, progress=None) -> dict:
    """Sliver perturbation of a labelled complex, in place (see the module notes).

    Parameters
    ----------
    complex_ : LabelledComplex
    oracle : LabelOracle
        The oracle the complex was refined from: interface vertices are put back on its
        interfaces.
    sliver_bound : float
        Tets with a smallest dihedral angle below this (degrees) are perturbed.
    max_iterations : int
        Stages of the rising bound (``sliver_bound * k / max_iterations``, k = 1, 2, ...);
        then up to ``HARD_STAGES`` stages search harder around the ``HARD_MAX`` worst tets still
        below ``HARD_FRACTION`` of the bound (stopping at the first that improves none).
    facet_angle : float
        Interface triangles at a moved vertex keep their smallest angle at least
        ``min(facet_angle, its value before the move)``.
    relative_error : float
        Bisection tolerance of the projection, relative to ``oracle.resolution``.
    criteria : imgmesh.criteria.Criteria, optional
        The refinement's criteria (``imgmesh.mesh`` passes them): a move may not make a
        labelled tet exceed its cell criteria by more than ``CELL_SLACK`` (nor more than the
        vertex's star did before). None: no such bound.
    seed : int
        Seed of the random directions (the result is deterministic for a given seed).
    time_limit : float, optional
        Seconds after which perturbation stops (between two slivers).
    progress : callable, optional
        Called with a dict (``iteration``, ``bound``, ``done``, ``of``, ``slivers``) every 1000
        slivers and after each stage.

    Returns
    -------
    dict
        ``complete``, ``stop_reason``, ``iterations``, ``vertices_tried``, ``moves_tried``,
        ``moves_kept``, ``reverted``, rejection counts, ``seconds``,
        ``min_dihedral_before``/``after``, ``slivers_before``/``after`` (labelled tets below
        ``sliver_bound``).
    """
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    pt = VertexMover(complex_, oracle, facet_angle=facet_angle, relative_error=relative_error, rng=rng,
                    criteria=criteria)
    tri = complex_.triangulation
    ids, q = labelled_quality(complex_)
    before = (float(q.min(initial=180.0)), int((q < sliver_bound).sum()))
    stopped = False
    it = 0
    n_stages = max_iterations + HARD_STAGES
    for it in range(1, n_stages + 1):
        hard = it > max_iterations
        bound = sliver_bound * min(it, max_iterations) / max_iterations
        effort = HARD_EFFORT if hard else (STEP_FRACTIONS, RANDOM_DIRECTIONS, TRIES_PER_VERTEX)
        sel = q < (HARD_FRACTION * sliver_bound if hard else bound)
        order = np.argsort(q[sel], kind="stable")
        if hard:
            order = order[:HARD_MAX]
        todo = tri.tet_vertices[ids[sel][order]].astype(np.int64).copy()
        kept = 0
        for k, quad in enumerate(todo):
            if time_limit is not None and time.perf_counter() - start > time_limit:
                stopped = True
                break
            if progress is not None and k % 1000 == 999:
                progress({"iteration": it, "bound": bound, "done": k + 1, "of": len(todo)})
            # the sliver may be gone already (a neighbour's move flipped it)
            star = tri.incident_tets(int(quad[0])) if tri.vertex_status[quad[0]] == 0 else np.zeros(0, np.int32)
            rows = star[(np.sort(tri.tet_vertices[star], axis=1) == np.sort(quad)).all(axis=1)]
            if len(rows) == 0 or complex_.tet_labels[rows[0]] == 0:
                continue
            pts = tri.points
            if K.min_dihedral(pts, quad[0], quad[1], quad[2], quad[3]) >= bound:
                continue
            movable = [int(x) for x in quad if pt.dims[x] in (DIM_JUNCTION, DIM_SURFACE, DIM_INTERIOR)]
            movable.sort(key=lambda x: -int(pt.dims[x]))  # interior vertices first
            for x in movable:
                if pt.try_vertex(x, quad, effort):
                    kept += 1
                    break
        ids, q = labelled_quality(complex_)
        if progress is not None:
            progress({"iteration": it, "bound": bound, "done": len(todo), "of": len(todo),
                      "slivers": int((q < sliver_bound).sum())})
        logger.info("perturbation stage %d (bound %.3g deg): %d of %d slivers improved; min dihedral %.3g",
                    it, bound, kept, len(todo), q.min(initial=180.0))
        if stopped or (hard and kept == 0):
            break
    stats = {"complete": not stopped,
             "stop_reason": f"time limit of {time_limit:.3g} s reached" if stopped else "",
             "iterations": it}
    stats.update(pt.stats)
    stats.update({"seconds": time.perf_counter() - start, "min_dihedral_before": before[0],
                  "slivers_before": before[1], "min_dihedral_after": float(q.min(initial=180.0)),
                  "slivers_after": int((q < sliver_bound).sum())})
    if stopped:
        logger.warning("perturbation stopped: %s", stats["stop_reason"])
    return stats
