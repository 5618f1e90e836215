"""LabeledImage: the oracle of a segmented volume (label map plus voxel-to-world affine)."""
from __future__ import annotations

import inspect
import logging
import os

import numpy as np

from . import _image, _kernels
from .base import (
    Oracle,
    OracleError,
    as_points,
    MAX_BISECTION_STEPS,
    check_affine,
    check_segments,
    label_grid,
    make_affine,
    worth_threads,
)

logger = logging.getLogger(__name__)

__all__ = ["LabeledImage", "INTERPOLATIONS", "label_statistics", "label_components", "unreached_components"]

INTERPOLATIONS = ("nearest", "linear", "smooth")

# Volume calibration of the linear labeling (see LabeledImage, preserve_volumes).
CALIBRATION_LIMIT = 0.1  # largest |offset|: voxel centres keep their labels while offsets differ by < 1
CALIBRATION_SUBDIVISION = 2  # samples per mixed interpolation cell: q^3
CALIBRATION_TOLERANCE = 2e-4  # stop once every label's sampled volume is this close (relative)
#: A calibration step may leave a label's volume error up to this (relative) even where the
#: plain labeling was closer (a bulk label that gives a thin one its volume back), never more.
CALIBRATION_SLACK = 5e-3
CALIBRATION_ITERATIONS = 30
CALIBRATION_MAX_SAMPLES = 4_000_000  # undecided samples kept (48 bytes each) before falling back to q = 1
CALIBRATION_TABLE_MAX = 1 << 20  # offsets live in a table indexed by label value
#: Largest Gaussian sigma of ``smooth``, voxels: wider smoothing erases every structure a label
#: map holds, and its cost grows with sigma (``smooth=1e6`` would run for hours).
MAX_SMOOTH_SIGMA = 10.0
#: Largest table of smoothed indicators (``smooth``: one float32 volume per label, labels x
#: voxels by construction), bytes; a whole-body map (110 labels, 52 M voxels) would need 23 GB.
MAX_SMOOTH_BYTES = 2 << 30
#: Grids at least this large are sampled for the volume calibration on numba's threads (when it
#: has more than one). Below, the parallel form does not pay for its compilation (about 5 s of CPU,
#: once per machine): image loading with 1 / 2 threads (warm, 2-core machine) took 0.48 / 0.38 s
#: on the 2 mm head (0.9 M voxels), 2.2-2.9 / 1.7-1.8 s on the 1 mm head (7.2 M) and 5.9 / 4.0 s
#: on the whole-body case (52 M).
CALIBRATION_PARALLEL_VOXELS = 1 << 22
#: Newton systems of more labels are solved by ``_image.solve_dense``: right after the parallel
#: sampling, numpy's BLAS threads and numba's spinning workers fight for the cores (17 solves of a
#: 110 x 110 system took 3.6 s on a loaded 2-core machine, 2 ms alone).
SOLVE_LAPACK_MAX = 16
#: From this many stored samples on, the calibration counts its two-label samples by label pair
#: (``_image.pair_calibration_counts``: a sort once, then two binary searches per pair and pass;
#: on the whole-body benchmark 55 passes over 2.2 M samples took 0.04 s instead of 7.7 s). Below
#: it the few passes over the samples cost less than the sort (and the kernels' compilation).
PAIR_COUNTING_MIN_SAMPLES = 1 << 20
#: Voxels around a component that the thickness field's lookups read (the interpolation cell
#: around a point, else the 27 voxels around the nearest centre; see oracles._thickness).
THICKNESS_QUERY_VOXELS = 2
#: Largest number of component boxes the local thickness of some labels is computed on one
#: by one (more: on the box around them all), and the largest ratio of their voxels together to
#: the voxels of the box around them all (larger: that box).
THICKNESS_MAX_BOXES = 512
THICKNESS_BOX_RATIO = 1.0


def _constructor_options(kwargs: dict) -> dict:
    """The constructor's keyword options: the defaults, updated by ``kwargs`` (a TypeError for
    a name the constructor does not take, as the constructor itself would raise)."""
    defaults = {name: p.default for name, p in inspect.signature(LabeledImage.__init__).parameters.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY}
    unknown = sorted(set(kwargs) - set(defaults))
    if unknown:
        raise TypeError(f"LabeledImage got an unexpected keyword argument {unknown[0]!r}")
    return {**defaults, **kwargs}


class LabeledImage(Oracle):
    """Labeling-function oracle of a label volume.

    Parameters
    ----------
    array : (I, J, K) array of non-negative whole numbers
        The label map in file index order; 0 is background. Float arrays holding whole
        numbers are accepted; trailing singleton axes are dropped.
    affine : (4, 4) array, optional
        Maps voxel centre ``(i, j, k)`` to world ``(x, y, z)``. Mutually exclusive with
        ``spacing``/``origin``/``direction``.
    spacing : float or (3,) floats, optional
        Voxel size (default 1). ``world = origin + direction @ diag(spacing) @ (i, j, k)``.
    origin : (3,) floats, optional
        World position of voxel centre ``(0, 0, 0)`` (default 0).
    direction : (3, 3) array, optional
        Orthonormal direction cosines, columns are the i, j, k axes (default identity).
    background : int
        The value that means "no tissue" in ``array``; it is stored as 0. When it is not 0,
        the array must not contain 0.
    interpolation : {"linear", "nearest", "smooth"}
        ``nearest``: label of the nearest voxel centre (exact voxel volumes, staircase
        interfaces). ``linear``: labelled trilinear: each label gets the summed trilinear
        weights of the 8 surrounding voxel centres that hold it, the largest wins, ties go to
        the smaller label; neighbours outside the image count as background. ``smooth``:
        per-label Gaussian-smoothed indicator volumes, interpolated trilinearly, argmax
        (background = 1 - sum of the others), ties to the smaller label.
    smooth : float, optional
        Gaussian sigma in voxels (per axis, in index units); giving it selects
        ``interpolation="smooth"``. ``interpolation="smooth"`` alone uses sigma 1. At most
        ``MAX_SMOOTH_SIGMA`` (10). Smoothing keeps one float32 volume per label (labels x
        voxels): more than ``MAX_SMOOTH_BYTES`` (2 GiB) of them is refused.
    preserve_volumes : bool, optional
        Volume calibration of the ``linear`` labeling (the default there; ignored by
        ``nearest``, whose volumes are exact; not available with ``smooth``). Labelled trilinear
        interpolation thins structures one voxel thick, most of all diagonal strands (1.7% of
        the CSF of the 2 mm sample head is lost by the labeling alone). Calibration gives every
        label ``l`` a constant offset ``b_l`` added to its summed weight, chosen so that each
        label's volume under the labeling equals its voxel volume; background keeps offset 0.
        The offsets are bounded by ``CALIBRATION_LIMIT`` (0.1), so every voxel centre keeps its
        own label; they are found from one jittered point in each of the 2 x 2 x 2 sub-cubes of
        every interpolation cell holding several labels (deterministic; one point per such cell
        on images too large for that) and reported by :attr:`label_offsets` and
        :attr:`calibration`. Label values above ``CALIBRATION_TABLE_MAX`` (2**20) are not
        calibrated: skipped (logged) by default, an error with ``preserve_volumes=True``.

    Notes
    -----
    Every labeling is 0 outside the image's voxel extent (half a voxel beyond the outer
    voxel centres) and gives each voxel centre its own label under ``nearest`` and
    ``linear``. Points with NaN coordinates get label 0.
    """

    #: Its ``labels`` and ``intersect`` answers meet the protocol by construction (int32 labels
    #: among ``label_values`` or 0, finite crossings; tests/test_oracle_image.py), so
    #: :class:`oracles.base.CheckedOracle` passes them on unchecked. Not inherited: a subclass
    #: is checked.
    answers_checked = True

    def __init__(
        self,
        array,
        affine=None,
        *,
        spacing=None,
        origin=None,
        direction=None,
        background: int = 0,
        interpolation: str = "linear",
        smooth: float | None = None,
        preserve_volumes: bool | None = None,
    ):
        self._build(array, affine, spacing=spacing, origin=origin, direction=direction, background=background,
                    interpolation=interpolation, smooth=smooth, preserve_volumes=preserve_volumes, owned=False)

    def _build(self, array, affine, *, spacing, origin, direction, background, interpolation, smooth,
               preserve_volumes, owned):
        """The constructor's work; ``owned``: ``array`` is the oracle's own (read from a file),
        so a grid that is ``array`` itself is kept without a copy when it owns its memory."""
        # the labels in the smallest of uint8 and int32 that holds them, C-ordered
        grid = label_grid(array, "array", allow_empty=True)
        if (isinstance(array, np.ndarray) and np.shares_memory(grid, array)
                and not (owned and grid.base is None)):
            # the oracle's grid is its own: never hold (or freeze) the caller's array, nor a view
            # of a buffer it does not own (an uncompressed NIfTI that nibabel memory-maps)
            grid = grid.copy()
        if isinstance(background, bool) or not isinstance(background, (int, np.integer)) or background < 0:
            raise OracleError(f"background: expected a non-negative integer label, got {background!r}")
        background = int(background)
        if background != 0:
            if np.any(grid == 0):
                raise OracleError(
                    f"background: array uses {background} as background but also contains label 0; "
                    "0 is reserved for background"
                )
            if background <= np.iinfo(grid.dtype).max:  # (else no voxel holds it)
                grid = label_grid(np.where(grid == background, 0, grid).astype(grid.dtype), "array",
                                  allow_empty=True)
        if affine is not None:
            if spacing is not None or origin is not None or direction is not None:
                raise OracleError("affine: give either affine or spacing/origin/direction, not both")
            aff, sp, rot = check_affine(affine, "affine")
        else:
            aff = make_affine(1.0 if spacing is None else spacing, origin, direction)
            aff, sp, rot = check_affine(aff, "affine")
        if interpolation not in INTERPOLATIONS:
            raise OracleError(f"interpolation: expected one of {INTERPOLATIONS}, got {interpolation!r}")
        sigma = None
        if smooth is not None:
            if interpolation == "nearest":
                raise OracleError("smooth: cannot combine smooth=sigma with interpolation='nearest'")
            try:
                sigma = float(smooth)
            except (TypeError, ValueError):
                raise OracleError(f"smooth: expected a positive sigma in voxels, got {smooth!r}") from None
            if not np.isfinite(sigma) or sigma <= 0:
                raise OracleError(f"smooth: expected a positive sigma in voxels, got {smooth!r}")
            if sigma > MAX_SMOOTH_SIGMA:
                raise OracleError(f"smooth: sigma {sigma:g} voxels is above {MAX_SMOOTH_SIGMA:g}; smoothing that "
                                  "wide erases the structures of a label map")
            interpolation = "smooth"
        elif interpolation == "smooth":
            sigma = 1.0
        # (the grid already typed: label_statistics would scan it again for its range)
        values, counts, faces = _typed_label_statistics(grid)
        if values.size == 0:
            raise OracleError("array: the volume holds only background (label 0)")
        if interpolation == "smooth" and 4 * grid.size * values.size > MAX_SMOOTH_BYTES:
            raise OracleError(
                f"smooth: {values.size} labels x {grid.size:,} voxels would need "
                f"{4 * grid.size * values.size / 2**30:.1f} GiB of smoothed indicators (at most "
                f"{MAX_SMOOTH_BYTES / 2**30:.0f} GiB); use interpolation='linear' (volume-calibrated) or select labels")
        # one grid, writable for the kernels (numba compiles read-only arrays apart); the int32
        # array the class shows (:attr:`array`) is a read-only view of it, or made once when asked
        # for a byte grid
        self._grid = grid
        self._array = None
        self._affine = aff
        self._spacing = sp
        self._direction = rot
        self._minv = np.ascontiguousarray(np.linalg.inv(aff[:3, :3]))
        self._t = np.ascontiguousarray(aff[:3, 3])
        self._label_values = values
        self._counts = counts
        self._faces = faces
        self._interpolation = interpolation
        self._sigma = sigma
        self._smoothed = None
        self._runs = {}  # connectivity -> the component runs of the array (components_at), once asked
        if interpolation == "smooth":
            self._smoothed = _smoothed_indicators(grid, values, sigma)
        if preserve_volumes is not None and not isinstance(preserve_volumes, (bool, np.bool_)):
            raise OracleError(f"preserve_volumes: expected True, False or None, got {preserve_volumes!r}")
        if preserve_volumes and interpolation == "smooth":
            raise OracleError("preserve_volumes: volume calibration is available for interpolation='linear' only")
        if preserve_volumes and values[-1] > CALIBRATION_TABLE_MAX:
            raise OracleError(
                f"preserve_volumes: labels above {CALIBRATION_TABLE_MAX} are not supported by the volume "
                "calibration; renumber them (LabeledImage.merge) or pass preserve_volumes=False"
            )
        # calibrated: the linear labeling unless told not to (True with large labels raised above)
        self._preserve = interpolation == "linear" and (preserve_volumes is None or bool(preserve_volumes))
        if self._preserve and values[-1] > CALIBRATION_TABLE_MAX:
            logger.info("labels above %d: the linear labeling is not volume-calibrated", CALIBRATION_TABLE_MAX)
            self._preserve = False
        # offsets are a table indexed by label value (empty when there are none)
        self._bias = np.zeros(0)
        self._calibration = None
        if self._preserve:
            self._bias, self._calibration = _calibrate_linear(self._grid, values, counts)

    # -- construction ----------------------------------------------------------------------

    @classmethod
    def from_file(cls, path: str | os.PathLike, *, spacing=None, origin=None, **kwargs) -> "LabeledImage":
        """Read a label map (see :func:`oracles.io.read_labels`) into a LabeledImage.

        ``spacing``/``origin`` apply to ``.npy``/``.npz`` files without geometry; the other
        keywords go to the constructor (``background``, ``interpolation``, ``smooth``).
        """
        from .io import read_labels

        array, affine = read_labels(path, spacing=spacing, origin=origin, compact=True)
        if cls.__init__ is not LabeledImage.__init__:
            return cls(array, affine, **kwargs)
        image = cls.__new__(cls)
        # (the array just read is nobody else's: no defensive copy of it)
        image._build(array, affine, **_constructor_options(kwargs), owned=True)
        return image

    def _derive(self, array, affine=None) -> "LabeledImage":
        return LabeledImage(
            array,
            self._affine if affine is None else affine,
            interpolation=self._interpolation,
            smooth=self._sigma if self._interpolation == "smooth" else None,
            preserve_volumes=self._preserve if self._interpolation == "linear" else None,
        )

    # -- geometry ----------------------------------------------------------------------------

    @property
    def array(self) -> np.ndarray:
        """(I, J, K) int32 label grid (C-contiguous, read-only)."""
        if self._array is None:
            # a view of the grid, or for a byte grid an int32 copy made on first use
            view = self._grid.view() if self._grid.dtype == np.int32 else self._grid.astype(np.int32)
            view.flags.writeable = False
            self._array = view
        return self._array

    @property
    def affine(self) -> np.ndarray:
        """(4, 4) float64 voxel centre ``(i, j, k)`` to world ``(x, y, z)``."""
        return self._affine.copy()

    @property
    def spacing(self) -> np.ndarray:
        """(3,) float64 voxel size along i, j, k."""
        return self._spacing.copy()

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 world position of voxel centre (0, 0, 0)."""
        return self._affine[:3, 3].copy()

    @property
    def direction(self) -> np.ndarray:
        """(3, 3) float64 direction cosines (columns: the i, j, k axes)."""
        return self._direction.copy()

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self._grid.shape)

    @property
    def interpolation(self) -> str:
        return self._interpolation

    @property
    def preserve_volumes(self) -> bool:
        """True when the linear labeling is volume-calibrated (see the class docstring)."""
        return self._preserve

    @property
    def label_offsets(self) -> dict[int, float]:
        """Per-label offsets of the volume calibration (all 0 without it)."""
        return {int(v): float(self._bias[v]) if v < len(self._bias) else 0.0 for v in self._label_values}

    @property
    def calibration(self) -> dict | None:
        """Diagnostics of the volume calibration: iterations, and the labeling's relative
        volume error per label before and after (sampled estimates); None without it."""
        return None if self._calibration is None else dict(self._calibration)

    @property
    def sigma(self) -> float | None:
        """Gaussian sigma in voxels for ``interpolation="smooth"``, else None."""
        return self._sigma

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """World box of the voxels' full extent (half a voxel beyond the outer centres)."""
        n = np.array(self._grid.shape, dtype=np.float64)
        corners = np.array([[x, y, z] for x in (-0.5, n[0] - 0.5) for y in (-0.5, n[1] - 0.5) for z in (-0.5, n[2] - 0.5)])
        world = corners @ self._affine[:3, :3].T + self._affine[:3, 3]
        return world.min(axis=0), world.max(axis=0)

    @property
    def resolution(self) -> float:
        """The smallest voxel spacing."""
        return float(self._spacing.min())

    @property
    def label_values(self) -> np.ndarray:
        """(L,) int32 sorted non-zero labels present in the volume."""
        return self._label_values.copy()

    def index_to_world(self, ijk) -> np.ndarray:
        """World coordinates ``(N, 3)`` of (continuous) voxel indices ``(N, 3)``."""
        idx = as_points(ijk, "ijk")
        return idx @ self._affine[:3, :3].T + self._affine[:3, 3]

    def world_to_index(self, points) -> np.ndarray:
        """Continuous voxel indices ``(N, 3)`` of world points ``(N, 3)``."""
        pts = as_points(points)
        return (pts - self._t) @ self._minv.T

    # -- the oracle --------------------------------------------------------------------------

    def labels(self, points) -> np.ndarray:
        """Labels of world points.

        Parameters
        ----------
        points : (N, 3) float64

        Returns
        -------
        (N,) int32
        """
        pts = as_points(points)
        out = np.empty(pts.shape[0], dtype=np.int32)
        par = worth_threads(pts.shape[0], _kernels.PARALLEL_POINTS)
        if self._interpolation == "nearest":
            kernel = _kernels.labels_nearest_parallel if par else _kernels.labels_nearest
            kernel(self._grid, self._minv, self._t, pts, out)
        elif self._interpolation == "linear":
            kernel = _kernels.labels_linear_parallel if par else _kernels.labels_linear
            kernel(self._grid, self._minv, self._t, self._bias, pts, out)
        else:
            kernel = _kernels.labels_smooth_parallel if par else _kernels.labels_smooth
            kernel(self._smoothed, self._label_values, self._minv, self._t, pts, out)
        return out

    def intersect(self, a, b, *, relative_error: float = 1e-3):
        """Crossing points by compiled bisection; same result as :meth:`Oracle.intersect`."""
        pa, pb, rel = check_segments(a, b, relative_error)
        tol = rel * self.resolution
        steps = np.empty(pa.shape[0], np.int32)
        _kernels.segment_steps(pa, pb, tol, MAX_BISECTION_STEPS, steps)  # (bisection_steps, compiled)
        la = np.empty(pa.shape[0], dtype=np.int32)
        lb = np.empty(pa.shape[0], dtype=np.int32)
        lo = pa.copy()
        hi = pb.copy()
        par = worth_threads(pa.shape[0], _kernels.PARALLEL_SEGMENTS)
        if self._interpolation == "nearest":
            kernel = _kernels.bisect_nearest_parallel if par else _kernels.bisect_nearest
            kernel(self._grid, self._minv, self._t, lo, hi, la, lb, steps)
        elif self._interpolation == "linear":
            kernel = _kernels.bisect_linear_parallel if par else _kernels.bisect_linear
            kernel(self._grid, self._minv, self._t, self._bias, lo, hi, la, lb, steps)
        else:
            kernel = _kernels.bisect_smooth_parallel if par else _kernels.bisect_smooth
            kernel(self._smoothed, self._label_values, self._minv, self._t, lo, hi, la, lb, steps)
        points = 0.5 * (lo + hi)
        points[la == lb] = np.nan
        return points, la, lb

    def seed_points(self, *, max_per_component: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Points on every connected component of every interface.

        Every pair of face-adjacent voxels with different labels (image-border voxels against
        the outside, label 0, included) is a crossing of the segment between their centres.
        Crossings are grouped into connected components per label pair (see
        :func:`oracles._kernels.interface_face_components`; the grouping may split a
        component, never merge two), and each component yields between 1 and
        ``max_per_component`` seeds (one per 64 crossings), spread along the i axis. Each
        seed is the bisected crossing of this oracle's own labeling, to 1e-3 voxel.

        With ``nearest`` and ``linear`` interpolation every voxel centre keeps its own label
        and the crossing lies at the face centre (moved along the segment by at most
        ``CALIBRATION_LIMIT`` voxel by the volume calibration) with exactly the voxels' label
        pair, so a 1-voxel component always gets its seed. With ``smooth`` a thin or tiny structure can
        disappear from the labeling: a crossing whose two voxel centres then carry the same
        smoothed label has no interface to sit on, and another crossing of the component is
        tried; a component hidden everywhere gets no seed (logged at INFO, since the mesher
        cannot find it either), and a crossing whose smoothed labels differ from the voxels'
        reports the smoothed pair.

        Returns
        -------
        points : (S, 3) float64
        pairs : (S, 2) int32
            Label pairs ``(a, b)`` with ``a < b`` on the two sides of each seed.
        """
        # in the compact grid's type (a byte per voxel when the labels fit: a quarter of the
        # copy and of the component pass's reads)
        padded = np.zeros(tuple(n + 2 for n in self._grid.shape), self._grid.dtype)
        padded[1:-1, 1:-1, 1:-1] = self._grid
        aff = self._affine.copy()
        aff[:3, 3] = self._affine[:3, 3] - self._affine[:3, :3] @ np.ones(3)
        return self._seeds_from_grid(padded, aff, max_per_component=max_per_component)

    # -- statistics --------------------------------------------------------------------------

    def label_volumes(self) -> dict[int, float]:
        """Volume of each non-zero label in world units cubed (voxel count times voxel volume).

        These are the exact volumes of the ``nearest`` labeling.
        """
        voxel = float(np.prod(self._spacing))
        return {int(v): float(c) * voxel for v, c in zip(self._label_values, self._counts)}

    def voxel_counts(self) -> dict[int, int]:
        """Number of voxels of each non-zero label."""
        return {int(v): int(c) for v, c in zip(self._label_values, self._counts)}

    def label_thickness(self) -> dict[int, float]:
        """Mean thickness of each non-zero label, ``2 V / A`` in world units.

        ``V`` is the label's voxel volume and ``A`` the area of the voxel faces between it and
        any other label (the outside of the image included). For a layer of thickness ``t``
        this is ``t`` with flat faces; staircases of oblique layers make ``A`` up to about 1.7
        times the true area, so it is about half the thickness there; for a ball of radius
        ``R`` it is ``2 R / 3``. :func:`imgmesh.api.default_sizes` uses it to size thin labels.
        """
        area = np.zeros(len(self._label_values))
        for axis in range(3):
            face = float(np.prod(np.delete(self._spacing, axis)))
            area += face * self._faces[axis]
        volumes = self.label_volumes()
        return {v: 2.0 * volumes[v] / a for v, a in zip(volumes, area)}

    def local_thickness(self, *, cap: float, labels=None):
        """Local thickness of the labels, as a :class:`oracles.thickness.ThicknessField`.

        Parameters
        ----------
        cap : float
            Largest thickness of interest (world units); thicker places report ``cap``.
        labels : iterable of int, optional
            Only these labels' thickness is needed: it is computed around each of their
            face-connected components, on the component's bounding box widened by
            ``THICKNESS_QUERY_VOXELS`` (the field's lookups) plus one voxel. That gives the
            component's voxels the values of the whole image: the running maximum at a voxel
            reads only voxels of its own component (it stops at other labels), and the nearest
            interface voxel of a voxel of the component is never farther than the component's
            own boundary, which lies in its bounding box (so the box's sides, read as the
            image's outside, are never nearer). A voxel of another component inside the box may
            read less there, so each voxel keeps the largest value its boxes give (its own
            box's). When the components'
            boxes together are larger than the box around them all widened the same way
            (``THICKNESS_BOX_RATIO``), or they are more than ``THICKNESS_MAX_BOXES``, that one
            box is used. The field covers
            the components' boxes (plus the lookups' margin) and answers ``cap`` elsewhere;
            its :attr:`~oracles.thickness.ThicknessField.labels` names the labels it holds.
            Default: every label, on the whole image.

        See :func:`oracles.thickness.local_thickness` (one pass over the voxels for every label).
        """
        from .thickness import ThicknessField, local_thickness

        cap = float(cap)
        if labels is None:
            return ThicknessField(self._grid, self._affine, local_thickness(self._grid, self._spacing, cap=cap), cap)
        held = sorted({int(v) for v in labels})
        lo, hi = self._component_boxes(held)
        if len(lo) == 0:  # none of them is in the image: nothing is thin
            grid = self._grid[:1, :1, :1]
            return ThicknessField(grid, self._affine, np.full(grid.shape, np.float32(cap)), cap, labels=held)
        shape = np.asarray(self._grid.shape, np.int64)
        core_lo = np.maximum(lo - THICKNESS_QUERY_VOXELS, 0)
        core_hi = np.minimum(hi + 1 + THICKNESS_QUERY_VOXELS, shape)
        box_lo = np.maximum(core_lo - 1, 0)
        box_hi = np.minimum(core_hi + 1, shape)
        f_lo, f_hi = core_lo.min(axis=0), core_hi.max(axis=0)
        u_lo, u_hi = box_lo.min(axis=0), box_hi.max(axis=0)

        def block(a, b):
            return np.ascontiguousarray(self._grid[a[0]:b[0], a[1]:b[1], a[2]:b[2]])

        grid = block(f_lo, f_hi)
        affine = self._affine.copy()
        affine[:3, 3] = self._affine[:3, :3] @ f_lo + self._affine[:3, 3]
        boxes = int(np.prod(box_hi - box_lo, axis=1).sum())
        if len(lo) <= THICKNESS_MAX_BOXES and boxes < THICKNESS_BOX_RATIO * float(np.prod(u_hi - u_lo)):
            thick = np.full(grid.shape, np.float32(-1.0))
            for c in range(len(lo)):
                t = local_thickness(block(box_lo[c], box_hi[c]), self._spacing, cap=cap)
                a, b = core_lo[c] - box_lo[c], core_hi[c] - box_lo[c]
                x, y = core_lo[c] - f_lo, core_hi[c] - f_lo
                view = thick[x[0]:y[0], x[1]:y[1], x[2]:y[2]]
                np.maximum(view, t[a[0]:b[0], a[1]:b[1], a[2]:b[2]], out=view)
            thick[thick < 0] = np.float32(cap)
        else:
            t = local_thickness(block(u_lo, u_hi), self._spacing, cap=cap)
            a, b = f_lo - u_lo, f_hi - u_lo
            thick = np.ascontiguousarray(t[a[0]:b[0], a[1]:b[1], a[2]:b[2]])
        return ThicknessField(grid, affine, thick, cap, labels=held)

    def _component_boxes(self, labels) -> tuple[np.ndarray, np.ndarray]:
        """Bounding boxes of the face-connected components of ``labels``: ``(lo, hi)``, (C, 3)
        int64 each, the smallest and largest voxel index per axis (inclusive), from the runs of
        :meth:`components_at` (found once per image)."""
        if 1 not in self._runs:
            self._runs[1] = _component_runs(self._grid, 1)
        (row_start, k0, k1, _, comp), comp_label, _ = self._runs[1]
        want = np.isin(comp_label, np.asarray(labels, np.int64))
        if not want.any():
            return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
        runs = np.flatnonzero(want[comp])
        c = comp[runs]
        order = np.argsort(c, kind="stable")
        runs, c = runs[order], c[order]
        first = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
        rows = np.searchsorted(row_start, runs, side="right") - 1
        nj = self._grid.shape[1]
        ii, jj = rows // nj, rows % nj
        lo = np.stack([np.minimum.reduceat(ii, first), np.minimum.reduceat(jj, first),
                       np.minimum.reduceat(k0[runs].astype(np.int64), first)], axis=1)
        hi = np.stack([np.maximum.reduceat(ii, first), np.maximum.reduceat(jj, first),
                       np.maximum.reduceat(k1[runs].astype(np.int64), first)], axis=1)
        return lo, hi

    def components(self, *, connectivity: int = 1) -> dict[int, np.ndarray]:
        """Connected components of each non-zero label.

        Parameters
        ----------
        connectivity : {1, 2, 3}
            1: voxels sharing a face (default), 2: also an edge, 3: also a corner.

        Returns
        -------
        dict label -> (C,) int64
            Component sizes in voxels, largest first; ``len`` gives the component count.

        One pass over the voxels for all labels (:func:`label_components`).
        """
        return label_components(self._grid, connectivity=connectivity)

    def components_at(self, points, labels, *, radius: float | None = None,
                      connectivity: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The connected component of its own label that each point lies in or next to.

        Parameters
        ----------
        points : (P, 3) float64
            World points (e.g. tet centroids).
        labels : (P,) int
            The label each point stands for.
        radius : float, optional
            A point takes the component of the nearest voxel of its label whose centre is
            closer than this (world units); default 1.5 times the longest voxel axis.
        connectivity : {1, 2, 3}
            1: voxels sharing a face (default), 2: also an edge, 3: also a corner.

        Returns
        -------
        ids : (P,) int64
            Component of each point, -1 where no voxel of its label is within ``radius``.
        voxels : (C,) int64
            Voxel count of every component.
        volumes : (C,) float64
            Volume of every component (voxels times the voxel volume).
        component_labels : (C,) int32
            Label of every component.

        One pass over the voxels for all labels (the components of :func:`label_components`).
        """
        connectivity = _check_connectivity(connectivity)
        pts = as_points(points)
        labs = np.ascontiguousarray(labels, dtype=np.int32).reshape(-1)
        if len(labs) != len(pts):
            raise OracleError(f"components_at: {len(pts)} points but {len(labs)} labels")
        if radius is None:
            radius = 1.5 * float(np.linalg.norm(self._affine[:3, :3], axis=0).max())
        grid = self._grid
        if connectivity not in self._runs:  # the array is read-only: its components never change
            self._runs[connectivity] = _component_runs(grid, connectivity)
        runs, comp_label, sizes = self._runs[connectivity]
        out = np.empty(len(pts), np.int64)
        _image.components_near(*runs, grid.shape[1], grid.shape[2], np.ascontiguousarray(self._affine[:3, :3]),
                               self._t, self._minv, pts, labs, float(radius), out)
        voxel = float(np.prod(self._spacing))
        return out, sizes, sizes.astype(np.float64) * voxel, comp_label

    # -- selecting, merging, cropping -----------------------------------------------------------

    def _check_labels(self, labels, name: str) -> np.ndarray:
        try:
            vals = np.atleast_1d(np.asarray(labels))
        except (TypeError, ValueError):
            raise OracleError(f"{name}: expected integer labels, got {labels!r}") from None
        if vals.size == 0 or vals.dtype.kind not in "iu":
            raise OracleError(f"{name}: expected a non-empty sequence of integer labels, got {labels!r}")
        missing = np.setdiff1d(vals, self._label_values)
        if missing.size:
            raise OracleError(
                f"{name}: label(s) {missing.tolist()} not in the volume (labels: {self._label_values.tolist()})"
            )
        return vals.astype(np.int32)

    def select(self, labels) -> "LabeledImage":
        """Keep only ``labels``; every other label becomes background."""
        vals = self._check_labels(labels, "labels")
        return self._derive(np.where(np.isin(self._grid, vals), self._grid, 0))

    def exclude(self, labels) -> "LabeledImage":
        """Turn ``labels`` into background."""
        vals = self._check_labels(labels, "labels")
        out = np.where(np.isin(self._grid, vals), 0, self._grid)
        if not out.any():
            raise OracleError(f"labels: excluding {vals.tolist()} leaves only background")
        return self._derive(out)

    def merge(self, mapping) -> "LabeledImage":
        """Relabel by ``mapping`` ``{old: new}`` (``new`` may be 0, or an existing label)."""
        if not isinstance(mapping, dict) or not mapping:
            raise OracleError(f"mapping: expected a non-empty dict {{old: new}}, got {mapping!r}")
        old = self._check_labels(list(mapping.keys()), "mapping keys")
        new = []
        for value in mapping.values():
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= np.iinfo(np.int32).max:
                raise OracleError(f"mapping: new labels must be int32 integers >= 0, got {value!r}")
            new.append(int(value))
        lut = np.arange(int(self._label_values.max()) + 1, dtype=np.int32)
        lut[old] = np.asarray(new, dtype=np.int32)
        out = lut[self._grid]
        if not out.any():
            raise OracleError("mapping: the merged volume holds only background")
        return self._derive(out)

    def crop(self, lo, hi) -> "LabeledImage":
        """Keep the voxels whose centres lie in the world box ``[lo, hi]``.

        The result is the smallest index block holding those voxels; for a rotated image,
        voxels of that block whose centres fall outside the box become background.
        """
        blo = np.asarray(lo, dtype=np.float64)
        bhi = np.asarray(hi, dtype=np.float64)
        if blo.shape != (3,) or bhi.shape != (3,) or not (np.all(np.isfinite(blo)) and np.all(np.isfinite(bhi))):
            raise OracleError(f"lo, hi: expected two finite 3-vectors, got {lo!r}, {hi!r}")
        if np.any(bhi < blo):
            raise OracleError(f"lo, hi: empty box, hi < lo ({blo.tolist()}, {bhi.tolist()})")
        corners = np.array([[x, y, z] for x in (blo[0], bhi[0]) for y in (blo[1], bhi[1]) for z in (blo[2], bhi[2])])
        idx = self.world_to_index(corners)
        n = np.array(self._grid.shape)
        start = np.maximum(np.ceil(idx.min(axis=0) - 1e-9).astype(int), 0)
        stop = np.minimum(np.floor(idx.max(axis=0) + 1e-9).astype(int) + 1, n)
        if np.any(stop <= start):
            raise OracleError(f"lo, hi: the box {blo.tolist()}..{bhi.tolist()} holds no voxel centre")
        block = self._grid[start[0] : stop[0], start[1] : stop[1], start[2] : stop[2]].copy()
        aff = self._affine.copy()
        aff[:3, 3] = self._affine[:3, :3] @ start + self._affine[:3, 3]
        grid = np.stack(np.meshgrid(*[np.arange(s) for s in block.shape], indexing="ij"), axis=-1).reshape(-1, 3)
        centres = grid @ aff[:3, :3].T + aff[:3, 3]
        tol = 1e-9 * max(1.0, float(np.abs(centres).max()))
        inside = np.all((centres >= blo - tol) & (centres <= bhi + tol), axis=1).reshape(block.shape)
        block[~inside] = 0
        if not block.any():
            raise OracleError(f"lo, hi: the box {blo.tolist()}..{bhi.tolist()} holds only background")
        return self._derive(block, aff)

    def __repr__(self) -> str:
        return (
            f"LabeledImage(shape={self.shape}, spacing={np.round(self._spacing, 6).tolist()}, "
            f"labels={self._label_values.tolist()}, interpolation={self._interpolation!r})"
        )


#: Label values below this index the per-label tables of the voxel passes directly; larger ones
#: are first renumbered (a sort of the voxels).
LABEL_TABLE_MAX = 1 << 20


def label_statistics(array: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Non-zero labels, their voxel counts and interface face counts, in one pass over the voxels.

    Parameters
    ----------
    array : (I, J, K) integer array
        Label grid (0 = background); read as bytes when every label fits in one, else as int32.

    Returns
    -------
    values : (L,) int32
        The sorted non-zero labels present.
    counts : (L,) int64
        Voxels of each label.
    faces : (3, L) int64
        ``faces[d, m]``: voxel faces normal to axis ``d`` between label ``values[m]`` and another
        label or the outside of the image.
    """
    # as the oracle keeps it (oracles.base.label_grid): bytes where the labels fit, a quarter of
    # the pass's reads and one compilation of it
    return _typed_label_statistics(label_grid(array, "array", allow_empty=True))


def _typed_label_statistics(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`label_statistics` of a C-contiguous uint8 or int32 grid, as it is."""
    hi = int(grid.max()) if grid.size else 0
    if hi < LABEL_TABLE_MAX:
        counts = np.zeros(hi + 1, np.int64)
        faces = np.zeros((3, hi + 1), np.int64)
        _image.label_faces(grid, counts, faces)
        values = np.flatnonzero(counts[1:]) + 1
        return values.astype(np.int32), counts[values], np.ascontiguousarray(faces[:, values])
    # large label values: compact indices 1..L (0 stays background), then the same pass
    values = np.unique(grid)
    values = values[values > 0].astype(np.int32)
    compact = np.searchsorted(np.concatenate(([0], values)), grid).astype(np.int32)
    counts = np.zeros(values.size + 1, np.int64)
    faces = np.zeros((3, values.size + 1), np.int64)
    _image.label_faces(compact, counts, faces)
    return values, counts[1:], np.ascontiguousarray(faces[:, 1:])


def _check_connectivity(connectivity) -> int:
    if isinstance(connectivity, bool) or connectivity not in (1, 2, 3):
        raise OracleError(f"connectivity: expected 1, 2 or 3, got {connectivity!r}")
    return int(connectivity)


def _component_runs(array: np.ndarray, connectivity: int):
    """Runs of the non-zero labels and their connected components (see ``oracles._image``)."""
    grid = np.asarray(array)
    if not (grid.dtype in (np.uint8, np.int32) and grid.flags.c_contiguous):  # (an oracle's grid is)
        grid = np.ascontiguousarray(grid, dtype=np.int32)
    row_start, k0, k1, lab = _image.label_runs(grid)
    comp, ncomp = _image.run_components(row_start, k0, k1, lab, grid.shape[1], connectivity)
    sizes = np.bincount(comp, weights=(k1 - k0 + 1).astype(np.float64), minlength=ncomp).astype(np.int64)
    comp_label = np.zeros(ncomp, np.int32)
    comp_label[comp] = lab
    return (row_start, k0, k1, lab, comp), comp_label, sizes


def label_components(array: np.ndarray, *, connectivity: int = 1) -> dict[int, np.ndarray]:
    """Connected components of every non-zero label of a label grid, in one pass.

    Union-find over runs of one label along the last axis (``oracles._image``); memory grows
    with the number of runs (the interfaces), not with labels x voxels.

    Parameters
    ----------
    array : (I, J, K) integer array
    connectivity : {1, 2, 3}
        1: voxels sharing a face, 2: also an edge, 3: also a corner.

    Returns
    -------
    dict label -> (C,) int64
        Component sizes in voxels, largest first, for every non-zero label present.
    """
    connectivity = _check_connectivity(connectivity)
    _, comp_label, sizes = _component_runs(array, connectivity)
    order = np.lexsort((-sizes, comp_label))
    labels, start = np.unique(comp_label[order], return_index=True)
    groups = np.split(sizes[order], start[1:])
    return {int(v): g.astype(np.int64) for v, g in zip(labels, groups)}


def unreached_components(array: np.ndarray, affine: np.ndarray, points: np.ndarray, point_labels: np.ndarray,
                         *, radius: float, connectivity: int = 3, min_voxels: int = 8) -> tuple[int, list]:
    """Components of a label grid that no point of their label comes near.

    Parameters
    ----------
    array : (I, J, K) integer array
        Label grid (0 = background).
    affine : (4, 4) float64
        Voxel index to world.
    points : (P, 3) float64
        World points (e.g. tet centroids) and ``point_labels (P,)`` their labels.
    radius : float
        A component is reached when a point of its label lies closer than ``radius`` (world,
        Euclidean) to one of its voxel centres.
    connectivity : {1, 2, 3}
    min_voxels : int
        Smaller components are not considered.

    Returns
    -------
    total : int
        Components of at least ``min_voxels`` voxels.
    missing : list of [label, voxels]
        Those not reached, by label, then in order of their first voxel (C order).
    """
    connectivity = _check_connectivity(connectivity)
    grid = np.ascontiguousarray(array, dtype=np.int32)
    aff = np.asarray(affine, dtype=np.float64)
    linear = np.ascontiguousarray(aff[:3, :3])
    runs, comp_label, sizes = _component_runs(grid, connectivity)
    reached = np.zeros(len(sizes), np.bool_)
    pts = as_points(points)
    labs = np.ascontiguousarray(point_labels, dtype=np.int32)
    _image.reached_components(*runs, grid.shape[1], grid.shape[2], linear, np.ascontiguousarray(aff[:3, 3]),
                              np.ascontiguousarray(np.linalg.inv(linear)), pts, labs, float(radius), reached)
    big = sizes >= min_voxels
    missing = np.flatnonzero(big & ~reached)
    missing = missing[np.argsort(comp_label[missing], kind="stable")]
    return int(big.sum()), [[int(comp_label[c]), int(sizes[c])] for c in missing]


def _smoothed_indicators(arr: np.ndarray, values: np.ndarray, sigma: float) -> np.ndarray:
    """(I, J, K, L) float32 Gaussian-smoothed indicator of each label (zero outside the image)."""
    from scipy import ndimage

    out = np.empty(arr.shape + (values.size,), dtype=np.float32)
    tmp = np.empty(arr.shape, dtype=np.float32)
    for m, value in enumerate(values):
        ndimage.gaussian_filter((arr == value).astype(np.float32), sigma, mode="constant", cval=0.0, output=tmp)
        out[..., m] = tmp
    return np.ascontiguousarray(out)


def _calibration_unsettled(offsets: np.ndarray, rel: np.ndarray) -> bool:
    """Whether the calibration should go on: some label's relative volume error ``rel`` is above
    ``CALIBRATION_TOLERANCE``, not counting labels whose offset sits at the bound with an error
    that asks for more of the same (too small at ``+CALIBRATION_LIMIT``, too large at
    ``-CALIBRATION_LIMIT``): they cannot improve, and counting them ran the abdomen phantom's
    calibration to 12 iterations instead of 3, for changes of 1e-5 in the other labels."""
    pinned = ((offsets >= CALIBRATION_LIMIT) & (rel < 0)) | ((offsets <= -CALIBRATION_LIMIT) & (rel > 0))
    return bool(np.abs(rel[~pinned]).max(initial=0.0) > CALIBRATION_TOLERANCE)


def _calibrate_linear(grid: np.ndarray, values: np.ndarray, counts: np.ndarray):
    """Per-label offsets that make the labelled-trilinear volumes equal the voxel volumes.

    With offsets ``b`` the labeling is ``argmax_l (w_l(x) + b_l)``, and its volumes are the
    gradient of the convex function ``phi(b) = integral of max_l (w_l + b_l) - sum_l b_l V_l``
    (``V_l`` the voxel volumes; the semi-discrete transport dual): the offsets minimise
    ``phi``. It is minimised by damped Newton steps on the sampled integral (see
    ``oracles._kernels`` for the sampling), with the Hessian counted by finite differences
    (:func:`_kernels.calibration_jacobian`), a backtracking line search and the bound
    ``CALIBRATION_LIMIT``; when the Newton step is refused, the diagonal step (each label's own
    curvature) is tried. A step is taken only when it lowers ``phi`` and leaves every label's
    volume error within the larger of its uncalibrated error and ``CALIBRATION_SLACK`` (0.5%):
    calibration never makes a label's volume worse than the plain labeling's beyond that. Background keeps offset 0. Returns the offset table (indexed by
    label value) and the diagnostics of :attr:`LabeledImage.calibration`.
    """
    margin = 2.0 * CALIBRATION_LIMIT
    size = int(values[-1]) + 1
    # the same samples either way, in one pass (the buffers grow): serially, or on large grids
    # with several threads by windows of slabs in parallel
    kernel = (_kernels.linear_calibration_samples_parallel if worth_threads(grid.size, CALIBRATION_PARALLEL_VOXELS)
              else _kernels.linear_calibration_samples)
    for q in (CALIBRATION_SUBDIVISION, 1):
        fixed = np.zeros(size)
        n, out_l, out_w = kernel(grid, q, margin, fixed, CALIBRATION_MAX_SAMPLES if q > 1 else -1)
        if n <= CALIBRATION_MAX_SAMPLES or q == 1:
            break  # (stopped past the limit: one sample per mixed cell, memory bounded)
    # the stored rows (a copy when the buffers have much room left)
    out_l, out_w = (out_l[:n].copy(), out_w[:n].copy()) if len(out_l) > 1.25 * n else (out_l[:n], out_w[:n])
    target = counts.astype(np.float64) * q ** 3  # a voxel is one cell: q^3 samples
    index = np.full(size, -1, np.int64)
    index[values] = np.arange(len(values))
    delta = 0.05 * CALIBRATION_LIMIT
    pairs = None
    if n >= PAIR_COUNTING_MIN_SAMPLES:
        # two-label samples grouped by label pair for counting (see oracles._image), the rest as they are
        *pairs, out_l, out_w = _image.pair_groups(out_l, out_w, size)

    def evaluate(b):
        c = fixed.copy()
        total = _kernels.calibration_counts(out_l, out_w, b, c)
        if pairs is not None:
            total = _image.pair_calibration_counts(*pairs, b, c) + total
        phi = total + float(fixed[values] @ b[values]) - float(target @ b[values])
        return phi, c[values] - target

    bias = np.zeros(size)
    phi, grad = evaluate(bias)
    phi_before = phi
    before = grad / target
    allowed = np.maximum(np.abs(before), CALIBRATION_SLACK) + 1e-12
    iterations = 0
    while iterations < CALIBRATION_ITERATIONS and _calibration_unsettled(bias[values], grad / target):
        iterations += 1
        jac = np.zeros((len(values), len(values)))
        if pairs is not None:
            _image.pair_calibration_jacobian(*pairs[:6], bias, delta, index, jac)
        _kernels.calibration_jacobian(out_l, out_w, bias, delta, index, jac)
        hess = 0.5 * (jac + jac.T) / delta
        hess[np.diag_indices_from(hess)] += 1e-6 * max(float(np.abs(np.diag(hess)).max()), 1.0)
        # LAPACK for the few labels of most images (single-threaded there, the results as they
        # were); many labels: see _image.solve_dense
        newton = -(np.linalg.solve(hess, grad) if len(values) <= SOLVE_LAPACK_MAX else _image.solve_dense(hess, grad))
        # the Newton step, and when it is refused the diagonal one (each label's own curvature:
        # with many small labels the clipped Newton step can give no descent at all)
        diagonal = -grad / np.maximum(np.diag(hess), 1e-12)
        base = bias[values].copy()
        accepted = False
        for step in (newton, diagonal):
            # a step must lower the objective and leave no label's volume error above both its
            # uncalibrated one and CALIBRATION_SLACK (lowering the objective alone can trade one
            # label's error for others'): backtracking until both hold
            t = 1.0
            while True:
                trial = bias.copy()
                trial[values] = np.clip(base + t * step, -CALIBRATION_LIMIT, CALIBRATION_LIMIT)
                phi_t, grad_t = evaluate(trial)
                admissible = bool(np.all(np.abs(grad_t / target) <= allowed))
                if (admissible and phi_t <= phi + 1e-4 * t * float(grad @ step)) or t < 1e-3:
                    break
                t *= 0.5
            if admissible and phi_t <= phi:
                accepted = True
                break
        if not accepted:  # no admissible descent left at the sampling's granularity
            break
        moved = float(np.abs(trial - bias).max())
        bias, phi, grad = trial, phi_t, grad_t
        if moved < 1e-6:  # offsets pinned at the bound: nothing left to gain
            break
    rel = grad / target
    at_limit = np.abs(bias[values]) >= CALIBRATION_LIMIT
    if at_limit.any():
        logger.info("volume calibration: offsets of labels %s at the bound %.2g (volume errors %s)",
                    values[at_limit].tolist(), CALIBRATION_LIMIT, np.round(rel[at_limit], 4).tolist())
    info = {
        "iterations": int(iterations),
        "samples": int(n),
        "samples_per_cell": int(q) ** 3,
        "objective_before": float(phi_before),
        "objective_after": float(phi),
        "relative_error_before": {int(v): float(e) for v, e in zip(values, before)},
        "relative_error_after": {int(v): float(e) for v, e in zip(values, rel)},
    }
    logger.debug("volume calibration: %s", info)
    return bias, info
