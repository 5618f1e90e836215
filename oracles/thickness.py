"""Local thickness of the structures of a label map, in one pass over the voxels for all labels.

The local thickness of a region at a point is the diameter of the largest ball inside the
region that holds the point (Hildebrand and Rüegsegger 1997). Here it is computed for every
label at once, up to a cap:

1. the *interface voxels*: voxels with a face neighbour of another label (the image's outside
   is label 0);
2. ``r`` = the Euclidean distance from each voxel centre to the nearest interface voxel centre
   (with the voxel spacing) plus half the smallest spacing: the distance to the interface,
   which lies between voxel centres: the separable squared-distance transform (Saito and
   Toriwaki 1994), each of its three compiled passes the lower envelope of parabolas of
   Felzenszwalb and Huttenlocher (a few operations per voxel whatever the distances; the test
   compares it with :func:`scipy.ndimage.distance_transform_edt`, which computes the
   transform with a feature transform: 20 bytes a voxel against 4 here);
3. the thickness at a voxel is twice the largest ``r`` of the voxels of its own label within
   ``cap / 2`` of it, found by three passes of a running maximum along the image axes that stop
   at other labels, so that a thin sheet never takes the value of a thick region across a gap
   of another label (van Herk and Gil-Werman's block maxima: a few operations per voxel
   whatever the width), and clipped to ``cap``.

A ball of radius ``r(y)`` centred at a voxel ``y`` of the region lies in the region, and step
3 gives each voxel the largest such ball centred within the cap's reach along axis-parallel
paths: exact for slabs and tubes along the axes, within a voxel for oblique ones. Memory: two
float32 and one bool per voxel while it runs, one float32 per voxel for the result.

scikit-image's skeletons were considered for step 3 (thickness read on the medial axis): they
work on one binary mask at a time (one pass per label) and a structure one or two voxels thick
has no interior voxel left to skeletonise; the running maximum of the distance over each label
gives the medial-axis value at every voxel of every label in one pass.
"""
from __future__ import annotations

import math

import numpy as np

from . import _thickness as K

__all__ = ["local_thickness", "ThicknessField"]

def local_thickness(grid, spacing, *, cap: float) -> np.ndarray:
    """Local thickness of every voxel's own label, in world units, clipped to ``cap``.

    Parameters
    ----------
    grid : (I, J, K) integer array
        Labels (0 is background, which gets a thickness too).
    spacing : (3,) floats
        Voxel size along i, j, k.
    cap : float
        Largest thickness of interest (world units); thicker places get ``cap``.

    Returns
    -------
    (I, J, K) float32
    """
    grid = np.ascontiguousarray(grid)
    sp = np.asarray(spacing, np.float64).reshape(3)
    cap = float(cap)
    if not cap > 0:
        raise ValueError(f"cap must be positive, got {cap!r}")
    half = 0.5 * float(sp.min())
    reach = 0.5 * cap  # distances beyond this make a thickness above the cap
    # squared distance to the nearest interface voxel centre (three passes of the separable
    # transform from 0 on the interface voxels; beyond the reach only "far" matters). The two
    # buffers are the only large allocations: on a 52 M-voxel image every fresh array costs
    # about as much as a pass.
    far = np.float32(reach * reach)
    r = np.empty(grid.shape, np.float32)
    K.interface_voxels(grid, np.float32(0.0), far, r)
    out = np.empty_like(r)
    for axis in range(3):
        K.squared_distance(r, axis, float(sp[axis]) ** 2, out)
        r, out = out, r
    np.minimum(r, far, out=r)
    np.sqrt(r, out=r)
    r += np.float32(half)
    for axis in range(3):
        width = int(math.ceil(reach / sp[axis]))
        K.run_max(grid, r, axis, width, out)
        r, out = out, r
    r *= np.float32(2.0)
    np.minimum(r, np.float32(cap), out=r)
    return r


class ThicknessField:
    """The local thickness of a label map as a function of position and region.

    Parameters
    ----------
    grid : (I, J, K) integer array
        Labels.
    affine : (4, 4) array
        Voxel centre ``(i, j, k)`` to world.
    thickness : (I, J, K) float32
        :func:`local_thickness` of ``grid``.
    cap : float
        The cap it was computed with: the value where nothing thinner is known.
    labels : list of int, optional
        The labels whose thickness it holds (``grid`` may then be a box of the image around
        them, and ``thickness`` the cap away from their components: the values of other
        labels say nothing). None: every label.
    """

    def __init__(self, grid, affine, thickness, cap: float, *, labels=None):
        self.grid = grid
        self.thickness = thickness
        self.cap = float(cap)
        self.labels = None if labels is None else [int(v) for v in labels]
        aff = np.asarray(affine, np.float64)
        self._minv = np.ascontiguousarray(np.linalg.inv(aff[:3, :3]))
        self._t = np.ascontiguousarray(aff[:3, 3])

    def __call__(self, points, labels) -> np.ndarray:
        """Thickness of region ``labels[n]`` at ``points[n]`` (see
        :func:`oracles._thickness.thickness_at`); ``cap`` where unknown.

        Parameters
        ----------
        points : (N, 3) float64
        labels : (N,) int

        Returns
        -------
        (N,) float64
        """
        pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        labs = np.ascontiguousarray(labels, np.int64).reshape(-1)
        out = np.empty(len(pts))
        K.thickness_at(self.grid, self.thickness, self._minv, self._t, pts, labs, self.cap, out)
        return out
