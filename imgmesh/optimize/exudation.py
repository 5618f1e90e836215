"""Sliver exudation: an optimizer pass over the labelled complex (:func:`exude`).

Sliver exudation (Cheng, Dey, Edelsbrunner, Facello and Teng; seeds/003 §4.2) turns the Delaunay
triangulation into a regular one: the weight of a vertex is raised, which grows its cell and
flips the tets around it, until the smallest dihedral angle of the tets it changes is as large
as it can be made. Here a weight change is kept only when

- it improves the smallest dihedral angle among the mesh tets it replaces (background tets
  around the mesh do not count);
- no vertex disappears (checked; the weight stays below ``(0.6 d)^2``, ``d`` the distance to
  the nearest neighbour);
- the labelled complex is unchanged: every new tet takes the label of the old tet on the far
  side of its face opposite the vertex, and the interface faces inside the changed region are
  exactly the old ones, with the same label pairs. Each label's region is therefore exactly
  the same polyhedron: volumes, interfaces, junctions and manifoldness are untouched; only the
  tets inside each region change.

The result is a regular (weighted Delaunay) triangulation: tets no longer meet the refinement's
cell criteria exactly (on the 2 mm head 1,270 of 447,809 tets get a circumradius above
cell_size, the largest radius-edge ratio is 3.6 rather than 3), in exchange for far fewer
slivers.

The region a weight change replaces is predicted in floating point; the exact triangulation
then makes the change, and if it differs from the prediction (near-degenerate configurations)
the weight is set back, which restores the same tets.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from ..arrays import unique
from ..complex import LabelledComplex
from ..geometry import dihedral_angles
from . import _kernels as K

logger = logging.getLogger(__name__)

__all__ = ["Exuder", "exude"]

# Largest weight of a vertex, as a fraction of its nearest-neighbour distance (squared). The
# theory's bound is far smaller; vertices that a larger weight would hide are refused by the
# plan. Measured on the 2 mm head (tets under 10 degrees left / smallest dihedral angle):
# 0.3: 3,347 / 0.19; 0.45: 1,006 / 1.85; 0.6: 411 / 4.74; 0.8: 185 / 4.74, but the larger the
# weights the further the tets are from Delaunay: tets with circumradius above cell_size 401,
# 1,296, 4,150 and largest radius-edge ratio 3.2, 3.6, 4.5 for 0.45, 0.6, 0.8.
WEIGHT_RATIO = 0.6
# Tets a weight change may replace at most (larger regions are left alone).
REGION_BUFFER = 512
_STATUS = {K.PLAN_OK: "ok", K.PLAN_HULL: "hull", K.PLAN_OVERFLOW: "overflow", K.PLAN_HIDDEN: "hidden",
           K.PLAN_SHAPE: "shape", K.PLAN_INTERFACE: "interface"}
# Trial weights, as fractions of the largest one.
TRIAL_FRACTIONS = (0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 1.0)


def _min_dihedral(points, quads) -> np.ndarray:
    if len(quads) == 0:
        return np.zeros(0)
    return np.nan_to_num(dihedral_angles(points, quads).min(axis=1), nan=0.0)


def _grown(arr: np.ndarray, size: int) -> np.ndarray:
    """``arr`` extended with zeros to ``size`` entries (itself when long enough)."""
    if len(arr) >= size:
        return arr
    out = np.zeros(size, arr.dtype)
    out[: len(arr)] = arr
    return out


def _face_key(a, b, c):
    return tuple(sorted((int(a), int(b), int(c))))


class Exuder:
    """Weight changes of single vertices of a labelled regular triangulation that keep the
    labelled complex (:meth:`pump`); ``lab`` follows the triangulation's tet rows."""

    def __init__(self, tri, labels, frozen):
        self.tri = tri
        self.lab = np.array(labels, np.int64)  # a copy: the caller's labels stay as they are
        self.frozen = frozen
        self.stats = {"vertices_tried": 0, "weights_changed": 0, "reverted": 0}
        self.tmark = np.zeros(0, np.int64)
        self.vmark = np.zeros(0, np.int64)
        self.stamp = 0
        self.reg = np.zeros(REGION_BUFFER, np.int64)
        self.new_quads = np.zeros((REGION_BUFFER, 4), np.int64)
        self.new_lab = np.zeros(REGION_BUFFER, np.int64)
        self.entries_old = np.zeros((4 * REGION_BUFFER, 2), np.int64)
        self.entries_new = np.zeros((4 * REGION_BUFFER, 2), np.int64)
        self.n_labels = int(self.lab.max(initial=0)) + 1

    def _grow(self):
        """Per-tet labels and marks follow the triangulation's capacity, vertex marks its
        vertex count (new entries 0)."""
        cap = self.tri.tet_vertices.shape[0]
        self.lab = _grown(self.lab, cap)
        self.tmark = _grown(self.tmark, cap)
        self.vmark = _grown(self.vmark, self.tri.n_vertices)

    # ------------------------------------------------------------------ prediction

    def _evaluate(self, v, w, star):
        """Predicted new star of (v, w) and its labels (:func:`imgmesh._optimize.plan_weight`),
        or None when it would change the labelled complex."""
        tri = self.tri
        self._grow()
        self.stamp += 1
        status, n, m, old_q, new_q = K.plan_weight(
            v, w, np.asarray(star, np.int64), tri.tet_vertices, tri.tet_neighbors, tri.points, tri.weights,
            self.lab, self.tmark, self.vmark, self.stamp, self.reg, self.new_quads, self.new_lab,
            self.entries_old, self.entries_new, self.n_labels)
        self.stats["plans_" + _STATUS[status]] = self.stats.get("plans_" + _STATUS[status], 0) + 1
        if status != K.PLAN_OK:
            return None
        ids = self.reg[:n].copy()
        return {"ids": ids, "quads": tri.tet_vertices[ids].astype(np.int64), "new_quads": self.new_quads[:m].copy(),
                "new_lab": self.new_lab[:m].copy(), "old_q": old_q, "new_q": new_q}

    # ---------------------------------------------------------------------- commit
    def _commit(self, v, w_old, w, plan) -> bool:
        tri = self.tri
        plan["boundary"] = {_face_key(*[x for x in quad if x != v]): int(label)
                            for quad, label in zip(plan["new_quads"], plan["new_lab"])}
        tri.set_weight(v, w)
        self._grow()
        alive, tv = tri.tet_alive, tri.tet_vertices
        star = tri.incident_tets(v)
        # every old tet of the region not incident to v is gone (its id may be reused by a new
        # tet); those incident to v are replaced by the new star, checked face by face below
        ids, quads = plan["ids"], plan["quads"]
        outer = ~(quads == v).any(axis=1)
        survived = outer & alive[ids] & (np.sort(tv[ids], axis=1) == np.sort(quads, axis=1)).all(axis=1)
        ok = not survived.any() and len(star) == len(plan["boundary"])
        labels = []
        if ok:
            for t in star:
                q = tv[t]
                face = _face_key(*[x for x in q if x != v])
                if face not in plan["boundary"]:
                    ok = False
                    break
                labels.append(plan["boundary"][face])
        if ok:
            self.lab[star] = labels
            return True
        # the exact triangulation disagrees with the prediction: undo, which restores the same
        # tets (the regular triangulation of given weights is unique), and relabel them
        tri.set_weight(v, w_old)
        self._grow()
        old = {tuple(sorted(q.tolist())): int(self.lab[t]) for t, q in zip(plan["ids"], plan["quads"])}
        tv, tn = tri.tet_vertices, tri.tet_neighbors
        todo = list(tri.incident_tets(v))
        seen = set()
        while todo:
            t = int(todo.pop())
            if t in seen:
                continue
            seen.add(t)
            key = tuple(sorted(tv[t].tolist()))
            if key not in old:
                continue
            self.lab[t] = old[key]
            todo.extend(int(n) for n in tn[t] if n >= 0)
        self.stats["reverted"] += 1
        return False

    # ------------------------------------------------------------------------ pass
    def pump(self, v) -> bool:
        tri = self.tri
        star = tri.incident_tets(v)
        if len(star) == 0 or (tri.tet_vertices[star] < 0).any():
            return False
        quads = tri.tet_vertices[star].astype(np.int64)
        pts = tri.points
        neighbours = unique(quads)
        neighbours = neighbours[neighbours != v]
        nearest2 = ((pts[neighbours] - pts[v]) ** 2).sum(axis=1).min()
        w_old = float(tri.weights[v])
        w_max = WEIGHT_RATIO ** 2 * nearest2
        best = None
        for f in TRIAL_FRACTIONS:
            w = f * w_max
            if w <= w_old:
                continue
            plan = self._evaluate(v, w, star)
            if plan is None:
                continue
            if plan["new_q"] > plan["old_q"] + 1e-9 and (best is None or plan["new_q"] > best[1]["new_q"]):
                best = (w, plan)
        self.stats["vertices_tried"] += 1
        if best is None:
            return False
        if self._commit(v, w_old, best[0], best[1]):
            self.stats["weights_changed"] += 1
            return True
        return False


def exude(complex_: LabelledComplex, oracle=None, *, sliver_bound: float = 10.0, max_iterations: int = 2, time_limit=None,
          progress=None) -> dict:
    """Sliver exudation of a labelled complex, in place (see the module notes).

    Vertex weights change and the tets with them; every label's region stays exactly the
    same polyhedron. The corners of the enlarged box keep their weights.

    Parameters
    ----------
    complex_ : LabelledComplex
    oracle : LabelOracle, optional
        Not used: exudation changes no vertex position (taken for the common signature of the
        optimizers).
    sliver_bound : float
        Vertices of mesh tets with a dihedral angle below this (degrees) are pumped, worst
        first.
    max_iterations : int
        Passes over those vertices.
    time_limit : float, optional
        Seconds after which exudation stops (between two vertices; the report's ``complete``
        is then False and ``stop_reason`` says so).
    progress : callable, optional
        Called with a dict (``pass``, ``done``, ``of``: vertices pumped so far in this pass and
        its total, ``slivers``) every 1000 vertices and after each pass.

    Returns
    -------
    dict
        ``complete``, ``stop_reason``, ``iterations`` (passes made), ``vertices_tried`` and
        ``weights_changed`` (also as ``moves_tried`` and ``moves_kept``), ``reverted``, ``seconds``,
        ``min_dihedral_before``/``after`` and ``slivers_before``/``after`` (mesh tets below
        ``sliver_bound``).
    """
    start = time.perf_counter()
    tri = complex_.triangulation
    labels = complex_.tet_labels
    ex = Exuder(tri, labels, complex_.far_vertices())
    ex._grow()

    def mesh_quality():
        cap = len(ex.lab)
        alive = tri.tet_alive[:cap]
        tv = tri.tet_vertices[:cap]
        ids = np.flatnonzero(alive & (tv >= 0).all(axis=1) & (ex.lab[:cap] != 0))
        return ids, _min_dihedral(tri.points, tv[ids].astype(np.int64))

    ids, q = mesh_quality()
    before = (float(q.min(initial=180.0)), int((q < sliver_bound).sum()))
    n_pass = 0
    stopped = False
    for n_pass in range(1, max_iterations + 1):
        bad = ids[q < sliver_bound]
        order = np.argsort(q[q < sliver_bound], kind="stable")
        verts = []
        seen = set()
        for t in bad[order]:
            for x in tri.tet_vertices[t]:
                x = int(x)
                if x >= 0 and x not in seen and not (x < len(ex.frozen) and ex.frozen[x]):
                    seen.add(x)
                    verts.append(x)
        changed = 0
        for k, x in enumerate(verts):
            if time_limit is not None and time.perf_counter() - start > time_limit:
                stopped = True
                break
            changed += ex.pump(x)
            if progress is not None and k % 1000 == 999:
                progress({"iteration": n_pass, "done": k + 1, "of": len(verts)})
        ids, q = mesh_quality()
        if progress is not None:
            progress({"iteration": n_pass, "done": len(verts), "of": len(verts), "slivers": int((q < sliver_bound).sum())})
        logger.info("exudation pass %d: %d of %d vertices re-weighted; min dihedral %.3g", n_pass, changed,
                    len(verts), q.min(initial=180.0))
        if stopped or changed == 0:
            break
        if time_limit is not None and time.perf_counter() - start > time_limit and n_pass < max_iterations:
            stopped = True
            break
    stats = {"complete": not stopped,
             "stop_reason": f"time limit of {time_limit:.3g} s reached" if stopped else ""}
    stats.update(ex.stats)
    stats.update({"iterations": n_pass, "moves_tried": ex.stats["vertices_tried"],
                  "moves_kept": ex.stats["weights_changed"], "seconds": time.perf_counter() - start,
                  "min_dihedral_before": before[0], "slivers_before": before[1],
                  "min_dihedral_after": float(q.min(initial=180.0)), "slivers_after": int((q < sliver_bound).sum())})
    if stopped:
        logger.warning("exudation stopped: %s", stats["stop_reason"])
    complex_.tet_labels = ex.lab.astype(np.int32)
    complex_.fit()
    return stats
