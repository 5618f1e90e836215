"""Test meshes shared by several test modules: Kuhn-triangulated lattices of unit cubes."""
from __future__ import annotations

import itertools

import numpy as np


def kuhn(shape, label_of_cube):
    """Kuhn triangulation of a grid of unit cubes (6 positively oriented tets per cube,
    conforming across cubes); ``label_of_cube(i, j, k)`` labels each cube, ``None`` leaves it
    out of the mesh. Returns points (N, 3), tets (M, 4), labels (M,), cube (M, 3)."""
    nx, ny, nz = shape
    grid = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1),
                                indexing="ij"), -1)
    points = grid.reshape(-1, 3).astype(float)

    def vid(p):
        return (p[0] * (ny + 1) + p[1]) * (nz + 1) + p[2]

    tets, labels, cubes = [], [], []
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        lab = label_of_cube(i, j, k)
        if lab is None:
            continue
        for perm in itertools.permutations(range(3)):
            p = np.array([i, j, k])
            path = [vid(p)]
            for axis in perm:
                p = p.copy()
                p[axis] += 1
                path.append(vid(p))
            tets.append(path)
            labels.append(lab)
            cubes.append((i, j, k))
    tets = np.array(tets, np.int64)
    P = points[tets]
    vol = np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))
    tets[vol < 0] = tets[vol < 0][:, [1, 0, 2, 3]]
    return points, tets, np.array(labels, np.int32), np.array(cubes)
