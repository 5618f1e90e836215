"""Exact geometric predicates for the regular triangulation (numba kernels).

Three predicates are provided, each in three stages:

1. **Floating-point filter** with a proven semi-static error bound.  The determinant is evaluated
   in double precision on the coordinate differences, together with its *permanent* (the same
   expression with every term replaced by its absolute value).  Every monomial of the expanded
   determinant is a product of at most ``k`` rounded differences (each carrying one relative error
   ``eps = 2**-53``) and passes through at most ``D`` further rounded operations, so the computed
   value differs from the exact one by at most ``gamma_(k+D) * permanent`` (Higham, *Accuracy and
   Stability of Numerical Algorithms*, §3.1; the same argument as Shewchuk's ``errboundA``).
   For ``orient3d`` ``k + D = 3 + 5 = 8`` and we use ``12 eps``; for the power test
   ``k + D <= 5 + 8 = 13`` and we use ``20 eps``.  The slack also covers the rounding of the
   permanent itself.  Under- and overflow are not covered, as in Shewchuk's predicates: every
   stage is exact for coordinates that are zero or of magnitude ``COORDINATE_MIN`` (1e-40) to
   ``COORDINATE_MAX`` (1e60), and weights zero or of magnitude ``WEIGHT_MIN`` (1e-80) to
   ``WEIGHT_MAX`` (1e120). Why these: a coordinate difference is an exact multiple of the ulp of
   its smaller operand (at least ``1e-40 * 2**-52``), so every product of five of them (the
   power test's terms) and their rounding errors are multiples of ``(1e-40 * 2**-52)**5``, about
   ``5e-280``: normal doubles, never underflowing (with coordinates of 1e-289, a case found by
   hypothesis, the squares underflow to zero and a cospherical test came out -1); the largest terms,
   ``(2e60)**5`` and ``1e120 * (2e60)**3``, stay below the largest double. The triangulation
   takes coordinates and weights of smaller magnitude as 0 and refuses larger ones
   (:mod:`imgmesh.delaunay.triangulation`).
2. **Integer stage.**  When all inputs are integers and the computed permanent is below ``2**53``,
   every intermediate value of the double evaluation is an integer of magnitude at most the
   permanent, hence exactly representable, so the filtered value *is* exact.  This makes integer
   lattices, which are cospherical everywhere, as fast as generic input.
3. **Double-double stage**: the determinant of the exact differences
   (Two-Diff) in double-double arithmetic, with a rigorous forward bound ``128 u^2 permanent``
   derived from per-operation bounds (see ``_power_test_dd``).  It decides nearly-cospherical
   input such as rounded points on a sphere at a fraction of the cost of expansions.
4. **Exact stage** by floating-point expansion arithmetic (J. R. Shewchuk, *Adaptive Precision
   Floating-Point Arithmetic and Fast Robust Geometric Predicates*, 1997): every difference is
   formed exactly as a two-component expansion (Two-Diff), products by Scale-Expansion, sums by
   Fast-Expansion-Sum, all with zero elimination.  Zero elimination keeps expansions of exactly
   representable inputs at one or two components, so the exact stage is also cheap on grid data.
   Written from the paper's description of the algorithms. Compiled code reaches this stage
   through object mode, so that it is compiled only when a run first needs it (see the end of
   the module).

Conventions
-----------
``orient3d(a, b, c, d) = det[b - a, c - a, d - a]``: positive when ``(a, b, c, d)`` is a
positively oriented (right-handed) tetrahedron, e.g. the unit corner ``(0,0,0), (1,0,0),
(0,1,0), (0,0,1)``.

``power_test(a, b, c, d, e)`` with weights ``w``: with ``(a, b, c, d)`` positively oriented, it is
positive when ``e`` lies strictly inside the orthosphere of the four weighted points (``e`` is in
conflict with the tetrahedron), negative outside, zero on it.  With all weights zero it is the
insphere test.  It is the sign of ``-P`` where ``P`` is the 5x5 determinant with rows
``(x, y, z, x^2 + y^2 + z^2 - w, 1)``; ``P`` is evaluated on differences to ``e`` as the 4x4
determinant with rows ``(p - e, |p - e|^2 - (w_p - w_e))``.

Symbolic perturbation (``power_test_sos``): the lifted coordinate of vertex ``i`` is raised by
``delta_i`` with ``delta_i >> delta_j`` whenever ``i > j`` (vertex index order, as in
Devillers & Teillaud, *Perturbations for Delaunay and weighted Delaunay 3D triangulations*, 2011).
``P`` is linear in each lifted coordinate, ``P = P_0 + sum_k (-1)^k delta_k O_k`` with ``O_k`` the
orientation of the four other points, so the sign of the perturbed test is that of the first
non-zero ``O_k`` in decreasing index order.  It is never zero when ``(a, b, c, d)`` is not flat.

Compilation: no predicate is inlined at numba-IR level (``inline="always"``), so that each is
typed and lowered once, not at every call site (see :mod:`imgmesh.delaunay._expansion`); LLVM
inlines the filters into their callers. Measured on the 2-core machine: a cold start compiling
the triangulation took 39.7 s of CPU with the IR-level inlining and 26.8 s without, the same
triangulations in the same time warm (1.84 s for 300k uniform points either way).
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numba import njit, objmode

from ._expansion import (
    dd_add,
    dd_lift,
    dd_minor2,
    dd_minor3,
    dd_mul,
    two_diff,
)
from ._predicates_exact import (
    orient2d_exact_ws,
    orient3d_exact_ws,
    power_test_exact_ws,
    orient3d_exact,
    power_test_exact,
)

__all__ = [
    "orient3d",
    "orient3d_exact",
    "orient2d_exact",
    "power_test",
    "power_test_exact",
    "power_test_sos",
    "insphere",
]

#: The range in which every stage is exact (module docstring): coordinates 0 or of magnitude
#: COORDINATE_MIN to COORDINATE_MAX, weights 0 or of magnitude WEIGHT_MIN to WEIGHT_MAX.
COORDINATE_MIN = 1e-40
COORDINATE_MAX = 1e60
WEIGHT_MIN = 1e-80
WEIGHT_MAX = 1e120

_EPS = 2.0**-53
_O3D_BOUND = 12.0 * _EPS
_POW_BOUND = 20.0 * _EPS
ORIENT2D_BOUND = 8.0 * _EPS  # the 2-D filter's bound (also triangulation._first_simplex's)
_INT_LIMIT = 2.0**53
_DD_BOUND = 128.0 * 2.0**-106
_DD_BOUND_O3D = 64.0 * 2.0**-106
_WS_ORIENT = 512  # doubles of workspace for the exact stages (larger cases allocate)
_WS_POWER = 2048
_DD_MIN_PERM = 1e-200  # keep double-double tails clear of underflow


@njit(cache=True, no_cpython_wrapper=True)
def _lowbit(x):
    """Value of the least significant set bit of ``x`` (``inf`` for zero): every double is an
    integer multiple of it."""
    if x == 0.0:
        return np.inf
    m, e = math.frexp(x)
    mi = np.int64(abs(m) * 9007199254740992.0)  # exact: |m| in [0.5, 1), times 2**53
    return math.ldexp(float(mi & -mi), e - 53)


@njit(cache=True, no_cpython_wrapper=True)
def _is_int(x):
    return x == np.floor(x)


@njit(cache=True, no_cpython_wrapper=True)
def _same(ax, ay, az, bx, by, bz):
    return ax == bx and ay == by and az == bz


@njit(cache=True, no_cpython_wrapper=True)
def _box_step(x, a, p, q):
    """``x - a`` over the extent of the values ``x, a, p, q`` when they take at most two
    values (0 or +-1, exact), else NaN."""
    if x == a:
        return 0.0
    if not ((p == a or p == x) and (q == a or q == x)):
        return np.nan
    return 1.0 if x > a else -1.0


@njit(cache=True, no_cpython_wrapper=True)
def _two_values(a, b, c, d, e):
    """Whether the five values take at most two distinct values."""
    other = a
    for x in (b, c, d, e):
        if x != a:
            if other != a and x != other:
                return False
            other = x
    return True


# --------------------------------------------------------------------------------------------
# orient2d (used only to find an initial non-degenerate simplex)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def orient2d_exact(ax, ay, bx, by, cx, cy):
    """Exact sign of ``det[b - a, c - a]`` in the plane."""
    ux = bx - ax
    uy = by - ay
    vx = cx - ax
    vy = cy - ay
    det = ux * vy - uy * vx
    perm = abs(ux * vy) + abs(uy * vx)
    bound = ORIENT2D_BOUND * perm
    if det > bound:
        return 1
    if -det > bound:
        return -1
    size = 64  # always enough for two-component differences; grown if it ever were not
    while True:
        r = orient2d_exact_ws(np.empty(size, np.float64), ax, ay, bx, by, cx, cy)
        if r != 2:
            return r
        size *= 16


# --------------------------------------------------------------------------------------------
# orient3d
# --------------------------------------------------------------------------------------------
@njit(cache=True, no_cpython_wrapper=True)
def _orient3d_slow(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, det, perm):
    """Integer stage, the exact zero and box rules, the double-double stage, then the
    expansion stage, when the filter cannot decide."""
    if perm < _INT_LIMIT and (
        _is_int(ax) and _is_int(ay) and _is_int(az) and _is_int(bx) and _is_int(by)
        and _is_int(bz) and _is_int(cx) and _is_int(cy) and _is_int(cz) and _is_int(dx)
        and _is_int(dy) and _is_int(dz)
    ):
        if det > 0.0:
            return 1
        if det < 0.0:
            return -1
        return 0
    # four points on one axis-aligned plane (a face of a bounding box, a plane of voxel
    # centres) or two of them equal: a column or a row of the differences is exactly zero (a
    # difference of doubles is zero only when they are equal), so is the determinant; the
    # double-double stage's certificate cannot see it when the coordinates are not dyadic
    if ((ax == bx and ax == cx and ax == dx) or (ay == by and ay == cy and ay == dy)
            or (az == bz and az == cz and az == dz)):
        return 0
    if (_same(ax, ay, az, bx, by, bz) or _same(ax, ay, az, cx, cy, cz) or _same(ax, ay, az, dx, dy, dz)
            or _same(bx, by, bz, cx, cy, cz) or _same(bx, by, bz, dx, dy, dz)
            or _same(cx, cy, cz, dx, dy, dz)):
        return 0
    # corners of one box (two values per coordinate, as the triangulation's far vertices):
    # every difference is 0 or +-(the box's extent), so the determinant is the product of
    # the extents times that of a matrix of 0 and +-1, exact in doubles
    ux = _box_step(bx, ax, cx, dx)
    uy = _box_step(by, ay, cy, dy)
    uz = _box_step(bz, az, cz, dz)
    vx = _box_step(cx, ax, bx, dx)
    vy = _box_step(cy, ay, by, dy)
    vz = _box_step(cz, az, bz, dz)
    wx = _box_step(dx, ax, bx, cx)
    wy = _box_step(dy, ay, by, cy)
    wz = _box_step(dz, az, bz, cz)
    if not (np.isnan(ux) or np.isnan(uy) or np.isnan(uz) or np.isnan(vx) or np.isnan(vy)
            or np.isnan(vz) or np.isnan(wx) or np.isnan(wy) or np.isnan(wz)):
        sign = ux * (vy * wz - vz * wy) - uy * (vx * wz - vz * wx) + uz * (vx * wy - vy * wx)
        if sign > 0.0:
            return 1
        if sign < 0.0:
            return -1
        return 0
    if perm > _DD_MIN_PERM:
        s = _orient3d_dd(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, perm)
        if s != 2:
            return s
    with objmode(r="int64"):  # the expansion stage, compiled on first use (see below)
        r = _orient3d_expansion_call(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz)
    return r


@njit(cache=True, no_cpython_wrapper=True)
def _orient3d_dd(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, perm):
    """Double-double orient3d with a rigorous bound; 2 if undecided, 0 only when certified.

    Exact differences, then 2x2 minors (error constant 11), products (19) and two sums (25),
    see ``_power_test_dd``; we use ``64 u^2 perm``.
    """
    uxh, uxl = two_diff(bx, ax)
    uyh, uyl = two_diff(by, ay)
    uzh, uzl = two_diff(bz, az)
    vxh, vxl = two_diff(cx, ax)
    vyh, vyl = two_diff(cy, ay)
    vzh, vzl = two_diff(cz, az)
    wxh, wxl = two_diff(dx, ax)
    wyh, wyl = two_diff(dy, ay)
    wzh, wzl = two_diff(dz, az)
    m1h, m1l = dd_minor2(vyh, vyl, vzh, vzl, wyh, wyl, wzh, wzl)
    m2h, m2l = dd_minor2(vxh, vxl, vzh, vzl, wxh, wxl, wzh, wzl)
    m3h, m3l = dd_minor2(vxh, vxl, vyh, vyl, wxh, wxl, wyh, wyl)
    rh, rl = dd_minor3(uxh, uxl, uyh, uyl, uzh, uzl, m1h, m1l, m2h, m2l, m3h, m3l)
    det = rh + rl
    bound = _DD_BOUND_O3D * perm
    if det > bound:
        return 1
    if -det > bound:
        return -1
    # Quantum certificate: with exact (one-double) differences, all multiples of q, the
    # determinant is a multiple of q**3; if that exceeds the error bound it must be zero.
    if (uxl == 0.0 and uyl == 0.0 and uzl == 0.0 and vxl == 0.0 and vyl == 0.0
            and vzl == 0.0 and wxl == 0.0 and wyl == 0.0 and wzl == 0.0):
        # (two arguments at a time: numba compiles min once per argument count and types)
        q = _lowbit(uxh)
        q = min(q, _lowbit(uyh))
        q = min(q, _lowbit(uzh))
        q = min(q, _lowbit(vxh))
        q = min(q, _lowbit(vyh))
        q = min(q, _lowbit(vzh))
        q = min(q, _lowbit(wxh))
        q = min(q, _lowbit(wyh))
        q = min(q, _lowbit(wzh))
        if q < np.inf and 2.0 * bound < q * q * q:
            return 0
    return 2


@njit(cache=True)
def orient3d(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """Exact sign (+1, 0, -1) of ``det[b - a, c - a, d - a]``.

    Positive for a positively oriented tetrahedron ``(a, b, c, d)``.
    """
    ux = bx - ax
    uy = by - ay
    uz = bz - az
    vx = cx - ax
    vy = cy - ay
    vz = cz - az
    wx = dx - ax
    wy = dy - ay
    wz = dz - az
    p1 = vy * wz
    p2 = vz * wy
    p3 = vx * wz
    p4 = vz * wx
    p5 = vx * wy
    p6 = vy * wx
    det = ux * (p1 - p2) - uy * (p3 - p4) + uz * (p5 - p6)
    perm = (
        abs(ux) * (abs(p1) + abs(p2))
        + abs(uy) * (abs(p3) + abs(p4))
        + abs(uz) * (abs(p5) + abs(p6))
    )
    bound = _O3D_BOUND * perm
    if det > bound:
        return 1
    if -det > bound:
        return -1
    return _orient3d_slow(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, det, perm)


@njit(cache=True, no_cpython_wrapper=True)
def orient3d_filter(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """The floating-point filter of :func:`orient3d` alone: +1 / -1 when it is certain,
    2 when the sign needs the exact stages."""
    ux = bx - ax
    uy = by - ay
    uz = bz - az
    vx = cx - ax
    vy = cy - ay
    vz = cz - az
    wx = dx - ax
    wy = dy - ay
    wz = dz - az
    p1 = vy * wz
    p2 = vz * wy
    p3 = vx * wz
    p4 = vz * wx
    p5 = vx * wy
    p6 = vy * wx
    det = ux * (p1 - p2) - uy * (p3 - p4) + uz * (p5 - p6)
    perm = (
        abs(ux) * (abs(p1) + abs(p2))
        + abs(uy) * (abs(p3) + abs(p4))
        + abs(uz) * (abs(p5) + abs(p6))
    )
    bound = _O3D_BOUND * perm
    if det > bound:
        return 1
    if -det > bound:
        return -1
    return 2


# --------------------------------------------------------------------------------------------
# power test (insphere on lifted weighted points)
# --------------------------------------------------------------------------------------------
@njit(cache=True, no_cpython_wrapper=True)
def _power_test_slow(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                     ex, ey, ez, ew, det, perm):
    """Integer stage, the box rule, the double-double stage, then the expansion stage, when
    the filter cannot decide."""
    if perm < _INT_LIMIT and (
        _is_int(ax) and _is_int(ay) and _is_int(az) and _is_int(aw)
        and _is_int(bx) and _is_int(by) and _is_int(bz) and _is_int(bw)
        and _is_int(cx) and _is_int(cy) and _is_int(cz) and _is_int(cw)
        and _is_int(dx) and _is_int(dy) and _is_int(dz) and _is_int(dw)
        and _is_int(ex) and _is_int(ey) and _is_int(ez) and _is_int(ew)
    ):
        if det > 0.0:
            return -1
        if det < 0.0:
            return 1
        return 0
    # five corners of one box (two values per coordinate) with equal weights: all on the
    # box's circumsphere, the test is exactly zero (the triangulation's far vertices)
    if (aw == bw and aw == cw and aw == dw and aw == ew and _two_values(ax, bx, cx, dx, ex)
            and _two_values(ay, by, cy, dy, ey) and _two_values(az, bz, cz, dz, ez)):
        return 0
    if perm > _DD_MIN_PERM:
        s = _power_test_dd(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                           ex, ey, ez, ew, perm)
        if s != 2:
            return s
    with objmode(r="int64"):  # the expansion stage, compiled on first use (see below)
        r = _power_test_expansion_call(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                                       ex, ey, ez, ew)
    return r


@njit(cache=True)
def _power_test_dd(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                   ex, ey, ez, ew, perm):
    """Double-double evaluation of the power test with a rigorous bound; 2 if undecided, 0
    only when certified exactly zero.

    The differences are exact double-doubles (Two-Diff).  With the per-operation bounds of
    ``dd_add`` / ``dd_mul`` a node's error is at most ``c u^2 perm(node)`` with ``c`` growing
    by 3 per sum and by ``c_x + c_y + 8`` per product; along this expression tree ``c <= 56``.
    We use ``128 u^2 perm`` (also covering the rounding of the computed permanent).
    """
    xah, xal = two_diff(ax, ex)
    yah, yal = two_diff(ay, ey)
    zah, zal = two_diff(az, ez)
    xbh, xbl = two_diff(bx, ex)
    ybh, ybl = two_diff(by, ey)
    zbh, zbl = two_diff(bz, ez)
    xch, xcl = two_diff(cx, ex)
    ych, ycl = two_diff(cy, ey)
    zch, zcl = two_diff(cz, ez)
    xdh, xdl = two_diff(dx, ex)
    ydh, ydl = two_diff(dy, ey)
    zdh, zdl = two_diff(dz, ez)
    wah, wal = two_diff(aw, ew)
    wbh, wbl = two_diff(bw, ew)
    wch, wcl = two_diff(cw, ew)
    wdh, wdl = two_diff(dw, ew)
    lah, lal = dd_lift(xah, xal, yah, yal, zah, zal, wah, wal)
    lbh, lbl = dd_lift(xbh, xbl, ybh, ybl, zbh, zbl, wbh, wbl)
    lch, lcl = dd_lift(xch, xcl, ych, ycl, zch, zcl, wch, wcl)
    ldh, ldl = dd_lift(xdh, xdl, ydh, ydl, zdh, zdl, wdh, wdl)
    abh, abl = dd_minor2(yah, yal, zah, zal, ybh, ybl, zbh, zbl)
    ach, acl = dd_minor2(yah, yal, zah, zal, ych, ycl, zch, zcl)
    adh, adl = dd_minor2(yah, yal, zah, zal, ydh, ydl, zdh, zdl)
    bch, bcl = dd_minor2(ybh, ybl, zbh, zbl, ych, ycl, zch, zcl)
    bdh, bdl = dd_minor2(ybh, ybl, zbh, zbl, ydh, ydl, zdh, zdl)
    cdh, cdl = dd_minor2(ych, ycl, zch, zcl, ydh, ydl, zdh, zdl)
    m1h, m1l = dd_minor3(xbh, xbl, xch, xcl, xdh, xdl, cdh, cdl, bdh, bdl, bch, bcl)  # bcd
    m2h, m2l = dd_minor3(xah, xal, xch, xcl, xdh, xdl, cdh, cdl, adh, adl, ach, acl)  # acd
    m3h, m3l = dd_minor3(xah, xal, xbh, xbl, xdh, xdl, bdh, bdl, adh, adl, abh, abl)  # abd
    m4h, m4l = dd_minor3(xah, xal, xbh, xbl, xch, xcl, bch, bcl, ach, acl, abh, abl)  # abc
    p1h, p1l = dd_mul(lbh, lbl, m2h, m2l)
    p2h, p2l = dd_mul(ldh, ldl, m4h, m4l)
    n1h, n1l = dd_mul(lah, lal, m1h, m1l)
    n2h, n2l = dd_mul(lch, lcl, m3h, m3l)
    ph, pl = dd_add(p1h, p1l, p2h, p2l)
    nh, nl = dd_add(n1h, n1l, n2h, n2l)
    dh, dl = dd_add(ph, pl, -nh, -nl)
    det = dh + dl
    bound = _DD_BOUND * perm
    if det > bound:
        return -1
    if -det > bound:
        return 1
    # Quantum certificate (see _orient3d_dd): coordinate differences multiples of q, weight
    # differences multiples of qw, so P is a multiple of min(q**2, qw) * q**3.
    if (xal == 0.0 and yal == 0.0 and zal == 0.0 and xbl == 0.0 and ybl == 0.0 and zbl == 0.0
            and xcl == 0.0 and ycl == 0.0 and zcl == 0.0 and xdl == 0.0 and ydl == 0.0
            and zdl == 0.0 and wal == 0.0 and wbl == 0.0 and wcl == 0.0 and wdl == 0.0):
        # (two arguments at a time, as in _orient3d_dd)
        q = _lowbit(xah)
        q = min(q, _lowbit(yah))
        q = min(q, _lowbit(zah))
        q = min(q, _lowbit(xbh))
        q = min(q, _lowbit(ybh))
        q = min(q, _lowbit(zbh))
        q = min(q, _lowbit(xch))
        q = min(q, _lowbit(ych))
        q = min(q, _lowbit(zch))
        q = min(q, _lowbit(xdh))
        q = min(q, _lowbit(ydh))
        q = min(q, _lowbit(zdh))
        qw = _lowbit(wah)
        qw = min(qw, _lowbit(wbh))
        qw = min(qw, _lowbit(wch))
        qw = min(qw, _lowbit(wdh))
        if q < np.inf:
            quantum = min(q * q, qw) * q * q * q
            if 2.0 * bound < quantum:
                return 0
    return 2


@njit(cache=True, no_cpython_wrapper=True)
def _power_det(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
               ex, ey, ez, ew):
    """The power test's floating-point determinant and its permanent ``(det, perm)``: the sign
    of ``det`` is certain when ``|det| > _POW_BOUND * perm`` (the filter of :func:`power_test`)."""
    xa = ax - ex
    ya = ay - ey
    za = az - ez
    xb = bx - ex
    yb = by - ey
    zb = bz - ez
    xc = cx - ex
    yc = cy - ey
    zc = cz - ez
    xd = dx - ex
    yd = dy - ey
    zd = dz - ez
    wa = aw - ew
    wb = bw - ew
    wc = cw - ew
    wd = dw - ew
    sa = xa * xa + ya * ya + za * za
    sb = xb * xb + yb * yb + zb * zb
    sc = xc * xc + yc * yc + zc * zc
    sd = xd * xd + yd * yd + zd * zd
    la = sa - wa
    lb = sb - wb
    lc = sc - wc
    ld = sd - wd
    pla = sa + abs(wa)
    plb = sb + abs(wb)
    plc = sc + abs(wc)
    pld = sd + abs(wd)

    t1 = ya * zb
    t2 = za * yb
    ab = t1 - t2
    pab = abs(t1) + abs(t2)
    t1 = ya * zc
    t2 = za * yc
    ac = t1 - t2
    pac = abs(t1) + abs(t2)
    t1 = ya * zd
    t2 = za * yd
    ad = t1 - t2
    pad = abs(t1) + abs(t2)
    t1 = yb * zc
    t2 = zb * yc
    bc = t1 - t2
    pbc = abs(t1) + abs(t2)
    t1 = yb * zd
    t2 = zb * yd
    bd = t1 - t2
    pbd = abs(t1) + abs(t2)
    t1 = yc * zd
    t2 = zc * yd
    cd = t1 - t2
    pcd = abs(t1) + abs(t2)

    m_bcd = xb * cd - xc * bd + xd * bc
    p_bcd = abs(xb) * pcd + abs(xc) * pbd + abs(xd) * pbc
    m_acd = xa * cd - xc * ad + xd * ac
    p_acd = abs(xa) * pcd + abs(xc) * pad + abs(xd) * pac
    m_abd = xa * bd - xb * ad + xd * ab
    p_abd = abs(xa) * pbd + abs(xb) * pad + abs(xd) * pab
    m_abc = xa * bc - xb * ac + xc * ab
    p_abc = abs(xa) * pbc + abs(xb) * pac + abs(xc) * pab

    det = (lb * m_acd + ld * m_abc) - (la * m_bcd + lc * m_abd)
    perm = (plb * p_acd + pld * p_abc) + (pla * p_bcd + plc * p_abd)
    return det, perm


@njit(cache=True, no_cpython_wrapper=True)
def _power_sign(det, perm):
    """The power test's sign from its filter (:func:`_power_det`): +1 (conflict) / -1 when
    certain, 2 when it needs the exact stages."""
    bound = _POW_BOUND * perm
    if det > bound:
        return -1
    if -det > bound:
        return 1
    return 2


@njit(cache=True)
def power_test(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
               ex, ey, ez, ew):
    """Exact unperturbed power test: +1 if ``e`` is in conflict with ``(a, b, c, d)``.

    ``(a, b, c, d)`` must be positively oriented; ``*w`` are the weights.  Zero when ``e`` lies
    on the orthosphere.  See the module docstring for the derivation of the filter bound.
    """
    det, perm = _power_det(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw, ex, ey, ez, ew)
    s = _power_sign(det, perm)
    if s != 2:
        return s
    return _power_test_slow(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                            ex, ey, ez, ew, det, perm)


@njit(cache=True, no_cpython_wrapper=True)
def power_test_filter(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                      ex, ey, ez, ew):
    """The floating-point filter of :func:`power_test` alone: +1 / -1 when it is certain, 2
    when the sign needs the exact stages (which the split insertion leaves to serial code)."""
    det, perm = _power_det(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw, ex, ey, ez, ew)
    return _power_sign(det, perm)


@njit(cache=True)
def insphere(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, ex, ey, ez):
    """Exact insphere test: +1 if ``e`` is strictly inside the sphere of positive ``(a,b,c,d)``."""
    return power_test(ax, ay, az, 0.0, bx, by, bz, 0.0, cx, cy, cz, 0.0, dx, dy, dz, 0.0,
                      ex, ey, ez, 0.0)


@njit(cache=True, no_cpython_wrapper=True)
def _orient_skip(k, ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, ex, ey, ez):
    """orient3d of the four points of ``(a, b, c, d, e)`` other than position ``k``, in order."""
    if k == 0:
        return orient3d(bx, by, bz, cx, cy, cz, dx, dy, dz, ex, ey, ez)
    if k == 1:
        return orient3d(ax, ay, az, cx, cy, cz, dx, dy, dz, ex, ey, ez)
    if k == 2:
        return orient3d(ax, ay, az, bx, by, bz, dx, dy, dz, ex, ey, ez)
    if k == 3:
        return orient3d(ax, ay, az, bx, by, bz, cx, cy, cz, ex, ey, ez)
    return orient3d(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz)


@njit(cache=True, no_cpython_wrapper=True)
def sos_perturbation(ax, ay, az, ia, bx, by, bz, ib, cx, cy, cz, ic, dx, dy, dz, id_,
                     ex, ey, ez, ie):
    """Sign of the perturbed power test when the unperturbed one is zero.

    ``P = P_0 + sum_k (-1)^k delta_k O_k``; the test is ``-sign(P)``, decided by the first
    non-zero ``O_k`` in decreasing order of the vertex indices.
    """
    bound = np.int64(2**62)
    for r in range(5):
        # position with the largest index below 'bound'
        k = -1
        best = np.int64(-(2**62))
        if best < ia < bound:
            k = 0
            best = ia
        if best < ib < bound:
            k = 1
            best = ib
        if best < ic < bound:
            k = 2
            best = ic
        if best < id_ < bound:
            k = 3
            best = id_
        if best < ie < bound:
            k = 4
            best = ie
        if k < 0:
            return 0
        bound = best
        o = _orient_skip(k, ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, ex, ey, ez)
        if o != 0:
            return o if k % 2 == 1 else -o
    return 0


@njit(cache=True)
def power_test_sos(ax, ay, az, aw, ia, bx, by, bz, bw, ib, cx, cy, cz, cw, ic,
                   dx, dy, dz, dw, id_, ex, ey, ez, ew, ie):
    """Perturbed power test: like :func:`power_test` but never zero for non-flat ``(a,b,c,d)``.

    ``ia .. ie`` are the (distinct) vertex indices that order the symbolic perturbation.
    """
    s = power_test(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                   ex, ey, ez, ew)
    if s != 0:
        return s
    return sos_perturbation(ax, ay, az, ia, bx, by, bz, ib, cx, cy, cz, ic, dx, dy, dz, id_,
                            ex, ey, ez, ie)


# --------------------------------------------------------------------------------------------
# The rare stages, compiled on first use
# --------------------------------------------------------------------------------------------
# The expansion stage decides only what the filter, the integer and double-double stages and
# the zero and box rules leave open: exact degeneracies (cospherical, coplanar) of coordinates
# that are not small dyadic numbers, or near-degeneracies beyond double-double precision.
# The box rules decide the triangulation's far vertices, the corners of a box around the image,
# which had made 17 to 25 power-test and 2 orient3d expansions per run (counted on 2026-12-24
# with an empty cache on the 2 mm head, the partition and the abdomen); after them the abdomen
# never reaches the stage, the 2 mm head 8 times and the partition 5 (symmetric configurations
# of far corners and voxel-grid seeds). Called directly, it would be compiled with every kernel
# that might reach it (about 2.5 s of CPU on a first run, issue 11). Compiled code reaches it
# instead through numba's object mode, which calls the plain-Python functions below: a process's
# first RATIONAL_CALLS calls are decided in exact rational arithmetic (nothing to compile), the
# later ones by the expansion kernels, which numba compiles (or loads from the cache) the first
# time a run needs them. Both are exact, so which one decides changes no result. A call through
# object mode costs about 1.7 us more than a direct call (measured: 2.5 against 0.7 us per
# orient3d expansion), paid only where the stage is reached. With NUMBA_DISABLE_JIT object mode
# is a plain block.


@njit(cache=True)
def orient3d_expansion(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """The exact stage of :func:`orient3d` alone: the sign by expansion arithmetic, in a
    workspace that grows until it is enough (:func:`orient3d_exact` gives the same sign)."""
    size = _WS_ORIENT
    while True:
        r = orient3d_exact_ws(np.empty(size, np.float64), ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz)
        if r != 2:
            return r
        size *= 16


@njit(cache=True)
def power_test_expansion(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                         ex, ey, ez, ew):
    """The exact stage of :func:`power_test` alone (as :func:`orient3d_expansion`)."""
    size = _WS_POWER
    while True:
        r = power_test_exact_ws(np.empty(size, np.float64), ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw,
                                dx, dy, dz, dw, ex, ey, ez, ew)
        if r != 2:
            return r
        size *= 16


#: The first calls of the exact stage in a process are decided in exact rational arithmetic
#: (:class:`fractions.Fraction` on the doubles, about 0.1 ms a call), which compiles nothing;
#: from then on by the compiled expansion kernels. Most runs reach the stage a few times or
#: never (8 times on the 2 mm head), so their first run does not compile its 18 kernels (about
#: 3.4 s of CPU, issue 11); a run that reaches it often compiles them once it has.
RATIONAL_CALLS = 64
_stage_calls = [0]  # exact-stage calls so far in this process


def _rational_first() -> bool:
    _stage_calls[0] += 1
    return _stage_calls[0] <= RATIONAL_CALLS


def _det3(m):
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def _sign(x) -> int:
    return (x > 0) - (x < 0)


def orient3d_rational(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz) -> int:
    """:func:`orient3d`'s sign in exact rational arithmetic (the doubles as fractions)."""
    a = [Fraction(ax), Fraction(ay), Fraction(az)]
    rows = [[Fraction(x) - a[k] for k, x in enumerate(p)] for p in ((bx, by, bz), (cx, cy, cz), (dx, dy, dz))]
    return _sign(_det3(rows))


def power_test_rational(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw, ex, ey, ez, ew) -> int:
    """:func:`power_test`'s unperturbed sign in exact rational arithmetic: ``-sign`` of the 4 x 4
    determinant with rows ``(p - e, |p - e|^2 - (w_p - w_e))`` (module docstring)."""
    e = [Fraction(ex), Fraction(ey), Fraction(ez)]
    we = Fraction(ew)
    rows = []
    for x, y, z, w in ((ax, ay, az, aw), (bx, by, bz, bw), (cx, cy, cz, cw), (dx, dy, dz, dw)):
        d = [Fraction(x) - e[0], Fraction(y) - e[1], Fraction(z) - e[2]]
        rows.append(d + [d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - (Fraction(w) - we)])
    det = Fraction(0)
    for col in range(4):  # expansion along the last column
        minor = [[r[k] for k in range(3)] for i, r in enumerate(rows) if i != col]
        det += (-1) ** (col + 3) * rows[col][3] * _det3(minor)
    return -_sign(det)


def _orient3d_expansion_call(*coordinates):
    c = [float(x) for x in coordinates]
    return orient3d_rational(*c) if _rational_first() else int(orient3d_expansion(*c))


def _power_test_expansion_call(*coordinates):
    c = [float(x) for x in coordinates]
    return power_test_rational(*c) if _rational_first() else int(power_test_expansion(*c))
