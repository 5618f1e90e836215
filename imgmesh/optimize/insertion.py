"""Sliver-driven point insertion: an optimizer pass over the labelled complex (:func:`insert`).

Perturbation cannot remove a sliver whose four vertices lie on interfaces when every move
that would flip it changes an interface triangle below the facet angle or the patch's
topology (a flat tet lying against a surface, often carrying two of its triangles, or spanning
a thin layer), nor one whose vertices are corners. Delaunay refinement removes such a tet by
inserting a point in its circumball (Chew; Shewchuk's and Li's sliver-driven refinement,
seeds/003 §4.2): every tet whose circumball contains the point is replaced by the point's star.
Here the point is chosen so that the labelled complex keeps every interface face:

- candidates: the sliver's circumcentre, points of its circumball along the normal of its
  largest face (both ways), and points drawn uniformly in the ball that lie outside the
  circumballs of the tets of other labels at the sliver's vertices (the admissible part of the
  ball of a flat tet lying on an interface is small: on its own label's side, away from the
  other side's circumballs);
- a candidate is admissible only when its whole conflict region (the tets the insertion
  replaces, :meth:`imgmesh.delaunay.Triangulation.conflict_region`, exact) consists of finite
  tets of the sliver's own label. The new tets, the point joined to the region's boundary
  faces, then all take that label: every label's region is exactly the same polyhedron, so
  volumes, interface faces (with their label pairs), components and manifoldness are untouched;
  the new vertex is an interior vertex;
- the new tets are predicted from the conflict region (exactly the tets the insertion makes);
  the candidate whose new tets have the largest smallest dihedral angle is inserted when that
  angle exceeds the smallest angle of the tets it replaces, and no new tet exceeds its cell
  criteria by more than the perturber's ``CELL_SLACK`` (nor more than the replaced tets did).

So the mesh's smallest dihedral angle never decreases; the price is one vertex per sliver
removed.

When no candidate is admissible for a sliver that carries exactly two interface triangles,
both against one other label ``M`` (a flat tet lying on a patch: its four vertices are the
corners of a quad of that patch, the two triangles one diagonal of it), the interface there
may be flipped to the quad's other diagonal (:meth:`Inserter.try_flip`): the sliver takes
``M``, so that its two other faces become the interface, and a point is then inserted for it
on ``M``'s side as above (when ``M`` is the outside, the sliver simply leaves the mesh). The
flip is kept only when the patch stays the same surface (the old diagonal lies in no other
interface triangle and the new one in none: edges, vertex dimensions, Euler characteristic
and junctions are unchanged), the new triangles keep their smallest angle at least
``min(facet_angle, the old ones')``, their circumcentres are within facet_distance of the
interface along their normals (the oracle's bisection) and, when ``M`` is a label, the
insertion succeeds; otherwise nothing changes. A flip moves the sliver's (tiny) volume from
one label to the other.

A sliver whose four neighbours all carry other labels (a piece of its label one tet big, found
squeezed flat between two other labels at their junction, where its vertices are all junction
vertices and no move or interior point helps) may likewise take the label ``M`` of some of its
neighbours, then get a point on ``M``'s side (:meth:`Inserter.try_fragment`): kept only when
the interface faces at its vertices have no more non-manifold places than before, its faces
that become interface faces keep their smallest angle and lie within facet_distance of an
interface between the labels around, and its own label has another tet at one of its
vertices, or, when the sliver is a whole component of its label in the mesh, when it holds
less than ``FRAGMENT_VOLUME`` of a voxel's volume (the trace of a one- or two-voxel island
the sizes cannot carry; reported as ``fragments_dropped`` with their volume).

A sliver that none of these treats (in head meshes: a flat piece of white or grey matter at
a place where the grey-matter layer is thinner than the sampling, its vertices corners and
junction vertices of the CSF / grey / white junctions, labelled against the image there) may
get a point whose conflict region holds tets of several labels (:meth:`Inserter.try_mixed`):
each new tet takes the label of the region tet whose boundary face it stands on, so the
region's boundary faces keep their labels on both sides and nothing outside the region
changes; inside it the interface becomes the new point joined to the boundary edges where
the label changes. Kept only when every label of the region keeps a tet there, the smallest
angle rises, the new interface triangles keep the facet angle (or that of the triangles they
replace) and lie within facet_distance of their pair's interface (or, where the replaced
triangles did not, cover no more area away from it than they did), the cell criteria and a
volume budget (``MIXED_VOLUME_BUDGET``) hold and no non-manifold place appears.

Last, the ``LAST_MOVES`` worst slivers left get one vertex move each, searched as hard as
perturbation's last stages (:class:`imgmesh.optimize.perturbation.VertexMover`, with all its
checks: labels, angles, facet angles, cell criteria, volume budget; interface vertices along
their interface), then one more insertion try.

``flip=False`` turns flips, fragments, mixed insertions and the last moves off: then every
region stays exactly the same polyhedron and no vertex moves.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from ..arrays import unique
from ..complex import KIND_INTERIOR, KIND_SURFACE, LabelledComplex
from ..geometry import circumspheres_into, signed_volumes, triangle_circumcentres
from ..topology import non_manifold_faces
from . import _kernels as K
from .perturbation import (CELL_SLACK, DIM_INTERIOR, DIM_JUNCTION, DIM_SURFACE, HARD_EFFORT, VertexMover,
                           labels_by_quad, volumes_by_label, labelled_quality)

logger = logging.getLogger(__name__)

__all__ = ["insert"]

# Candidate points: the sliver's circumcentre and points along the normal of its largest face,
# both ways, at these fractions of its circumradius; then RANDOM_POINTS points drawn uniformly in
# its circumball (a flat tet lying against an interface has admissible points only in a small
# part of its ball, on its own label's side, away from the other labels' circumballs).
NORMAL_OFFSETS = (0.0, 0.3, -0.3, 0.6, -0.6)
RANDOM_POINTS = 48
# Random points drawn in the ball before those inside the circumball of a tet of another label
# at the sliver's vertices (which the conflict region would reach) are set aside.
RANDOM_DRAWS = 1000
# A candidate whose new tets have at least this smallest dihedral angle (degrees) is taken at once.
GOOD_ENOUGH = 20.0
# A sliver carrying two interface triangles of one patch may first be given the label on their
# other side (a 2-2 flip of the interface: its two other faces become the interface) when each
# new triangle's circumcentre is within facet_distance of the interface along its normal (found
# by the oracle; without an oracle: when the sliver's smallest height is at most FLIP_THICKNESS
# times facet_distance); then a point is inserted on that side.
FLIP_THICKNESS = 0.25
# A sliver whose four neighbours carry other labels may take one of theirs when its own label
# has another tet at one of its vertices, or when it is a whole component of its label in the
# mesh of less than this fraction of a voxel's volume (resolution^3): a flat tet that stands for
# a one- or two-voxel island squeezed between two other labels (in a 2 mm head mesh of a
# seed-coverage variant, benchmarks/README.md: 24 of the 53 face-connected pieces of grey matter
# were single tets; the flattest, 0.095 mm^3 against 8 mm^3 voxels, was the mesh's worst tet at
# 4.1 degrees), which no vertex move or interior point can improve.
FRAGMENT_VOLUME = 0.05
# After the passes, the LAST_MOVES worst slivers left get one vertex move each, searched as
# hard as perturbation's last stages (perturbation.HARD_EFFORT), then one more insertion try:
# perturbation's hard stages take only its 200 worst tets, and the 1 mm head kept one tet of
# 9.54 degrees that a move of one of its surface vertices then an insertion removed.
LAST_MOVES = 20
# Conflict regions larger than this are not considered (a far-reaching circumball).
MAX_REGION = 200
# A sliver nothing else treats may get a point whose conflict region holds several labels
# (Inserter.try_mixed): candidates are its circumcentre, the points along its largest face's
# normal and MIXED_POINTS points drawn uniformly in its circumball; at most MIXED_TRIES of them,
# best predicted first, are inserted and checked; the volumes these insertions move between
# labels stay within MIXED_VOLUME_BUDGET of each label's volume in all.
MIXED_POINTS = 64
MIXED_TRIES = 8
MIXED_VOLUME_BUDGET = 1e-4


def _row_of(tri, quad, rows=None) -> int:
    """The live tet row holding the vertex set ``quad`` (among ``rows``, by default the tets at
    its first vertex), or -1."""
    if rows is None:
        if tri.vertex_status[quad[0]] != 0:
            return -1
        rows = tri.incident_tets(int(quad[0]))
    hit = np.flatnonzero((np.sort(tri.tet_vertices[rows], axis=1) == np.sort(np.asarray(quad))).all(axis=1))
    return int(rows[hit[0]]) if len(hit) else -1


def _thickness(p) -> float:
    """The largest distance of a vertex of the tet ``p`` (4, 3) from the plane of the other three
    along its smallest height: the tet's smallest height."""
    best = np.inf
    for j in range(4):
        f = np.delete(p, j, axis=0)
        n = np.cross(f[1] - f[0], f[2] - f[0])
        area = np.linalg.norm(n)
        if area > 0:
            best = min(best, abs(float(np.dot(p[j] - f[0], n))) / area)
    return best


def _largest_face_normal(p) -> np.ndarray:
    """The unit normal of the largest face of the tet ``p`` (4, 3) (zero for a degenerate one)."""
    best, normal = -1.0, np.zeros(3)
    for j in range(4):
        f = np.delete(p, j, axis=0)
        n = np.cross(f[1] - f[0], f[2] - f[0])
        a = float(np.linalg.norm(n))
        if a > best:
            best, normal = a, n / a if a > 0 else n
    return normal


def _min_dihedral(points, quads) -> float:
    """Smallest dihedral angle (degrees) of the tets ``quads`` (180 if none, 0 for a flat one),
    compiled: numpy's dihedral_angles per candidate took half of this pass."""
    quads = np.ascontiguousarray(quads, dtype=np.int64)
    return float(K.region_min_dihedral(np.ascontiguousarray(points, dtype=np.float64), quads,
                                       np.ones(len(quads), np.int64)))


class Inserter:
    """Checked insertions of single points into a labelled complex (:meth:`try_sliver`)."""

    def __init__(self, cx: LabelledComplex, *, oracle=None, criteria=None, relative_error: float = 1e-3, rng=None):
        self.cx = cx
        self.oracle = oracle
        self.relative_error = float(relative_error)
        self.tri = cx.triangulation
        self.criteria = criteria
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.mark = np.zeros(0, np.int64)
        self.stamp = 0
        self.stats = {"slivers_tried": 0, "candidates": 0, "points_inserted": 0, "rejected_labels": 0,
                      "rejected_quality": 0, "rejected_cells": 0, "reverted": 0, "flips_out": 0,
                      "flips_with_insertion": 0, "flips_refused_topology": 0, "flips_refused_angle": 0,
                      "flips_refused_distance": 0, "fragments_out": 0, "fragments_with_insertion": 0,
                      "fragments_refused_component": 0, "fragments_refused_angle": 0,
                      "fragments_refused_distance": 0, "fragments_flat": 0, "fragments_refused_topology": 0,
                      "fragments_refused_insertion": 0, "fragments_dropped": 0, "fragments_dropped_volume": 0.0,
                      "mixed_tried": 0, "mixed_inserted": 0, "mixed_on_interface": 0, "mixed_refused_distance": 0,
                      "mixed_refused_topology": 0, "mixed_refused_volume": 0}
        # points for try_mixed come from their own stream, so that the other candidates do not
        # depend on how often it ran
        self.mixed_rng = np.random.Generator(self.rng.bit_generator.jumped())
        self.volume = self.drift = None

    def _cell_badness(self, points, quads, labels) -> float:
        if self.criteria is None or len(quads) == 0:
            return 0.0
        q = np.ascontiguousarray(quads, dtype=np.int32)
        n = len(q)
        cc, r2, me2 = np.empty((n, 3)), np.empty(n), np.empty(n)
        circumspheres_into(q, points, np.arange(n, dtype=np.int64), cc, r2, me2)
        bad = self.criteria.cell_badness(cc, r2, me2, np.asarray(labels))[1]
        return float(np.nan_to_num(bad, nan=np.inf).max())

    def _ball_points(self, quad, rng, draws: int = RANDOM_DRAWS):
        """``(fixed, random)``: the sliver's circumcentre and the points along the normal of its
        largest face (``NORMAL_OFFSETS``), and ``draws`` points drawn (by ``rng``) uniformly in
        its circumball; None for a flat or degenerate ball."""
        pts = self.tri.points
        cc, r2, me2 = np.empty((1, 3)), np.empty(1), np.empty(1)
        circumspheres_into(np.asarray([quad], np.int32), pts, np.zeros(1, np.int64), cc, r2, me2)
        c, r = cc[0], float(np.sqrt(r2[0]))
        if not (np.isfinite(c).all() and np.isfinite(r)) or r <= 0:
            return None
        normal = _largest_face_normal(pts[np.asarray(quad)])
        out = np.asarray([c + s * r * normal for s in NORMAL_OFFSETS])
        g = rng.normal(size=(draws, 3))
        g *= (r * rng.uniform(0.0, 1.0, size=(draws, 1)) ** (1.0 / 3.0)
              / np.linalg.norm(g, axis=1, keepdims=True))
        g += c
        return out, g

    def _candidates(self, quad) -> np.ndarray:
        ball = self._ball_points(quad, self.rng)
        if ball is None:
            return np.zeros((0, 3))
        out, g = ball
        # tets of another label around the sliver: a point in one of their circumballs would
        # put it in the conflict region
        tri, cx = self.tri, self.cx
        near = unique(np.concatenate([tri.incident_tets(int(x)) for x in quad]))
        quads = tri.tet_vertices[near]
        foreign = near[((quads < 0).any(axis=1)) | (cx.tet_labels[near] != cx.tet_labels[_row_of(tri, quad, near)])]
        fin = foreign[(tri.tet_vertices[foreign] >= 0).all(axis=1)]
        if len(fin):
            m = len(fin)
            fc, fr2, fme = np.empty((m, 3)), np.empty(m), np.empty(m)
            circumspheres_into(np.ascontiguousarray(tri.tet_vertices[fin]), tri.points, np.arange(m, dtype=np.int64),
                               fc, fr2, fme)
            ok = np.isfinite(fr2)
            fc, fr2 = fc[ok], fr2[ok]
            d2 = ((g[:, None, :] - fc[None, :, :]) ** 2).sum(axis=2)
            g = g[(d2 > fr2[None, :]).all(axis=1)]
        return np.concatenate([out, g[:RANDOM_POINTS]])

    def _plan(self, p, row, label):
        """``(q_new, q_old, new_quads, points, old_quads)`` for inserting ``p``: the new tets as
        quads into ``points`` (the region's vertices, then ``p``), or None when its conflict
        region is not made of finite tets of ``label`` containing ``row``."""
        plan = self._region_plan(p, row)
        if plan is None:
            return None
        if (plan["old_labels"] != label).any():
            self.stats["rejected_labels"] += 1
            return None
        return plan["q_new"], plan["q_old"], plan["new"], plan["points"], plan["old"]

    def _region_plan(self, p, row):
        """What inserting ``p`` would make, when its conflict region consists of finite tets
        and contains ``row``, else None: a dict with ``old`` (the region's quads),
        ``old_labels``, ``new`` (the new tets as quads into ``points``: the region's vertices,
        then ``p``), ``owners`` (each new tet's label: that of the region tet whose boundary face
        it stands on), ``q_new`` / ``q_old`` (smallest dihedral angle of the new labelled tets /
        of the region's labelled tets), ``faces`` and ``pairs`` (the new interface triangles,
        into ``points``, and their label pairs: ``p`` joined to each boundary edge whose two
        faces have different owners), ``removed`` (the region's interior interface triangles,
        global vertex ids) and ``used`` (the global ids behind ``points[:-1]``)."""
        tri, cx = self.tri, self.cx
        region = tri.conflict_region(p, hint=int(row))
        if len(region) == 0 or len(region) > MAX_REGION or row not in region:
            return None
        tv, tn, lab = tri.tet_vertices, tri.tet_neighbors, cx.tet_labels
        quads = tv[region]
        if (quads < 0).any():
            self.stats["rejected_labels"] += 1
            return None
        labels = lab[region]
        inside = np.isin(tn[region], region)
        faces, owners = [], []
        for j in range(4):
            sel = ~inside[:, j]
            if sel.any():
                # the face opposite vertex j, oriented so that (face, p) is positive like the tet
                # with p in place of vertex j
                faces.append(np.where(np.arange(4)[None, :] == j, -1, quads[sel]))
                owners.append(labels[sel])
        new = np.concatenate(faces)  # -1 marks p's place
        owners = np.concatenate(owners).astype(np.int64)
        used = unique(quads)
        points = np.vstack([tri.points[used], p[None, :]])
        remap = np.full(new.shape, len(used), np.int64)
        remap[new >= 0] = np.searchsorted(used, new[new >= 0])
        old_local = np.searchsorted(used, quads)
        plan = {"old": quads, "old_labels": labels, "new": remap, "owners": owners, "points": points, "used": used,
                "q_new": _min_dihedral(points, remap[owners != 0]),
                "q_old": _min_dihedral(points, old_local[labels != 0])}
        if (labels == labels[0]).all():
            plan["faces"], plan["removed"] = np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
            plan["pairs"], plan["removed_pairs"] = np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)
            return plan
        # boundary edges (each in two boundary faces) whose faces have different owners
        tris = np.sort(remap, axis=1)[:, :3]  # p's index is the largest
        edges = np.concatenate([tris[:, [0, 1]], tris[:, [0, 2]], tris[:, [1, 2]]])
        who = np.tile(owners, 3)
        order = np.lexsort((who, edges[:, 1], edges[:, 0]))
        edges, who = edges[order], who[order]
        first = np.flatnonzero((edges[0::2] == edges[1::2]).all(axis=1) & (who[0::2] != who[1::2])) * 2
        plan["faces"] = np.column_stack([edges[first], np.full(len(first), len(used))])
        plan["pairs"] = np.column_stack([who[first], who[first + 1]])
        across = lab[tn[region]]
        k, j = np.nonzero(inside & (across != labels[:, None]) & (labels[:, None] < across))  # each face once
        plan["removed"] = np.asarray([[int(x) for i, x in enumerate(quads[a]) if i != b] for a, b in zip(k, j)],
                                     np.int64).reshape(-1, 3)
        plan["removed_pairs"] = np.column_stack([labels[k], across[k, j]]).astype(np.int64)
        return plan

    def try_sliver(self, row) -> bool:
        """Insert the best admissible candidate point for the sliver at tet ``row``."""
        tri, cx = self.tri, self.cx
        label = int(cx.tet_labels[row])
        quad = tri.tet_vertices[row].astype(np.int64)
        self.stats["slivers_tried"] += 1
        best = None
        tri_points = tri.points
        if len(self.mark) < tri.tet_vertices.shape[0]:
            self.mark = np.zeros(tri.tet_vertices.shape[0], np.int64)
        for p in self._candidates(quad):
            self.stats["candidates"] += 1
            region = tri.conflict_region(p, hint=int(row))
            if len(region) == 0 or len(region) > MAX_REGION or row not in region:
                continue
            self.stamp += 1
            code, q_new, q_old, _ = K.insertion_plan(tri_points, tri.tet_vertices, tri.tet_neighbors, cx.tet_labels,
                                                     region.astype(np.int64), label, float(p[0]), float(p[1]),
                                                     float(p[2]), self.mark, self.stamp)
            if code != K.INSERT_OK:
                self.stats["rejected_labels"] += 1
                continue
            if q_new <= q_old + 1e-9:
                self.stats["rejected_quality"] += 1
                continue
            if best is None or q_new > best[1]:
                best = (p, q_new)
                if q_new >= GOOD_ENOUGH:
                    break
        if best is None:
            return False
        p = best[0]
        q_new, q_old, new_local, points, old_quads = self._plan(p, row, label)
        if self.criteria is not None:
            old_bad = self._cell_badness(tri.points, old_quads, np.full(len(old_quads), label))
            if self._cell_badness(points, new_local, np.full(len(new_local), label)) > max(CELL_SLACK, old_bad) + 1e-9:
                self.stats["rejected_cells"] += 1
                return False
        res = self._insert_point(p, row, KIND_INTERIOR)
        if res is None:
            return False
        cx.tet_labels[res.created] = label
        # the insertion made exactly the predicted tets (the same exact conflict region): check
        created_q = _min_dihedral(tri.points, tri.tet_vertices[res.created].astype(np.int64))
        hidden = (tri.vertex_status[unique(old_quads)] != 0).any()
        if len(res.created) != len(new_local) or hidden or created_q <= q_old + 1e-9:
            self._revert(res.vertex, old_quads, label)
            return False
        self.stats["points_inserted"] += 1
        return True

    def _insert_point(self, p, row, kind):
        """Insert ``p`` into the triangulation (located from tet ``row``) as a vertex of
        ``kind``; the insertion's result, or None when it did not insert."""
        tri, cx = self.tri, self.cx
        res = tri.insert(p, hint=int(row))
        if res.status != "inserted":
            return None
        cx.fit()
        if len(cx.vertex_kind) < tri.n_vertices:
            grown = np.zeros(max(tri.n_vertices, 2 * len(cx.vertex_kind)), np.int8)
            grown[: len(cx.vertex_kind)] = cx.vertex_kind
            cx.vertex_kind = grown
        cx.vertex_kind[res.vertex] = kind
        return res

    def _edge_interface_faces(self, u, w) -> int:
        """The number of interface faces (any label pair) that contain edge ``uw``."""
        tri, lab = self.tri, self.cx.tet_labels
        tv, tn = tri.tet_vertices, tri.tet_neighbors
        seen = set()
        for t in tri.incident_tets(int(u)):
            q = tv[t]
            if w not in q:
                continue
            for j in range(4):
                if q[j] == u or q[j] == w or lab[t] == lab[tn[t, j]]:
                    continue
                seen.add(tuple(sorted(int(x) for x in np.delete(q, j))))
        return len(seen)

    def try_flip(self, row, facet_angle: float) -> bool:
        """For a sliver with exactly two interface faces, both against one label ``M``: give it
        ``M`` (the interface there takes the sliver's two other faces, the other diagonal of
        the same quad) and insert a point on ``M``'s side; or, when ``M`` is the outside, just
        leave the sliver out of the mesh. Kept when the patch stays the same surface (the old
        diagonal lies in no other interface face, the new one in none before), the new
        triangles keep their smallest angle at least ``min(facet_angle, the old ones')``, and
        the sliver is thin (``FLIP_THICKNESS`` of facet_distance); otherwise nothing changes."""
        tri, cx = self.tri, self.cx
        tv, tn, lab = tri.tet_vertices, tri.tet_neighbors, cx.tet_labels
        quad = tv[row].astype(np.int64)
        own = int(lab[row])
        sides = [j for j in range(4) if lab[tn[row, j]] != own]
        if len(sides) != 2 or lab[tn[row, sides[0]]] != lab[tn[row, sides[1]]]:
            return False
        other = int(lab[tn[row, sides[0]]])
        c, d = int(quad[sides[0]]), int(quad[sides[1]])  # the old faces are those without c, d
        a, b = [int(x) for x in quad if x != c and x != d]
        if self._edge_interface_faces(a, b) != 2 or self._edge_interface_faces(c, d) != 0:
            self.stats["flips_refused_topology"] += 1
            return False
        pts = tri.points
        angle = K.triangle_min_angle
        old = min(angle(pts, a, b, c), angle(pts, a, b, d))
        new = min(angle(pts, a, c, d), angle(pts, b, c, d))
        if new < min(facet_angle, old) - 1e-9:
            self.stats["flips_refused_angle"] += 1
            return False
        if self.criteria is not None and not self._near_interface(((a, c, d), (b, c, d)), (own, other)):
            self.stats["flips_refused_distance"] += 1
            return False
        lab[row] = other
        if other == 0:
            self.stats["flips_out"] += 1
            return True
        if self.try_sliver(row):
            self.stats["flips_with_insertion"] += 1
            return True
        # the insertion did not happen (nothing changed, or it was taken back: rows may differ)
        row = _row_of(tri, quad)
        if row < 0:
            raise RuntimeError("insertion: the flipped sliver is gone after an insertion was taken back")
        lab[row] = own
        return False

    def _local_interface(self, vertices):
        """Interface faces (sorted vertex triples) with their label pairs among the tets at
        ``vertices``: every face through one of them."""
        tri, lab = self.tri, self.cx.tet_labels
        tv, tn = tri.tet_vertices, tri.tet_neighbors
        near = unique(np.concatenate([tri.incident_tets(int(v)) for v in vertices]))
        faces = {}
        for t in near.tolist():
            mine = int(lab[t])
            for j in range(4):
                other = int(lab[tn[t, j]])
                if mine == other:
                    continue
                key = tuple(sorted(int(x) for k, x in enumerate(tv[t]) if k != j))
                if min(key) < 0 or key in faces:
                    continue
                faces[key] = (min(mine, other), max(mine, other))
        if not faces:
            return np.zeros((0, 3), np.int64), np.zeros((0, 2), np.int64)
        return np.asarray(list(faces), np.int64), np.asarray(list(faces.values()), np.int64)

    def _problems(self, vertices) -> int:
        """Non-manifold places among the interface faces at ``vertices``."""
        faces, pairs = self._local_interface(vertices)
        groups = non_manifold_faces(faces, pairs)
        return len(unique(groups[groups >= 0]))

    def try_fragment(self, row, facet_angle: float) -> bool:
        """For a sliver whose four neighbours all carry other labels (a piece of its label one
        tet big, typically squeezed flat between two others at their junction, where no vertex
        can move and no point fits): give it the label ``M`` of some neighbours and insert a
        point on ``M``'s side (when ``M`` is the outside, it leaves the mesh). Kept only when its
        label has another tet at one of its vertices, or, when the sliver is a whole component
        of its label in the mesh, when it holds less than ``FRAGMENT_VOLUME`` of a voxel's
        volume (then counted in ``fragments_dropped``); when the interface faces at its
        vertices have no more non-manifold places than before; when its faces that become
        interface faces keep their smallest angle at least ``min(facet_angle, the smallest of
        its four faces)`` and lie within facet_distance of the interface between their labels
        (of any two of the labels around, for a lone one, and for a flat one: thinner than
        ``FLIP_THICKNESS`` of facet_distance, counted in ``fragments_flat``); and, when ``M`` is a label, when the
        insertion succeeds. Otherwise nothing changes. The sliver's (tiny) volume moves from
        its label to ``M``."""
        tri, cx = self.tri, self.cx
        tv, tn, lab = tri.tet_vertices, tri.tet_neighbors, cx.tet_labels
        quad = tv[row].astype(np.int64)
        own = int(lab[row])
        around = lab[tn[row]].astype(np.int64)
        if (around == own).any():
            return False
        attached = False
        for v in quad.tolist():
            star = tri.incident_tets(v)
            attached |= bool(((lab[star] == own) & (star != row)).any())
        volume = abs(float(signed_volumes(tri.points, quad[None, :])[0]))
        lone = not attached  # the sliver is a whole component of its label in the mesh
        if lone and (self.oracle is None or volume >= FRAGMENT_VOLUME * float(self.oracle.resolution) ** 3):
            self.stats["fragments_refused_component"] += 1
            return False
        pts = tri.points
        angle = K.triangle_min_angle
        faces = [[int(x) for k, x in enumerate(quad) if k != j] for j in range(4)]
        floor = min(facet_angle, min(angle(pts, *f) for f in faces))
        before = self._problems(quad)
        # the label across the larger faces first
        area = [float(np.linalg.norm(np.cross(pts[f[1]] - pts[f[0]], pts[f[2]] - pts[f[0]]))) for f in faces]
        choices = sorted(set(around.tolist()), key=lambda m: -sum(a for a, l in zip(area, around) if l == m))
        for other in choices:
            new = [(faces[j], int(around[j])) for j in range(4) if around[j] != other]
            if any(angle(pts, *f) < floor - 1e-9 for f, _ in new):
                self.stats["fragments_refused_angle"] += 1
                continue
            # (a lone fragment's faces replace the island's: they must lie near its interfaces; so
            # must those of a flat attached one, which lie within its thickness of its own faces:
            # where its label is thinner than the sampling, the interface of the two labels around
            # it may not be near, one with its own label is)
            if self.criteria is not None and not all(
                    self._near_interface([f], (other, nb), among=(own, other, nb) if lone else None)
                    for f, nb in new):
                if lone or not self._flat(quad, (own, other)) or not all(
                        self._near_interface([f], (other, nb), among=(own, other, nb)) for f, nb in new):
                    self.stats["fragments_refused_distance"] += 1
                    continue
                self.stats["fragments_flat"] += 1
            lab[row] = other
            if self._problems(quad) > before:
                lab[row] = own
                self.stats["fragments_refused_topology"] += 1
                continue
            if other == 0:
                self.stats["fragments_out"] += 1
                self._count_fragment(lone, volume)
                return True
            if self.try_sliver(row):
                self.stats["fragments_with_insertion"] += 1
                self._count_fragment(lone, volume)
                return True
            row = _row_of(tri, quad)
            if row < 0:
                raise RuntimeError("insertion: the relabelled sliver is gone after an insertion was taken back")
            lab[row] = own
            self.stats["fragments_refused_insertion"] += 1
        return False

    def try_mixed(self, row, facet_angle: float) -> bool:
        """For a sliver that nothing else treats: insert a point whose conflict region holds
        tets of several labels (the sliver's circumcentre, points along its largest face's
        normal and ``MIXED_POINTS`` points drawn in its circumball), each new tet taking the
        label of the region tet whose boundary face it stands on (:meth:`_region_plan`). The
        region's boundary faces keep their labels on both sides, so the rest of the complex is
        untouched; inside the region the interface becomes the point joined to the boundary
        edges where the label changes. Candidates are taken best predicted first (the
        smallest dihedral angle of the new labelled tets, which must exceed the region's), at
        most ``MIXED_TRIES`` of them, and one is kept only when every label of the region
        keeps a tet, the new interface triangles keep their smallest angle at least
        ``min(facet_angle, that of the interface triangles they replace)`` and lie within
        facet_distance of the interface of their label pair (the oracle's bisection along their
        normals), no new tet exceeds its cell criteria by more than ``CELL_SLACK`` (nor more
        than the region's tets did), the volumes moved between labels stay within
        ``MIXED_VOLUME_BUDGET`` of each label's volume in all, and the interface faces at the
        region's vertices have no more non-manifold places than before. Otherwise nothing
        changes. Candidates put on an interface first (each moved along the sliver's normal to
        where the oracle's labels change, within the ball's radius), at most ``MIXED_TRIES`` of
        them, then as many of the others. Counted in ``mixed_inserted`` (``mixed_on_interface``
        for the first kind). Needs an oracle and the criteria (else False)."""
        tri = self.tri
        if self.oracle is None or self.criteria is None:
            return False  # nothing to judge the new interface triangles by
        quad = tri.tet_vertices[row].astype(np.int64)
        ball = self._ball_points(quad, self.mixed_rng, MIXED_POINTS)
        if ball is None:
            return False
        self.stats["mixed_tried"] += 1
        points = np.concatenate(ball)
        # the candidates put on an interface along the sliver's normal come first: the new
        # vertex is then an interface vertex on the image's interface
        normal = _largest_face_normal(tri.points[quad])
        reach = np.linalg.norm(points - ball[0][0], axis=1).max(initial=0.0)
        on, _, _ = self.oracle.intersect(points - reach * normal, points + reach * normal,
                                         relative_error=self.relative_error)
        on = np.asarray(on, np.float64)
        on = on[np.isfinite(on).all(axis=1)]
        plans = []
        angle = K.triangle_min_angle
        for k, p in enumerate(np.concatenate([on, points])):
            plan = self._region_plan(p, row)
            if plan is None or len(plan["faces"]) == 0 or plan["q_new"] <= plan["q_old"] + 1e-9:
                continue
            if set(plan["owners"].tolist()) != set(plan["old_labels"].tolist()):
                continue  # a label of the region would lose its tets there
            pts = tri.points
            floor = min([facet_angle] + [angle(pts, *f) for f in plan["removed"]])
            loc = plan["points"]
            if min(angle(loc, *f) for f in plan["faces"]) < floor - 1e-9:
                continue
            plans.append((k >= len(on), -plan["q_new"], k, p, plan))
        plans.sort(key=lambda x: x[:3])
        projected = [x for x in plans if not x[0]][:MIXED_TRIES]
        for raw, _, _, p, plan in projected + [x for x in plans if x[0]][:MIXED_TRIES]:
            if self._mixed_insert(row, quad, p, plan, KIND_INTERIOR if raw else KIND_SURFACE):
                self.stats["mixed_inserted"] += 1
                self.stats["mixed_on_interface"] += int(not raw)
                return True
            row = _row_of(tri, quad)
            if row < 0:
                raise RuntimeError("insertion: the sliver is gone after an insertion was taken back")
        return False

    def _mixed_insert(self, row, quad, p, plan, kind) -> bool:
        """Make the insertion ``plan`` of :meth:`try_mixed` (the new vertex of ``kind``) and keep
        it if its checks pass."""
        tri, cx = self.tri, self.cx
        old, old_labels, owners = plan["old"], plan["old_labels"], plan["owners"]
        old_bad = self._cell_badness(tri.points, old, old_labels)  # (try_mixed runs with criteria only)
        if self._cell_badness(plan["points"], plan["new"], owners) > max(CELL_SLACK, old_bad) + 1e-9:
            self.stats["rejected_cells"] += 1
            return False
        n = int(max(cx.tet_labels.max(initial=0), owners.max(initial=0))) + 1
        if self.volume is None or len(self.volume) < n:
            lt = cx.labelled_tets()
            self.volume = volumes_by_label(lt.points, lt.tets, lt.labels, n)
            self.drift = np.zeros(n) if self.drift is None else np.pad(self.drift, (0, n - len(self.drift)))
        delta = (volumes_by_label(plan["points"], plan["new"], owners, n)
                 - volumes_by_label(tri.points, old, old_labels, n))
        drift = self.drift + delta
        if np.any(np.abs(drift) > MIXED_VOLUME_BUDGET * self.volume + 1e-12):
            self.stats["mixed_refused_volume"] += 1
            return False
        vertices = unique(old)
        before = self._problems(vertices)
        res = self._insert_point(p, row, kind)
        if res is None:
            return False
        v = int(res.vertex)
        created = np.asarray(res.created, np.int64)
        hidden = (tri.vertex_status[vertices] != 0).any()
        if len(created) != len(plan["new"]) or hidden:
            self._revert(v, old, old_labels)
            return False
        # each created tet stands on one boundary face of the region: its owner's label
        used = plan["used"]
        want = np.sort(np.where(plan["new"] < len(used), used[np.minimum(plan["new"], len(used) - 1)], v), axis=1)
        cx.tet_labels[created] = labels_by_quad(want, owners, tri.tet_vertices[created])
        faces = np.where(plan["faces"] < len(used), used[np.minimum(plan["faces"], len(used) - 1)], v)
        if not self._no_farther(faces, plan["pairs"], plan["removed"], plan["removed_pairs"]):
            self.stats["mixed_refused_distance"] += 1
            self._revert(v, old, old_labels)
            return False
        if self._problems(np.append(vertices, v)) > before:
            self.stats["mixed_refused_topology"] += 1
            self._revert(v, old, old_labels)
            return False
        self.drift = drift
        return True

    def _no_farther(self, faces, pairs, removed, removed_pairs) -> bool:
        """Whether the interface triangles ``faces`` (with ``pairs``) that replace ``removed``
        (with ``removed_pairs``) are at least as near the image's interfaces: every new one
        lies within facet_distance of the interface of its pair (:meth:`_near_mask`), or the
        area of those that do not is at most the area of the replaced ones that did not (where
        the labels there are thinner than the sampling, the replaced triangles may already miss
        it: a region labelled against the image)."""
        near = self._near_mask(faces, pairs)
        if near.all():
            return True
        pts = self.tri.points

        def area(t):
            return float(np.linalg.norm(np.cross(pts[t[:, 1]] - pts[t[:, 0]], pts[t[:, 2]] - pts[t[:, 0]]), axis=1).sum())

        was_near = self._near_mask(removed, removed_pairs)
        return area(faces[~near]) <= area(removed[~was_near]) + 1e-12

    def _count_fragment(self, lone: bool, volume: float):
        if lone:
            self.stats["fragments_dropped"] += 1
            self.stats["fragments_dropped_volume"] += volume

    def _distance_limits(self, centres, pairs) -> np.ndarray:
        """(K,): the smaller facet_distance of the two labels of each row of ``pairs`` (K, 2)
        at each of the points ``centres`` (K, 3); ``inf`` where unconstrained."""
        k = len(centres)
        limit = self.criteria.facet_distance.evaluate_sides(np.vstack([centres, centres]),
                                                            np.concatenate([pairs[:, 0], pairs[:, 1]]))
        return np.minimum(limit[:k], limit[k:])

    def _flat(self, quad, pair) -> bool:
        """Whether the tet ``quad`` is thinner than ``FLIP_THICKNESS`` of the facet_distance of
        the labels ``pair`` at its centroid (always, where that distance is unconstrained)."""
        pts = self.tri.points
        limit = float(self._distance_limits(pts[quad].mean(axis=0)[None, :], np.asarray([pair], np.int64))[0])
        return not np.isfinite(limit) or _thickness(pts[quad]) <= FLIP_THICKNESS * limit

    def _near_interface(self, triangles, pair, among=None) -> bool:
        """Whether each triangle's circumcentre is within facet_distance of the interface between
        the labels ``pair``, along the triangle's normal (the oracle's bisection); with
        ``among`` (labels), of an interface between any two of them."""
        tris = np.asarray(triangles, np.int64).reshape(-1, 3)
        pairs = np.tile(np.asarray(pair, np.int64), (len(tris), 1))
        return bool(self._near_mask(tris, pairs, among=among, shared=True).all())

    def _near_mask(self, tris, pairs, among=None, shared=False) -> np.ndarray:
        """:meth:`_near_interface` per triangle, each with its own label pair (rows of ``pairs``);
        the facet_distance limit of each triangle is that of its pair at its circumcentre, or,
        with ``shared``, the smallest of those limits for every triangle."""
        pts = self.tri.points
        p0, p1, p2 = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
        n = np.cross(p1 - p0, p2 - p0)
        n2 = (n * n).sum(axis=1)
        out = n2 > 0
        if not out.any():
            return out
        cc = triangle_circumcentres(p0, p1, p2)
        limit = self._distance_limits(cc, pairs)
        if shared:
            limit = np.full(len(limit), limit.min())
        free = out & ~np.isfinite(limit)
        check = out & np.isfinite(limit)
        if self.oracle is None:
            if check.any():
                check &= _thickness(pts[unique(tris[check])]) <= FLIP_THICKNESS * limit.min(where=check, initial=np.inf)
            return free | check
        if check.any():
            nrm = n[check] / np.sqrt(n2[check])[:, None]
            reach = limit[check][:, None]
            on, la, lb = self.oracle.intersect(cc[check] - reach * nrm, cc[check] + reach * nrm,
                                               relative_error=self.relative_error)
            ok = np.isfinite(np.asarray(on, np.float64)).all(axis=1)
            la, lb = np.asarray(la), np.asarray(lb)
            pa, pb = pairs[check, 0], pairs[check, 1]
            if among is None:
                ok &= ((la == pa) & (lb == pb)) | ((la == pb) & (lb == pa))
            else:
                ok &= np.isin(la, list(among)) & np.isin(lb, list(among)) & (la != lb)
            check[check] = ok
        return free | check

    def _revert(self, v, old_quads, labels):
        """Remove the inserted vertex: the tets before come back; give them ``labels`` (one
        label, or one per row of ``old_quads``)."""
        tri, cx = self.tri, self.cx
        tri.remove(int(v))
        cx.fit()
        labels = np.broadcast_to(np.asarray(labels), (len(old_quads),))
        want = {tuple(sorted(q)): int(lab) for q, lab in zip(old_quads.tolist(), labels.tolist())}
        for u in unique(old_quads):
            for t in tri.incident_tets(int(u)):
                key = tuple(sorted(tri.tet_vertices[t].tolist()))
                if key in want:
                    cx.tet_labels[t] = want[key]
        cx.vertex_kind[v] = 0
        self.stats["reverted"] += 1


def insert(complex_: LabelledComplex, oracle=None, *, sliver_bound: float = 10.0, max_iterations: int = 4,
           flip: bool = True, facet_angle: float = 25.0, relative_error: float = 1e-3, criteria=None, seed: int = 0,
           time_limit=None, progress=None) -> dict:
    """Sliver-driven point insertion into a labelled complex, in place (see the module notes).

    Parameters
    ----------
    complex_ : LabelledComplex
    oracle : LabelOracle, optional
        The oracle the complex was refined from: a flip's new interface triangles must lie
        within facet_distance of its interface (without one, a flip is judged by the sliver's
        thickness). Insertions do not use it: the point goes inside one label's region, which
        the conflict region's labels decide.
    sliver_bound : float
        Labelled tets with a smallest dihedral angle below this (degrees) are treated, worst
        first.
    max_iterations : int
        Passes over the slivers (a pass stops the iterations when it inserts nothing).
    flip : bool
        When no point can be inserted for a sliver carrying two interface triangles against
        one label, try the 2-2 flip of the interface there, then an insertion on the other
        side (:meth:`Inserter.try_flip`); for a sliver whose four neighbours carry other labels,
        give it one of theirs (:meth:`Inserter.try_fragment`); failing these, a point whose
        conflict region holds several labels (:meth:`Inserter.try_mixed`); and a last vertex
        move for the worst slivers left. False: interface faces never change and no vertex
        moves.
    facet_angle : float
        A flip keeps the smallest angle of the new interface triangles at least
        ``min(facet_angle, the old ones')``.
    relative_error : float
        Bisection tolerance of the oracle, relative to its resolution.
    criteria : imgmesh.criteria.Criteria, optional
        The refinement's criteria: no new tet may exceed its cell criteria by more than
        ``CELL_SLACK`` (nor more than the tets it replaces). None: no such bound.
    seed : int
        Seed of the random candidate directions (deterministic for a given seed).
    time_limit : float, optional
        Seconds after which the pass stops (between two slivers).
    progress : callable, optional
        Called with a dict (``iteration``, ``done``, ``of``, ``slivers``) every 100 slivers and
        after each pass.

    Returns
    -------
    dict
        ``complete``, ``stop_reason``, ``iterations``, ``slivers_tried``, ``candidates``,
        ``points_inserted`` (also as ``moves_tried`` / ``moves_kept``), rejection counts,
        flips and fragments (``fragments_dropped``: lone slivers that left their label, and
        ``fragments_dropped_volume``), mixed insertions (``mixed_tried``, ``mixed_inserted``,
        ``mixed_refused_*``), ``last_moves``,
        ``seconds``, ``min_dihedral_before``/``after``, ``slivers_before``/``after``.
    """
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise ValueError(f"max_iterations: expected a positive integer, got {max_iterations!r}")
    start = time.perf_counter()
    ins = Inserter(complex_, oracle=oracle, criteria=criteria, relative_error=relative_error,
                   rng=np.random.default_rng(seed))
    tri = complex_.triangulation
    ids, q = labelled_quality(complex_)
    before = (float(q.min(initial=180.0)), int((q < sliver_bound).sum()))
    stopped = False
    it = 0
    for it in range(1, max_iterations + 1):
        sel = q < sliver_bound
        order = np.argsort(q[sel], kind="stable")
        todo = tri.tet_vertices[ids[sel][order]].astype(np.int64).copy()
        done = 0
        for k, quad in enumerate(todo):
            if time_limit is not None and time.perf_counter() - start > time_limit:
                stopped = True
                break
            if progress is not None and k % 100 == 99:
                progress({"iteration": it, "done": k + 1, "of": len(todo)})
            row = _row_of(tri, quad)
            if row < 0 or complex_.tet_labels[row] == 0:
                continue  # gone already (an earlier insertion replaced it)
            if ins.try_sliver(row):
                done += 1
                continue
            # (a candidate taken back may have moved the sliver to another row)
            row = _row_of(tri, quad)
            if flip and row >= 0 and ins.try_flip(row, facet_angle):
                done += 1
                continue
            row = _row_of(tri, quad)
            if flip and row >= 0 and ins.try_fragment(row, facet_angle):
                done += 1
                continue
            row = _row_of(tri, quad)
            if flip and row >= 0 and ins.try_mixed(row, facet_angle):
                done += 1
        ids, q = labelled_quality(complex_)
        if progress is not None:
            progress({"iteration": it, "done": len(todo), "of": len(todo), "slivers": int((q < sliver_bound).sum())})
        logger.info("insertion pass %d: %d points inserted for %d slivers; min dihedral %.3g", it, done, len(todo),
                    q.min(initial=180.0))
        if stopped or done == 0:
            break
    moved = 0
    if flip and not stopped and (q < sliver_bound).any():
        # the worst few left: a hard search for one vertex move each, then one more insertion
        sel = q < sliver_bound
        order = np.argsort(q[sel], kind="stable")[:LAST_MOVES]
        mover = VertexMover(complex_, oracle, facet_angle=facet_angle, relative_error=relative_error,
                            rng=np.random.default_rng(seed), criteria=criteria)
        # interior vertices first; interface vertices go back onto their interface through the
        # oracle, so without one only interior vertices move
        dims = (DIM_JUNCTION, DIM_SURFACE, DIM_INTERIOR) if oracle is not None else (DIM_INTERIOR,)
        for quad in tri.tet_vertices[ids[sel][order]].astype(np.int64).copy():
            if time_limit is not None and time.perf_counter() - start > time_limit:
                stopped = True
                break
            if _row_of(tri, quad) < 0:
                continue
            movable = sorted((int(x) for x in quad if mover.dims[x] in dims), key=lambda x: -int(mover.dims[x]))
            for x in movable:
                if mover.try_vertex(x, quad, HARD_EFFORT):
                    moved += 1
                    break
        if moved:
            ids, q = labelled_quality(complex_)
            sel = q < sliver_bound
            for quad in tri.tet_vertices[ids[sel][np.argsort(q[sel], kind="stable")]].astype(np.int64).copy():
                row = _row_of(tri, quad)
                if row >= 0 and complex_.tet_labels[row] != 0:
                    ins.try_sliver(row)
            ids, q = labelled_quality(complex_)
        logger.info("insertion: %d of the %d worst slivers left moved; min dihedral %.3g", moved, len(order),
                    q.min(initial=180.0))
    stats = {"complete": not stopped,
             "stop_reason": f"time limit of {time_limit:.3g} s reached" if stopped else "",
             "iterations": it, "last_moves": moved}
    stats.update(ins.stats)
    stats.update({"moves_tried": ins.stats["slivers_tried"], "moves_kept": ins.stats["points_inserted"],
                  "seconds": time.perf_counter() - start, "min_dihedral_before": before[0],
                  "slivers_before": before[1], "min_dihedral_after": float(q.min(initial=180.0)),
                  "slivers_after": int((q < sliver_bound).sum())})
    if stopped:
        logger.warning("insertion stopped: %s", stats["stop_reason"])
    return stats
