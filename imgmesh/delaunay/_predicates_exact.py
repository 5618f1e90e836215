"""Exact stages of the predicates: expansion arithmetic on all inputs (no filter).

``*_ws`` variants work in one preallocated workspace and return 2 when it is too small; the
plain variants allocate as they go and always finish.  Conventions as in
:mod:`imgmesh.delaunay._predicates`.  The predicates call only the ``*_ws`` variants (with a
larger workspace when one is too small), so a run compiles neither the plain variants nor the
allocating expansion kernels they use; those stay as an independent exact reference.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._expansion import (
    diff_expansion,
    exp_minor2,
    exp_minor3,
    exp_mul,
    exp_neg,
    exp_sign,
    exp_sum,
    w_diff,
    w_lift,
    w_minor2,
    w_minor3,
    w_mul,
    w_neg,
    w_sum,
)


@njit(cache=True)
def orient3d_exact(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """Sign of ``det[b - a, c - a, d - a]`` by expansion arithmetic only (no filter)."""
    ux = diff_expansion(bx, ax)
    uy = diff_expansion(by, ay)
    uz = diff_expansion(bz, az)
    vx = diff_expansion(cx, ax)
    vy = diff_expansion(cy, ay)
    vz = diff_expansion(cz, az)
    wx = diff_expansion(dx, ax)
    wy = diff_expansion(dy, ay)
    wz = diff_expansion(dz, az)
    m_yz = exp_minor2(vy, vz, wy, wz)  # vy*wz - vz*wy
    m_xz = exp_minor2(vx, vz, wx, wz)  # vx*wz - vz*wx
    m_xy = exp_minor2(vx, vy, wx, wy)  # vx*wy - vy*wx
    return exp_sign(exp_minor3(ux, uy, uz, m_yz, m_xz, m_xy))


@njit(cache=True)
def power_test_exact(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                     ex, ey, ez, ew):
    """Unperturbed power test by expansion arithmetic only (no filter); see module docstring."""
    xa = diff_expansion(ax, ex)
    ya = diff_expansion(ay, ey)
    za = diff_expansion(az, ez)
    xb = diff_expansion(bx, ex)
    yb = diff_expansion(by, ey)
    zb = diff_expansion(bz, ez)
    xc = diff_expansion(cx, ex)
    yc = diff_expansion(cy, ey)
    zc = diff_expansion(cz, ez)
    xd = diff_expansion(dx, ex)
    yd = diff_expansion(dy, ey)
    zd = diff_expansion(dz, ez)
    la = exp_sum(
        exp_sum(exp_sum(exp_mul(xa, xa), exp_mul(ya, ya)), exp_mul(za, za)),
        exp_neg(diff_expansion(aw, ew)),
    )
    lb = exp_sum(
        exp_sum(exp_sum(exp_mul(xb, xb), exp_mul(yb, yb)), exp_mul(zb, zb)),
        exp_neg(diff_expansion(bw, ew)),
    )
    lc = exp_sum(
        exp_sum(exp_sum(exp_mul(xc, xc), exp_mul(yc, yc)), exp_mul(zc, zc)),
        exp_neg(diff_expansion(cw, ew)),
    )
    ld = exp_sum(
        exp_sum(exp_sum(exp_mul(xd, xd), exp_mul(yd, yd)), exp_mul(zd, zd)),
        exp_neg(diff_expansion(dw, ew)),
    )
    ab = exp_minor2(ya, za, yb, zb)
    ac = exp_minor2(ya, za, yc, zc)
    ad = exp_minor2(ya, za, yd, zd)
    bc = exp_minor2(yb, zb, yc, zc)
    bd = exp_minor2(yb, zb, yd, zd)
    cd = exp_minor2(yc, zc, yd, zd)
    m_bcd = exp_minor3(xb, xc, xd, cd, bd, bc)
    m_acd = exp_minor3(xa, xc, xd, cd, ad, ac)
    m_abd = exp_minor3(xa, xb, xd, bd, ad, ab)
    m_abc = exp_minor3(xa, xb, xc, bc, ac, ab)
    # P = lb*M(acd) + ld*M(abc) - la*M(bcd) - lc*M(abd); the test is -sign(P).
    pos = exp_sum(exp_mul(lb, m_acd), exp_mul(ld, m_abc))
    neg = exp_sum(exp_mul(la, m_bcd), exp_mul(lc, m_abd))
    return -exp_sign(exp_sum(pos, exp_neg(neg)))


@njit(cache=True, no_cpython_wrapper=True)
def orient2d_exact_ws(ws, ax, ay, bx, by, cx, cy):
    """Sign of ``det[b - a, c - a]`` in the plane by expansions in ``ws``; 2 if ``ws`` is too
    small."""
    t = np.int64(0)
    uxo, uxn, t = w_diff(ws, t, bx, ax)
    uyo, uyn, t = w_diff(ws, t, by, ay)
    vxo, vxn, t = w_diff(ws, t, cx, ax)
    vyo, vyn, t = w_diff(ws, t, cy, ay)
    ro, rn, t = w_minor2(ws, uxo, uxn, uyo, uyn, vxo, vxn, vyo, vyn, t)  # ux*vy - uy*vx
    if rn < 0:
        return 2
    top = ws[ro + rn - 1]
    return 1 if top > 0.0 else (-1 if top < 0.0 else 0)


@njit(cache=True, no_cpython_wrapper=True)
def orient3d_exact_ws(ws, ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):
    """orient3d by expansions in the workspace ``ws``; 2 if ``ws`` is too small."""
    t = np.int64(0)  # not the literal 0: one compilation of the w_* kernels
    uxo, uxn, t = w_diff(ws, t, bx, ax)
    uyo, uyn, t = w_diff(ws, t, by, ay)
    uzo, uzn, t = w_diff(ws, t, bz, az)
    vxo, vxn, t = w_diff(ws, t, cx, ax)
    vyo, vyn, t = w_diff(ws, t, cy, ay)
    vzo, vzn, t = w_diff(ws, t, cz, az)
    wxo, wxn, t = w_diff(ws, t, dx, ax)
    wyo, wyn, t = w_diff(ws, t, dy, ay)
    wzo, wzn, t = w_diff(ws, t, dz, az)
    m1o, m1n, t = w_minor2(ws, vyo, vyn, vzo, vzn, wyo, wyn, wzo, wzn, t)
    m2o, m2n, t = w_minor2(ws, vxo, vxn, vzo, vzn, wxo, wxn, wzo, wzn, t)
    m3o, m3n, t = w_minor2(ws, vxo, vxn, vyo, vyn, wxo, wxn, wyo, wyn, t)
    ro, rn, t = w_minor3(ws, uxo, uxn, uyo, uyn, uzo, uzn, m1o, m1n, m2o, m2n, m3o, m3n, t)
    if rn < 0:
        return 2
    top = ws[ro + rn - 1]
    return 1 if top > 0.0 else (-1 if top < 0.0 else 0)


@njit(cache=True, no_cpython_wrapper=True)
def power_test_exact_ws(ws, ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw,
                   ex, ey, ez, ew):
    """Unperturbed power test by expansions in the workspace ``ws``; 2 if ``ws`` is too
    small."""
    t = np.int64(0)  # not the literal 0: one compilation of the w_* kernels
    xao, xan, t = w_diff(ws, t, ax, ex)
    yao, yan, t = w_diff(ws, t, ay, ey)
    zao, zan, t = w_diff(ws, t, az, ez)
    xbo, xbn, t = w_diff(ws, t, bx, ex)
    ybo, ybn, t = w_diff(ws, t, by, ey)
    zbo, zbn, t = w_diff(ws, t, bz, ez)
    xco, xcn, t = w_diff(ws, t, cx, ex)
    yco, ycn, t = w_diff(ws, t, cy, ey)
    zco, zcn, t = w_diff(ws, t, cz, ez)
    xdo, xdn, t = w_diff(ws, t, dx, ex)
    ydo, ydn, t = w_diff(ws, t, dy, ey)
    zdo, zdn, t = w_diff(ws, t, dz, ez)
    wao, wan, t = w_diff(ws, t, aw, ew)
    wbo, wbn, t = w_diff(ws, t, bw, ew)
    wco, wcn, t = w_diff(ws, t, cw, ew)
    wdo, wdn, t = w_diff(ws, t, dw, ew)
    lao, lan, t = w_lift(ws, xao, xan, yao, yan, zao, zan, wao, wan, t)
    lbo, lbn, t = w_lift(ws, xbo, xbn, ybo, ybn, zbo, zbn, wbo, wbn, t)
    lco, lcn, t = w_lift(ws, xco, xcn, yco, ycn, zco, zcn, wco, wcn, t)
    ldo, ldn, t = w_lift(ws, xdo, xdn, ydo, ydn, zdo, zdn, wdo, wdn, t)
    abo, abn, t = w_minor2(ws, yao, yan, zao, zan, ybo, ybn, zbo, zbn, t)
    aco, acn, t = w_minor2(ws, yao, yan, zao, zan, yco, ycn, zco, zcn, t)
    ado, adn, t = w_minor2(ws, yao, yan, zao, zan, ydo, ydn, zdo, zdn, t)
    bco, bcn, t = w_minor2(ws, ybo, ybn, zbo, zbn, yco, ycn, zco, zcn, t)
    bdo, bdn, t = w_minor2(ws, ybo, ybn, zbo, zbn, ydo, ydn, zdo, zdn, t)
    cdo, cdn, t = w_minor2(ws, yco, ycn, zco, zcn, ydo, ydn, zdo, zdn, t)
    m1o, m1n, t = w_minor3(ws, xbo, xbn, xco, xcn, xdo, xdn, cdo, cdn, bdo, bdn, bco, bcn, t)
    m2o, m2n, t = w_minor3(ws, xao, xan, xco, xcn, xdo, xdn, cdo, cdn, ado, adn, aco, acn, t)
    m3o, m3n, t = w_minor3(ws, xao, xan, xbo, xbn, xdo, xdn, bdo, bdn, ado, adn, abo, abn, t)
    m4o, m4n, t = w_minor3(ws, xao, xan, xbo, xbn, xco, xcn, bco, bcn, aco, acn, abo, abn, t)
    if lan < 0 or lbn < 0 or lcn < 0 or ldn < 0 or m1n < 0 or m2n < 0 or m3n < 0 or m4n < 0:
        return 2
    # P = lb*M(acd) + ld*M(abc) - la*M(bcd) - lc*M(abd); the test is -sign(P).
    p1o, p1n, t = w_mul(ws, lbo, lbn, m2o, m2n, t)
    p2o, p2n, t = w_mul(ws, ldo, ldn, m4o, m4n, t)
    n1o, n1n, t = w_mul(ws, lao, lan, m1o, m1n, t)
    n2o, n2n, t = w_mul(ws, lco, lcn, m3o, m3n, t)
    if p1n < 0 or p2n < 0 or n1n < 0 or n2n < 0:
        return 2
    po, pn, t = w_sum(ws, p1o, p1n, p2o, p2n, t)
    no, nn, t = w_sum(ws, n1o, n1n, n2o, n2n, t)
    if pn < 0 or nn < 0:
        return 2
    w_neg(ws, no, nn)
    ro, rn, t = w_sum(ws, po, pn, no, nn, t)
    if rn < 0:
        return 2
    top = ws[ro + rn - 1]
    return -1 if top > 0.0 else (1 if top < 0.0 else 0)
