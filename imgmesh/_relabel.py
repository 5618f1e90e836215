"""Numba kernels of :mod:`imgmesh.relabel`: the greedy volume-faithful relabelling."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._refine import sorted_position

# Faces of a positively oriented tet, face k opposite local vertex k, normals outward (the
# same table as imgmesh.geometry.OUTWARD_FACES).
FACE_VERTICES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


@njit(cache=True, no_cpython_wrapper=True)
def _face_fits(points, a, b, c, max_r, sin_bound):
    """True when triangle ``abc`` has circumradius <= ``max_r`` and smallest angle's sine >=
    ``sin_bound`` (the facet criteria a restricted facet is refined to)."""
    ux, uy, uz = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1], points[b, 2] - points[a, 2]
    vx, vy, vz = points[c, 0] - points[a, 0], points[c, 1] - points[a, 1], points[c, 2] - points[a, 2]
    wx, wy, wz = points[c, 0] - points[b, 0], points[c, 1] - points[b, 1], points[c, 2] - points[b, 2]
    la = math.sqrt(wx * wx + wy * wy + wz * wz)
    lb = math.sqrt(vx * vx + vy * vy + vz * vz)
    lc = math.sqrt(ux * ux + uy * uy + uz * uz)
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    area2 = math.sqrt(nx * nx + ny * ny + nz * nz)  # twice the area
    if area2 <= 0.0:
        return False
    r = la * lb * lc / (2.0 * area2)
    if r > max_r:
        return False
    shortest = min(la, min(lb, lc))
    return shortest / (2.0 * r) >= sin_bound


@njit(cache=True)
def mark_contacts(tet_vertices, ids, labels, n_labels, dense):
    """Set ``dense[v * n_labels + labels[t]]`` for every vertex ``v`` of every tet row
    ``t`` in ``ids`` (the (vertex, label) contact table of :func:`relabel_by_centroid`)."""
    for k in range(ids.shape[0]):
        t = ids[k]
        lab = np.int64(labels[t])
        for j in range(4):
            dense[np.int64(tet_vertices[t, j]) * n_labels + lab] = True


@njit(cache=True, no_cpython_wrapper=True)
def _touches(dense, keys, key):
    """Key lookup in the dense boolean table ``dense`` when it is not empty, else in the
    sorted int64 ``keys``."""
    if dense.shape[0] > 0:
        return dense[key]
    pos = sorted_position(keys, key)
    return pos < keys.shape[0] and keys[pos] == key


@njit(cache=True)
def relabel_by_centroid(order, new_label, max_r, tet_vertices, tet_neighbors, points, label, sin_bound,
                        touching_dense, touching_keys, n_labels, sliver):
    """Volume-faithful relabelling of tets (see :mod:`imgmesh.refine`, ``labeling="volume"``).

    Tets ``order[k]`` are visited in that order; tet ``t = order[k]`` takes ``new_label[k]``
    unless one of its faces that would be an interface afterwards (a new interface, or one
    whose label pair changes) fails the facet criteria (circumradius above ``max_r[k, i]`` for face ``i``, or smallest angle with
    sine below ``sin_bound``); a face on the infinite vertex never qualifies. A tet is also left
    alone unless each of its four vertices already touches a tet of the new label: the keys
    ``vertex * n_labels + label`` of the labels before relabelling are either set in the dense
    boolean table ``touching_dense`` or, when that is empty, listed in the sorted
    ``touching_keys`` (see :func:`_touches`),
    so that relabelling fills layers but never makes two labels meet where they did not (no
    new junction, no label breaking through another). ``label`` is updated in place; returns
    the number of tets relabelled. Slivers (``sliver[t]``) are never relabelled, nor does a
    relabelling give a sliver a new interface face: a sliver between two labels could no
    longer be removed by exudation, which keeps interface faces.
    """
    changed = 0
    for k in range(order.shape[0]):
        t = order[k]
        new = new_label[k]
        old = label[t]
        if new == old or sliver[t]:
            continue
        ok = True
        for j in range(4):
            v = tet_vertices[t, j]
            if v < 0 or not _touches(touching_dense, touching_keys, v * n_labels + new):
                ok = False
                break
        if not ok:
            continue
        for i in range(4):
            n = tet_neighbors[t, i]
            ln = label[n] if n >= 0 else 0
            if ln == old and n >= 0 and sliver[n]:
                ok = False  # the neighbour, a sliver, would get a new interface face
                break
            if ln != new:
                # an interface after the change (a new one, or one whose label pair changes):
                # it must meet the facet criteria of its new pair
                a = tet_vertices[t, FACE_VERTICES[i, 0]]
                b = tet_vertices[t, FACE_VERTICES[i, 1]]
                c = tet_vertices[t, FACE_VERTICES[i, 2]]
                if a < 0 or b < 0 or c < 0 or not _face_fits(points, a, b, c, max_r[k, i], sin_bound):
                    ok = False
                    break
        if ok:
            label[t] = new
            changed += 1
    return changed
