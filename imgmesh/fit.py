"""Volume fitting: the last pass of :func:`imgmesh.mesh` (:func:`fit_volumes`).

A mesh whose interface vertices lie on a curved interface is a polyhedron inscribed in it:
every triangle is a chord, so each structure loses the volume between its triangles and its
surface. On thick structures that is a fraction of a percent; on structures only a few
samples across it is not (a tube with 6 vertices around keeps 83% of its cross-section, a
ball meshed as an octahedron 32% of its volume), and refining until the chords are short
enough costs vertices everywhere on such a structure.

This pass moves interface vertices a little along the interface normals so that every
connected piece of every label gets the volume of the image component(s) it stands for.
Pieces off by more than ``ACTIVE_ERROR`` (and not short of more than ``MAX_DEFICIT``: the
mesh hardly has those) are fitted; each gets an offset ``lambda``; an interface triangle
between pieces ``a`` and ``b`` is asked to move by ``lambda_a - lambda_b`` along its normal
from ``a`` into ``b`` (the outside, pieces without a reference and pieces not fitted count as
0), and each vertex takes the displacement that fits the offsets of its triangles best in
least squares (weighted by area, slightly regularised: a surface vertex moves along its
normal, a junction vertex so that every sheet through it moves by its own offset). The volume
change is linear in the offsets to first order; the offsets solve that sparse system, then the
exact volumes correct it (Newton steps with the same matrix, at most ``ITERATIONS``, until a
step removes less than ``1 - STALL`` of what is missing). Pieces that the fit pushes off their
volume by more than ``ACTIVE_ERROR`` are fitted too (``PUSHED_ROUNDS`` more rounds at most): a
round stops at the step that pushes one off, and the next goes on from its offsets with that
piece added, rather than starting over.

Nothing else changes: the tets, their labels, the interface faces and patches, the vertex
dimensions. Each displacement is bounded by ``EDGE_FRACTION`` of the vertex's shortest
interface edge, and a vertex moves less (halved, up to ``BACKOFF_ROUNDS`` times, then not at
all) where a tet at it would flip or fall below ``min(a, max(m, min(ANGLE_FLOOR, LOSS * a)))``
(``a`` its smallest dihedral angle before, ``m`` the smallest of the tets at the moving
vertices), or an interface triangle at it below ``min(its smallest angle before,
facet_angle)``, or where an element would exceed a size criterion (facet_size, cell_size,
radius-edge ratio) it met before. So the pass never lowers the smallest angle of the mesh,
never breaks a criterion that held, and where it cannot give a piece its volume it reports so.

References: the reference volume of a piece is that of the voxels of its label at (or nearest
to) its tets' centroids (:meth:`oracles.LabeledImage.components_at`, face-connected
components); pieces and components that share tets are fitted together as one group. An
oracle with only ``label_volumes()`` fits whole labels; an oracle with neither is not fitted.
Surface vertices then lie off the oracle's interface by at most ``EDGE_FRACTION`` of their
shortest interface edge (``mesh.info["volume_fit"]["max_displacement"]`` says how far they
went).
"""
from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from . import _fit
from .arrays import unique
from .audit import TOLERANCE, element_figures
from ._topology import face_neighbours, rows_touching
from .geometry import OUTWARD_FACES, centroids_of_rows, interface_faces, signed_volumes
from .thin import volume_errors

logger = logging.getLogger(__name__)

__all__ = ["fit_volumes", "fitted_volume_errors", "ANGLE_FLOOR", "EDGE_FRACTION"]

#: Groups whose volume is off by more than this (relative) are fitted.
ACTIVE_ERROR = 0.01
#: Groups that lost more than this share of their volume are not (the mesh hardly has them).
MAX_DEFICIT = 0.5
#: Rounds that add the groups a fit pushed off their volume (beyond ACTIVE_ERROR) to those fitted
#: (each going on from the offsets the last one reached).
PUSHED_ROUNDS = 2
#: Newton steps on the offsets at most.
ITERATIONS = 5
#: A group counts as fitted when its volume is within this relative error of its reference.
FIT_TOLERANCE = 1e-3
#: The steps stop when one removes less than this share of the volume still missing (summed
#: over the groups): what is left is held back by the bounds.
STALL = 0.8
#: Largest displacement of a vertex, as a fraction of its shortest interface edge.
EDGE_FRACTION = 0.35
#: A tet's smallest dihedral angle may fall to this (degrees), never below its value before
#: when that was lower.
ANGLE_FLOOR = 12.0
#: A tet below ANGLE_FLOOR may keep this share of its smallest dihedral angle (not less than the
#: mesh's smallest).
LOSS = 0.75
#: Halvings of a vertex's displacement before it is left where it was.
BACKOFF_ROUNDS = 6
#: Tikhonov weight of the per-vertex least squares (relative to the vertex's triangle area).
REGULARIZATION = 0.02
#: Sweeps at most in which tets without an image component take a face neighbour's (of their label).
SWEEPS = 64



def _groups(points, tets, tet_labels, nb, oracle, subset):
    """The groups fitted, each with one reference volume: ``(group of each tet (-1: none),
    reference volume, voxel count and label of each group, kind of reference)``; kind None
    when the oracle gives no reference. Only tets of ``subset`` ((M,) bool) join a group.

    With ``components_at``: each tet takes the image component of its label at its centroid
    (tets farther than the oracle's radius from any voxel of their label take that of a
    face neighbour of their label, sweeping until none changes); components that face-adjacent
    tets of one label join are one group (a piece of the mesh spanning several components).
    With ``label_volumes`` only: one group per label."""
    m = len(tets)
    components_at = getattr(oracle, "components_at", None)
    if callable(components_at):
        ids = np.full(m, -1, np.int64)
        rows = np.flatnonzero(subset)
        # (compiled, on numba's threads for large meshes: the values of
        # (((p0 + p1) + p2) + p3) / 4 without four gathered copies; int32 rows as the
        # triangulation's, so that the kernel is compiled once)
        centroids = centroids_of_rows(tets.astype(np.int32), points, rows)
        got, comp_voxels, comp_volumes, _ = components_at(centroids, tet_labels[rows])
        ids[rows] = np.asarray(got, np.int64)
        # the face-adjacent pairs t < s of subset tets of one label (read from the subset's rows
        # only: a trial fit of a few labels does not scan every tet); tets without a component
        # take a neighbour's; the component pairs that such pairs join
        joins = _fit.component_sweep(rows, np.ascontiguousarray(nb, np.int64), np.ascontiguousarray(subset, np.bool_),
                                     np.ascontiguousarray(tet_labels, np.int64), ids, SWEEPS)
        n_comp = len(comp_volumes)
        graph = sp.coo_matrix((np.ones(len(joins)), (joins[:, 0], joins[:, 1])), shape=(n_comp, n_comp))
        _, comp_root = connected_components(graph, directed=False)
        reached = np.zeros(n_comp, np.bool_)
        reached[ids[ids >= 0]] = True
        used, comp_group = np.unique(np.where(reached, comp_root, -1), return_inverse=True)
        if len(used) and used[0] == -1:  # the unreached components: no group
            comp_group = comp_group - 1
            used = used[1:]
        n_groups = len(used)
        ok = comp_group >= 0
        target = np.bincount(comp_group[ok], weights=np.asarray(comp_volumes, np.float64)[ok], minlength=n_groups)
        voxels = np.bincount(comp_group[ok], weights=np.asarray(comp_voxels, np.float64)[ok],
                             minlength=n_groups).astype(np.int64)
        tet_group = np.where(ids >= 0, comp_group[np.maximum(ids, 0)], -1)
        group_label = np.zeros(n_groups, np.int64)
        group_label[tet_group[tet_group >= 0]] = tet_labels[tet_group >= 0]
        return tet_group, target, voxels, group_label, "components"
    label_volumes = getattr(oracle, "label_volumes", None)
    if callable(label_volumes):
        ref = {int(k): float(v) for k, v in label_volumes().items()}
        counts = getattr(oracle, "voxel_counts", None)
        counts = {int(k): int(v) for k, v in counts().items()} if callable(counts) else {}
        values = np.array(sorted(ref), np.int64)
        pos = np.minimum(np.searchsorted(values, tet_labels), max(len(values) - 1, 0))
        known = (values[pos] == tet_labels) & subset if len(values) else np.zeros(m, np.bool_)
        tet_group = np.where(known, pos, -1)
        target = np.array([ref[int(v)] for v in values])
        voxels = np.array([counts.get(int(v), -1) for v in values], np.int64)
        return tet_group, target, voxels, values, "labels"
    return None, None, None, None, None


def fit_volumes(points, tets, tet_labels, faces, face_patches, oracle, criteria, *, neighbours=None,
                progress=None, groups: bool = False, only=None) -> tuple[np.ndarray, dict]:
    """Move interface vertices so that every piece of every label has its reference volume.

    Parameters
    ----------
    points : (N, 3) float64
    tets : (M, 4) int
        Positively oriented.
    tet_labels : (M,) int
        Non-zero labels.
    faces : (F, 3) int
        The mesh's interface triangles and ``face_patches (F, 2)`` their label pairs (the
        facet criteria are kept on them).
    oracle : LabelOracle
        With ``components_at`` (image oracles) or ``label_volumes``; otherwise nothing moves.
    criteria : imgmesh.criteria.Criteria
        The criteria an element that met them must keep meeting.
    neighbours : (M, 4) int, optional
        Tet across face j (-1: none); computed when not given.
    progress : callable, optional
        Called with a dict (``iteration``, ``worst_error``) after each step.
    only : iterable of int, optional
        Fit the pieces of these labels only (the others stay as they are).
    groups : bool
        Also return ``report["group_table"]``: per group, ``label``, ``voxels`` (-1: unknown),
        ``reference`` volume, ``error_before`` and ``error_after`` (arrays).

    Returns
    -------
    points : (N, 3) float64
        The new positions (a new array).
    report : dict
        ``fitted`` (bool), ``reference`` ("components", "labels" or None; with ``reason``
        when None), ``groups`` (with a reference), ``groups_off`` (fitted: off by more than
        ``ACTIVE_ERROR``), ``groups_out_of_reach`` (short of more than ``MAX_DEFICIT``, not
        fitted), ``groups_fitted`` (within ``FIT_TOLERANCE`` after), ``groups_off_after``,
        ``worst_error_before`` / ``after`` (relative, signed, of the group within reach
        farthest from its reference), ``moved`` (vertices), ``held_back`` (vertices moved less
        than asked), ``max_displacement`` (world units) and ``max_displacement_edges`` (in
        shortest interface edges), ``iterations`` (of the last round), ``rounds``, ``seconds``.
    """
    start = time.perf_counter()
    tets = np.ascontiguousarray(tets, dtype=np.int64).reshape(-1, 4)
    nb = face_neighbours(tets) if neighbours is None else np.asarray(neighbours, np.int64).reshape(-1, 4)
    force = None
    rounds = 0
    grouping = None  # the groups are those of the unmoved mesh: found once for every round
    warm = None  # where the last round stopped: the next one goes on from there
    for rounds in range(1, PUSHED_ROUNDS + 2):
        new, report, pushed, grouping, warm = _fit_once(
            points, tets, tet_labels, faces, face_patches, oracle, criteria, neighbours=nb, progress=progress,
            groups=groups, only=only, force=force, grouping=grouping, warm=warm, more_rounds=rounds <= PUSHED_ROUNDS)
        if pushed is None or not pushed.any():
            break
        # groups the fitted ones pushed off their volume are fitted too
        force = pushed if force is None else force | pushed
    report["rounds"] = rounds
    report["seconds"] = time.perf_counter() - start
    return new, report


def _fit_once(points, tets, tet_labels, faces, face_patches, oracle, criteria, *, neighbours, progress, groups,
              only, force, grouping=None, warm=None, more_rounds=False):
    """One fit of the groups off (and of ``force``, a bool per group); returns ``(points,
    report, pushed, grouping, warm)``, ``pushed`` the groups not fitted that the fit moved off
    their volume (None when nothing was fitted), ``grouping`` what :func:`_groups` gave and
    ``warm`` the offsets per group and step scales per vertex reached (pass both back for another
    round on the same mesh, which then goes on from there). With ``more_rounds`` the steps stop
    as soon as a group is pushed off (another round fits it), instead of going on."""
    start = time.perf_counter()
    points = np.ascontiguousarray(points, dtype=np.float64)
    tets = np.ascontiguousarray(tets, dtype=np.int64).reshape(-1, 4)
    labels = np.asarray(tet_labels, np.int64).reshape(-1)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    pairs = np.asarray(face_patches, np.int64).reshape(-1, 2)
    n, m = len(points), len(tets)
    report = {"fitted": False, "reference": None, "groups": 0, "groups_fitted": 0, "worst_error_before": None,
              "worst_error_after": None, "moved": 0, "held_back": 0, "max_displacement": 0.0,
              "max_displacement_edges": 0.0, "iterations": 0}
    if m == 0:
        report["seconds"] = time.perf_counter() - start
        return points.copy(), report, None, grouping, None
    if grouping is None:
        subset = np.ones(m, np.bool_) if only is None else np.isin(labels, np.asarray(list(only), np.int64))
        grouping = _groups(points, tets, labels, neighbours, oracle, subset)
    tet_group, target, group_voxels, group_label, kind = grouping
    if kind is None:
        report["reason"] = "the oracle gives no reference volume (components_at or label_volumes)"
        report["seconds"] = time.perf_counter() - start
        return points.copy(), report, None, grouping, None
    report["reference"] = kind
    n_groups = len(target)

    grouped = np.flatnonzero(tet_group >= 0)  # the tets of the groups: only these are measured
    grouped_tets, grouped_of = tets[grouped], tet_group[grouped]

    def group_volumes(pts):
        return np.bincount(grouped_of, weights=signed_volumes(pts, grouped_tets), minlength=n_groups)

    current = group_volumes(points)
    with np.errstate(divide="ignore", invalid="ignore"):
        err0 = np.where(target > 0, current / target - 1.0, 0.0)
    reachable = (target > 0) & (err0 > -MAX_DEFICIT)
    # (no group at all when the labels asked have no tets left: nothing to fit)
    worst0 = int(np.argmax(np.where(reachable, np.abs(err0), -1.0))) if reachable.any() else -1
    report["worst_error_before"] = float(err0[worst0]) if worst0 >= 0 else 0.0
    # groups off by more than ACTIVE_ERROR are fitted; those that lost most of their volume
    # (the mesh hardly has them) are not
    active = (target > 0) & (np.abs(err0) > ACTIVE_ERROR) & (err0 > -MAX_DEFICIT)
    if force is not None:
        active |= force & (target > 0)
    report["groups"] = int((target > 0).sum())
    report["groups_off"] = int(active.sum())
    report["groups_out_of_reach"] = int(((target > 0) & (err0 <= -MAX_DEFICIT)).sum())

    # the faces that move: between a fitted group and anything else, found from the fitted
    # groups' tets (each face once: from the lower tet row when both sides are fitted), oriented
    # outward of the tet they are found from; the outside, pieces without a reference and
    # groups not fitted stay put
    tet_active = np.zeros(m + 1, np.bool_)  # the extra entry stands for "no tet" (-1)
    tet_active[grouped] = active[grouped_of]
    rows = np.flatnonzero(tet_active[:m])
    t_idx = np.repeat(rows, 4)
    j_idx = np.tile(np.arange(4), len(rows))
    s_idx = neighbours[rows].reshape(-1)
    g_t = tet_group[t_idx]
    s_on = tet_active[s_idx]  # s_idx == -1 reads the extra entry
    g_s = np.where(s_on, tet_group[np.maximum(s_idx, 0)], -1)
    differ = (g_t != g_s) & (~s_on | (s_idx > t_idx))
    ft, fj, fa, fb = t_idx[differ], j_idx[differ], g_t[differ], g_s[differ]
    fv = tets[ft[:, None], OUTWARD_FACES[fj]]  # (F', 3): the face opposite vertex fj

    def table(err_after):
        if not groups:
            return
        report["group_table"] = {"label": group_label, "voxels": group_voxels, "reference": target,
                                 "error_before": err0, "error_after": err_after}

    if len(fv) == 0 or not active.any():
        report.update(fitted=True, worst_error_after=report["worst_error_before"], groups_off_after=report["groups_off"])
        table(err0)
        report["seconds"] = time.perf_counter() - start
        return points.copy(), report, None, grouping, None
    p0, p1, p2 = points[fv[:, 0]], points[fv[:, 1]], points[fv[:, 2]]
    cross = np.cross(p1 - p0, p2 - p0)
    opposite = points[tets[ft, fj]]
    flip = np.einsum("ij,ij->i", cross, opposite - p0) > 0
    cross[flip] *= -1.0
    area = 0.5 * np.linalg.norm(cross, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        normal = np.where(area[:, None] > 0, cross / (2.0 * area[:, None]), 0.0)
    nf = len(fv)

    # per-vertex least squares: G_v d = sum_f A_f n_f s_f, G_v = sum_f A_f n_f n_f^T + mu A_v I
    moving = unique(fv)
    local = np.full(n, -1, np.int64)
    local[moving] = np.arange(len(moving))
    lv = local[fv]  # (F', 3)
    nv = len(moving)
    flat = lv.reshape(-1)
    gram = np.empty((nv, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            gram[:, i, j] = gram[:, j, i] = np.bincount(flat, weights=np.repeat(area * normal[:, i] * normal[:, j], 3),
                                                        minlength=nv)
    av = np.bincount(flat, weights=np.repeat(area, 3), minlength=nv)
    # (the tiny term keeps a vertex whose triangles all have zero area solvable: it then stays)
    gram += (REGULARIZATION * av + 1e-300)[:, None, None] * np.eye(3)[None]
    ginv = np.linalg.inv(gram)
    # D (3V x F'): displacement of the moving vertices per unit offset of each face
    rows, cols, vals = [], [], []
    for k in range(3):
        w = np.einsum("vij,vj->vi", ginv[lv[:, k]], normal * area[:, None])  # (F', 3)
        for c in range(3):
            rows.append(3 * lv[:, k] + c)
            cols.append(np.arange(nf))
            vals.append(w[:, c])
    D = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(3 * len(moving), nf))
    # B (F' x G): offset of each face from the group offsets (+ first side, - second side)
    act = np.flatnonzero(active)
    col = np.full(n_groups, -1, np.int64)
    col[act] = np.arange(len(act))
    ra, rb = fa >= 0, fb >= 0
    B = sp.csr_matrix((np.concatenate([np.ones(int(ra.sum())), -np.ones(int(rb.sum()))]),
                       (np.concatenate([np.flatnonzero(ra), np.flatnonzero(rb)]),
                        np.concatenate([col[fa[ra]], col[fb[rb]]]))), shape=(nf, len(act)))
    # Q (F' x 3V): first-order volume swept by each face per displacement of its vertices
    qrows = np.repeat(np.arange(nf), 9)
    qcols = (3 * lv[:, :, None] + np.arange(3)[None, None, :]).reshape(nf, 9).reshape(-1)
    qvals = np.repeat((area / 3.0)[:, None, None] * normal[:, None, :], 3, axis=1).reshape(-1)
    Q = sp.csr_matrix((qvals, (qrows, qcols)), shape=(nf, 3 * len(moving)))
    DB = (D @ B).tocsr()
    J = (B.T @ (Q @ DB)).tocsc()
    J = J + sp.identity(len(act), format="csc") * (1e-12 * max(float(abs(J).max()), 1e-300))
    solve = splu(J).solve

    # bounds: the shortest interface edge at each moving vertex (the checks below guard the rest)
    turned = fv[:, [1, 2, 0]]
    lengths = np.linalg.norm(points[turned] - points[fv], axis=2).reshape(-1)  # edges 01, 12, 20 of each face
    shortest = np.full(n, np.inf)
    np.minimum.at(shortest, fv.reshape(-1), lengths)  # (a minimum: the same whatever the order)
    np.minimum.at(shortest, turned.reshape(-1), lengths)
    touch = np.zeros(n, np.bool_)
    touch[moving] = True
    near_tets = np.flatnonzero(touch[tets].any(axis=1))
    reach = EDGE_FRACTION * shortest[moving]

    # the elements a moving vertex touches, and what they must keep
    near_faces = np.flatnonzero(touch[faces].any(axis=1)) if len(faces) else np.zeros(0, np.int64)
    sub_tets, sub_labels = tets[near_tets], labels[near_tets]
    sub_faces, sub_pairs = faces[near_faces], pairs[near_faces]

    def figures(pts, tsel, fsel):  # (one compiled pass over the tets: sizes, volumes and angles)
        return element_figures(pts, sub_tets, sub_labels, sub_faces, sub_pairs, criteria, tet_rows=tsel,
                               face_rows=fsel)

    all_t = np.arange(len(sub_tets), dtype=np.int64)
    all_f = np.arange(len(sub_faces), dtype=np.int64)
    state = figures(points, all_t, all_f)  # figures of the elements at the points last evaluated
    # a tet may lose angle down to ANGLE_FLOOR, one below it a quarter of its angle, none below
    # the smallest angle of the mesh's tets (so the mesh's smallest angle never falls)
    old_angle = np.nan_to_num(state["angle"], nan=0.0)
    lowest = float(np.nanmin(old_angle, initial=180.0))  # of the tets at moving vertices
    tet_floor = np.minimum(old_angle, np.maximum(lowest, np.minimum(ANGLE_FLOOR, LOSS * old_angle))) - 1e-9
    face_floor = np.minimum(state["facet_angle"], criteria.facet_angle) - 1e-9
    slack = 1.0 + TOLERANCE

    def ceiling(x):
        return np.maximum(np.nan_to_num(x, nan=np.inf, posinf=np.inf), slack)

    limits = {key: ceiling(state[key]) for key in ("facet_size", "cell_size", "cell_radius_edge_ratio")}
    evaluated = points.copy()

    def tet_breaks(sel):
        bad = ~(state["volume"][sel] > 0) | ~(state["angle"][sel] >= tet_floor[sel])
        bad |= state["cell_size"][sel] > limits["cell_size"][sel]
        bad |= state["cell_radius_edge_ratio"][sel] > limits["cell_radius_edge_ratio"][sel]
        return bad

    def face_breaks(sel):
        return ~(state["facet_angle"][sel] >= face_floor[sel]) | (state["facet_size"][sel] > limits["facet_size"][sel])

    # what the elements break at the points last evaluated (updated where they move)
    bad_t = tet_breaks(all_t)
    bad_f = face_breaks(all_f)

    def broken(pts):
        """(tets, faces) of the neighbourhood that the points ``pts`` break; only the elements
        at vertices that moved since the last call are measured again."""
        changed = np.zeros(n, np.bool_)
        changed[moving] = (pts[moving] != evaluated[moving]).any(axis=1)
        tsel = rows_touching(sub_tets, changed)
        fsel = rows_touching(sub_faces, changed)
        if len(tsel) or len(fsel):
            fig = figures(pts, tsel, fsel)
            for key in ("angle", "volume", "cell_size", "cell_radius_edge_ratio"):
                state[key][tsel] = fig[key]
            for key in ("facet_angle", "facet_size"):
                state[key][fsel] = fig[key]
            evaluated[moving] = pts[moving]
            bad_t[tsel] = tet_breaks(tsel)
            bad_f[fsel] = face_breaks(fsel)
        return bad_t, bad_f

    def place(lam, scale):
        """The points for offsets ``lam``, each vertex's step scaled down (``scale``, in place)
        where an element it touches would break what it must keep."""
        d = (DB @ lam).reshape(-1, 3)
        size = np.linalg.norm(d, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            d *= np.where(size > reach, reach / size, 1.0)[:, None]
        for round_ in range(BACKOFF_ROUNDS + 2):
            trial = points.copy()
            trial[moving] += scale[:, None] * d
            bad_t, bad_f = broken(trial)
            if not bad_t.any() and not bad_f.any():
                break
            hit = np.zeros(n, np.bool_)
            hit[sub_tets[bad_t].ravel()] = True
            hit[sub_faces[bad_f].ravel()] = True
            lh = local[np.flatnonzero(hit)]
            lh = lh[lh >= 0]
            scale[lh] = 0.0 if round_ >= BACKOFF_ROUNDS else 0.5 * scale[lh]
        return trial

    def pushed_off(err):  # groups not fitted that the fit moved off their volume
        return ~active & reachable & (np.abs(err) > ACTIVE_ERROR) & (np.abs(err) > np.abs(err0))

    scale = np.ones(len(moving))
    lam = np.zeros(len(act))
    new = points.copy()
    vol, err = current, err0
    if warm is not None:
        # go on from the offsets and step scales the previous round reached (the groups added
        # since start at offset 0): that round's steps are not taken again
        lam = warm[0][act].copy()
        scale = warm[1][moving].copy()
        if lam.any():
            new = place(lam, scale)
            vol = group_volumes(new)
    it = 0
    last_total = np.inf
    for it in range(1, ITERATIONS + 1):
        lam = lam + solve(target[act] - vol[act])
        new = place(lam, scale)
        vol = group_volumes(new)
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.where(target > 0, vol / target - 1.0, 0.0)
        worst = float(np.abs(err[active]).max(initial=0.0))
        if progress is not None:
            progress({"iteration": it, "worst_error": worst})
        total = float(np.abs(target[act] - vol[act]).sum())
        if worst <= FIT_TOLERANCE or (it > 1 and total > STALL * last_total):
            break
        if more_rounds and pushed_off(err).any():
            break  # the next round fits these too, from here
        last_total = total
    shift = np.linalg.norm(new[moving] - points[moving], axis=1)
    worst = int(np.argmax(np.where(reachable, np.abs(err), -1.0)))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(shortest[moving] > 0, shift / shortest[moving], 0.0)
    report.update({
        "fitted": True,
        "groups_fitted": int((active & (np.abs(err) <= FIT_TOLERANCE)).sum()),
        "groups_off_after": int(((target > 0) & (np.abs(err) > ACTIVE_ERROR) & (err0 > -MAX_DEFICIT)).sum()),
        "worst_error_after": float(err[worst]) if reachable.any() else 0.0,
        "moved": int((shift > 0).sum()),
        "held_back": int((scale < 1.0).sum()),
        "max_displacement": float(shift.max(initial=0.0)),
        "max_displacement_edges": float(rel.max(initial=0.0)),
        "iterations": it,
        "seconds": time.perf_counter() - start,
    })
    table(err)
    pushed = pushed_off(err)
    logger.info("volume fit: %d groups, worst error %.3g%% -> %.3g%%, %d vertices moved (at most %.3g, %.2f edges)",
                report["groups"], 100 * report["worst_error_before"], 100 * report["worst_error_after"],
                report["moved"], report["max_displacement"], report["max_displacement_edges"])
    lam_g = np.zeros(n_groups)
    lam_g[act] = lam
    scale_v = np.ones(n)
    scale_v[moving] = scale
    return new, report, pushed, grouping, (lam_g, scale_v)


def fitted_volume_errors(complex_, oracle, criteria, *, labels=None, min_voxels: int = 8, tolerance: float = 0.03):
    """What :func:`fit_volumes` would leave of the volume errors of ``complex_`` (whose
    positions are not changed), fitting the pieces of ``labels`` only (default all):
    ``(errors, uneven)``, ``errors`` the relative volume error of each label against
    ``oracle.label_volumes()`` after the fit and ``uneven`` the labels with a
    group of at least ``min_voxels`` voxels still off by more than ``tolerance``; None when the
    oracle gives no reference. The thin-structure sampling (:mod:`imgmesh.thin`) asks this, so
    that it refines only the labels the fit cannot mend."""
    label_volumes = getattr(oracle, "label_volumes", None)
    if not callable(label_volumes):
        return None
    lt = complex_.labelled_tets()
    # (the fit reads the faces one by one, never their order: unsorted)
    faces, pairs = interface_faces(lt.tets, lt.labels, neighbours=lt.neighbours, sort=False)
    points, report = fit_volumes(lt.points, lt.tets, lt.labels, faces, pairs, oracle, criteria,
                                 neighbours=lt.neighbours, groups=True, only=labels)
    if not report["fitted"]:
        return None
    errors = volume_errors(points, lt.tets, lt.labels, oracle)
    table = report["group_table"]
    off = (table["voxels"] >= min_voxels) & (np.abs(table["error_after"]) > tolerance)
    return errors, set(unique(table["label"][off]).tolist())
