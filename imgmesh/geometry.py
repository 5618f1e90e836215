"""Numpy geometry and combinatorics of tets and triangles that every module shares.

Plain vectorised numpy: circumcentres (with weights: power centres), volumes, dihedral angles,
radius ratios, the faces of a tet set and its interface faces between labels (and the numbering
of their patches), and the dimension of the feature each vertex lies on. The triangulation
(:mod:`imgmesh.delaunay`), the labelled complex, the optimizers, the writers and the quality
figures (:mod:`imgmesh.metrics`) all use these; none of them depends on anything but numpy.

Conventions
-----------
- A tet ``(p0, p1, p2, p3)`` is *positively oriented* when
  ``det[p1 - p0, p2 - p0, p3 - p0] > 0`` (the VTK, Gmsh and meshio convention: ``p3`` lies on the
  side the right-handed normal of ``(p0, p1, p2)`` points to). :func:`signed_volumes` is that
  determinant over 6.
- The six edges of a tet are taken in the order ``(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)``
  (:data:`EDGES`) and :func:`dihedral_angles` returns the interior dihedral angle at each, in
  degrees (the regular tet has ``arccos(1/3) = 70.53°`` everywhere).
- Interface faces (:func:`interface_faces`) are the faces between tets of different labels, with
  label 0 standing for the outside of the mesh. Each face carries the ordered label pair
  ``(a, b)``, ``a < b``, and is oriented so that its right-handed normal points **from** ``a``
  **to** ``b``: out of the region of the smaller label into the larger one. Every patch is thus
  consistently oriented; on the mesh's outer boundary, patch ``(0, L)``, normals point into the
  tissue ``L``.
"""
from __future__ import annotations

import numpy as np

from .arrays import unique
from . import _geometry
from .parallel import worth_threads

__all__ = [
    "circumspheres_into",
    "EDGES",
    "OUTWARD_FACES",
    "as_points_tets",
    "check_faces",
    "circumcenter_offsets",
    "circumradius",
    "dihedral_angles",
    "face_edges",
    "faces_in_more_than_two_tets",
    "group_rows",
    "inradius",
    "interface_faces",
    "patch_table",
    "radius_edge_ratio",
    "radius_ratio",
    "signed_volumes",
    "triangle_circumcentres",
    "vertex_dim",
]

# Edges of a tet, and for each edge the two other vertices (the faces (a, b, c) and (a, b, d)
# meet at edge (a, b)).
EDGES = np.array([(0, 1, 2, 3), (0, 2, 1, 3), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 0, 2), (2, 3, 0, 1)])
# Faces of a positively oriented tet, each listed so that its normal points out of the tet,
# face k being the one opposite local vertex k.
OUTWARD_FACES = np.array([(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)])


def as_points_tets(points, tets) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"tets must have shape (M, 4), got {tets.shape}")
    if not np.issubdtype(tets.dtype, np.integer):
        raise TypeError(f"tets must be an integer array, got dtype {tets.dtype}")
    if len(tets) and (tets.min() < 0 or tets.max() >= len(points)):
        raise ValueError(f"tets refer to vertex ids outside 0..{len(points) - 1}")
    return points, tets.astype(np.int64, copy=False)


def _corner_vectors(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = points[tets]
    return p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]


def signed_volumes(points, tets) -> np.ndarray:
    """Signed volume of each tet, positive for positively oriented tets.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
        ``det[p1 - p0, p2 - p0, p3 - p0] / 6``.
    """
    points, tets = as_points_tets(points, tets)
    out = np.empty(len(tets))
    _geometry.signed_volumes(np.ascontiguousarray(points), np.ascontiguousarray(tets), out)
    return out


def dihedral_angles(points, tets) -> np.ndarray:
    """Interior dihedral angles of each tet, in degrees.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M, 6) float64 array
        The angle at edges ``(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)``; the angle between
        the two faces that meet at the edge, measured inside the tet (0 to 180). Degenerate faces
        give NaN.
    """
    points, tets = as_points_tets(points, tets)
    p = points[tets]
    out = np.empty((len(tets), 6))
    for k, (a, b, c, d) in enumerate(EDGES):
        edge = p[:, b] - p[:, a]
        # e x (c - a) is the component of (c - a) normal to the edge, turned by 90 degrees about
        # it; the same turn for (d - a), so the angle between the two is the dihedral angle.
        n1 = np.cross(edge, p[:, c] - p[:, a])
        n2 = np.cross(edge, p[:, d] - p[:, a])
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.einsum("ij,ij->i", n1, n2) / (np.linalg.norm(n1, axis=1) * np.linalg.norm(n2, axis=1))
        out[:, k] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return out


def triangle_circumcentres(a, b, c) -> np.ndarray:
    """Circumcentres of the triangles ``(a[k], b[k], c[k])``, in their planes.

    Parameters
    ----------
    a, b, c : (K, 3) float arrays
        The corners.

    Returns
    -------
    (K, 3) float64 array
        NaN or infinite for degenerate (collinear) triangles.
    """
    u, w = b - a, c - a
    n = np.cross(u, w)
    n2 = np.einsum("ij,ij->i", n, n)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return a + (np.einsum("ij,ij->i", u, u)[:, None] * np.cross(w, n)
                    + np.einsum("ij,ij->i", w, w)[:, None] * np.cross(n, u)) / (2.0 * n2)


def circumcenter_offsets(points, tets, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Circumcentres (power centres with ``weights``) relative to each tet's first vertex.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array
    weights : (N,) float array, optional
        Vertex weights of a regular triangulation: the offsets are then to the power centre.

    Returns
    -------
    offsets : (M, 3) float64 array (non-finite for flat tets)
    det : (M,) float64 array, 12 times the signed volume (0 for flat tets)
    """
    points, tets = as_points_tets(points, tets)
    u, v, w = _corner_vectors(points, tets)
    ru = np.einsum("ij,ij->i", u, u)
    rv = np.einsum("ij,ij->i", v, v)
    rw = np.einsum("ij,ij->i", w, w)
    if weights is not None:
        wt = np.asarray(weights, np.float64)[tets]
        ru = ru - (wt[:, 1] - wt[:, 0])
        rv = rv - (wt[:, 2] - wt[:, 0])
        rw = rw - (wt[:, 3] - wt[:, 0])
    vw = np.cross(v, w)
    num = ru[:, None] * vw + rv[:, None] * np.cross(w, u) + rw[:, None] * np.cross(u, v)
    det = 2.0 * np.einsum("ij,ij->i", u, vw)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / det[:, None], det


def circumradius(points, tets) -> np.ndarray:
    """Radius of the circumscribed sphere of each tet (``inf`` for flat tets).

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
    """
    offsets, det = circumcenter_offsets(points, tets)
    return np.where(det == 0.0, np.inf, np.linalg.norm(offsets, axis=1))


def inradius(points, tets) -> np.ndarray:
    """Radius of the inscribed sphere of each tet: ``3 |V| / (total face area)``.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
    """
    points, tets = as_points_tets(points, tets)
    p = points[tets]
    area = np.zeros(len(tets))
    for a, b, c in OUTWARD_FACES:
        area += 0.5 * np.linalg.norm(np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]), axis=1)
    volume = np.abs(signed_volumes(points, tets))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(area > 0, 3.0 * volume / area, 0.0)


def radius_ratio(points, tets) -> np.ndarray:
    """Normalised radius ratio ``3 * inradius / circumradius``: 1 for the regular tet, 0 flat.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array in [0, 1]
    """
    r_in = inradius(points, tets)
    r_out = circumradius(points, tets)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.isfinite(r_out) & (r_out > 0), 3.0 * r_in / r_out, 0.0)


def _edge_lengths(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = points[tets]
    return np.stack([np.linalg.norm(p[:, b] - p[:, a], axis=1) for a, b, _, _ in EDGES], axis=1)


def radius_edge_ratio(points, tets) -> np.ndarray:
    """Circumradius over shortest edge: ``sqrt(6)/4 = 0.612`` for the regular tet, large for
    needles and caps (slivers can still have a small value).

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
    """
    points, tets = as_points_tets(points, tets)
    shortest = _edge_lengths(points, tets).min(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(shortest > 0, circumradius(points, tets) / shortest, np.inf)


def group_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group equal rows of an (K, c) int array.

    Returns ``order, starts, counts``: ``rows[order]`` is sorted, group ``g`` occupies
    ``order[starts[g]:starts[g] + counts[g]]``, its row indices in increasing order (the sort
    is stable).
    """
    if len(rows) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    cols = rows.shape[1]
    top = int(rows.max()) + 1 if rows.size else 1
    bits = max(1, top - 1).bit_length()
    if rows.min() >= 0 and bits * cols <= 63:
        # pack the row into one int64 key: one argsort instead of a lexsort over columns
        key = np.zeros(len(rows), np.int64)
        for c in range(cols):
            key = (key << bits) | rows[:, c].astype(np.int64)
        order = np.argsort(key, kind="stable")
        srt_key = key[order]
        new = np.ones(len(rows), bool)
        new[1:] = srt_key[1:] != srt_key[:-1]
        starts = np.flatnonzero(new)
        counts = np.diff(np.append(starts, len(rows)))
        return order, starts, counts
    order = np.lexsort(rows.T[::-1])
    srt = rows[order]
    new = np.ones(len(rows), bool)
    new[1:] = np.any(srt[1:] != srt[:-1], axis=1)
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(rows)))
    return order, starts, counts


def _tet_faces(tets: np.ndarray, tet_labels: np.ndarray):
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    tet_labels = np.asarray(tet_labels).reshape(-1)
    if len(tet_labels) != len(tets):
        raise ValueError(f"tet_labels has {len(tet_labels)} entries for {len(tets)} tets")
    # Row k * M + t is face k (opposite local vertex k) of tet t, outward oriented.
    faces = np.concatenate([tets[:, f] for f in OUTWARD_FACES])
    owner = np.tile(tet_labels.astype(np.int64), 4)
    order, starts, counts = group_rows(np.sort(faces, axis=1))
    return faces, owner, order, starts, counts


def faces_in_more_than_two_tets(tets) -> int:
    """Number of distinct triangles shared by more than two tets (0 for a valid mesh).

    Parameters
    ----------
    tets : (M, 4) int array
    """
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    _, _, counts = group_rows(np.sort(np.concatenate([tets[:, f] for f in OUTWARD_FACES]), axis=1))
    return int((counts > 2).sum())


def interface_faces(tets, tet_labels, *, neighbours=None, sort: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Faces between tets of different labels, label 0 standing for the outside.

    Parameters
    ----------
    tets : (M, 4) int array
        Positively oriented tets (see the module notes).
    tet_labels : (M,) int array
    neighbours : (M, 4) int array, optional
        The tet across the face opposite each local vertex, -1 on the boundary, for a valid
        mesh whose caller has it (a triangulation does): the faces are then found without
        sorting all of them. The result is the same.
    sort : bool
        Lay the faces out by patch (below). False (only with ``neighbours``): the same faces
        and pairs in the order the tets give them, for callers that do not depend on it.

    Returns
    -------
    faces : (F, 3) int32 array
        Each interface triangle once, oriented with its normal pointing from the smaller label
        of its pair to the larger (into the tet for a boundary face).
    patches : (F, 2) int32 array
        The label pair ``(a, b)``, ``a < b``, on the two sides; ``a = 0`` on the mesh boundary.
        Rows are sorted by pair, so each patch is a contiguous block.

    Notes
    -----
    A face shared by more than two tets (an invalid mesh) is reported as a boundary face of the
    first of its tets in sorted order, as ``../shared/tools/meshcheck.py`` does;
    :func:`faces_in_more_than_two_tets` counts them.
    """
    if neighbours is not None:
        return _interface_faces_from_neighbours(tets, tet_labels, neighbours, sort=sort)
    faces, owner, order, starts, counts = _tet_faces(tets, tet_labels)
    if len(starts) == 0:
        return np.zeros((0, 3), np.int32), np.zeros((0, 2), np.int32)
    first = order[starts]
    second = order[np.minimum(starts + 1, len(order) - 1)]
    two = counts == 2
    label_first = owner[first]
    label_second = np.where(two, owner[second], 0)
    keep = label_first != label_second
    first, second, two = first[keep], second[keep], two[keep]
    label_first, label_second = label_first[keep], label_second[keep]
    # The face is taken from the tet of the smaller label, whose outward orientation points from
    # that label to the other; on the boundary the tet's outward face points from the tet to the
    # outside (label 0), so it is flipped when the tet label exceeds 0.
    from_second = two & (label_second < label_first)
    src = np.where(from_second, second, first)
    tri = faces[src].copy()
    flip = ~two & (label_first > 0)
    tri[flip] = tri[flip][:, ::-1]
    pairs = np.sort(np.stack([label_first, label_second], axis=1), axis=1)
    return _sorted_by_patch(tri, pairs)


def _sorted_by_patch(tri, pairs):
    """Sort by patch, then by the face's sorted vertex ids, for a deterministic layout.

    The order of ``np.lexsort`` on the five columns (ties by row), from two stable sorts of
    single int64 keys when the vertex ids and the labels fit them (a five-key lexsort was most
    of the time of finding a mesh's interface)."""
    key = np.sort(tri, axis=1).astype(np.int64)
    pairs = np.asarray(pairs)
    n = int(key.max()) + 1 if len(key) else 1
    top = int(pairs[:, 1].max()) + 1 if len(pairs) else 1
    if n ** 3 < 2 ** 62 and len(pairs) and pairs.min() >= 0 and top ** 2 < 2 ** 62:
        sort = np.argsort((key[:, 0] * n + key[:, 1]) * n + key[:, 2], kind="stable")
        patch = pairs[:, 0].astype(np.int64) * top + pairs[:, 1]
        sort = sort[np.argsort(patch[sort], kind="stable")]
    else:
        sort = np.lexsort((key[:, 2], key[:, 1], key[:, 0], pairs[:, 1], pairs[:, 0]))
    return tri[sort].astype(np.int32), pairs[sort].astype(np.int32)


def _interface_faces_from_neighbours(tets, tet_labels, neighbours, *, sort: bool = True):
    """:func:`interface_faces` of a valid mesh with known face neighbours (``sort`` False: in
    the order of the tets and their faces)."""
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    labels = np.asarray(tet_labels).reshape(-1).astype(np.int64)
    neigh = np.asarray(neighbours, dtype=np.int64)
    if neigh.shape != tets.shape or len(labels) != len(tets):
        raise ValueError(f"neighbours must have shape {tets.shape} and tet_labels {len(tets)} entries")
    other = np.where(neigh >= 0, labels[np.maximum(neigh, 0)], 0)  # (M, 4)
    # each face from the tet of its smaller label, outward; a boundary face (other label 0)
    # from its tet, flipped when that tet's label exceeds 0
    take = labels[:, None] < other
    boundary = (neigh < 0) & (labels[:, None] > 0)
    rows = take | boundary
    t, k = np.nonzero(rows)
    tri = tets[t[:, None], OUTWARD_FACES[k]]
    flip = boundary[t, k]
    tri[flip] = tri[flip][:, ::-1]
    pairs = np.sort(np.stack([labels[t], other[t, k]], axis=1), axis=1)
    if not sort:
        return tri.astype(np.int32), pairs.astype(np.int32)
    return _sorted_by_patch(tri, pairs)


def patch_table(face_patches) -> tuple[np.ndarray, np.ndarray]:
    """Number the interface patches.

    Parameters
    ----------
    face_patches : (F, 2) int array
        The label pair of each interface face (:func:`interface_faces`).

    Returns
    -------
    pairs : (P, 2) int32 array
        The distinct label pairs, in lexicographic order.
    patch_ids : (F,) int32 array
        Patch id of each face, 1-based: the row of its pair in ``pairs`` plus one (the MEDIT
        reference and the Gmsh physical surface tag of the mesh files).
    """
    face_patches = np.asarray(face_patches, dtype=np.int32).reshape(-1, 2)
    if len(face_patches) == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.int32)
    pairs, inverse = np.unique(face_patches, axis=0, return_inverse=True)
    return pairs.astype(np.int32), (np.asarray(inverse).ravel() + 1).astype(np.int32)


def face_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) directed edges ``(f0, f1), (f1, f2), (f2, f0)``; row ``k * F + f`` belongs to face f."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def check_faces(faces) -> np.ndarray:
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise TypeError(f"faces must be an integer array, got dtype {faces.dtype}")
    return faces.astype(np.int64, copy=False)


def vertex_dim(tets, tet_labels, n_points: int, *, interfaces=None) -> np.ndarray:
    """Dimension of the feature each vertex lies on, from the interfaces of a labelled mesh.

    Parameters
    ----------
    tets : (M, 4) int array
    tet_labels : (M,) int array
    n_points : int
        Number of vertices (ids ``0..n_points - 1``).
    interfaces : tuple of (F, 3) and (F, 2) arrays, optional
        ``interface_faces(tets, tet_labels)`` when the caller already has it.

    Returns
    -------
    (n_points,) int8 array
        With the interface faces of :func:`interface_faces` (outside = label 0), call an interface
        edge a *junction edge* when it does not lie in exactly two interface faces of one and the
        same patch (in a valid mesh: when three or more regions meet around it). Then

        - 3 (interior): the vertex is on no interface face (vertices in no tet count as interior);
        - 2 (surface): it is on no junction edge and all its interface faces belong to one patch;
        - 1 (junction curve): it is on exactly two junction edges, and these edges see every patch
          that the vertex sees (the vertex is inside one junction curve);
        - 0 (corner): anything else: where three or more junction edges meet, where a junction
          curve ends, where two curves with different patches touch, or where patches touch at an
          isolated point.
    """
    faces, patches = interface_faces(tets, tet_labels) if interfaces is None else interfaces
    n_points = int(n_points)
    dim = np.full(n_points, 3, np.int8)
    if len(faces) == 0:
        return dim
    if faces.max() >= n_points:
        raise ValueError(f"tets refer to vertex ids >= n_points={n_points}")
    faces = faces.astype(np.int64)
    pairs = patches.astype(np.int64)
    span = int(pairs.max()) + 1
    _, patch_id = np.unique(pairs[:, 0] * span + pairs[:, 1], return_inverse=True)
    patch_id = patch_id.ravel().astype(np.int64)
    n_patches = int(patch_id.max()) + 1
    on_surface = np.zeros(n_points, bool)
    on_surface[faces.ravel()] = True
    # Distinct patches around each vertex (one int64 key per (vertex, patch)).
    vp = unique(faces.ravel() * n_patches + np.repeat(patch_id, 3))
    patches_at_vertex = np.bincount(vp // n_patches, minlength=n_points)

    edges = np.sort(face_edges(faces), axis=1)
    edge_patch = np.tile(patch_id, 3)
    order, starts, counts = group_rows(edges)
    n_edges = len(starts)
    edge_of_row = np.empty(len(edges), np.int64)
    edge_of_row[order] = np.repeat(np.arange(n_edges), counts)
    ep = unique(edge_of_row * n_patches + edge_patch)
    patches_at_edge = np.bincount(ep // n_patches, minlength=n_edges)
    junction = (counts != 2) | (patches_at_edge != 1)
    unique_edges = edges[order[starts]]
    j_edges = unique_edges[junction]
    j_patches = patches_at_edge[junction]
    junctions_at_vertex = np.bincount(j_edges.ravel(), minlength=n_points)
    # Smallest and largest patch count among the junction edges at each vertex.
    lo = np.full(n_points, np.iinfo(np.int64).max)
    hi = np.zeros(n_points, np.int64)
    np.minimum.at(lo, j_edges.ravel(), np.repeat(j_patches, 2))
    np.maximum.at(hi, j_edges.ravel(), np.repeat(j_patches, 2))

    surface = on_surface & (junctions_at_vertex == 0) & (patches_at_vertex == 1)
    curve = (junctions_at_vertex == 2) & (lo == patches_at_vertex) & (hi == patches_at_vertex)
    dim[on_surface] = 0
    dim[surface] = 2
    dim[curve] = 1
    return dim


def centroids_of_rows(tet_vertices, points, ids) -> np.ndarray:
    """Centroids of rows ``ids`` of a tet table (compiled; the same values as
    ``points[tet_vertices[ids]].mean(axis=1)`` without its ``(K, 4, 3)`` gather).

    Parameters
    ----------
    tet_vertices : (T, 4) int array
        Vertex ids per tet row; the rows ``ids`` must be finite.
    points : (N, 3) float64 array
    ids : (K,) int array

    Returns
    -------
    (K, 3) float64 array
    """
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    out = np.empty((len(ids), 3))
    kernel = _geometry.tet_centroids
    if worth_threads(len(ids), _geometry.PARALLEL_TETS):
        kernel = _geometry.tet_centroids_parallel  # the same values, on numba's threads
    kernel(tet_vertices, np.ascontiguousarray(points, dtype=np.float64), ids, out)
    return out


def circumspheres_into(tet_vertices, points, ids, centres, r2, min_edge2) -> None:
    """Circumcentre, squared circumradius and squared shortest edge of rows ``ids`` of a tet
    table, written in place (compiled; the kernel behind the refinement's per-tet records).

    Parameters
    ----------
    tet_vertices : (T, 4) int32 array
        Vertex ids per tet row; a negative id marks an infinite tet.
    points : (N, 3) float64 array
    ids : (K,) int64 array
        The rows to evaluate.
    centres : (T, 3) float64 array, r2 : (T,) float64 array, min_edge2 : (T,) float64 array
        Outputs, written at rows ``ids``: infinite tets get ``nan`` centres and infinite
        radii and edges; a flat tet (zero determinant) a ``nan`` centre and infinite radius.
    """
    kernel = _geometry.tet_geometry
    if worth_threads(len(ids), _geometry.PARALLEL_TETS):
        kernel = _geometry.tet_geometry_parallel  # the same values, on numba's threads
    kernel(tet_vertices, points, ids, centres, r2, min_edge2)
