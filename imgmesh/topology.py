"""Manifold repair of a labelled tet mesh: the last step of ``facet_topology="manifold"``.

Restricted Delaunay refinement makes every interface patch a 2-manifold wherever the label
partition itself is one at the sampling scale. Segmented images are not everywhere: two voxels
of one label touching along an edge with another label in the other two voxels (a checkerboard
configuration) form a non-manifold crossing of the *partition*, at every scale, and refining
around it only produces smaller and smaller faces until ``min_size`` stops it. Such places are
resolved here, after refinement, by relabelling the smallest piece of the star:

- around a *non-manifold patch edge* (an edge in more than two faces of one patch), the tets
  containing the edge form runs of equal labels; the smallest-volume run of one of the patch's
  two labels that has several runs is given the label of its neighbours;
- around a *non-manifold vertex* (the patch's faces around it form several fans), the tets of the
  star are grouped into face-connected components of equal label; the smallest component of one
  of the patch's labels that has several components is given the label of its neighbours.

Relabelling to 0 removes tets (they fall outside the mesh). The pass repeats until no place is
left or a pass changes nothing; the number of relabelled tets and their volume are reported.
Only labels change: no vertex is moved, so the mesh stays a valid triangulation.
"""
from __future__ import annotations

import logging

import numpy as np

from . import _refine as K
from .quality import interface_faces

logger = logging.getLogger(__name__)

__all__ = ["repair_manifold"]


def _star_table(tets: np.ndarray, n_points: int):
    """CSR table of the tets around each vertex."""
    flat = tets.ravel()
    order = np.argsort(flat, kind="stable")
    tet_of = (order // 4).astype(np.int64)
    start = np.searchsorted(flat[order], np.arange(n_points + 1))
    return start, tet_of


def _face_adjacent(tets: np.ndarray, ids: np.ndarray):
    """Pairs (p, q) of positions in ``ids`` whose tets share a face (three vertices)."""
    sub = tets[ids]
    pairs = []
    for p in range(len(ids)):
        shared = (sub[p][None, :, None] == sub[:, None, :]).any(axis=2).sum(axis=1)
        for q in np.flatnonzero(shared == 3):
            if q > p:
                pairs.append((p, q))
    return pairs


def _components(n: int, pairs, same):
    parent = list(range(n))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for p, q in pairs:
        if same[p] == same[q]:
            rp, rq = find(p), find(q)
            if rp != rq:
                parent[rq] = rp
    return np.array([find(x) for x in range(n)])


def _relabel_smallest(tets, labels, volumes, ids, patch) -> bool:
    """Relabel the smallest piece of ``ids`` (a star) of one of ``patch``'s labels that has
    several face-connected pieces. Returns whether a label changed."""
    lab = labels[ids]
    pairs = _face_adjacent(tets, ids)
    comp = _components(len(ids), pairs, lab)
    best = None
    for side in patch:
        if side == 0:
            continue  # the outside cannot be relabelled
        roots = np.unique(comp[lab == side])
        if len(roots) < 2:
            continue
        for root in roots:
            members = np.flatnonzero(comp == root)
            vol = float(volumes[ids[members]].sum())
            if best is None or vol < best[0]:
                best = (vol, members)
    if best is None:
        return False
    members = best[1]
    inside = np.zeros(len(ids), bool)
    inside[members] = True
    votes: dict[int, int] = {}
    for p, q in pairs:
        if inside[p] != inside[q]:
            other = q if inside[p] else p
            votes[int(lab[other])] = votes.get(int(lab[other]), 0) + 1
    if not votes:
        # the piece touches the rest of the star only through the outside
        new = 0
    else:
        new = max(sorted(votes), key=lambda k: votes[k])
    labels[ids[members]] = new
    return True


def _problems(tets, labels, n_points):
    keep = labels != 0
    faces, patches = interface_faces(tets[keep], labels[keep])
    if len(faces) == 0:
        return [], [], faces, patches
    faces = faces.astype(np.int64)
    key_pairs = patches.astype(np.int64)
    top = int(key_pairs.max()) + 1
    patch_key = key_pairs[:, 0] * top + key_pairs[:, 1]
    uniq, patch = np.unique(patch_key, return_inverse=True)
    patch = patch.reshape(-1).astype(np.int64)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    key = (lo * n_points + hi) * len(uniq) + patch[owner]
    u, first, counts = np.unique(key, return_index=True, return_counts=True)
    bad_edges = [(int(lo[k]), int(hi[k]), tuple(int(x) for x in key_pairs[owner[k]]))
                 for k in first[counts > 2]]
    fan = K.fan_problems(faces, patch, n_points)
    bad_vertices = []
    if (fan >= 0).any():
        seen = set()
        for f in np.flatnonzero(fan >= 0):
            g = int(fan[f])
            if g in seen:
                continue
            seen.add(g)
            members = np.flatnonzero(fan == g)
            common = set(faces[members[0]].tolist())
            for m in members[1:]:
                common &= set(faces[m].tolist())
            if len(common) == 1:
                bad_vertices.append((common.pop(), tuple(int(x) for x in key_pairs[f])))
    return bad_edges, bad_vertices, faces, patches


def repair_manifold(points, tets, labels, *, max_passes: int = 20):
    """Relabel tets until every interface patch is a 2-manifold (see the module notes).

    Parameters
    ----------
    points : (N, 3) float64
    tets : (M, 4) int array, positively oriented
    labels : (M,) int array

    Returns
    -------
    labels : (M,) int32
        The repaired labels (a copy); tets relabelled 0 should be dropped by the caller.
    report : dict
        ``relabelled_tets``, ``relabelled_volume``, ``passes``, ``remaining_edges``,
        ``remaining_vertices``.
    """
    points = np.asarray(points, np.float64)
    tets = np.asarray(tets, np.int64)
    new = np.asarray(labels, np.int32).copy()
    P = points[tets]
    volumes = np.abs(np.einsum("ij,ij->i", P[:, 1] - P[:, 0],
                               np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))) / 6.0
    start, tet_of = _star_table(tets, len(points))
    passes = 0
    bad_edges, bad_vertices = [], []
    for passes in range(1, max_passes + 1):
        bad_edges, bad_vertices, _, _ = _problems(tets, new, len(points))
        if not bad_edges and not bad_vertices:
            passes -= 1
            break
        changed = False
        for u, v, patch in bad_edges:
            su = tet_of[start[u]:start[u + 1]]
            sv = tet_of[start[v]:start[v + 1]]
            ids = np.intersect1d(su, sv)
            changed |= _relabel_smallest(tets, new, volumes, ids, patch)
        for v, patch in bad_vertices:
            ids = tet_of[start[v]:start[v + 1]]
            changed |= _relabel_smallest(tets, new, volumes, ids, patch)
        if not changed:
            break
    else:
        bad_edges, bad_vertices, _, _ = _problems(tets, new, len(points))
    moved = new != np.asarray(labels)
    report = {
        "relabelled_tets": int(moved.sum()),
        "relabelled_volume": float(volumes[moved].sum()),
        "passes": int(passes),
        "remaining_edges": len(bad_edges),
        "remaining_vertices": len(bad_vertices),
    }
    if moved.any():
        logger.info("manifold repair relabelled %d tets (%.3g volume units) in %d passes",
                    report["relabelled_tets"], report["relabelled_volume"], passes)
    if bad_edges or bad_vertices:
        logger.warning("manifold repair left %d non-manifold edges and %d vertices",
                       len(bad_edges), len(bad_vertices))
    return new, report
