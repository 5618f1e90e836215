"""Restricted Delaunay refinement of a labelled partition (Boissonnat et al., seeds/003 §3-4.4).

The engine keeps a regular triangulation (:class:`imgmesh.delaunay.Triangulation`) of an
enlarged bounding box and labels each tet with the oracle's label at its circumcentre
(Del|P(E)). A facet whose two tets carry different labels is *restricted*: it is an interface
face, and its surface Delaunay ball is centred where its dual Voronoi edge crosses the interface
(``oracle.intersect``). Refinement inserts

- Rule 1: the surface-ball centres of bad restricted facets (too large, too far from the
  interface, a small angle, or a vertex that is not on an interface);
- Rule 2, once no facet is bad: circumcentres of bad tets of non-background labels (radius-edge
  ratio, size), unless the circumcentre falls inside the surface ball of a restricted facet, in
  which case that facet's centre is inserted instead;
- once no tet is bad either, *seed coverage*: a seed (``oracle.seed_points()``) whose star
  (the tets at it) no longer has restricted facets carrying each label of its pair gets the
  circumcentres of the largest tets around it inserted, so that small components are never
  lost (down to ``min_size``). A seed within ``SEED_SPACING`` facet sizes of a seed inserted
  before it is *deferred*: it is not inserted at the start, and the first time refinement runs
  out of facets and tets it is inserted (and from then on covered like the others) unless its
  pair's labels are already seen in the star of that nearby seed;
- then, with ``facet_topology="manifold"``, surface-ball centres of the largest facets around
  non-manifold patch edges and vertices whose link in a patch is not a single fan, down to one
  voxel (``oracle.resolution``); what remains below is a property of the labeling itself and is
  resolved after refinement by the repair pass, :func:`imgmesh.topology.repair`.

Refinement returns a :class:`imgmesh.complex.LabelledComplex` (Del|P(E): circumcentre labels)
and a report; the passes that follow it (volume relabelling, manifold repair, optimizers) are
separate calls on that complex, run by :func:`imgmesh.mesh`.

Work proceeds in *rounds*. Each round re-evaluates only the tets that changed, collects all bad
elements of the current rule, orders them worst first and keeps a candidate unless its conflict
walk meets the neighbourhood (the first ``CLAIM_LIMIT`` tets of the walk) of a candidate already
kept; the others wait for the next round. The kept points are inserted in one batch. This is the
sequential algorithm's order up to the independence of far-apart insertions, keeps every step
vectorised, and is deterministic.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .arrays import unique
from . import _refine as K
from .complex import KIND_FAR, KIND_INTERIOR, KIND_SURFACE, LabelledComplex
from .criteria import Criteria
from .delaunay import Triangulation
from .errors import MeshingError
from .geometry import circumspheres_into
from .parallel import worth_threads
from .topology import non_manifold_places

logger = logging.getLogger(__name__)

__all__ = ["RefinementStats", "refine"]

# Tets of its conflict region that an accepted point claims within a round (see
# _refine.select_independent). Measured on the 2 mm head: 16 gives the same vertex count as
# claiming the whole region in 457 rather than 527 rounds (CPU 8.2 s rather than 9.5 s).
CLAIM_LIMIT = 16
# Changed tets from which an update finds the facets' dual segments on numba's threads (when
# it has more than one): a few blocks of _refine.SEGMENT_TET_BLOCK.
PARALLEL_SEGMENT_TETS = 2048
# Facets from which an update measures and stores their judgements on numba's threads (when it
# has more than one).
PARALLEL_STORE_FACETS = 4096
# Tets judged for the cell criteria on numba's threads (when it has more than one).
PARALLEL_CELL_TETS = 8192
# Initial tet capacity from an estimated vertex count (refine(expected_vertices=)): a Delaunay
# tetrahedralisation has about 6.2 tets per vertex (6.1 to 6.3 on the 2 mm head, abdomen and
# partition meshes), and the estimate can be low by a quarter (the abdomen phantom: 104,788
# estimated, 112,796 made, the thin-structure sampling included), so 8 per vertex; growing from
# 4096 by doubling copied the per-tet arrays eight times there (0.4 s of 13). The cap keeps a
# wild estimate from allocating gigabytes at once.
TETS_PER_VERTEX = 8.0
PRESIZE_MAX_TETS = 1 << 22
# Seeds closer than this fraction of the local facet_size to a seed inserted before them are
# deferred (see _space_seeds). Seeds of neighbouring interface components lie a voxel apart
# along every junction of three labels (the grouping of crossings splits components there), and
# vertices that close make facets far below facet_size, which the facet_angle rule then grades
# out over many more facets: on a 42-label crop of the whole-body volume around the liver
# (facet_size 6, facet_distance 2, facet_angle 30) the liver-body interface had 1,383 facets of
# circumradius below 2 (CGAL: 1), at a median 1.4 mm from a junction, and 1.7 times CGAL's
# vertices.
SEED_SPACING = 0.5
# The manifold check reads the restricted facets of the changed stars rather than of every tet
# row when the stars hold fewer tets than the rows (a star has about 25 tets; a read from the
# stars costs a few times a row's).
STAR_KEYS_PER_VERTEX = 128
_NO_KEYS = np.zeros(0, np.int64)

@dataclass
class RefinementStats:
    """Counts and timings of one refinement run."""

    rounds: int = 0
    seeds: int = 0
    seeds_deferred: int = 0
    deferred_inserted: int = 0
    facet_insertions: int = 0
    cell_insertions: int = 0
    seed_insertions: int = 0
    manifold_insertions: int = 0
    duplicates: int = 0
    continued: int = 0
    complete: bool = True
    stop_reason: str = ""
    seconds: dict = field(default_factory=dict)


class _Refiner:
    def __init__(self, oracle, criteria: Criteria, *, relative_error: float, facet_topology: str,
                 progress, time_limit, max_vertices, expected_vertices=None):
        self.oracle = oracle
        self.criteria = criteria
        self.relative_error = float(relative_error)
        self.facet_topology = facet_topology
        self.progress = progress
        self.time_limit = time_limit
        self.max_vertices = max_vertices
        self.stats = RefinementStats()
        lo, hi = oracle.bbox
        self.lo = np.asarray(lo, dtype=np.float64).copy()
        self.hi = np.asarray(hi, dtype=np.float64).copy()
        self.diag = float(np.linalg.norm(self.hi - self.lo))
        self.sin_bound = criteria.sin_bound
        self.manifold_floor = max(criteria.min_size, 1.0 * float(oracle.resolution))
        self.stage_rounds: dict[str, int] = {}
        self.pending_facets: list[np.ndarray] = []  # keys t * 4 + i of facets found bad since the last collection
        self.facet_keys = np.zeros(0, np.int64)  # the candidates of the last collection (ascending)
        # tets found bad since the last collection (None: scan every tet at the next one)
        self.pending_cells: list[np.ndarray] | None = None
        self._timers: dict[str, float] = {}
        capacity = 4096
        if expected_vertices is not None and expected_vertices > 0:
            capacity = int(min(max(capacity, TETS_PER_VERTEX * float(expected_vertices)), PRESIZE_MAX_TETS))
        self.tri = Triangulation(capacity=capacity)
        self.tri.track_changes(True)
        self.cap = 0
        self.kind = np.zeros(0, np.int8)
        self._visit_stamp = 0
        self._round_stamp = 0
        self._forced = None  # tets to judge again at the next update (continuations)
        self._star_cache = None  # the seed links of the last coverage check (see _seed_candidates)
        # per vertex, for the manifold check (_manifold_candidates): its star changed since the
        # last check (a vertex of a tet judged since), and a non-manifold place found there then
        self.v_stale = np.ones(0, np.bool_)
        self.v_problem = np.zeros(0, np.bool_)

    # ------------------------------------------------------------------ storage
    #: The per-tet records: name, dtype, shape per tet, and whether a new row starts at zero.
    #: The others (circumsphere and facet centres) are written when their tet is judged and
    #: read only for live judged tets and restricted facets, so their rows are never filled:
    #: the capacity is sized ahead (up to twice the tets a run makes, 2.3 M rows for the 1 mm
    #: head), and filling rows never used touched 318 MB of memory (0.75 s) for nothing, where
    #: zeroed rows cost nothing until written.
    _RECORDS = (
        ("label", np.int32, (), True), ("cc", np.float64, (3,), False), ("r2", np.float64, (), False),
        ("min_edge2", np.float64, (), False), ("c_bad", np.float64, (), True), ("c_stuck", np.bool_, (), True),
        ("restricted", np.bool_, (4,), True), ("f_center", np.float64, (4, 3), False),
        ("f_r2", np.float64, (4,), True), ("f_bad", np.float64, (4,), True), ("f_refinable", np.bool_, (4,), True),
        ("f_stuck", np.bool_, (4,), True), ("changed_mark", np.bool_, (), True),
        # judged since the last seed coverage check
        ("tet_new", np.bool_, (), True), ("visit", np.int64, (), True), ("claim", np.int64, (), True),
    )

    def _ensure_capacity(self) -> None:
        cap = self.tri.tet_vertices.shape[0]
        if cap == self.cap:
            return
        old = self.cap
        for name, dtype, shape, zeroed in self._RECORDS:
            new = (np.zeros if zeroed else np.empty)((cap,) + shape, dtype)
            if old:
                new[:old] = getattr(self, name)[:old]
            setattr(self, name, new)
        self.stack = np.zeros(cap, np.int64)  # (scratch)
        self.cap = cap

    def _insert(self, points: np.ndarray, kind: int | np.ndarray, hints=None) -> np.ndarray:
        """Insert points (each located from its ``hints`` tet when given: one whose
        circumsphere holds it), record their kinds; returns the vertex ids and the duplicate mask."""
        if len(points) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.bool_)
        n_before = self.tri.n_vertices
        ids = np.asarray(self.tri.insert_points(np.ascontiguousarray(points, dtype=np.float64), hints=hints), np.int64)
        n_after = self.tri.n_vertices
        if n_after > len(self.kind):
            grown = np.full(max(n_after, 2 * len(self.kind)), KIND_INTERIOR, np.int8)
            grown[: len(self.kind)] = self.kind
            self.kind = grown
        status = np.asarray(self.tri.vertex_status)[ids]
        duplicate = (status == 2) | (ids < n_before)
        fresh = ~duplicate
        kinds = np.broadcast_to(np.asarray(kind, np.int8), ids.shape)
        self.kind[ids[fresh]] = kinds[fresh]
        self.stats.duplicates += int(duplicate.sum())
        return ids, duplicate

    # --------------------------------------------------------------- evaluation
    def _tick(self, name: str, t0: float) -> None:
        self._timers[name] = self._timers.get(name, 0.0) + time.perf_counter() - t0

    def _update(self) -> None:
        """Re-evaluate tets and facets that changed since the last call."""
        t0 = time.perf_counter()
        self._ensure_capacity()
        tri = self.tri
        tv, tn, alive = tri.tet_vertices, tri.tet_neighbors, tri.tet_alive
        changed = tri.pop_changed()  # the tets created since the last call, ascending
        if self._forced is not None:  # a continuation under new criteria: these are judged again
            changed = np.union1d(changed, self._forced[tri.tet_alive[self._forced]])
            self._forced = None
        if len(changed) == 0:
            return
        self.tet_new[changed] = True  # (for _unchanged_links)
        self._mark_stale(tv[changed])
        points = tri.points
        circumspheres_into(tv, points, changed, self.cc, self.r2, self.min_edge2)
        finite = np.isfinite(self.cc[changed, 0])
        fin_ids = changed[finite]
        self.label[changed[~finite]] = 0
        self._tick("geometry", t0)
        t0 = time.perf_counter()
        if len(fin_ids):
            self.label[fin_ids] = np.asarray(self.oracle.labels(self.cc[fin_ids]), np.int32)
        self._tick("labels", t0)

        # cells
        t0 = time.perf_counter()
        self.c_stuck[changed] = False
        self.c_bad[changed] = 0.0
        cells = fin_ids[self.label[fin_ids] != 0]
        if len(cells):
            crit = self.criteria
            bad = np.empty(len(cells), np.bool_)
            judge = K.judge_cells_parallel if worth_threads(len(cells), PARALLEL_CELL_TETS) else K.judge_cells
            judge(cells, np.asarray(crit.cell_size.evaluate(self.cc[cells], self.label[cells]), np.float64),
                  self.r2, self.min_edge2, tv, self.kind, KIND_FAR, float(crit.cell_radius_edge_ratio),
                  float(crit.min_size), self.c_bad, bad)
            if self.pending_cells is not None:  # (None: the next collection scans every tet)
                self.pending_cells.append(cells[bad])
        self._tick("cells", t0)

        # facets
        t0 = time.perf_counter()
        self.changed_mark[changed] = True
        segments = K.facet_segments
        if worth_threads(len(changed), PARALLEL_SEGMENT_TETS):
            segments = K.facet_segments_parallel  # the same rows, on numba's threads
        rows, a, b = segments(changed, self.changed_mark, tv, tn, self.label, self.cc,
                              points, self.lo, self.hi, self.restricted)
        self.changed_mark[changed] = False
        self._tick("facet_segments", t0)
        finite_ends = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
        if not finite_ends.all():
            # a tet too flat for a floating-point circumcentre: its facets wait for refinement
            # around it rather than being judged on a meaningless dual edge
            gone = rows[~finite_ends]
            self.restricted[gone[:, 0], gone[:, 1]] = False
            self.restricted[gone[:, 2], gone[:, 3]] = False
            rows, a, b = rows[finite_ends], a[finite_ends], b[finite_ends]
        if len(rows) == 0:
            return
        t0 = time.perf_counter()
        centers, _, _ = self.oracle.intersect(a, b, relative_error=self.relative_error)
        centers = np.asarray(centers, dtype=np.float64)
        self._tick("intersect", t0)
        t0 = time.perf_counter()
        ok = np.isfinite(centers).all(axis=1)
        t_side, n_side = rows[:, 0], rows[:, 2]
        # large batches on numba's threads when there are several (the same figures and records)
        parallel = worth_threads(len(rows), PARALLEL_STORE_FACETS)
        shape = K.facet_shape_parallel if parallel else K.facet_shape
        rf2, dist, sin_min, off, fverts = shape(rows, tv, points, np.where(ok[:, None], centers, 0.0),
                                                  self.kind, KIND_SURFACE)
        la = self.label[t_side]
        lb = self.label[n_side]
        rf = np.sqrt(rf2)
        crit = self.criteria
        fsize = np.minimum(crit.facet_size.evaluate_sides(centers, la), crit.facet_size.evaluate_sides(centers, lb))
        fdist = np.minimum(crit.facet_distance.evaluate_sides(centers, la),
                           crit.facet_distance.evaluate_sides(centers, lb))
        with np.errstate(divide="ignore", invalid="ignore"):
            badness = np.maximum(rf / fsize, dist / fdist)
            if self.sin_bound > 0:
                badness = np.maximum(badness, self.sin_bound / np.maximum(sin_min, 1e-300))
        badness = np.where(off, 1e6 + rf, badness)
        refinable = rf >= self.criteria.min_size
        bad = (badness > 1.0) & refinable & ok
        fbad = np.where(bad, badness, 0.0)
        # stored on both sides; the bad ones (by their smaller tet id) are remembered for the
        # next candidate collection
        store = K.store_facets_parallel if parallel else K.store_facets
        self.pending_facets.append(store(rows, ok, centers, rf2, fbad, refinable, self.restricted, self.f_center,
                                         self.f_r2, self.f_bad, self.f_refinable, self.f_stuck))
        self._tick("facets", t0)

    def _vertex_marks(self) -> int:
        """Grow the per-vertex marks to the vertex count (a new vertex is stale); returns it."""
        nv = self.tri.n_vertices
        if len(self.v_stale) < nv:
            size = max(nv, 2 * len(self.v_stale))
            self.v_stale = np.concatenate([self.v_stale, np.ones(size - len(self.v_stale), np.bool_)])
            self.v_problem = np.concatenate([self.v_problem, np.zeros(size - len(self.v_problem), np.bool_)])
        return nv

    def _mark_stale(self, rows) -> None:
        """The vertices of tet rows ``(K, 4)`` just judged: their stars changed."""
        self._vertex_marks()
        ends = rows.reshape(-1)
        self.v_stale[ends[ends >= 0]] = True

    # ---------------------------------------------------------------- selection
    def _facet_candidates(self):
        """Bad restricted facets, once each: ``(t, i)`` with ``t`` the smaller tet id.

        Only facets re-evaluated since the last call can have become bad, so the candidates are
        the previous ones plus those, filtered by what is still true now.
        """
        new = np.sort(np.concatenate(self.pending_facets)) if self.pending_facets else np.zeros(0, np.int64)
        keys = K.merge_unique(self.facet_keys, new)  # (ascending, once each: as np.unique of both)
        t, i = keys // 4, keys % 4
        valid = (self.tri.tet_alive[t] & self.restricted[t, i] & (self.f_bad[t, i] > 0)
                 & ~self.f_stuck[t, i] & (t < self.tri.tet_neighbors[t, i]))
        self.facet_keys = keys[valid]
        self.pending_facets = []
        return t[valid], i[valid]

    def _cell_candidates(self, cap: int) -> np.ndarray:
        """Live bad tets not given up, ascending. A tet becomes bad only when it is judged
        (:meth:`_update`), so after one scan of every tet the candidates are the previous ones
        plus the tets found bad since, filtered by what is still true now."""
        if self.pending_cells is None:
            cells = K.collect_bad_cells(self.c_bad, self.c_stuck, self.tri.tet_alive, cap)
        else:
            # each pending array is ascending without repeats (a previous candidate list, or
            # the tets judged by one update): merged, not sorted again
            cells = np.zeros(0, np.int64)
            for more in self.pending_cells:
                cells = K.merge_bad_cells(cells, np.asarray(more, np.int64), self.tri.tet_alive,
                                          self.c_bad, self.c_stuck, cap)
        self.pending_cells = [cells]
        return cells

    def _select(self, points, start, badness, *, encroachment: bool):
        order = np.lexsort((np.arange(len(badness)), -badness)).astype(np.int64)
        self._round_stamp += 1
        accepted, out_points, out_facet, dropped, vs = K.select_independent(
            np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(start, np.int64),
            np.zeros((len(points), 2), np.int64), order, encroachment,
            self.tri.tet_neighbors, self.cc, self.r2, self.restricted,
            self.f_center, self.f_r2, self.f_refinable, self.visit, self.claim, self.stack,
            self._round_stamp, self._visit_stamp, CLAIM_LIMIT)
        self._visit_stamp = int(vs)
        return accepted, out_points, out_facet, dropped

    def _finite_side(self, t, i):
        """For facets ``(t, i)``: the finite tet of the two, for starting conflict walks."""
        n = self.tri.tet_neighbors[t, i].astype(np.int64)
        t_inf = (self.tri.tet_vertices[t] < 0).any(axis=1)
        return np.where(t_inf, n, t)

    def _refine_facets(self, t, i) -> int:
        points = self.f_center[t, i]
        start = self._finite_side(t, i)
        accepted, out_points, _, _ = self._select(points, start, self.f_bad[t, i], encroachment=False)
        pts = out_points[accepted]
        # (a point on a facet's dual segment lies in the circumsphere of one of its two tets)
        _, dup = self._insert(pts, KIND_SURFACE, start[accepted])
        if dup.any():
            self.f_stuck[t[accepted][dup], i[accepted][dup]] = True
        return int((~dup).sum())

    def _seed_candidates(self) -> np.ndarray:
        """Tets to refine so that every seed has restricted facets in its star.

        A seed whose star has no restricted facet means its interface component is not yet seen
        by Del|P(E) (a small blob, or a surface whose few seeds span no tet with a circumcentre
        inside it). Inserting the circumcentre of the largest tet around such a seed shrinks its
        Voronoi cell until the interface through the seed crosses a Voronoi edge. Seeds whose
        surrounding tets are all below ``min_size`` are given up (and logged).
        """
        todo = ~self.seed_done
        if not todo.any():
            return np.zeros(0, np.int64)
        # a seed is covered while, for each non-zero label of its pair, a tet of its star has a
        # restricted facet with that label on one side (through the seed or one tet away: the
        # component is then seen by Del|P(E) right there). This is checked on the current
        # triangulation every time, because later insertions can remove the few tets that made
        # a small component visible. Requiring the facets to pass through the seed itself
        # costs 4% more vertices on the 2 mm head at 4 / 1 / 4 (74,905 against 71,746) for no
        # component more; the coarse skull-only head of tests/test_cli.py then needs the
        # manifold repair to grow the skull by one tet (imgmesh.topology.repair's second
        # attempt). Only the faces of the stars of the seeds still to check are read, and a seed
        # covered at the last check whose link is unchanged since (_unchanged_links: no vertex of
        # it is a vertex of a tet judged since) is covered still, without reading its star again.
        tri = self.tri
        unchanged = self._unchanged_links(self._judged_vertices())
        check = todo & ~(self.seed_covered & self._in_cache(self.seed_ids, unchanged))
        todo_v = unique(self.seed_ids[check])
        which, star = tri.incident_tets_of(todo_v)
        star = star.astype(np.int64)
        covered = K.seeds_covered(self.seed_ids, self.seed_pairs, check, todo_v, which, star, self.restricted,
                                  self.label, tri.tet_neighbors) | (todo & ~check)
        self.seed_covered = covered
        self._cache_stars(todo_v, which, star, unchanged)
        pending_mask = todo & ~covered
        if not pending_mask.any():
            return np.zeros(0, np.int64)
        star_v = todo_v[which]
        tv = tri.tet_vertices[star]
        # the finite tets around each pending seed
        pending = unique(self.seed_ids[pending_mask])
        finite = (tv >= 0).all(axis=1) & np.isin(star_v, pending)
        verts, tets = star_v[finite], star[finite]
        radius = np.sqrt(self.r2[tets])
        # the largest radius around each pending seed
        order = np.lexsort((-radius, verts))
        first = np.r_[True, verts[order][1:] != verts[order][:-1]]
        seed_v = verts[order][first]
        seed_r = radius[order][first]
        largest = np.zeros(self.tri.n_vertices)
        largest[seed_v] = seed_r
        # the seed's pair exists at the seed by construction (it was found by bisection on the
        # oracle), so only the resolution floor can hide it: give up below min_size, or after
        # many attempts as a safeguard against a labeling that keeps changing under refinement
        self.seed_attempts[pending_mask] += 1
        too_small = np.isin(self.seed_ids, seed_v[seed_r < self.criteria.min_size])
        no_tets = ~np.isin(self.seed_ids, seed_v)
        hopeless = pending_mask & (too_small | no_tets | (self.seed_attempts > self.max_seed_attempts))
        if hopeless.any():
            self.seed_done |= hopeless
            logger.info("%d seeds left uncovered at the resolution floor", int(hopeless.sum()))
        live = np.zeros(self.tri.n_vertices, np.bool_)
        live[self.seed_ids[pending_mask & ~hopeless]] = True
        # shrink the seed's Voronoi cell: refine the tets around it nearly as large as the largest
        pick = live[verts] & (radius >= 0.9 * largest[verts]) & (radius >= self.criteria.min_size)
        return unique(tets[pick]).astype(np.int64)

    def _judged_vertices(self) -> np.ndarray:
        """(n_vertices,) bool: the vertices of the live tets judged since the last coverage
        check, which are all the vertices of tets judged since (a tet destroyed since leaves its
        vertices in the tets that replaced it; refinement removes no vertex)."""
        tri = self.tri
        judged = np.flatnonzero(self.tet_new[: self.cap] & tri.tet_alive[: self.cap])
        out = np.zeros(tri.n_vertices, np.bool_)
        ends = tri.tet_vertices[judged].reshape(-1)
        out[ends[ends >= 0]] = True
        return out

    def _unchanged_links(self, judged) -> np.ndarray:
        """``(C,) bool`` for the ``C`` seed vertices cached at the last coverage check: whether
        no vertex of its link (itself included) is ``judged`` (:meth:`_judged_vertices`).

        What the coverage check reads at a seed (the tets of its star, their restricted facets
        and their face neighbours' labels) changes only where a tet is created or judged again:
        a star losing tets gains new ones at the seed itself, and a new face neighbour of a star
        tet has the three vertices of the face it shares, all in the seed's link.
        """
        if self._star_cache is None:
            return np.zeros(0, np.bool_)
        cv, cwhich, clink = self._star_cache
        return ~(np.bincount(cwhich, weights=judged[clink], minlength=len(cv)) > 0)

    def _in_cache(self, vertices, unchanged) -> np.ndarray:
        """For each of ``vertices``: cached at the last check and ``unchanged`` there."""
        if self._star_cache is None or len(self._star_cache[0]) == 0:
            return np.zeros(len(vertices), np.bool_)
        cv = self._star_cache[0]
        pos = np.minimum(np.searchsorted(cv, vertices), len(cv) - 1)
        return (cv[pos] == vertices) & unchanged[pos]

    def _cache_stars(self, todo_v, which, star, unchanged) -> None:
        """Keep the links of the stars just read (``todo_v``, ``which``, ``star`` as
        ``incident_tets_of`` gives them) and the cached ones still ``unchanged``
        (:meth:`_unchanged_links`), for the next coverage check; from here on ``tet_new`` marks
        what is judged after this check."""
        tv = self.tri.tet_vertices[star]
        entry = np.repeat(np.asarray(which, np.int64), 4)
        link = tv.reshape(-1).astype(np.int64)
        finite = link >= 0
        key = unique(entry[finite] * (self.tri.n_vertices + 1) + link[finite])  # each link vertex once
        entry_v, link = todo_v[key // (self.tri.n_vertices + 1)], key % (self.tri.n_vertices + 1)
        if self._star_cache is not None and len(self._star_cache[0]):
            cv, cwhich, clink = self._star_cache
            keep_v = unchanged & ~np.isin(cv, todo_v)
            kept = keep_v[cwhich]
            entry_v = np.concatenate([cv[cwhich][kept], entry_v])
            link = np.concatenate([clink[kept], link])
            todo_v = np.union1d(cv[keep_v], todo_v)
        self._star_cache = (np.asarray(todo_v, np.int64), np.searchsorted(todo_v, entry_v), link)
        self.tet_new[:] = False

    def _release_deferred(self) -> int:
        """Insert the deferred seeds whose interface is not seen near them; returns how many.

        A deferred seed lies within ``SEED_SPACING`` facet sizes of a kept seed (its anchor). It
        counts as seen while the anchor's star has, for each non-zero label of the deferred
        seed's pair, a restricted facet with that label on one side (the rule of
        :meth:`_seed_candidates`, at the anchor). Checked once, the first time refinement runs
        out of facets and tets to refine (checking again after later refinement released a seed
        or two at a time on the whole-body volume, each costing another cycle of rounds and
        manifold checks: 1.2 s); a seed not seen is inserted and from then on is an ordinary seed
        (kept covered by :meth:`_seed_candidates`), so no interface component is lost for being
        deferred.
        """
        n = len(self.deferred_points)
        if n == 0:
            return 0
        tri = self.tri
        anchors = self.deferred_anchor
        todo_v = unique(anchors)
        which, star = tri.incident_tets_of(todo_v)
        seen = K.seeds_covered(anchors, self.deferred_pairs, np.ones(n, np.bool_), todo_v, which,
                               star.astype(np.int64), self.restricted, self.label, tri.tet_neighbors)
        out = np.flatnonzero(~seen)
        points, pairs = self.deferred_points[out], self.deferred_pairs[out]
        self.deferred_points = self.deferred_points[:0]  # each is checked once
        self.deferred_pairs = self.deferred_pairs[:0]
        self.deferred_anchor = self.deferred_anchor[:0]
        if len(out) == 0:
            return 0
        ids, dup = self._insert(points, KIND_SURFACE)
        self._add_seeds(ids[~dup], pairs[~dup])
        return int((~dup).sum())

    def _add_seeds(self, ids, pairs) -> None:
        """Append seeds (vertex ids, sorted label pairs) to those kept covered, with their
        per-seed state: not given up, no attempt yet, not covered at the last check."""
        k = len(ids)
        self.seed_ids = np.concatenate([self.seed_ids, ids])
        self.seed_pairs = np.concatenate([self.seed_pairs, pairs])
        self.seed_done = np.concatenate([self.seed_done, np.zeros(k, np.bool_)])  # given up
        self.seed_attempts = np.concatenate([self.seed_attempts, np.zeros(k, np.int64)])
        self.seed_covered = np.concatenate([self.seed_covered, np.zeros(k, np.bool_)])  # at the last check

    def _refine_cells(self, cells, *, allow_encroachment: bool = True, kind: int = KIND_INTERIOR) -> int:
        badness = self.c_bad[cells] if allow_encroachment else self.r2[cells]
        points = self.cc[cells]
        accepted, out_points, out_facet, dropped = self._select(points, cells, badness,
                                                                encroachment=allow_encroachment)
        if not allow_encroachment:
            sel = np.flatnonzero(accepted)
            _, dup = self._insert(out_points[sel], kind, cells[sel])
            return int((~dup).sum())
        if not accepted.any():
            # every candidate encroaches a facet too small to refine: give up on them
            self.c_stuck[cells] = True
            return 0
        sel = np.flatnonzero(accepted)
        kinds = np.where(out_facet[sel, 0] >= 0, KIND_SURFACE, KIND_INTERIOR).astype(np.int8)
        # each point from the tet it refines, or from the facet's tet when its centre replaced it
        _, dup = self._insert(out_points[sel], kinds, np.where(out_facet[sel, 0] >= 0, out_facet[sel, 0], cells[sel]))
        if dup.any():
            self.c_stuck[cells[sel[dup]]] = True
        # candidates that encroach a facet too small to refine wait until their tet changes;
        # those rejected for a clash with an accepted point are retried next round
        self.c_stuck[cells[dropped]] = True
        return int((~dup).sum())

    # ----------------------------------------------------------------- topology
    def _manifold_candidates(self):
        """The largest refinable face of each non-manifold place: ``(t, i, n_places)``.

        Only the stars that can have changed since the last call are read again: those of the
        vertices of tets judged since (a face's status and pair follow from its two tets, and
        a face that appears or goes has its vertices in new tets) and those of the vertices
        where a place was found last time. The places found, their ids and so the faces picked
        are those of a check of every star (``non_manifold_places`` numbers them by vertex).
        """
        nv = self._vertex_marks()
        check = self.v_stale[:nv] | self.v_problem[:nv]
        near = np.flatnonzero(check)
        keys, from_keys = _NO_KEYS, False
        if STAR_KEYS_PER_VERTEX * len(near) < self.cap:
            # few stars changed: read the restricted facets of their stars, not every tet row
            # (24 ms a call on the 1 mm head's 2.3 M rows); the same faces, in the same order
            _, star = self.tri.incident_tets_of(near)
            keys, from_keys = unique(K.restricted_keys(star, self.tri.tet_neighbors, self.restricted)), True
        faces, pairs, t, i = K.collect_restricted_faces(self.restricted, self.tri.tet_alive, self.tri.tet_vertices,
                                                        self.tri.tet_neighbors, self.label, self.cap, check,
                                                        keys, from_keys)
        self.v_stale[:nv] = False
        bad_faces, at = non_manifold_places(faces, pairs, check)
        self.v_problem[:nv] = at
        if len(faces) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
        # below about a voxel a non-manifold place is a property of the labeling itself (a
        # checkerboard of voxels), which refinement cannot change: the repair handles those
        refinable = self.f_refinable[t, i] & ~self.f_stuck[t, i] & (self.f_r2[t, i] >= self.manifold_floor ** 2)
        n_problems = int(bad_faces.max() + 1) if len(bad_faces) and bad_faces.max() >= 0 else 0
        # bad_faces[k] = problem group id or -1; keep the largest refinable face per group
        sel = (bad_faces >= 0) & refinable
        if not sel.any():
            return np.zeros(0, np.int64), np.zeros(0, np.int64), n_problems
        groups = bad_faces[sel]
        r2 = self.f_r2[t[sel], i[sel]]
        order = np.lexsort((-r2, groups))
        first = np.r_[True, groups[order][1:] != groups[order][:-1]]
        pick = np.flatnonzero(sel)[order[first]]
        return t[pick], i[pick], n_problems

    # --------------------------------------------------------------------- main
    def _report(self, stage, **extra):
        self.stage_rounds[stage] = self.stage_rounds.get(stage, 0) + 1
        if self.progress is not None:
            info = {"stage": stage, "round": self.stats.rounds, "vertices": int(self.tri.n_vertices)}
            info.update(extra)
            self.progress(info)

    def run(self, seeds, seed_pairs, followup=None) -> LabelledComplex:
        start_time = time.perf_counter()
        crit = self.criteria
        margin = 0.25 * self.diag + 4 * crit.min_size
        lo, hi = self.lo - margin, self.hi + margin
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self._insert(corners, KIND_FAR)
        seeds = np.asarray(seeds, dtype=np.float64).reshape(-1, 3)
        if len(seeds) == 0:
            raise MeshingError("the oracle returned no seed points: it has no interface to mesh")
        t0 = time.perf_counter()
        seed_pairs = np.sort(np.asarray(seed_pairs, np.int64).reshape(-1, 2), axis=1)
        keep, anchor = _space_seeds(seeds, seed_pairs, self.criteria)
        kept = np.flatnonzero(keep)
        seed_ids, seed_dup = self._insert(seeds[kept], KIND_SURFACE)
        self.seed_ids, self.seed_pairs = np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
        self.seed_done, self.seed_attempts = np.zeros(0, np.bool_), np.zeros(0, np.int64)
        self.seed_covered = np.zeros(0, np.bool_)
        self._add_seeds(seed_ids[~seed_dup], seed_pairs[kept][~seed_dup])
        # the deferred seeds, each with the vertex of the kept seed it is near (see _release_deferred)
        vertex_of = np.full(len(seeds), -1, np.int64)
        vertex_of[kept] = seed_ids
        later = np.flatnonzero(~keep)
        self.deferred_points = seeds[later]
        self.deferred_pairs = seed_pairs[later]
        self.deferred_anchor = vertex_of[anchor[later]]
        self.stats.seeds_deferred = len(later)
        # a safeguard, not the floor (min_size is): shrinking the Voronoi cell of a seed from
        # the size of the box down to a one-voxel component takes rounds in proportion to
        # log(box / min_size) (a single voxel in a 30^3 image needs 42)
        self.max_seed_attempts = 40 + int(16 * math.log2(max(self.diag / crit.min_size, 2.0)))
        self._tick("insert", t0)
        self.stats.seeds = len(seeds)
        logger.info("seeded %d interface points (%d more deferred: within %g facet sizes of one before them)",
                    len(kept), len(later), SEED_SPACING)
        self._report("seeds", seeds=len(seeds))
        self._loop(start_time)
        self._update()  # the labels of the last batch's tets
        while followup is not None and self.stats.complete:
            more = followup(self._complex())
            if more is None:
                break
            # continue under the new criteria: the tets of the labels they change, and their
            # neighbours (for the facets between them), are judged again
            self.criteria, labels = more
            self.sin_bound = self.criteria.sin_bound
            self._forced = self._tets_of_labels(labels)
            self.f_stuck[:] = False
            self.c_stuck[:] = False
            self.pending_facets = []
            self.facet_keys = np.zeros(0, np.int64)
            self.pending_cells = None  # every tet bad under the old criteria may go again
            self.stats.continued += 1
            self._loop(start_time)
            self._update()
        self.tri.track_changes(False)
        self.stats.seconds = dict(self._timers)
        self.stats.seconds["total"] = time.perf_counter() - start_time
        self._report("done", bad_facets=0, bad_cells=0)
        return self._complex()

    def _tets_of_labels(self, labels) -> np.ndarray:
        """Live tets with a label in ``labels`` or a face neighbour with one (ascending)."""
        tri = self.tri
        n = self.cap
        alive = tri.tet_alive[:n]
        mine = alive & np.isin(self.label[:n], np.asarray(labels, np.int64))
        nb = tri.tet_neighbors[:n]
        near = mine.copy()
        for i in range(4):
            valid = nb[:, i] >= 0
            near[nb[mine & valid, i]] = True
        return np.flatnonzero(near & alive).astype(np.int64)

    def _complex(self) -> LabelledComplex:
        return LabelledComplex(self.tri, self.label[: self.cap].copy(), self.kind[: self.tri.n_vertices].copy())

    def _loop(self, start_time: float) -> None:
        """Refinement rounds until nothing is bad or a limit is reached."""
        stage = "facets"
        while True:
            if self.time_limit is not None and time.perf_counter() - start_time > self.time_limit:
                self.stats.complete = False
                self.stats.stop_reason = f"time limit of {self.time_limit:.1f} s reached"
                logger.warning("refinement stopped: %s", self.stats.stop_reason)
                break
            if self.max_vertices is not None and self.tri.n_vertices >= self.max_vertices:
                self.stats.complete = False
                self.stats.stop_reason = f"max_vertices={self.max_vertices} reached"
                logger.warning("refinement stopped: %s", self.stats.stop_reason)
                break
            self._update()
            self.stats.rounds += 1
            t0 = time.perf_counter()
            ft, fi = self._facet_candidates()
            if len(ft):
                stage = "facets"
                n = self._refine_facets(ft, fi)
                self.stats.facet_insertions += n
                self._tick("refine_facets", t0)
                self._report(stage, bad_facets=len(ft), inserted=n)
                if n == 0:
                    self.f_stuck[ft, fi] = True
                continue
            cap = self.cap
            cells = self._cell_candidates(cap)
            if len(cells):
                stage = "cells"
                n = self._refine_cells(cells.astype(np.int64))
                self.stats.cell_insertions += n
                self._tick("refine_cells", t0)
                self._report(stage, bad_facets=0, bad_cells=len(cells), inserted=n)
                continue
            released = self._release_deferred()
            if released:
                stage = "seeds"
                self.stats.deferred_inserted += released
                self._tick("seed_coverage", t0)
                self._report(stage, bad_facets=0, deferred_seeds=released, inserted=released)
                continue
            uncovered = self._seed_candidates()
            if len(uncovered):
                stage = "seeds"
                n = self._refine_cells(uncovered, allow_encroachment=False, kind=KIND_INTERIOR)
                self.stats.seed_insertions += n
                self._tick("seed_coverage", t0)
                self._report(stage, bad_facets=0, uncovered_seeds=len(uncovered), inserted=n)
                continue
            if self.facet_topology == "manifold":
                mt, mi, n_problems = self._manifold_candidates()
                self._tick("manifold_check", t0)
                if len(mt):
                    stage = "manifold"
                    t0 = time.perf_counter()
                    n = self._refine_facets(mt, mi)
                    self.stats.manifold_insertions += n
                    self._tick("refine_manifold", t0)
                    self._report(stage, bad_facets=0, bad_cells=0, non_manifold=n_problems, inserted=n)
                    if n == 0:
                        self.f_stuck[mt, mi] = True
                    continue
                if n_problems:
                    self.stats.stop_reason = (
                        f"{n_problems} non-manifold places left below the refinement floor "
                        f"({self.manifold_floor:.3g}); the manifold repair resolves them"
                    )
                    logger.info("refinement finished with %s", self.stats.stop_reason)
            break

    def report(self) -> dict:
        """The refinement's counts, stop reason and stage timings."""
        return {
            "rounds": self.stats.rounds,
            "seeds": self.stats.seeds,
            "seeds_deferred": self.stats.seeds_deferred,
            "deferred_seeds_inserted": self.stats.deferred_inserted,
            "facet_insertions": self.stats.facet_insertions,
            "cell_insertions": self.stats.cell_insertions,
            "seed_insertions": self.stats.seed_insertions,
            "manifold_insertions": self.stats.manifold_insertions,
            "duplicates": self.stats.duplicates,
            "continued": self.stats.continued,
            "complete": self.stats.complete,
            "stop_reason": self.stats.stop_reason,
            "seconds": dict(self.stats.seconds),
            "rounds_by_stage": dict(self.stage_rounds),
        }


def _space_seeds(seeds: np.ndarray, pairs: np.ndarray, criteria: Criteria) -> tuple[np.ndarray, np.ndarray]:
    """Which seeds to insert at the start: ``(keep (S,) bool, anchor (S,) int64)``.

    In the given order, a seed is kept unless it lies within ``SEED_SPACING`` times the
    facet_size at a kept seed (the smaller of its pair's two sides) of that kept seed, which
    is then its ``anchor`` (-1 for the kept ones). A kept seed where facet_size is unbounded
    defers nothing. Deterministic: the order and a fixed radius per kept seed decide.
    """
    n = len(seeds)
    keep = np.ones(n, np.bool_)
    anchor = np.full(n, -1, np.int64)
    if n < 2:
        return keep, anchor
    size = np.minimum(criteria.facet_size.evaluate_sides(seeds, pairs[:, 0]),
                      criteria.facet_size.evaluate_sides(seeds, pairs[:, 1]))
    radius = np.where(np.isfinite(size), SEED_SPACING * size, 0.0)
    if not (radius > 0).any():
        return keep, anchor
    from scipy.spatial import cKDTree

    near = cKDTree(seeds).query_ball_point(seeds, radius)
    for i in range(n):
        if not keep[i]:
            continue
        for j in near[i]:
            if j > i and keep[j]:
                keep[j] = False
                anchor[j] = i
    return keep, anchor


def refine(oracle, criteria: Criteria, seeds, seed_pairs, *, relative_error: float = 1e-3,
           facet_topology: str = "manifold", progress=None, time_limit=None,
           max_vertices=None, followup=None, expected_vertices=None) -> tuple[LabelledComplex, dict]:
    """Run restricted Delaunay refinement of ``oracle`` under ``criteria`` from ``seeds``.

    Parameters
    ----------
    oracle : LabelOracle
    criteria : Criteria
    seeds : (S, 3) float64 array
        Points on the interfaces, at least one on every interface component
        (``oracle.seed_points()``).
    seed_pairs : (S, 2) int array
        The label pair on the two sides of each seed.
    relative_error : float
        Bisection tolerance relative to ``oracle.resolution``.
    facet_topology : {"manifold", "any"}
        With "manifold", refine until every interface patch is a 2-manifold (down to one voxel).
    progress : callable, optional
        Called with a dict (``stage``, ``round``, ``vertices``, ``bad_facets``, ``bad_cells``, ...).
    time_limit : float, optional
        Seconds after which refinement stops (the report's ``complete`` is then False).
    max_vertices : int, optional
        Stop once the triangulation has this many vertices.
    followup : callable, optional
        ``followup(complex) -> (Criteria, labels) or None``, called each time refinement
        completes (with the complex as it stands, circumcentre labels): new criteria that differ
        from the current ones only for ``labels`` continue the refinement on the same
        triangulation, the tets of those labels and their neighbours judged again (the
        thin-structure sampling of :mod:`imgmesh.thin` uses it); None ends it. The report's ``continued``
        counts the continuations.
    expected_vertices : int, optional
        An estimate of the vertices refinement will make (:func:`imgmesh.limits.estimate_vertices`):
        the tet arrays are then allocated for ``TETS_PER_VERTEX`` times as many tets at once
        (at most ``PRESIZE_MAX_TETS``) instead of growing by doubling from a few thousand. The
        mesh is the same either way.

    Returns
    -------
    complex : LabelledComplex
        Every tet labelled by the oracle at its circumcentre (Del|P(E)).
    report : dict
        ``rounds``, ``seeds`` (given), ``seeds_deferred`` (not inserted at the start),
        ``deferred_seeds_inserted`` (of those, inserted later: not seen), ``facet_insertions``,
        ``cell_insertions``, ``seed_insertions``, ``manifold_insertions``, ``duplicates``,
        ``complete``, ``stop_reason``, ``seconds`` (per stage and ``total``), ``rounds_by_stage``.

    Raises
    ------
    MeshingError
        ``seeds`` is empty: the oracle has no interface to mesh.
    """
    refiner = _Refiner(oracle, criteria, relative_error=relative_error, facet_topology=facet_topology,
                       progress=progress, time_limit=time_limit, max_vertices=max_vertices,
                       expected_vertices=expected_vertices)
    cx = refiner.run(seeds, seed_pairs, followup)
    return cx, refiner.report()
