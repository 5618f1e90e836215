"""Incremental regular (weighted Delaunay) triangulation with exact predicates.

The triangulation of a set of weighted points ``(p_i, w_i)`` is the projection of the lower
convex hull of the lifted points ``(p_i, |p_i|^2 - w_i)``; with all weights zero it is the
Delaunay triangulation.  Predicates are exact (:mod:`imgmesh.delaunay._predicates`) and ties are broken by
a symbolic perturbation of the lifted coordinates in vertex-index order, so the result is always
a valid triangulation of the convex hull, also on lattices where every five corners of a voxel
are cospherical.

State is kept in plain arrays (see :mod:`imgmesh.delaunay._insert`); the arrays exposed by
:class:`Triangulation` are read-only views valid until the next mutation.

Conventions
-----------
* :data:`INFINITE` (``-1``) is the id of the infinite vertex that closes the hull.
* Finite tets are positively oriented (``orient3d > 0``).  An infinite tet is oriented as if the
  infinite vertex were a finite point beyond its hull face.
* ``tet_neighbors[t, i]`` is the tet across the face opposite ``tet_vertices[t, i]``.
* Rows of dead tets (``tet_alive[t] == False``) are garbage, except that the vertex rows of the
  tets deleted by the last :meth:`Triangulation.insert` stay readable until the next mutation:
  a single insertion never reuses the ids it deletes.
* Vertex ids never change.  A batch (:meth:`Triangulation.from_points`,
  :meth:`Triangulation.insert_points`) gives vertex ``base + i`` to ``points[i]``.  Status
  (``vertex_status``): 0 vertex, 1 hidden (its weighted point lies above the lower hull), 2
  duplicate (a batch point equal to an earlier vertex; its slot is kept so that ids match the
  input), 3 removed, 4 pending (fewer than four affinely independent points so far).

Performance notes
-----------------
* Pass ``hint`` (any live tet near the point, e.g. the tet whose circumcentre is inserted) to
  :meth:`Triangulation.insert`, :meth:`~Triangulation.locate` and
  :meth:`~Triangulation.conflict_region`; without it the walk starts from the last created tet.
* The kernels in :mod:`imgmesh.delaunay._insert` take the state arrays directly (see
  ``Triangulation._state``) so that compiled code can insert without Python round trips; they
  return ``R_NEED_TETS`` / ``R_NEED_WORK`` with the triangulation unchanged when arrays must grow.

Example
-------
>>> import numpy as np
>>> from imgmesh.delaunay import Triangulation
>>> tri = Triangulation.from_points(np.random.default_rng(0).random((100, 3)))
>>> res = tri.insert([0.5, 0.5, 0.5])
>>> res.status, bool(np.all(tri.tet_alive[res.created]))
('inserted', True)
"""
from __future__ import annotations

import logging
import math
from fractions import Fraction
from typing import NamedTuple

import numpy as np

from . import _insert as _k
from . import _predicates
from . import _simplex as _i
from . import _query as _q
from . import _remove as _r

from ..errors import TriangulationError
from ..geometry import circumcenter_offsets
from ._predicates import COORDINATE_MAX, COORDINATE_MIN, WEIGHT_MAX, WEIGHT_MIN
from ._sort import brio_order
from ..parallel import worth_threads

# Creation log of a batch insertion: room for this many tets per point (a refinement point
# creates about 20, some of which die again within the batch); batches larger than the log
# allows are relabelled by a scan of every tet instead.
LOG_PER_POINT = 48
LOG_SLACK = 1024
LOG_MIN_CAPACITY = 1 << 22
#: Hinted batches of at least this many points are inserted in two halves of space first
#: (:meth:`Triangulation._insert_split`); the halves run on numba's threads from this many.
SPLIT_MIN_POINTS = 256
SPLIT_PARALLEL_POINTS = 256
#: Rows of its own each half may fill, per point (an insertion adds about six tets net).
SPLIT_ROWS_PER_POINT = 10
_NO_LOG = np.zeros(0, dtype=np.int32)
_NO_HINTS = np.zeros(0, dtype=np.int64)
_NO_SIDES = np.zeros(0, dtype=np.int8)  # (insert_many on the whole triangulation: no side)
_NO_DEFERRED = np.zeros(0, dtype=np.bool_)

__all__ = ["INFINITE", "InsertResult", "MoveResult", "Triangulation", "TriangulationError", "delaunay"]

logger = logging.getLogger(__name__)

INFINITE = -1

_EMPTY = np.zeros(0, dtype=np.int32)
_EMPTY.setflags(write=False)



class InsertResult(NamedTuple):
    """Result of :meth:`Triangulation.insert`.

    Attributes
    ----------
    vertex : int
        Id of the new vertex, or of the existing vertex for a duplicate.
    status : str
        ``"inserted"``, ``"duplicate"`` or ``"hidden"``.
    created : (K,) int32 array
        Ids of the new tets (empty unless inserted).
    deleted : (D,) int32 array
        Ids of the tets of the cavity, now dead (empty unless inserted).  Disjoint from
        ``created``; their ``tet_vertices`` rows stay readable until the next mutation.
    """

    vertex: int
    status: str
    created: np.ndarray
    deleted: np.ndarray


class MoveResult(NamedTuple):
    """Result of :meth:`Triangulation.relocate`.

    Attributes
    ----------
    moved : bool
        False when the new point was already a vertex and the vertex stayed where it was.
    removed_rows : (D,) int32 array
        Rows of the tets of the triangulation before the move that no longer exist (some may
        now hold new tets).
    removed : (D, 4) int32 array
        Their vertex ids, as they were.
    created : (K,) int32 array
        Rows of the tets that replaced them, all alive. The removed and the created tets cover
        the same region.
    """

    moved: bool
    removed_rows: np.ndarray
    removed: np.ndarray
    created: np.ndarray


def _exact_range(arr: np.ndarray, name: str, smallest: float, largest: float) -> np.ndarray:
    """``arr`` (float64, finite) with the magnitudes below ``smallest`` made 0 (a copy then), or
    ValueError for a magnitude of ``largest`` or more: the range in which the predicates are exact
    (``_predicates.COORDINATE_MIN`` etc.)."""
    mag = np.abs(arr)
    if mag.size and float(mag.max()) >= largest:
        raise ValueError(f"{name}: magnitudes must stay below {largest:g} (the exact predicates' range), "
                         f"got {float(mag.max()):g}")
    tiny = (mag < smallest) & (arr != 0.0)
    if tiny.any():
        arr = np.where(tiny, 0.0, arr)
    return arr


def _as_points(points, name="points") -> np.ndarray:
    """``(N, 3)`` finite float64 coordinates, C-contiguous; magnitudes below
    ``COORDINATE_MIN`` (1e-40) are taken as 0, ``COORDINATE_MAX`` (1e60) or more refused."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return np.ascontiguousarray(_exact_range(arr, name, COORDINATE_MIN, COORDINATE_MAX))


def _as_weights(weights, n, name="weights") -> np.ndarray:
    """``(n,)`` finite float64 weights (zeros for None); magnitudes below ``WEIGHT_MIN``
    (1e-80) are taken as 0, ``WEIGHT_MAX`` (1e120) or more refused."""
    if weights is None:
        return np.zeros(n, dtype=np.float64)
    arr = np.asarray(weights, dtype=np.float64).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name} must have shape ({n},), got {np.shape(weights)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return np.ascontiguousarray(_exact_range(arr, name, WEIGHT_MIN, WEIGHT_MAX))


def _exact_scalar(x: float, name: str, smallest: float, largest: float) -> float:
    """:func:`_exact_range` of one finite float (no numpy: the single-point operations are
    called tens of thousands of times by the optimizers)."""
    a = abs(x)
    if a >= largest:
        raise ValueError(f"{name}: magnitudes must stay below {largest:g} (the exact predicates' range), got {x!r}")
    return 0.0 if a < smallest else x


def _as_point(point, name="new_point") -> np.ndarray:
    """One point as :func:`_as_points` takes it: ``(3,)`` float64 (plain float arithmetic: the
    optimizers move vertices tens of thousands of times)."""
    p = np.asarray(point, dtype=np.float64).reshape(-1)
    if p.shape != (3,):
        raise ValueError(f"{name} must be 3 finite coordinates, got {point!r}")
    x, y, z = p.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name} must be 3 finite coordinates, got {point!r}")
    if (abs(x) >= COORDINATE_MAX or abs(y) >= COORDINATE_MAX or abs(z) >= COORDINATE_MAX
            or 0.0 < abs(x) < COORDINATE_MIN or 0.0 < abs(y) < COORDINATE_MIN or 0.0 < abs(z) < COORDINATE_MIN):
        # (a new array where a coordinate becomes 0: never the caller's)
        return np.array([_exact_scalar(c, name, COORDINATE_MIN, COORDINATE_MAX) for c in (x, y, z)])
    return p


def _pow2(n: int) -> int:
    return 1 << max(4, int(n - 1).bit_length())


def _orient2d_sign(a, b, c) -> int:
    """Exact sign of ``det[b - a, c - a]`` for 2-D points (rational arithmetic)."""
    ax, ay = Fraction(a[0]), Fraction(a[1])
    det = (Fraction(b[0]) - ax) * (Fraction(c[1]) - ay) - (Fraction(b[1]) - ay) * (Fraction(c[0]) - ax)
    return (det > 0) - (det < 0)


# candidates the numpy start looks at; a degenerate prefix longer than this goes to the kernel
FIRST_SIMPLEX_WINDOW = 64


def _first_simplex(pts: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Positions ``(i0, i1, i2, i3)`` in ``cand`` of the first four affinely independent points
    (in ``cand`` order), or ``-1`` entries if the points are degenerate.

    The same positions as :func:`imgmesh.delaunay._simplex.find_simplex`, the kernel that
    vertex removal uses inside compiled code. A triangulation starts once, usually from a few
    points in general position (refinement: the eight corners of its box), so the first
    ``FIRST_SIMPLEX_WINDOW`` candidates are searched in numpy, exactly
    (:func:`_first_simplex_of`): a first run then compiles neither that kernel nor the exact 2-D
    predicate (about 3 s of CPU) for four points. Only when those candidates are all collinear
    or coplanar (a degenerate input) does the compiled kernel search them all, in linear time.
    The positions only depend on the candidates up to the fourth one found, so both give the
    kernel's answer.
    """
    head = _first_simplex_of(pts, cand[:FIRST_SIMPLEX_WINDOW])
    if head[3] >= 0 or cand.shape[0] <= FIRST_SIMPLEX_WINDOW:
        return head
    return _i.find_simplex(pts, cand)


def _first_simplex_of(pts: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """:func:`_first_simplex` in numpy, for a few candidates: a floating-point filter, rational
    arithmetic where it cannot decide, the compiled exact orient3d for the fourth point."""
    res = np.full(4, -1, dtype=np.int64)
    n = cand.shape[0]
    if n == 0:
        return res
    p = pts[cand]
    res[0] = 0
    other = np.flatnonzero((p[1:] != p[0]).any(axis=1))
    if len(other) == 0:
        return res
    i1 = int(other[0]) + 1
    res[1] = i1
    a, b = p[0], p[i1]
    # collinear with a and b unless a projection on a coordinate plane has a non-zero area;
    # the filter certifies non-zero areas (bound as orient2d_exact's), the others are exact
    u = b - a
    v = p[i1 + 1:] - a
    certain = np.zeros(len(v), np.bool_)
    for x, y in ((0, 1), (1, 2), (0, 2)):
        det = u[x] * v[:, y] - u[y] * v[:, x]
        perm = np.abs(u[x] * v[:, y]) + np.abs(u[y] * v[:, x])
        certain |= np.abs(det) > _predicates.ORIENT2D_BOUND * perm
    first = int(np.argmax(certain)) if certain.any() else len(v)
    i2 = -1
    for k in range(first):
        c = p[i1 + 1 + k]
        if any(_orient2d_sign(a[[x, y]], b[[x, y]], c[[x, y]]) != 0 for x, y in ((0, 1), (1, 2), (0, 2))):
            i2 = i1 + 1 + k
            break
    if i2 < 0:
        if first == len(v):
            return res
        i2 = i1 + 1 + first
    res[2] = i2
    c = p[i2]
    for k in range(i2 + 1, n):  # the compiled exact orient3d (typically one call)
        d = p[k]
        if _predicates.orient3d(a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2], d[0], d[1], d[2]) != 0:
            res[3] = k
            break
    return res


def _build_simplex(tri, a: int, b: int, c: int, d: int) -> None:
    """The first tet on vertices ``a, b, c, d`` (affinely independent) and its four infinite
    neighbours, in the arrays of ``tri``: the same slots, rows and links as
    :func:`imgmesh.delaunay._simplex.make_simplex` (the kernel vertex removal uses), in numpy."""
    pts, meta = tri._pts, tri._meta
    if _predicates.orient3d(*pts[a], *pts[b], *pts[c], *pts[d]) < 0:
        c, d = d, c
    tets = []
    for _ in range(5):  # as _insert.alloc_tet: the free list first, then new slots
        f = int(meta[_k.M_FREE])
        if f >= 0:
            meta[_k.M_FREE] = tri._tn[f, 0]
            meta[_k.M_NFREE] -= 1
            t = f
        else:
            t = int(meta[_k.M_USED])
            meta[_k.M_USED] = t + 1
        tri._alive[t] = True
        tets.append(t)
    first = np.array([a, b, c, d], dtype=tri._tv.dtype)
    tri._tv[tets[0]] = first
    for j in range(4):
        row = first.copy()
        row[j] = _k.INF
        # flip the orientation: swap the first two positions other than j
        p0 = 0 if j != 0 else 1
        p1 = p0 + 1 if p0 + 1 != j else p0 + 2
        row[p0], row[p1] = row[p1], row[p0]
        tri._tv[tets[j + 1]] = row
    # neighbours: the face of tet t opposite position i is shared with the tet holding its
    # three vertices (each face of the five is shared by exactly two of them)
    for t in tets:
        for i in range(4):
            face = set(tri._tv[t, [k for k in range(4) if k != i]].tolist())
            for s in tets:
                if s != t and face <= set(tri._tv[s].tolist()):
                    tri._tn[t, i] = s
                    break
    for u in (a, b, c, d):
        tri._vtet[u] = tets[0]
        tri._vstat[u] = _k.V_IN
    meta[_k.M_LAST] = tets[0]
    meta[_k.M_NALIVE] = 5


class Triangulation:
    """Incremental regular triangulation of weighted points in 3D.

    Parameters
    ----------
    capacity : int
        Initial number of tet slots (grown by doubling).

    Notes
    -----
    Vertex ids are assigned in insertion order and never change (:meth:`move` and
    :meth:`set_weight` keep the id).  Until four affinely independent points have been inserted
    there are no tets; such points are stored with status ``4`` (pending).
    """

    def __init__(self, *, capacity: int = 1024):
        capacity = int(capacity)
        if capacity < 8:
            raise ValueError(f"capacity must be >= 8, got {capacity}")
        self._nv = 0
        self._alloc_vertices(64)
        self._alloc_tets(capacity)
        self._meta = _k.new_meta()
        self._alloc_work(1024)
        self._pending: list[int] = []
        self._state_cache = None
        # change tracking (track_changes / pop_changed)
        self._tracking = False
        self._track_base = 0
        self._track_logs: list[np.ndarray] = []
        self._track_mode = "log"
        self._flags = np.zeros(0, np.bool_)  # scratch flags per tet slot (_scratch)
        self._split_work = None  # per-side work arrays of _insert_split
        self._split_stats = (0, 0)  # points of the last split batch, and those its halves inserted

    # ---------------------------------------------------------------- storage management
    def _alloc_vertices(self, cap: int) -> None:
        old = getattr(self, "_pts", None)
        pts = np.zeros((cap, 3))
        wts = np.zeros(cap)
        vstat = np.full(cap, _k.V_REMOVED, dtype=np.int8)
        vtet = np.full(cap, -1, dtype=np.int32)
        vmark = np.zeros(cap, dtype=np.int64)
        rank = np.arange(cap, dtype=np.int64)
        if old is not None:
            n = self._nv
            pts[:n] = self._pts[:n]
            wts[:n] = self._wts[:n]
            vstat[:n] = self._vstat[:n]
            vtet[:n] = self._vtet[:n]
            vmark[:n] = self._vmark[:n]
        self._pts, self._wts, self._vstat, self._vtet, self._vmark = pts, wts, vstat, vtet, vmark
        self._rank = rank

    def _reserve_vertices(self, n_more: int) -> None:
        need = self._nv + n_more
        if need > self._pts.shape[0]:
            self._alloc_vertices(max(need, 2 * self._pts.shape[0]))

    def _alloc_tets(self, cap: int) -> None:
        old = getattr(self, "_tv", None)
        n = 0 if old is None else old.shape[0]
        # (the old rows copied, the new ones filled: each entry written once)
        tv = np.empty((cap, 4), dtype=np.int32)
        tn = np.empty((cap, 4), dtype=np.int32)
        tv[n:] = -2
        tn[n:] = -1
        alive = np.zeros(cap, dtype=np.bool_)
        mark = np.zeros(cap, dtype=np.int32)
        if old is not None:
            tv[:n] = self._tv
            tn[:n] = self._tn
            alive[:n] = self._alive
            mark[:n] = self._mark
        self._tv, self._tn, self._alive, self._mark = tv, tn, alive, mark

    def _reserve_tets(self, n_free: int) -> None:
        free = int(_k.free_slots(self._tv, self._meta))
        if free < n_free:
            cap = self._tv.shape[0]
            self._alloc_tets(max(2 * cap, cap + n_free - free))

    def _alloc_work(self, w: int) -> None:
        self._cav = np.zeros(w, dtype=np.int32)
        self._bnd = np.zeros(2 * w + 8, dtype=np.int32)
        self._newt = np.zeros(2 * w + 8, dtype=np.int32)
        h = _pow2(8 * w + 32)
        self._hkey = np.zeros(h, dtype=np.int64)
        self._hval = np.zeros(h, dtype=np.int32)
        self._hstamp = np.zeros(h, dtype=np.int64)

    def _grow(self, code: int) -> None:
        if code == _k.R_NEED_TETS:
            self._reserve_tets(self._tv.shape[0])
        else:
            self._alloc_work(2 * self._cav.shape[0])

    @property
    def _state(self):
        """The state arrays in kernel argument order (cached: arrays are replaced in groups
        by the ``_alloc_*`` methods, so checking one array of each group suffices)."""
        c = self._state_cache
        if c is None or c[0] is not self._pts or c[1] is not self._tv or c[2] is not self._cav:
            state = (self._pts, self._wts, self._rank, self._vstat, self._vtet, self._vmark,
                     self._tv, self._tn, self._alive, self._mark, self._meta, self._cav,
                     self._bnd, self._newt, self._hkey, self._hval, self._hstamp)
            c = self._state_cache = (self._pts, self._tv, self._cav, state)
        return c[3]

    # ---------------------------------------------------------------- read-only state
    @property
    def n_vertices(self) -> int:
        return self._nv

    @property
    def points(self) -> np.ndarray:
        """(n_vertices, 3) float64 vertex coordinates (view)."""
        return self._pts[: self._nv]

    @property
    def weights(self) -> np.ndarray:
        """(n_vertices,) float64 vertex weights (view)."""
        return self._wts[: self._nv]

    @property
    def capacity(self) -> int:
        return self._tv.shape[0]

    @property
    def tet_vertices(self) -> np.ndarray:
        """(capacity, 4) int32; ``INFINITE`` for the infinite vertex; valid where alive."""
        return self._tv

    @property
    def tet_neighbors(self) -> np.ndarray:
        """(capacity, 4) int32; neighbour across the face opposite local vertex ``i``."""
        return self._tn

    @property
    def tet_alive(self) -> np.ndarray:
        """(capacity,) bool."""
        return self._alive

    @property
    def vertex_tet(self) -> np.ndarray:
        """(n_vertices,) int32 one live tet incident to each vertex, -1 if not a vertex."""
        return self._vtet[: self._nv]

    @property
    def vertex_status(self) -> np.ndarray:
        """(n_vertices,) int8: 0 vertex, 1 hidden, 2 duplicate, 3 removed, 4 pending."""
        return self._vstat[: self._nv]

    @property
    def n_tets(self) -> int:
        """Number of live tets, infinite ones included."""
        return int(self._meta[_k.M_NALIVE])

    @property
    def dimension_complete(self) -> bool:
        """Whether the triangulation has tets (four affinely independent points were seen)."""
        return self._meta[_k.M_NALIVE] > 0

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_points(cls, points, weights=None, *, seed: int = 0) -> Triangulation:
        """Triangulate ``points`` in one batch (BRIO + Hilbert order).

        Parameters
        ----------
        points : (N, 3) float array
        weights : (N,) float array, optional
        seed : int
            Seed of the BRIO round assignment.

        Returns
        -------
        Triangulation
            Vertex ``i`` is ``points[i]``; duplicates get status 2, hidden points status 1.
        """
        pts = _as_points(points)
        wts = _as_weights(weights, pts.shape[0])
        tri = cls(capacity=max(64, int(6.9 * pts.shape[0]) + 64))
        tri._insert_batch(pts, wts, seed=seed)
        return tri

    def insert_points(self, points, weights=None, *, seed: int = 0, hints=None) -> np.ndarray:
        """Insert a batch of points (BRIO + Hilbert order).

        The batch is inserted in spatial order and relabelled afterwards, which costs a pass
        over all tets: for a handful of points call :meth:`insert` instead.

        Parameters
        ----------
        points : (N, 3) float array
        weights : (N,) float array, optional
        seed : int
            Of the BRIO rounds.
        hints : (N,) int array, optional
            A live tet near each point (-1: none), for instance one whose circumsphere holds
            it: each point is located from its hint instead of from the point inserted before
            it, which shortens the walk. The triangulation is the same. For a batch below
            ``SPLIT_MIN_POINTS`` of points strictly inside one tet of the hull (the tet found
            either way) so are the arrays, while a point on a face or outside the hull may be
            located in another of the tets that hold or see it, which can change the order of
            the new tets. A hinted batch of ``SPLIT_MIN_POINTS`` or more unweighted points into an
            unweighted triangulation is inserted in two halves of space first (on numba's threads when
            there are several, with the same arrays), which numbers the new tets in another
            order than serial insertion.

        Returns
        -------
        (N,) int32 array
            Vertex id of each point: its new id, the id of the existing vertex for a duplicate
            (the duplicate's own slot then has status 2), or its new id flagged hidden.
        """
        pts = _as_points(points)
        wts = _as_weights(weights, pts.shape[0])
        if hints is not None:
            hints = np.asarray(hints).reshape(-1)
            if hints.shape != (pts.shape[0],) or hints.dtype.kind not in "iu":
                raise ValueError(f"hints must be ({pts.shape[0]},) integers, got {hints.dtype} {hints.shape}")
            hints = hints.astype(np.int64)
        return self._insert_batch(pts, wts, seed=seed, hints=hints)

    def _insert_batch(self, pts: np.ndarray, wts: np.ndarray, *, seed: int, hints=None) -> np.ndarray:
        # The batch is stored and inserted in BRIO/Hilbert order, so that consecutive
        # insertions touch nearby memory, with rank[] = final id so that the symbolic
        # perturbation is the one of the final ids; then the new vertices are relabelled in
        # the tets created (logged by the insertion kernel), or by a scan of every tet when
        # the batch is too large for the log.
        n = pts.shape[0]
        self._reserve_vertices(n)
        base = self._nv
        order = brio_order(pts, seed=seed)
        sl = slice(base, base + n)
        self._pts[sl] = pts[order]
        self._wts[sl] = wts[order]
        self._rank[sl] = base + order
        self._vstat[sl] = _k.V_PENDING
        self._vtet[sl] = -1
        self._nv = base + n
        seq = np.arange(base, base + n, dtype=np.int64)
        logged = self.dimension_complete
        if not self.dimension_complete:
            cand = np.concatenate([np.asarray(self._pending, dtype=np.int64), seq])
            self._pending = []
            seq = self._start(cand)
            self._untracked()  # the first tets are made outside the log
        size = LOG_PER_POINT * n + LOG_SLACK
        log = np.empty(size if logged and size <= max(LOG_MIN_CAPACITY, 4 * self._tv.shape[0]) else 0, np.int32)
        self._meta[_k.M_NLOG] = 0
        # (hints in the insertion order; none while the first tet is still to be built)
        res = self._insert_ids(seq, log, hints[order] if hints is not None and logged else _NO_HINTS)
        n_log = int(self._meta[_k.M_NLOG]) if log.shape[0] else -1
        # a slot can be made, killed and made again within the batch: each row once
        created = (np.sort(_q.distinct(log, n_log, self._scratch(), False, self._alive)).astype(np.int32)
                   if n_log >= 0 else _NO_LOG)
        # relabel internal id base + j -> final id base + order[j]
        rank = self._rank
        _q.relabel_tets(self._tv, self._meta, base, rank, created, len(created) if n_log >= 0 else -1)
        if self._tracking:
            if n_log >= 0:
                self._track_logs.append(created)
            elif self._track_mode == "log":
                self._track_mode = "scan"
        for arr in (self._pts, self._wts, self._vstat, self._vtet, self._vmark):
            arr[base + order] = arr[sl].copy()
        self._pending = [int(rank[u]) for u in self._pending]
        out = np.arange(base, base + n, dtype=np.int64)
        m = seq >= base
        out[rank[seq[m]] - base] = rank[res[m]]
        rank[sl] = np.arange(base, base + n)
        return out.astype(np.int32)

    # ---------------------------------------------------------------- change tracking
    def track_changes(self, on: bool = True) -> None:
        """Start (or stop) recording the tets that change, for :meth:`pop_changed`.

        Refinement re-evaluates only the tets its insertions create; the insertion kernel
        logs them, so finding them costs nothing per unchanged tet.
        """
        self._tracking = bool(on)
        self._track_base = self._nv
        self._track_logs = []
        self._track_mode = "log"

    def pop_changed(self) -> np.ndarray:
        """Ids (ascending, int64) of the live tets created since tracking started or since the
        last call, then start a new record. After a change other than :meth:`insert_points`
        (a removal, a move, a weight change, a single insertion) every live tet is returned.

        Raises
        ------
        TriangulationError
            Tracking is off (:meth:`track_changes`).
        """
        if not self._tracking:
            raise TriangulationError("pop_changed: change tracking is off; call track_changes() first")
        used = int(self._meta[_k.M_USED])
        if self._track_mode == "all":
            out = np.flatnonzero(self._alive[:used]).astype(np.int64)
        elif self._track_mode == "scan":
            out = _q.live_tets_with_vertex_from(self._tv, self._alive, self._meta, self._track_base)
        else:
            ids = (self._track_logs[0] if len(self._track_logs) == 1 else np.concatenate(self._track_logs)) \
                if self._track_logs else _NO_LOG
            out = np.sort(_q.distinct(ids, len(ids), self._scratch(), True, self._alive))
        self.track_changes(True)
        return out

    def _scratch(self) -> np.ndarray:
        """A False flag per tet slot, for kernels that leave it False."""
        if self._flags.shape[0] < self._tv.shape[0]:
            self._flags = np.zeros(self._tv.shape[0], np.bool_)
        return self._flags

    def _untracked(self) -> None:
        """A change the creation log does not see: the next :meth:`pop_changed` returns all."""
        if self._tracking:
            self._track_mode = "all"

    def _start(self, cand: np.ndarray) -> np.ndarray:
        """Build the first tet from the first four affinely independent vertices of ``cand``;
        returns the vertices still to insert (all of ``cand`` stay pending if degenerate)."""
        sel = _first_simplex(self._pts, cand)
        if sel[3] < 0:
            self._pending = [int(u) for u in cand]
            return cand[:0]
        first = cand[sel]
        _build_simplex(self, *[int(u) for u in first])
        if np.any(self._wts[first] != 0.0):
            self._meta[_k.M_WEIGHTED] = 1
        keep = np.ones(cand.shape[0], dtype=bool)
        keep[sel] = False
        return cand[keep]

    def _insert_ids(self, order: np.ndarray, log: np.ndarray = _NO_LOG, hints: np.ndarray = _NO_HINTS) -> np.ndarray:
        """Insert stored vertices ``order`` (int64) one after the other; returns their ids
        (the existing vertex for duplicates). A non-empty ``log`` records the tets created,
        non-empty ``hints`` (int64, one per entry of ``order``) are tets to locate each from
        (``_k.insert_many``). A large hinted batch of unweighted points into an unweighted
        triangulation is inserted in two halves of space first (:meth:`_insert_split`)."""
        if (order.shape[0] >= SPLIT_MIN_POINTS and hints.shape[0] == order.shape[0] and self.dimension_complete
                and self._meta[_k.M_WEIGHTED] == 0 and not self._wts[order].any()):
            return self._insert_split(order, log, hints)
        return self._insert_serial(order, log, hints)

    def _insert_serial(self, order: np.ndarray, log: np.ndarray, hints: np.ndarray) -> np.ndarray:
        """:meth:`_insert_ids` one point after the other (``_k.insert_many``)."""
        res = order.copy()
        start = 0
        while start < order.shape[0]:
            self._reserve_tets(64)
            start, code = _k.insert_many(*self._state, order, start, res, log, hints, _NO_SIDES, -1, 0, 0.0,
                                         _NO_DEFERRED)
            if code < 0:
                self._grow(code)
        return res

    def _insert_split(self, order: np.ndarray, log: np.ndarray, hints: np.ndarray) -> np.ndarray:
        """Insert ``order`` as two halves of space side by side, then the points neither half
        could insert alone, one after the other.

        The batch is split at the median of its points' coordinate along the axis of their
        largest extent; each side inserts its points in batch order touching only tets whose
        four vertices are on its side (``_k.insert_many`` with a side, on numba's threads when there are
        several: the arrays are the same either way), and a point whose walk or cavity crosses
        the plane, or needs an exact predicate, is inserted after both sides, in batch order,
        by the serial kernel. The triangulation is the one serial insertion gives.
        """
        n = order.shape[0]
        res = order.copy()
        meta = self._meta
        used = int(meta[_k.M_USED])
        # only tets alive now are hints: a dead row may join a side's pool (see _k.insert_many)
        live = (hints >= 0) & (hints < used)
        live[live] = self._alive[hints[live]]
        side_hints = np.where(live, hints, -1)
        coords = self._pts[order]
        axis = int(np.argmax(coords.max(axis=0) - coords.min(axis=0)))
        split = float(np.median(coords[:, axis]))
        sides = (coords[:, axis] >= split).astype(np.int8)
        n1 = int(sides.sum())
        sizes = np.array([SPLIT_ROWS_PER_POINT * (n - n1) + 64, SPLIT_ROWS_PER_POINT * n1 + 64], np.int64)
        fresh = int(sizes.sum()) - int(meta[_k.M_NFREE])  # (the pools take the free rows first)
        if self._tv.shape[0] - used < fresh:
            self._alloc_tets(max(2 * self._tv.shape[0], used + fresh + 64))
        span = 2 * (n + 4)  # (each cavity search takes one stamp: two values)
        if int(meta[_k.M_STAMP]) + 2 * span + 4 - int(meta[_k.M_MARKBASE]) > 2_000_000_000:
            self._mark[:] = 0  # (as _k.tet_stamp does when the stamps reach the int32 range)
            meta[_k.M_MARKBASE] = meta[_k.M_STAMP]
        work = self._split_work
        if work is None or work[0].shape[1] != self._cav.shape[0] or work[4].shape[1] != self._hkey.shape[0]:
            work = self._split_work = tuple(np.zeros((2,) + a.shape, a.dtype) for a in
                                            (self._cav, self._bnd, self._newt, self._hkey, self._hval, self._hstamp))
        metas = np.zeros((2, _k.META_SIZE), np.int64)
        _k.split_pools(self._tn, self._alive, meta, metas, sizes, span)
        logs = np.empty((2, LOG_PER_POINT * max(n - n1, n1) + LOG_SLACK if log.shape[0] else 0), np.int32)
        deferred = np.zeros(n, np.bool_)
        (pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark) = self._state[:10]
        if worth_threads(n, SPLIT_PARALLEL_POINTS):
            _k.insert_sides_parallel(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, metas, *work, order,
                                     sides, axis, split, side_hints, res, deferred, logs)
        else:  # the same two calls, one after the other
            for s in range(2):
                _k.insert_many(pts, wts, rank, vstat, vtet, vmark, tv, tn, alive, mark, metas[s],
                               *(w[s] for w in work), order, 0, res, logs[s], side_hints, sides, s, axis, split,
                               deferred)
        _k.merge_sides(self._tn, meta, metas)
        if log.shape[0] and meta[_k.M_NLOG] >= 0:
            at = int(meta[_k.M_NLOG])
            made = [logs[s, : int(metas[s, _k.M_NLOG])] for s in range(2)]
            if min(metas[:, _k.M_NLOG]) < 0 or at + sum(len(m) for m in made) > log.shape[0]:
                meta[_k.M_NLOG] = -1  # (the caller then scans for the new tets)
            else:
                for m in made:
                    log[at: at + len(m)] = m
                    at += len(m)
                meta[_k.M_NLOG] = at
        later = np.flatnonzero(deferred)
        if len(later):
            res[later] = self._insert_serial(order[later], log, hints[later])
        self._split_stats = (n, n - len(later))
        return res

    def insert(self, point, weight: float = 0.0, *, hint: int = -1) -> InsertResult:
        """Insert one weighted point.

        Parameters
        ----------
        point : (3,) float
        weight : float
        hint : int
            A tet near the point (any live tet id); -1 uses the last created tet.

        Returns
        -------
        InsertResult
            Duplicates (a point equal to an existing vertex, whatever its weight) consume no id.
        """
        self._untracked()
        if len(point) != 3:
            raise ValueError(f"point must have 3 coordinates, got {point!r}")
        x, y, z = float(point[0]), float(point[1]), float(point[2])
        weight = float(weight)
        hint = int(hint)
        v = self._nv
        if v >= self._pts.shape[0]:
            self._reserve_vertices(1)
        pts = self._pts
        pts[v, 0] = x
        pts[v, 1] = y
        pts[v, 2] = z
        self._wts[v] = weight
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
                and math.isfinite(weight)):
            raise ValueError(f"point and weight must be finite, got {point!r}, {weight!r}")
        # (the predicates' exact range, as for batches)
        pts[v, 0] = _exact_scalar(x, "point", COORDINATE_MIN, COORDINATE_MAX)
        pts[v, 1] = _exact_scalar(y, "point", COORDINATE_MIN, COORDINATE_MAX)
        pts[v, 2] = _exact_scalar(z, "point", COORDINATE_MIN, COORDINATE_MAX)
        self._wts[v] = _exact_scalar(weight, "weight", WEIGHT_MIN, WEIGHT_MAX)
        self._nv = v + 1
        if self._meta[_k.M_NALIVE] == 0:
            return self._insert_pending(v)
        while True:
            if self._tv.shape[0] - self._meta[_k.M_USED] + self._meta[_k.M_NFREE] < 256:
                self._reserve_tets(256)
            st, info = _k.insert_vertex(*self._state, v, hint, 0, 0.0, -1)
            if st >= 0:
                break
            self._grow(st)
        if st == _k.R_INSERTED:
            meta = self._meta
            return InsertResult(v, "inserted", self._newt[: meta[_k.M_NNEW]].copy(),
                                self._cav[: meta[_k.M_NCAV]].copy())
        if st == _k.R_DUPLICATE:
            self._nv = v
            self._vstat[v] = _k.V_REMOVED
            return InsertResult(int(info), "duplicate", _EMPTY, _EMPTY)
        return InsertResult(v, "hidden", _EMPTY, _EMPTY)

    def _insert_pending(self, v: int) -> InsertResult:
        pts = self._pts
        for u in self._pending:
            if np.array_equal(pts[u], pts[v]):
                self._nv = v
                self._vstat[v] = _k.V_REMOVED
                return InsertResult(int(u), "duplicate", _EMPTY, _EMPTY)
        self._vstat[v] = _k.V_PENDING
        self._vtet[v] = -1
        cand = np.asarray(self._pending + [v], dtype=np.int64)
        self._pending = []
        rest = self._start(cand)
        if not self.dimension_complete:
            return InsertResult(v, "inserted", _EMPTY, _EMPTY)
        self._insert_ids(rest)
        alive = np.flatnonzero(self._alive[: self._meta[_k.M_USED]]).astype(np.int32)
        status = "inserted" if self._vstat[v] == _k.V_IN else "hidden"
        return InsertResult(v, status, alive, _EMPTY)

    # ---------------------------------------------------------------- removal, move, weights
    def remove(self, vertex: int) -> None:
        """Remove a vertex (or forget a hidden or pending one).

        The star is re-triangulated in place; hidden points that the removal uncovers are
        inserted.  When the link of a hull vertex is coplanar the whole triangulation is rebuilt
        (tet ids then change).  The vertex id is not reused; its status becomes 3.

        Raises
        ------
        ValueError
            If ``vertex`` is out of range, a duplicate or already removed.
        """
        self._untracked()
        v = self._check_vertex(vertex)
        self._detach(v)

    def _detach(self, v: int) -> None:
        st = int(self._vstat[v])
        if st == _k.V_IN:
            self._remove_in(v)
        elif st == _k.V_HIDDEN:
            _r.forget_hidden(self._vstat, self._meta, np.array([v]), _k.V_REMOVED)
        elif st == _k.V_PENDING:
            self._pending.remove(v)
            self._vstat[v] = _k.V_REMOVED
        else:
            name = {_k.V_DUPLICATE: "a duplicate", _k.V_REMOVED: "removed"}[st]
            raise ValueError(f"vertex {v} is {name}, not in the triangulation")

    def _remove_in(self, v: int) -> None:
        box = np.empty(6)
        if not self._remove_star(v, box):
            self._rebuild(v)
            return
        if self._meta[_k.M_NHIDDEN] > 0:
            ids = _r.hidden_in_box(self._pts, self._vstat, self._nv, box)
            if ids.size:
                _r.forget_hidden(self._vstat, self._meta, ids, _k.V_PENDING)
                self._insert_ids(ids)

    def _remove_star(self, v: int, box: np.ndarray) -> bool:
        """Remove vertex ``v`` by re-triangulating its star (growing work space as needed);
        False, with nothing changed, when the star is degenerate for removal."""
        while True:
            code = _r.remove_vertex(self._pts, self._wts, self._rank, self._vstat, self._vtet, self._vmark,
                                    self._tv, self._tn, self._alive, self._mark, self._meta, self._cav,
                                    self._newt, v, box)
            if code == _r.RM_OK:
                return True
            if code == _k.R_NEED_TETS:
                self._reserve_tets(self._tv.shape[0])
            elif code == _k.R_NEED_WORK:
                self._alloc_work(2 * self._cav.shape[0])
            else:
                return False

    def _rebuild(self, removed: int) -> None:
        logger.debug("rebuilding the triangulation after removing hull vertex %d", removed)
        self._vstat[removed] = _k.V_REMOVED
        self._vtet[removed] = -1
        st = self._vstat[: self._nv]
        cand = np.flatnonzero((st == _k.V_IN) | (st == _k.V_HIDDEN)).astype(np.int64)
        cand = np.concatenate([np.asarray(self._pending, dtype=np.int64), cand])
        self._pending = []
        self._vstat[cand] = _k.V_PENDING
        self._vtet[cand] = -1
        stamp = int(self._meta[_k.M_STAMP])
        weighted = int(self._meta[_k.M_WEIGHTED])
        self._meta[:] = _k.new_meta()
        self._meta[_k.M_STAMP] = stamp
        self._meta[_k.M_WEIGHTED] = weighted
        self._tv[:] = -2
        self._tn[:] = -1
        self._alive[:] = False
        order = cand[brio_order(self._pts[cand])]
        self._insert_ids(self._start(order))

    def _reinsert(self, v: int, hint: int = -1) -> int:
        """Insert the stored vertex ``v`` again (same id); returns its id, or the existing
        vertex's id if it is now a duplicate."""
        self._vstat[v] = _k.V_PENDING
        self._vtet[v] = -1
        if not self.dimension_complete:
            for u in self._pending:
                if np.array_equal(self._pts[u], self._pts[v]):
                    self._vstat[v] = _k.V_DUPLICATE
                    return int(u)
            self._insert_ids(self._start(np.asarray(self._pending + [v], dtype=np.int64)))
            return v
        while True:
            self._reserve_tets(256)
            st, info = _k.insert_vertex(*self._state, v, hint, 0, 0.0, -1)
            if st >= 0:
                break
            self._grow(st)
        return int(info) if st == _k.R_DUPLICATE else v

    def move(self, vertex: int, new_point) -> int:
        """Move a vertex (remove, then insert at ``new_point`` with the same id and weight).

        Returns
        -------
        int
            ``vertex`` itself, or the id of the existing vertex at ``new_point`` if the moved
            point is a duplicate (``vertex`` then gets status 2).  A moved point that becomes
            hidden keeps its id with status 1.
        """
        self._untracked()
        v = self._check_vertex(vertex)
        p = _as_point(new_point)
        self._detach(v)
        self._pts[v] = p
        return self._reinsert(v)

    def relocate(self, vertex: int, new_point) -> MoveResult | None:
        """Move a vertex as :meth:`move` does, and report which tets changed.

        Only the tets whose vertices change are replaced: the old star of ``vertex`` and the
        tets in conflict with its new position; every other tet keeps its row. Callers that
        keep per-tet data (labels) update just the rows reported.

        Parameters
        ----------
        vertex : int
            A vertex of the triangulation (status 0).
        new_point : (3,) float

        Returns
        -------
        MoveResult or None
            ``None``, with nothing changed, when the move cannot be tracked: the vertex is not
            in the triangulation, the triangulation has hidden vertices or ``vertex`` or a
            vertex of its star has a non-zero weight (weighted moves can hide vertices), or its
            star is degenerate for removal. When ``new_point`` is already a vertex the vertex
            goes back to where it was (``moved`` False; the rows still change).

        Raises
        ------
        ValueError
            ``new_point`` is not three finite numbers.
        """
        self._untracked()
        v = self._check_vertex(vertex)
        p = _as_point(new_point)
        if self._vstat[v] != _k.V_IN or not self.dimension_complete or self._meta[_k.M_NHIDDEN] > 0:
            return None
        star = self.incident_tets(v)
        star_quads = self._tv[star]  # (a copy: fancy indexing)
        if self._meta[_k.M_WEIGHTED]:
            used = star_quads[star_quads >= 0]
            if np.any(self._wts[used] != 0.0):
                return None
        if not self._remove_star(v, np.empty(6)):
            return None  # degenerate star: nothing changed
        first = self._newt[: self._meta[_k.M_NNEW]].copy()
        old_point = self._pts[v].copy()
        removed_rows, removed_quads, created = [star], [star_quads], first
        moved = True
        for point in (p, old_point):
            self._pts[v] = point
            self._vstat[v] = _k.V_PENDING
            self._vtet[v] = -1
            while True:
                self._reserve_tets(256)
                st, info = _k.insert_vertex(*self._state, v, int(created[0]) if len(created) else -1, 0, 0.0, -1)
                if st >= 0:
                    break
                self._grow(st)
            if st == _k.R_INSERTED:
                cav = self._cav[: self._meta[_k.M_NCAV]]
                gone_old = ~_q.member(cav, created)
                gone = cav[gone_old]  # (copies: boolean and fancy indexing)
                removed_rows.append(gone)
                removed_quads.append(self._tv[gone])
                created = np.concatenate([created[~_q.member(created, cav)], self._newt[: self._meta[_k.M_NNEW]]])
                if self._meta[_k.M_NHIDDEN] > 0:
                    raise RuntimeError(f"moving vertex {v} hid a vertex (weighted triangulation)")
                break
            if st == _k.R_HIDDEN:
                raise RuntimeError(f"moving vertex {v} hid it (weighted triangulation)")
            moved = False  # a duplicate: back to the old point
        return MoveResult(moved, np.concatenate(removed_rows).astype(np.int32, copy=False),
                          np.concatenate(removed_quads).astype(np.int32, copy=False),
                          created.astype(np.int32, copy=False))

    def undo_relocate(self, move: MoveResult, vertex: int, old_point) -> np.ndarray:
        """Undo the :meth:`relocate` that returned ``move``: ``vertex`` goes back to
        ``old_point`` and the tets ``move.removed`` replace ``move.created``, without predicates.

        The triangulation must not have changed since that move (the regular triangulation of the
        points before it is the one it had then, so this equals relocating the vertex back, in
        the time of copying the tets).

        Returns
        -------
        (D,) int32 array
            The rows of the tets ``move.removed``, in their order.

        Raises
        ------
        ValueError
            ``move.created`` is not the current set of tets of that region (the triangulation
            changed since the move).
        """
        self._untracked()
        v = self._check_vertex(vertex)
        p = np.asarray(old_point, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"old_point must be 3 finite coordinates, got {old_point!r}")
        created = np.asarray(move.created, np.int64)
        quads = np.ascontiguousarray(move.removed, np.int64)
        if len(created) and not self._alive[created].all():
            raise ValueError("undo_relocate: the tets the move created are no longer all alive (the triangulation "
                             "changed since the move)")
        rows = np.empty(len(quads), np.int64)
        while True:
            code = _r.refill_region(self._vtet, self._tv, self._tn, self._alive, self._mark, self._meta, created,
                                    quads, rows)
            if code == _r.RM_OK:
                break
            if code == _k.R_NEED_TETS:
                self._reserve_tets(len(quads))
                continue
            raise ValueError("undo_relocate: the region the move changed does not match its tets before "
                             "(the triangulation changed since the move)")
        self._pts[v] = p
        return rows.astype(np.int32)

    def set_weight(self, vertex: int, weight: float) -> None:
        """Change the weight of a vertex (hidden vertices may appear or disappear)."""
        self._untracked()
        v = self._check_vertex(vertex)
        weight = float(weight)
        if not np.isfinite(weight):
            raise ValueError(f"weight must be finite, got {weight!r}")
        weight = _exact_scalar(weight, "weight", WEIGHT_MIN, WEIGHT_MAX)
        if self._vstat[v] == _k.V_PENDING:
            self._wts[v] = weight
            return
        self._detach(v)
        self._wts[v] = weight
        self._reinsert(v)

    # ---------------------------------------------------------------- queries
    def locate(self, point, *, hint: int = -1) -> int:
        """Id of a live tet whose closure contains ``point`` (an infinite tet whose hull face
        sees the point if it is outside the hull); -1 if there are no tets yet."""
        if len(point) != 3:
            raise ValueError(f"point must have 3 coordinates, got {point!r}")
        return int(_k.locate(self._pts, self._tv, self._tn, self._alive, self._meta,
                             float(point[0]), float(point[1]), float(point[2]), int(hint), 0, 0.0, -1))

    def conflict_region(self, point, weight: float = 0.0, *, hint: int = -1) -> np.ndarray:
        """Tets that inserting ``(point, weight)`` would delete, without inserting it.

        Returns
        -------
        (D,) int32 array
            Empty for a duplicate or hidden point (or before the first tet exists).
        """
        if len(point) != 3:
            raise ValueError(f"point must have 3 coordinates, got {point!r}")
        if self._meta[_k.M_NALIVE] == 0:
            return _EMPTY
        while True:
            n = _k.conflict_region(self._pts, self._wts, self._rank, self._vstat, self._tv,
                                   self._tn, self._alive, self._mark, self._meta, self._cav,
                                   self._bnd,
                                   float(point[0]), float(point[1]), float(point[2]),
                                   float(weight), self._nv, int(hint))
            if n >= 0:
                return self._cav[:n].copy()
            self._alloc_work(2 * self._cav.shape[0])

    def finite_tet_ids(self) -> np.ndarray:
        """(M,) int32 ids of the live finite tets."""
        return np.flatnonzero(self.finite_mask()).astype(np.int32)

    def finite_mask(self, rows: int | None = None) -> np.ndarray:
        """(rows,) bool: which of the first ``rows`` tet rows (default: the rows in use) are live
        tets with four finite vertices (one compiled pass; rows past those in use are False)."""
        used = int(self._meta[_k.M_USED])
        mask = _q.finite_mask(self._tv, self._alive, used)
        if rows is None or rows == used:
            return mask
        out = np.zeros(rows, np.bool_)
        k = min(rows, used)
        out[:k] = mask[:k]
        return out

    def finite_tets(self) -> np.ndarray:
        """(M, 4) int32 vertex ids of the live finite tets, positively oriented."""
        return self._tv[self.finite_tet_ids()]

    def is_infinite(self, tets) -> np.ndarray:
        """(K,) bool: whether each tet has the infinite vertex."""
        t = np.asarray(tets, dtype=np.int64)
        return np.any(self._tv[t] < 0, axis=-1)

    def incident_tets(self, vertex: int) -> np.ndarray:
        """(K,) int32 live tets incident to ``vertex``, infinite ones included (empty if the
        vertex is hidden, duplicate or removed)."""
        v = self._check_vertex(vertex)
        buf = np.empty(256, dtype=np.int32)
        while True:
            n = _q.incident_tets(self._tv, self._tn, self._mark, self._meta, self._vtet, v, buf)
            if n >= 0:
                return buf[:n].copy()
            buf = np.empty(2 * buf.shape[0], dtype=np.int32)

    def incident_tets_of(self, vertices) -> tuple[np.ndarray, np.ndarray]:
        """The stars of many vertices in one call: ``(which, tets)``, (K,) int64 index into
        ``vertices`` and (K,) int32 live tet (infinite ones included), vertex by vertex in the
        order of :meth:`incident_tets`. Hidden, duplicate or removed vertices have none."""
        vs = np.asarray(vertices, dtype=np.int64).reshape(-1)
        if vs.size and (vs.min() < 0 or vs.max() >= self._nv):
            raise ValueError("vertices contains ids out of range")
        size = max(64, 32 * vs.shape[0])
        while True:
            which = np.empty(size, dtype=np.int64)
            tets = np.empty(size, dtype=np.int32)
            n = _q.incident_tets_many(self._tv, self._tn, self._mark, self._meta, self._vtet, vs, which, tets)
            if n >= 0:
                return which[:n].copy(), tets[:n].copy()
            size *= 2

    def _finite_tet_array(self, tets) -> np.ndarray:
        t = np.asarray(tets, dtype=np.int64).reshape(-1)
        if t.size and (t.min() < 0 or t.max() >= self._tv.shape[0]):
            raise ValueError("tets contains ids out of range")
        verts = self._tv[t]
        if np.any(verts < 0):
            raise ValueError("tets must be finite tets (no infinite vertex)")
        return verts

    def circumcenters(self, tets) -> np.ndarray:
        """(K, 3) float64 circumcentres of finite tets (weights ignored)."""
        return self._centers(self._finite_tet_array(tets), weighted=False)

    def power_centers(self, tets) -> np.ndarray:
        """(K, 3) float64 power (orthogonal) centres of finite tets."""
        return self._centers(self._finite_tet_array(tets), weighted=True)

    def _centers(self, verts: np.ndarray, *, weighted: bool) -> np.ndarray:

        pts = self._pts[: self._nv]
        offsets, _ = circumcenter_offsets(pts, verts, self._wts[: self._nv] if weighted else None)
        return pts[verts[:, 0]] + offsets

    def _check_vertex(self, vertex) -> int:
        v = int(vertex)
        if v < 0 or v >= self._nv:
            raise ValueError(f"vertex {vertex} out of range [0, {self._nv})")
        return v

    # ---------------------------------------------------------------- validation
    def check(self) -> None:
        """Check topology, orientation, local regularity, hidden points and vertex bookkeeping.

        Raises
        ------
        TriangulationError
            Describing the first violation found.
        """
        if self._meta[_k.M_NALIVE] == 0:
            return
        code, t, f = _q.check_kernel(self._pts, self._wts, self._rank, self._vstat, self._vtet,
                                     self._tv, self._tn, self._alive, self._meta, self._nv)
        if code != 0:
            what = {1: "dead or invalid neighbour", 2: "asymmetric adjacency",
                    3: "shared face mismatch", 4: "non-positive finite tet",
                    5: "hull not convex / infinite tet misoriented",
                    6: "face not locally regular", 7: "vertex_tet inconsistent",
                    8: "live tet count mismatch", 9: "repeated vertex in a tet"}[int(code)]
            raise TriangulationError(f"invalid triangulation: {what} (tet/vertex {t}, face {f})")
        if self._meta[_k.M_NHIDDEN] > 0:
            v = _q.check_hidden(self._pts, self._wts, self._rank, self._vstat, self._tv,
                                self._tn, self._alive, self._meta, self._nv)
            if v >= 0:
                raise TriangulationError(f"invalid triangulation: hidden vertex {v} is not "
                                         "hidden by its containing tet")
        n_hidden = int(np.count_nonzero(self._vstat[: self._nv] == _k.V_HIDDEN))
        if n_hidden != self._meta[_k.M_NHIDDEN]:
            raise TriangulationError(f"invalid triangulation: {n_hidden} hidden vertices, "
                                     f"counter says {int(self._meta[_k.M_NHIDDEN])}")


def delaunay(points, weights=None) -> np.ndarray:
    """Delaunay (or regular, with ``weights``) tetrahedralization of ``points``.

    Parameters
    ----------
    points : (N, 3) float array
    weights : (N,) float array, optional

    Returns
    -------
    (M, 4) int32 array
        Positively oriented tets over all finite cells, indexing ``points``.
    """
    return Triangulation.from_points(points, weights).finite_tets()
