"""The labeling-function oracle protocol, its shared base class, input checks and errors.

An oracle answers "which label is at point p?" for batches of world points, and knows its
bounding box, its resolution and where its interfaces are (``seed_points``). The mesher sees
the domain only through this protocol (see ``DESIGN.md``).
"""
from __future__ import annotations

import abc
import logging
import math
from typing import Protocol, runtime_checkable

import numba
import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "CheckedOracle",
    "OracleError",
    "ImageReadError",
    "LabelOracle",
    "Oracle",
    "as_points",
    "as_label_array",
    "label_grid",
    "bisection_steps",
    "check_affine",
    "check_positive",
    "check_vec3",
    "make_affine",
    "worth_threads",
]

INT32_MAX = np.iinfo(np.int32).max
#: Volumes of at least this many voxels are copied to C order by tiles (``oracles._image``).
TILED_COPY_VOXELS = 1 << 20
#: From this many voxels on, the tiled copy runs by planes on numba's threads when it has several
#: (``_image.to_c_order_parallel``: the same copy).
PARALLEL_COPY_VOXELS = 1 << 23
#: The dtypes the tiled copy takes (native byte order; others are copied by numpy; boolean
#: volumes are converted before, see :func:`as_label_array`).
_TILED_DTYPES = frozenset(np.dtype(t) for t in (np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32,
                                                np.uint64, np.int64, np.float32, np.float64))
#: Bisection never runs more steps than this (a double has a 53-bit mantissa; 128 halvings
#: of any finite segment are far below its spacing).
MAX_BISECTION_STEPS = 128
#: Direction cosines must be orthonormal to this tolerance (float32 headers round to ~1e-7).
ORTHONORMAL_TOLERANCE = 1e-4


class OracleError(ValueError):
    """Bad input to an oracle; the message names the offending argument or path."""


class ImageReadError(OracleError, OSError):
    """A label file is missing, unreadable, truncated or of an unknown format."""


@runtime_checkable
class LabelOracle(Protocol):
    """What the mesher needs to know about a domain.

    Attributes
    ----------
    bbox : tuple of (3,) float64 arrays
        ``(lo, hi)``: world box outside which the label is 0.
    resolution : float
        The smallest length the oracle resolves (minimum voxel spacing for images).
    label_values : (L,) int32 array
        The sorted non-zero labels.
    """

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]: ...

    @property
    def resolution(self) -> float: ...

    @property
    def label_values(self) -> np.ndarray: ...

    def labels(self, points: np.ndarray) -> np.ndarray:
        """Labels ``(N,) int32`` of world points ``(N, 3) float64``."""
        ...

    def intersect(
        self, a: np.ndarray, b: np.ndarray, *, relative_error: float = 1e-3
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Crossing points of segments ``a[k] -> b[k]`` by bisection."""
        ...

    def seed_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Points on every connected component of every interface and their label pairs."""
        ...


# ----------------------------------------------------------------------------------------
# input checks shared by all oracles and readers


def as_points(points, name: str = "points") -> np.ndarray:
    """Return ``points`` as a C-contiguous ``(N, 3) float64`` array.

    Raises
    ------
    OracleError
        If the array is not two-dimensional with three columns, or not numeric.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise OracleError(f"{name}: cannot convert to a float64 array ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise OracleError(f"{name}: expected an (N, 3) array of world points, got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def worth_threads(n: int, minimum: int) -> bool:
    """Whether a batch of ``n`` goes to the parallel form of a kernel: large enough, and numba
    has more than one thread for this caller (``imgmesh.mesh(threads=)``)."""
    return n >= minimum and numba.get_num_threads() > 1


def as_label_array(data, name: str = "array", *, allow_empty: bool = False) -> np.ndarray:
    """Validate a label volume and return it as C-contiguous ``(I, J, K) int32``.

    Accepted: integer or boolean arrays, and float arrays holding whole numbers. Trailing
    singleton axes beyond the third (NIfTI's 4D/5D with one volume) are dropped.

    Raises
    ------
    OracleError
        For fewer than three axes, a non-singleton fourth (or later) axis, an empty volume,
        non-numeric data, float values that are not whole numbers (NaN included), negative
        labels, labels above the int32 range, or (unless ``allow_empty``) a volume with no
        non-zero label.
    """
    return label_grid(data, name, allow_empty=allow_empty, compact=False)


def label_grid(data, name: str = "array", *, allow_empty: bool = False, compact: bool = True) -> np.ndarray:
    """:func:`as_label_array`, but as ``uint8`` when every label fits in a byte (with ``compact``).

    The image oracle keeps its labels in the smallest of the two types: a byte-sized label map
    (most are) costs a quarter of the memory and of the voxel passes' reads, and a NIfTI volume
    stored as bytes is copied to C order once, byte for byte, instead of through an int32 grid.
    The returned array may be ``data`` itself (C-contiguous and already of the type).

    Returns
    -------
    (I, J, K) uint8 or int32, C-contiguous
    """
    arr = np.asanyarray(data)
    if arr.ndim < 3:
        raise OracleError(f"{name}: expected a 3D label volume, got {arr.ndim}D data of shape {arr.shape}")
    if arr.ndim > 3:
        if any(s != 1 for s in arr.shape[3:]):
            raise OracleError(
                f"{name}: expected a 3D label volume, got shape {arr.shape} "
                "(a 4th or later axis with more than one entry: a time series or vector image?)"
            )
        arr = arr.reshape(arr.shape[:3])
    if min(arr.shape) == 0:
        raise OracleError(f"{name}: the label volume is empty (shape {arr.shape})")
    kind = arr.dtype.kind
    if kind == "b":
        return np.ascontiguousarray(arr, dtype=np.uint8 if compact else np.int32)
    if kind == "f":
        if not np.all(np.isfinite(arr)):
            raise OracleError(f"{name}: float labels contain NaN or infinite values")
        if not np.array_equal(arr, np.floor(arr)):
            raise OracleError(f"{name}: float labels are not whole numbers (a probability or intensity map?)")
    elif kind not in "iu":
        raise OracleError(f"{name}: labels must be integers (or whole floats), got dtype {arr.dtype}")
    lo = arr.min()
    hi = arr.max()
    if lo < 0:
        raise OracleError(f"{name}: negative label {lo} (labels must be >= 0, 0 is background)")
    if hi > INT32_MAX:
        raise OracleError(f"{name}: label {hi} does not fit in int32 (max {INT32_MAX})")
    if hi == 0 and not allow_empty:
        raise OracleError(f"{name}: the volume holds only background (label 0)")
    dtype = np.dtype(np.uint8) if compact and hi <= np.iinfo(np.uint8).max else np.dtype(np.int32)
    if (arr.size >= TILED_COPY_VOXELS and arr.flags.f_contiguous and not arr.flags.c_contiguous
            and arr.dtype in _TILED_DTYPES):
        # NIfTI volumes come Fortran-ordered: a tiled copy instead of numpy's strided one (into
        # the grid's type directly: the values were checked above)
        from . import _image

        out = np.empty(arr.shape, dtype)
        copy = _image.to_c_order_parallel if worth_threads(arr.size, PARALLEL_COPY_VOXELS) else _image.to_c_order
        copy(arr, out)
        return out
    return np.ascontiguousarray(arr, dtype=dtype)


def _as_vector3(value, name: str) -> np.ndarray:
    try:
        vec = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise OracleError(f"{name}: expected three numbers, got {value!r}") from None
    if vec.ndim == 0:
        vec = np.full(3, float(vec))
    if vec.shape != (3,):
        raise OracleError(f"{name}: expected three numbers, got shape {vec.shape}")
    return vec


def check_vec3(value, name: str) -> np.ndarray:
    """``value`` as a finite (3,) float64 vector; :class:`OracleError` naming ``name`` otherwise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise OracleError(f"{name}: expected three finite numbers, got {value!r}")
    return arr


def check_positive(value, name: str) -> float:
    """``value`` as a positive finite float; :class:`OracleError` naming ``name`` otherwise."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise OracleError(f"{name}: expected a positive number, got {value!r}") from None
    if not math.isfinite(out) or out <= 0:
        raise OracleError(f"{name}: expected a positive finite number, got {value!r}")
    return out


def check_spacing(spacing, name: str = "spacing") -> np.ndarray:
    """Return a ``(3,) float64`` spacing; scalars are broadcast.

    Raises
    ------
    OracleError
        For zero, negative, NaN or infinite entries.
    """
    vec = _as_vector3(spacing, name)
    if not np.all(np.isfinite(vec)) or np.any(vec <= 0):
        raise OracleError(f"{name}: spacing must be positive and finite, got {vec.tolist()}")
    return vec


def check_direction(direction, name: str = "direction") -> np.ndarray:
    """Return a ``(3, 3) float64`` direction-cosine matrix (columns: the i, j, k axes).

    Raises
    ------
    OracleError
        If the matrix is singular or not orthonormal (to ``ORTHONORMAL_TOLERANCE``).
    """
    try:
        mat = np.asarray(direction, dtype=np.float64)
    except (TypeError, ValueError):
        raise OracleError(f"{name}: expected a 3x3 matrix, got {direction!r}") from None
    if mat.shape != (3, 3):
        raise OracleError(f"{name}: expected a 3x3 matrix, got shape {mat.shape}")
    if not np.all(np.isfinite(mat)):
        raise OracleError(f"{name}: direction cosines contain NaN or infinite values")
    det = np.linalg.det(mat)
    if abs(det) < 1e-12:
        raise OracleError(f"{name}: the direction matrix is singular (determinant {det:.3g})")
    err = np.abs(mat.T @ mat - np.eye(3)).max()
    if err > ORTHONORMAL_TOLERANCE:
        raise OracleError(
            f"{name}: the direction matrix is not orthonormal (|D^T D - I| = {err:.3g}); "
            "sheared or scaled direction cosines are not supported"
        )
    return mat


def make_affine(spacing, origin=None, direction=None) -> np.ndarray:
    """Voxel-centre-to-world affine ``(4, 4) float64`` from spacing, origin and direction.

    ``world = origin + direction @ diag(spacing) @ (i, j, k)``.
    """
    sp = check_spacing(spacing, "spacing")
    org = np.zeros(3) if origin is None else _as_vector3(origin, "origin")
    if not np.all(np.isfinite(org)):
        raise OracleError(f"origin: must be finite, got {org.tolist()}")
    rot = np.eye(3) if direction is None else check_direction(direction, "direction")
    aff = np.eye(4)
    aff[:3, :3] = rot * sp[None, :]
    aff[:3, 3] = org
    return aff


def check_affine(affine, name: str = "affine") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate a voxel-to-world affine.

    Returns
    -------
    affine : (4, 4) float64
    spacing : (3,) float64
        Column norms of the linear part.
    direction : (3, 3) float64
        Orthonormal direction cosines (columns).

    Raises
    ------
    OracleError
        For a wrong shape, non-finite entries, a last row other than ``(0, 0, 0, 1)``,
        zero spacing, or a singular / non-orthonormal direction.
    """
    try:
        aff = np.array(affine, dtype=np.float64)
    except (TypeError, ValueError):
        raise OracleError(f"{name}: expected a 4x4 matrix, got {affine!r}") from None
    if aff.shape != (4, 4):
        raise OracleError(f"{name}: expected a 4x4 matrix, got shape {aff.shape}")
    if not np.all(np.isfinite(aff)):
        raise OracleError(f"{name}: contains NaN or infinite values")
    if not np.allclose(aff[3], [0.0, 0.0, 0.0, 1.0]):
        raise OracleError(f"{name}: last row must be (0, 0, 0, 1), got {aff[3].tolist()}")
    spacing = np.linalg.norm(aff[:3, :3], axis=0)
    check_spacing(spacing, f"{name} (column norms = spacing)")
    direction = check_direction(aff[:3, :3] / spacing[None, :], f"{name} (direction cosines)")
    aff[3] = (0.0, 0.0, 0.0, 1.0)
    return aff, spacing, direction


def check_relative_error(relative_error) -> float:
    try:
        rel = float(relative_error)
    except (TypeError, ValueError):
        raise OracleError(f"relative_error: expected a positive number, got {relative_error!r}") from None
    if not math.isfinite(rel) or rel <= 0:
        raise OracleError(f"relative_error: must be positive and finite, got {relative_error!r}")
    return rel


def bisection_steps(a: np.ndarray, b: np.ndarray, tolerance: float) -> np.ndarray:
    """Number of halvings that make each segment ``a[k] -> b[k]`` shorter than ``tolerance``.

    Shared by every ``intersect`` implementation so that compiled and generic bisection run
    exactly the same steps: the smallest ``n`` with ``2**n > length / tolerance`` (0 below 1),
    at most ``MAX_BISECTION_STEPS``, read exactly from the ratio's binary exponent
    (``np.frexp``), not from a rounded ``log2``; ``oracles._kernels.segment_steps`` computes the
    same numbers in one compiled pass.

    Returns
    -------
    (K,) int32
    """
    with np.errstate(over="ignore"):  # (a length beyond the largest double: the most steps)
        length = np.sqrt(np.sum((b - a) ** 2, axis=1))
    ratio = length / tolerance
    # ratio = m * 2**e with 0.5 <= m < 1: 2**(e - 1) <= ratio < 2**e, so n = e
    with np.errstate(invalid="ignore"):
        _, exponent = np.frexp(ratio)
    steps = np.where(np.isinf(ratio), MAX_BISECTION_STEPS, np.minimum(exponent, MAX_BISECTION_STEPS))
    return np.where(ratio >= 1.0, steps, 0).astype(np.int32)


def check_segments(a, b, relative_error) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate the arguments of ``intersect``."""
    pa = as_points(a, "a")
    pb = as_points(b, "b")
    if pa.shape != pb.shape:
        raise OracleError(f"a, b: segment ends must have the same shape, got {pa.shape} and {pb.shape}")
    if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pb))):
        raise OracleError("a, b: segment ends must be finite")
    return pa, pb, check_relative_error(relative_error)


# ----------------------------------------------------------------------------------------
# the shared base class


class Oracle(abc.ABC):
    """Base class of the oracles: the shared ``intersect`` and grid seeding.

    Subclasses implement ``bbox``, ``resolution``, ``label_values``, ``labels`` and
    ``seed_points``; they may override ``intersect`` with a compiled kernel that returns
    exactly the same result.
    """

    @property
    @abc.abstractmethod
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` (3,) float64 world box outside which the label is 0."""

    @property
    @abc.abstractmethod
    def resolution(self) -> float:
        """The smallest length the oracle resolves."""

    @property
    @abc.abstractmethod
    def label_values(self) -> np.ndarray:
        """``(L,) int32`` sorted non-zero labels."""

    @abc.abstractmethod
    def labels(self, points) -> np.ndarray:
        """Labels ``(N,) int32`` of world points ``(N, 3)``."""

    @abc.abstractmethod
    def seed_points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(points (S, 3) float64, pairs (S, 2) int32)`` on every interface component."""

    def intersect(self, a, b, *, relative_error: float = 1e-3):
        """Crossing points of the segments ``a[k] -> b[k]`` by batched bisection.

        All segments advance together: one ``labels`` call per bisection step.

        Parameters
        ----------
        a, b : (K, 3) float64
            Segment ends (finite).
        relative_error : float
            Bisection stops when the bracket is shorter than
            ``relative_error * self.resolution``.

        Returns
        -------
        points : (K, 3) float64
            Midpoint of the final bracket; NaN for segments whose end labels are equal.
        label_a, label_b : (K,) int32
            Labels at the a-side and b-side ends of the final bracket (equal, and equal to
            the end label, where the end labels are equal).
        """
        pa, pb, rel = check_segments(a, b, relative_error)
        tol = rel * float(self.resolution)
        la = np.asarray(self.labels(pa), dtype=np.int32).copy()
        lb = np.asarray(self.labels(pb), dtype=np.int32).copy()
        active = la != lb
        steps = bisection_steps(pa, pb, tol)
        steps[~active] = 0
        lo = pa.copy()
        hi = pb.copy()
        rows = np.flatnonzero(steps > 0)
        step = 0
        while rows.size:
            mid = 0.5 * (lo[rows] + hi[rows])
            lm = np.asarray(self.labels(mid), dtype=np.int32)
            on_a = lm == la[rows]
            lo[rows[on_a]] = mid[on_a]
            moved_b = rows[~on_a]
            hi[moved_b] = mid[~on_a]
            lb[moved_b] = lm[~on_a]
            step += 1
            rows = rows[steps[rows] > step]
        points = 0.5 * (lo + hi)
        points[~active] = np.nan
        lb[~active] = la[~active]
        return points, la, lb

    # -- seeding from a label grid (shared by images and implicit oracles) ------------------

    def _seeds_from_grid(
        self, grid: np.ndarray, affine: np.ndarray, *, max_per_component: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Seeds from a label grid whose outer layer is label 0.

        Every pair of face-adjacent grid nodes with different labels is a crossing; crossings
        are grouped into connected components per label pair (two crossings are joined when
        their dual faces share a grid edge around which exactly two labels alternate), and
        each component contributes up to ``max_per_component`` crossings spread along the
        first grid axis. Each chosen segment between the two node centres is bisected with
        this oracle's own ``labels``, so every seed lies on an interface of the oracle.
        Where the labeling hides a chosen crossing (equal labels at both nodes, e.g. under
        smoothing), another visible crossing of the same component is used; a component
        with no visible crossing at all gets no seed (logged at INFO).
        """
        from ._kernels import interface_face_components

        # (byte grids as they are: the kernel only compares labels)
        grid = np.ascontiguousarray(grid, dtype=np.uint8 if grid.dtype == np.uint8 else np.int32)
        axis, lower, comp, ncomp = interface_face_components(grid)
        if ncomp == 0:
            return np.empty((0, 3)), np.empty((0, 2), dtype=np.int32)
        def ijk(faces):
            return np.stack(np.unravel_index(lower[faces], grid.shape), axis=1)

        counts = np.bincount(comp, minlength=ncomp)
        take = np.clip((counts + 63) // 64, 1, max(1, int(max_per_component)))
        # by component, then along the first axis: faces come in linear order of their lower
        # node, so a stable sort by component is that order
        order = np.argsort(comp, kind="stable")
        start = np.concatenate(([0], np.cumsum(counts)[:-1]))
        comp_of_pick = np.repeat(np.arange(ncomp), take)
        rank = np.arange(comp_of_pick.size) - np.repeat(np.cumsum(take) - take, take)
        offset = ((rank + 0.5) * counts[comp_of_pick] / take[comp_of_pick]).astype(np.int64)
        picked = order[start[comp_of_pick] + offset]
        points, la, lb = self._bisect_faces(ijk(picked), axis[picked], affine)
        keep = la != lb
        # a chosen crossing can be hidden by the labeling (smoothing); then look for any
        # visible crossing of the same component
        lost = np.setdiff1d(np.arange(ncomp), comp_of_pick[keep])
        extra = []
        if lost.size:
            faces = np.flatnonzero(np.isin(comp, lost))
            ends = self._face_ends(ijk(faces), axis[faces], affine)
            visible = faces[self.labels(ends[0]) != self.labels(ends[1])]
            first = visible[np.unique(comp[visible], return_index=True)[1]]
            if first.size:
                extra = [self._bisect_faces(ijk(first), axis[first], affine)]
            if first.size < lost.size:
                logger.info(
                    "seed_points: %d of %d interface components of the grid are hidden by "
                    "this oracle's labeling and get no seed",
                    lost.size - first.size,
                    ncomp,
                )
        points = np.concatenate([points[keep]] + [e[0] for e in extra])
        la = np.concatenate([la[keep]] + [e[1] for e in extra])
        lb = np.concatenate([lb[keep]] + [e[2] for e in extra])
        pairs = np.stack([np.minimum(la, lb), np.maximum(la, lb)], axis=1).astype(np.int32)
        logger.debug("seed_points: %d components, %d seeds", ncomp, len(points))
        return np.ascontiguousarray(points), np.ascontiguousarray(pairs)

    @staticmethod
    def _face_ends(ijk: np.ndarray, axis: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions of the two grid nodes on either side of each face."""
        lo_idx = ijk.astype(np.float64)
        hi_idx = lo_idx.copy()
        hi_idx[np.arange(len(axis)), axis] += 1.0
        return lo_idx @ affine[:3, :3].T + affine[:3, 3], hi_idx @ affine[:3, :3].T + affine[:3, 3]

    def _bisect_faces(self, ijk, axis, affine):
        a, b = self._face_ends(ijk, axis, affine)
        return self.intersect(a, b)


# ----------------------------------------------------------------------------------------
# what an oracle returns, checked at the mesher's boundary


class CheckedOracle:
    """An oracle whose answers are checked before the mesher uses them.

    :func:`imgmesh.mesh` wraps every oracle in one, so that an oracle that returns the wrong
    shape, NaN, fractional labels, labels outside ``label_values`` or beyond int32, or seeds
    outside its own box fails at once with an :class:`OracleError` naming the member at
    fault, instead of deep inside refinement (or, worse, being truncated and meshed). Each
    call's result is checked as a whole, vectorised (a few passes over the returned array).

    Construction checks ``bbox``, ``resolution`` and ``label_values``; ``labels``,
    ``intersect`` and ``seed_points`` are checked at every call, except the ``labels`` and
    ``intersect`` of an oracle class that sets ``answers_checked = True`` in its own body (the
    library's :class:`oracles.LabeledImage`, whose answers meet the protocol by construction:
    the perturbation asks it for a few crossings per vertex, and checking them cost as much as
    bisecting). Other attributes
    (``label_thickness``, ``label_volumes``, ``array``, ...) are the wrapped oracle's.

    Parameters
    ----------
    oracle : LabelOracle

    Raises
    ------
    OracleError
        ``bbox``, ``resolution`` or ``label_values`` are unusable (names the member).
    """

    def __init__(self, oracle):
        self._oracle = oracle
        name = type(oracle).__name__
        self._name = name
        self._trusted = vars(type(oracle)).get("answers_checked", False) is True
        try:
            lo, hi = oracle.bbox
            lo = np.asarray(lo, dtype=np.float64)
            hi = np.asarray(hi, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise OracleError(f"{name}.bbox: expected two (3,) corners (lo, hi), got an error: {exc}") from None
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) \
                or np.any(hi <= lo):
            raise OracleError(f"{name}.bbox: expected two finite (3,) corners with lo < hi, got {lo}, {hi}")
        self._bbox = (lo, hi)
        try:
            res = float(oracle.resolution)
        except (TypeError, ValueError):
            raise OracleError(f"{name}.resolution: expected a positive number, got {oracle.resolution!r}") from None
        if not math.isfinite(res) or res <= 0:
            raise OracleError(f"{name}.resolution: expected a positive finite number, got {res}")
        self._resolution = res
        self._values = self._check_label_values(oracle.label_values)
        top = int(self._values[-1]) if len(self._values) else 0
        # a table of the labels allowed (0 included) when they are small enough for one
        self._allowed = None
        if top < (1 << 22):
            self._allowed = np.zeros(top + 1, np.bool_)
            self._allowed[0] = True
            self._allowed[self._values] = True
        # a box a little larger than bbox, for the seeds (rounding of the oracle's own bisection)
        slack = 1e-6 * float(np.linalg.norm(hi - lo)) + 1e-3 * res
        self._seed_box = (lo - slack, hi + slack)

    def _check_label_values(self, values) -> np.ndarray:
        name = f"{self._name}.label_values"
        try:
            arr = np.asarray(values)
        except (TypeError, ValueError):
            raise OracleError(f"{name}: expected a 1-D array of labels, got {values!r}") from None
        if arr.ndim != 1 or arr.size == 0:
            raise OracleError(f"{name}: expected a non-empty 1-D array of labels, got shape {arr.shape}")
        self._check_whole(arr, name)
        if arr.min() <= 0:
            raise OracleError(f"{name}: labels must be positive (0 is background), got {arr.min()}")
        if arr.max() > INT32_MAX:
            raise OracleError(f"{name}: label {arr.max()} does not fit in int32 (max {INT32_MAX})")
        out = arr.astype(np.int32)
        if np.any(np.diff(out) <= 0):
            raise OracleError(f"{name}: labels must be sorted and distinct, got {out.tolist()[:20]}")
        return out

    @staticmethod
    def _check_whole(arr: np.ndarray, name: str) -> None:
        kind = arr.dtype.kind
        if kind == "f":
            if not np.all(np.isfinite(arr)):
                raise OracleError(f"{name}: returned NaN or infinite labels")
            if not np.array_equal(arr, np.floor(arr)):
                bad = arr[arr != np.floor(arr)][0]
                raise OracleError(f"{name}: returned a label that is not a whole number ({bad})")
        elif kind == "b":
            return
        elif kind not in "iu":
            raise OracleError(f"{name}: expected integer labels, got dtype {arr.dtype}")

    def _check_labels(self, out, n: int, member: str) -> np.ndarray:
        name = f"{self._name}.{member}"
        try:
            arr = np.asarray(out)
        except (TypeError, ValueError):
            raise OracleError(f"{name}: expected an (N,) integer array, got {type(out).__name__}") from None
        if arr.shape != (n,):
            raise OracleError(f"{name}: returned shape {arr.shape} for {n} points; expected ({n},)")
        if arr.dtype != np.int32:
            self._check_whole(arr, name)
            if n and (arr.min() < 0 or arr.max() > INT32_MAX):
                bad = arr.min() if arr.min() < 0 else arr.max()
                raise OracleError(f"{name}: returned label {bad}, outside 0..{INT32_MAX} (int32)")
            arr = arr.astype(np.int32)
        if n:
            if self._allowed is not None:
                inside = (arr >= 0) & (arr < len(self._allowed))
                ok = np.all(inside) and np.all(self._allowed[arr])
            else:
                ok = np.all(np.isin(arr, self._values) | (arr == 0))
            if not ok:
                known = np.concatenate(([0], self._values))
                bad = arr[~np.isin(arr, known)][0]
                raise OracleError(f"{name}: returned label {bad}, which is not 0 or among label_values "
                                  f"{self._values.tolist()[:20]}")
        return arr

    # -- the protocol ---------------------------------------------------------------------

    @property
    def oracle(self):
        """The oracle checked."""
        return self._oracle

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self._bbox[0].copy(), self._bbox[1].copy()

    @property
    def resolution(self) -> float:
        return self._resolution

    @property
    def label_values(self) -> np.ndarray:
        return self._values.copy()

    def labels(self, points) -> np.ndarray:
        """The wrapped oracle's labels, checked: ``(N,) int32``, each 0 or in ``label_values``."""
        pts = as_points(points)
        if self._trusted:
            return self._oracle.labels(pts)
        return self._check_labels(self._oracle.labels(pts), len(pts), "labels")

    def intersect(self, a, b, *, relative_error: float = 1e-3):
        """The wrapped oracle's crossings, checked (shapes, labels, finite where they differ)."""
        if self._trusted:
            return self._oracle.intersect(a, b, relative_error=relative_error)  # it checks its arguments
        pa, pb, rel = check_segments(a, b, relative_error)
        n = len(pa)
        try:
            points, la, lb = self._oracle.intersect(pa, pb, relative_error=rel)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, OracleError):
                raise
            raise OracleError(f"{self._name}.intersect: expected (points, labels_a, labels_b), "
                              f"got an error: {exc}") from None
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (n, 3):
            raise OracleError(f"{self._name}.intersect: returned points of shape {points.shape} for {n} "
                              f"segments; expected ({n}, 3)")
        la = self._check_labels(la, n, "intersect")
        lb = self._check_labels(lb, n, "intersect")
        if not np.all(np.isfinite(points[la != lb])):
            raise OracleError(f"{self._name}.intersect: returned a NaN or infinite crossing for a segment "
                              "whose end labels differ")
        return points, la, lb

    def seed_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The wrapped oracle's seeds, checked: finite, inside ``bbox``, label pairs of distinct
        labels, each 0 or in ``label_values``."""
        name = f"{self._name}.seed_points"
        try:
            points, pairs = self._oracle.seed_points()
        except (TypeError, ValueError) as exc:
            if isinstance(exc, OracleError):
                raise
            raise OracleError(f"{name}: expected (points, pairs), got an error: {exc}") from None
        try:
            points = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError):
            raise OracleError(f"{name}: points are not numbers") from None
        if points.size == 0:
            points = points.reshape(0, 3)
        if points.ndim != 2 or points.shape[1] != 3:
            raise OracleError(f"{name}: expected (S, 3) points, got shape {points.shape}")
        s = len(points)
        pairs = np.asarray(pairs)
        if pairs.size == 0 and s == 0:
            pairs = pairs.reshape(0, 2)
        if pairs.shape != (s, 2):
            raise OracleError(f"{name}: expected ({s}, 2) label pairs for {s} points, got shape {pairs.shape}")
        if not np.all(np.isfinite(points)):
            raise OracleError(f"{name}: returned NaN or infinite points")
        lo, hi = self._seed_box
        outside = np.any((points < lo) | (points > hi), axis=1)
        if outside.any():
            raise OracleError(f"{name}: seed {points[outside][0].tolist()} lies outside the oracle's bbox "
                              f"{self._bbox[0].tolist()} .. {self._bbox[1].tolist()}")
        flat = self._check_labels(pairs.reshape(-1), 2 * s, "seed_points").reshape(s, 2)
        if np.any(flat[:, 0] == flat[:, 1]):
            raise OracleError(f"{name}: a seed's label pair has the same label on both sides "
                              f"({flat[flat[:, 0] == flat[:, 1]][0].tolist()})")
        return np.ascontiguousarray(points), np.ascontiguousarray(np.sort(flat, axis=1))

    def __getattr__(self, name):
        # everything else (label_thickness, label_volumes, array, ...) is the wrapped oracle's
        if name.startswith("__") or name == "_oracle":
            raise AttributeError(name)
        return getattr(self._oracle, name)
