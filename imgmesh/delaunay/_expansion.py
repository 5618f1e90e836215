"""Error-free transformations, floating-point expansions and double-double arithmetic.

Building blocks of the exact predicates in :mod:`imgmesh.delaunay._predicates`, written from the
descriptions in J. R. Shewchuk, *Adaptive Precision Floating-Point Arithmetic and Fast Robust
Geometric Predicates* (1997): Two-Sum, Dekker's Split and Two-Product, Fast-Expansion-Sum and
Scale-Expansion with zero elimination; and double-double sums and products with the error bounds
stated in their docstrings (``u = 2**-53``).  Nothing here may be compiled with fast-math: every
algorithm relies on IEEE round-to-nearest double arithmetic.

None of these kernels is inlined at numba-IR level (``inline="always"``): numba would type and
lower the body again at every call site (a cold start spent about 7 s of CPU compiling the
double-double stage alone that way); LLVM inlines the small ones in the machine code anyway, with
the same IEEE operations, so the results are the same.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_SPLITTER = 134217729.0  # 2**27 + 1


# --------------------------------------------------------------------------------------------
# Error-free transformations and expansion arithmetic (Shewchuk 1997, sections 2.4-2.8)
# --------------------------------------------------------------------------------------------
@njit(cache=True, no_cpython_wrapper=True)
def two_sum(a, b):
    x = a + b
    bv = x - a
    av = x - bv
    return x, (a - av) + (b - bv)


@njit(cache=True)
def split(a):
    c = _SPLITTER * a
    hi = c - (c - a)
    return hi, a - hi


@njit(cache=True, no_cpython_wrapper=True)
def two_product(a, b):
    x = a * b
    ahi, alo = split(a)
    bhi, blo = split(b)
    err = x - ahi * bhi
    err = err - alo * bhi
    err = err - ahi * blo
    return x, alo * blo - err


@njit(cache=True, no_cpython_wrapper=True)
def dd_add(xh, xl, yh, yl):
    """Double-double sum.  Inputs normalized (``|xl| <= u |xh|``); the result is normalized and
    its absolute error is at most ``3 u^2 (|x| + |y|)`` (u = 2**-53)."""
    s, e = two_sum(xh, yh)
    e = e + (xl + yl)
    return two_sum(s, e)


@njit(cache=True, no_cpython_wrapper=True)
def dd_mul(xh, xl, yh, yl):
    """Double-double product.  Inputs normalized; the result is normalized and its absolute
    error is at most ``8 u^2 |x| |y|`` (dropped ``xl*yl``, three roundings in the cross terms)."""
    p, e = two_product(xh, yh)
    e = e + (xh * yl + xl * yh)
    return two_sum(p, e)


@njit(cache=True, no_cpython_wrapper=True)
def dd_minor2(ah, al, bh, bl, ch, cl, dh, dl):
    """``a * d - b * c`` in double-double."""
    ph, pl = dd_mul(ah, al, dh, dl)
    qh, ql = dd_mul(bh, bl, ch, cl)
    return dd_add(ph, pl, -qh, -ql)


@njit(cache=True, no_cpython_wrapper=True)
def dd_minor3(x0h, x0l, x1h, x1l, x2h, x2l, m12h, m12l, m02h, m02l, m01h, m01l):
    """``x0 * m12 - x1 * m02 + x2 * m01`` in double-double."""
    ah, al = dd_mul(x0h, x0l, m12h, m12l)
    bh, bl = dd_mul(x1h, x1l, m02h, m02l)
    ch, cl = dd_mul(x2h, x2l, m01h, m01l)
    sh, sl = dd_add(ah, al, -bh, -bl)
    return dd_add(sh, sl, ch, cl)


@njit(cache=True, no_cpython_wrapper=True)
def dd_lift(xh, xl, yh, yl, zh, zl, wh, wl):
    """``x^2 + y^2 + z^2 - w`` in double-double."""
    ah, al = dd_mul(xh, xl, xh, xl)
    bh, bl = dd_mul(yh, yl, yh, yl)
    ch, cl = dd_mul(zh, zl, zh, zl)
    sh, sl = dd_add(ah, al, bh, bl)
    sh, sl = dd_add(sh, sl, ch, cl)
    return dd_add(sh, sl, -wh, -wl)


@njit(cache=True, no_cpython_wrapper=True)
def two_diff(a, b):
    x = a - b
    bv = a - x
    av = x + bv
    return x, (a - av) + (bv - b)


@njit(cache=True, no_cpython_wrapper=True)
def diff_expansion(a, b):
    """Exact ``a - b`` as a zero-eliminated expansion (increasing magnitude)."""
    x = a - b
    bv = a - x
    av = x + bv
    y = (a - av) + (bv - b)
    if y != 0.0:
        out = np.empty(2, np.float64)
        out[0] = y
        out[1] = x
        return out
    out = np.empty(1, np.float64)
    out[0] = x
    return out


@njit(cache=True, no_cpython_wrapper=True)
def exp_sum(e, f):
    """Exact ``e + f`` of two nonoverlapping expansions (Fast-Expansion-Sum, zero elimination)."""
    ne = e.shape[0]
    nf = f.shape[0]
    h = np.empty(ne + nf, np.float64)
    i = 0
    j = 0
    # Take the components in order of increasing magnitude (a merge).
    if j >= nf or (i < ne and abs(e[i]) <= abs(f[j])):
        q = e[i]
        i += 1
    else:
        q = f[j]
        j += 1
    n = 0
    while i < ne or j < nf:
        if j >= nf or (i < ne and abs(e[i]) <= abs(f[j])):
            g = e[i]
            i += 1
        else:
            g = f[j]
            j += 1
        q, err = two_sum(q, g)
        if err != 0.0:
            h[n] = err
            n += 1
    if q != 0.0 or n == 0:
        h[n] = q
        n += 1
    return h[:n]


@njit(cache=True, no_cpython_wrapper=True)
def exp_scale(e, b):
    """Exact ``e * b`` for an expansion ``e`` and a double ``b`` (Scale-Expansion, zero elim.)."""
    ne = e.shape[0]
    h = np.empty(2 * ne, np.float64)
    n = 0
    q, low = two_product(e[0], b)
    if low != 0.0:
        h[n] = low
        n += 1
    for i in range(1, ne):
        hi, lo = two_product(e[i], b)
        q, err = two_sum(q, lo)
        if err != 0.0:
            h[n] = err
            n += 1
        q, err = two_sum(hi, q)
        if err != 0.0:
            h[n] = err
            n += 1
    if q != 0.0 or n == 0:
        h[n] = q
        n += 1
    return h[:n]


@njit(cache=True, no_cpython_wrapper=True)
def exp_mul(e, f):
    """Exact product of two expansions: sum of ``e * f_j`` over the components of ``f``."""
    acc = exp_scale(e, f[0])
    for j in range(1, f.shape[0]):
        acc = exp_sum(acc, exp_scale(e, f[j]))
    return acc


@njit(cache=True, no_cpython_wrapper=True)
def exp_neg(e):
    return -e


@njit(cache=True, no_cpython_wrapper=True)
def exp_sign(e):
    top = e[e.shape[0] - 1]
    if top > 0.0:
        return 1
    if top < 0.0:
        return -1
    return 0


@njit(cache=True, no_cpython_wrapper=True)
def exp_minor2(a, b, c, d):
    """Exact ``a * d - b * c`` for expansions."""
    return exp_sum(exp_mul(a, d), exp_neg(exp_mul(b, c)))


@njit(cache=True, no_cpython_wrapper=True)
def exp_minor3(x0, x1, x2, m12, m02, m01):
    """Exact ``x0 * m12 - x1 * m02 + x2 * m01``."""
    s = exp_sum(exp_mul(x0, m12), exp_neg(exp_mul(x1, m02)))
    return exp_sum(s, exp_mul(x2, m01))


# --------------------------------------------------------------------------------------------
# The same expansion algorithms on one preallocated workspace (no allocation per operation).
# An expansion is a (start, length) slice of ``ws``; each operation writes its result at
# ``top`` and returns ``(start, length, new_top)``, or length -1 when ``ws`` is too small.
# --------------------------------------------------------------------------------------------
@njit(cache=True, no_cpython_wrapper=True)
def w_diff(ws, top, a, b):
    if top + 2 > ws.shape[0]:
        return top, -1, top
    x, y = two_diff(a, b)
    if y != 0.0:
        ws[top] = y
        ws[top + 1] = x
        return top, 2, top + 2
    ws[top] = x
    return top, 1, top + 1


@njit(cache=True, no_cpython_wrapper=True)
def w_sum(ws, eo, ne, fo, nf, top):
    """Fast-Expansion-Sum with zero elimination of ``ws[eo:eo+ne]`` and ``ws[fo:fo+nf]``."""
    if ne < 0 or nf < 0 or top + ne + nf > ws.shape[0]:
        return top, -1, top
    i = 0
    j = 0
    if abs(ws[eo]) <= abs(ws[fo]):
        q = ws[eo]
        i = 1
    else:
        q = ws[fo]
        j = 1
    n = 0
    while i < ne or j < nf:
        if j >= nf or (i < ne and abs(ws[eo + i]) <= abs(ws[fo + j])):
            g = ws[eo + i]
            i += 1
        else:
            g = ws[fo + j]
            j += 1
        q, err = two_sum(q, g)
        if err != 0.0:
            ws[top + n] = err
            n += 1
    if q != 0.0 or n == 0:
        ws[top + n] = q
        n += 1
    return top, n, top + n


@njit(cache=True, no_cpython_wrapper=True)
def w_scale(ws, eo, ne, b, top):
    """Scale-Expansion with zero elimination of ``ws[eo:eo+ne]`` by ``b``."""
    if ne < 0 or top + 2 * ne > ws.shape[0]:
        return top, -1, top
    n = 0
    q, low = two_product(ws[eo], b)
    if low != 0.0:
        ws[top + n] = low
        n += 1
    for i in range(1, ne):
        hi, lo = two_product(ws[eo + i], b)
        q, err = two_sum(q, lo)
        if err != 0.0:
            ws[top + n] = err
            n += 1
        q, err = two_sum(hi, q)
        if err != 0.0:
            ws[top + n] = err
            n += 1
    if q != 0.0 or n == 0:
        ws[top + n] = q
        n += 1
    return top, n, top + n


@njit(cache=True, no_cpython_wrapper=True)
def w_mul(ws, eo, ne, fo, nf, top):
    """Product of two expansions (sum of ``e * f_j``); uses ``ws`` beyond the result as
    scratch."""
    # acc <= 2 ne nf, scaled <= 2 ne, their sum <= 2 ne nf + 2 ne
    if ne < 0 or nf < 0 or top + 4 * ne * nf + 4 * ne + 8 > ws.shape[0]:
        return top, -1, top
    ao, na, t = w_scale(ws, eo, ne, ws[fo], top)
    for j in range(1, nf):
        so, ns, t2 = w_scale(ws, eo, ne, ws[fo + j], ao + na)
        ro, nr, t3 = w_sum(ws, ao, na, so, ns, t2)
        if ns < 0 or nr < 0:
            return top, -1, top
        for k in range(nr):
            ws[ao + k] = ws[ro + k]
        na = nr
    return ao, na, ao + na


@njit(cache=True, no_cpython_wrapper=True)
def w_neg(ws, o, n):
    for i in range(o, o + n):
        ws[i] = -ws[i]


@njit(cache=True, no_cpython_wrapper=True)
def w_minor2(ws, ao, na, bo, nb, co, nc, do, nd, top):
    """``a * d - b * c``."""
    po, npp, t = w_mul(ws, ao, na, do, nd, top)
    qo, nq, t = w_mul(ws, bo, nb, co, nc, t)
    if npp < 0 or nq < 0:
        return top, -1, top
    w_neg(ws, qo, nq)
    return w_sum(ws, po, npp, qo, nq, t)


@njit(cache=True, no_cpython_wrapper=True)
def w_minor3(ws, x0o, n0, x1o, n1, x2o, n2, m12o, m12n, m02o, m02n, m01o, m01n, top):
    """``x0 * m12 - x1 * m02 + x2 * m01``."""
    ao, na, t = w_mul(ws, x0o, n0, m12o, m12n, top)
    bo, nb, t = w_mul(ws, x1o, n1, m02o, m02n, t)
    co, nc, t = w_mul(ws, x2o, n2, m01o, m01n, t)
    if na < 0 or nb < 0 or nc < 0:
        return top, -1, top
    w_neg(ws, bo, nb)
    so, ns, t = w_sum(ws, ao, na, bo, nb, t)
    return w_sum(ws, so, ns, co, nc, t)


@njit(cache=True, no_cpython_wrapper=True)
def w_lift(ws, xo, nx, yo, ny, zo, nz, wo, nw, top):
    """``x^2 + y^2 + z^2 - w``."""
    ao, na, t = w_mul(ws, xo, nx, xo, nx, top)
    bo, nb, t = w_mul(ws, yo, ny, yo, ny, t)
    co, nc, t = w_mul(ws, zo, nz, zo, nz, t)
    so, ns, t = w_sum(ws, ao, na, bo, nb, t)
    so, ns, t = w_sum(ws, so, ns, co, nc, t)
    if ns < 0 or nw < 0:
        return top, -1, top
    w_neg(ws, wo, nw)
    ro, nr, t = w_sum(ws, so, ns, wo, nw, t)
    w_neg(ws, wo, nw)
    return ro, nr, t
