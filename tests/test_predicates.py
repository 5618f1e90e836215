"""Exact predicates against plain-Python Fraction references."""
from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from imgmesh.delaunay._predicates import (
    COORDINATE_MIN,
    WEIGHT_MIN,
    insphere,
    orient2d_exact,
    orient3d,
    orient3d_exact,
    power_test,
    power_test_exact,
    power_test_sos,
)


def _sign(x) -> int:
    return (x > 0) - (x < 0)


def ref_orient3d(a, b, c, d) -> int:
    a, b, c, d = ([Fraction(float(x)) for x in p] for p in (a, b, c, d))
    u = [b[i] - a[i] for i in range(3)]
    v = [c[i] - a[i] for i in range(3)]
    w = [d[i] - a[i] for i in range(3)]
    det = (u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
           + u[2] * (v[0] * w[1] - v[1] * w[0]))
    return _sign(det)


def _det(m):
    """Exact determinant of a small Fraction matrix by fraction-exact elimination."""
    m = [row[:] for row in m]
    n = len(m)
    det = Fraction(1)
    for c in range(n):
        piv = next((r for r in range(c, n) if m[r][c] != 0), None)
        if piv is None:
            return Fraction(0)
        if piv != c:
            m[c], m[piv] = m[piv], m[c]
            det = -det
        det *= m[c][c]
        for r in range(c + 1, n):
            f = m[r][c] / m[c][c]
            for k in range(c, n):
                m[r][k] -= f * m[c][k]
    return det


def ref_lifted_det(pts, wts) -> Fraction:
    """The 5x5 determinant with rows (x, y, z, x^2+y^2+z^2-w, 1)."""
    rows = []
    for p, w in zip(pts, wts):
        x, y, z = (Fraction(float(c)) for c in p)
        rows.append([x, y, z, x * x + y * y + z * z - Fraction(float(w)), Fraction(1)])
    return _det(rows)


def ref_power(pts, wts) -> int:
    """+1 when point 4 is inside the orthosphere of positively oriented points 0..3."""
    return -_sign(ref_lifted_det(pts, wts)) * ref_orient3d(*pts[:4])


def ref_power_sos(pts, wts, ids) -> int:
    """Perturbed test: lifted coordinate of vertex i raised by delta_i, delta_i >> delta_j for
    i > j.  Expanding P along the lifted column gives P = P0 + sum_k delta_k C_k; the sign is
    read from the dominant non-zero term."""
    o = ref_orient3d(*pts[:4])
    p0 = ref_lifted_det(pts, wts)
    if p0 != 0:
        return -_sign(p0) * o
    for k in sorted(range(5), key=lambda i: -ids[i]):
        # C_k = d P / d h_k, computed independently as a difference of two determinants
        w2 = list(wts)
        w2[k] = float(w2[k]) - 1.0  # raising h_k by 1 = lowering w_k by 1
        c = ref_lifted_det(pts, w2) - p0
        if c != 0:
            return -_sign(c) * o
    return 0


def _args(pts, wts):
    out = []
    for p, w in zip(pts, wts):
        out += [float(p[0]), float(p[1]), float(p[2]), float(w)]
    return out


def _point_sets(rng, n):
    for it in range(n):
        kind = it % 4
        if kind == 0:
            yield rng.random((5, 3)), rng.random(5) * 0.1
        elif kind == 1:
            yield rng.integers(-2, 3, (5, 3)).astype(float), np.zeros(5)
        elif kind == 2:
            pts = rng.integers(-2, 3, (5, 3)) * 0.1 + rng.integers(-1, 2, (5, 3)) * 2.0**-50
            yield pts, rng.integers(0, 2, 5) * 0.01
        else:
            # nearly cospherical: points on the unit sphere, rounded
            v = rng.normal(size=(5, 3))
            yield v / np.linalg.norm(v, axis=1)[:, None], np.zeros(5)


def test_orient3d_against_fractions():
    rng = np.random.default_rng(0)
    for pts, _ in _point_sets(rng, 800):
        ref = ref_orient3d(*pts[:4])
        assert orient3d(*pts[:4].ravel()) == ref
        assert orient3d_exact(*pts[:4].ravel()) == ref


def test_orient3d_convention():
    def o(*c):
        return orient3d(*[float(x) for x in c])

    assert o(0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1) == 1
    assert o(0, 0, 0, 0, 1, 0, 1, 0, 0, 0, 0, 1) == -1
    assert o(0, 0, 0, 1, 0, 0, 2, 0, 0, 0, 0, 1) == 0


def test_orient3d_tiny_perturbation():
    # the classic failure of naive evaluation: four nearly coplanar points
    base = np.array([[0.5, 0.5, 0.5], [12.0, 12.0, 12.0], [24.0, 24.0, 24.0], [1.0, 2.0, 3.0]])
    for k in range(60):
        pts = base.copy()
        pts[0, 0] += k * 2.0**-52
        assert orient3d(*pts.ravel()) == ref_orient3d(*pts)


def test_orient2d():
    rng = np.random.default_rng(1)
    for _ in range(300):
        p = rng.integers(-3, 4, (3, 2)) * 0.1
        a, b, c = ([Fraction(float(x)) for x in q] for q in p)
        ref = _sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        assert orient2d_exact(*p.ravel()) == ref


def test_power_against_fractions():
    rng = np.random.default_rng(2)
    for pts, wts in _point_sets(rng, 600):
        o = ref_orient3d(*pts[:4])
        if o <= 0:
            continue
        ref = ref_power(pts, wts)
        assert power_test(*_args(pts, wts)) == ref
        assert power_test_exact(*_args(pts, wts)) == ref


def test_insphere_convention():
    t = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    assert insphere(*t, 0.25, 0.25, 0.25) == 1
    assert insphere(*t, 2.0, 2.0, 2.0) == -1
    assert insphere(*t, 1.0, 1.0, 0.0) == 0  # cube corner: cospherical


def test_power_sos_lattice_cube():
    """All 8 cube corners are cospherical: the perturbed test is never zero and matches the
    independent reference."""
    corners = [np.array(c, dtype=float) for c in itertools.product((0, 1), repeat=3)]
    ids = list(range(8))
    n = 0
    for combo in itertools.permutations(range(8), 5):
        pts = [corners[i] for i in combo]
        if ref_orient3d(*pts[:4]) <= 0:
            continue
        wts = [0.0] * 5
        idv = [ids[i] for i in combo]
        s = power_test_sos(*_sos_args(pts, wts, idv))
        assert s != 0
        assert s == ref_power_sos(pts, wts, idv)
        n += 1
        if n > 400:
            break
    assert n > 100


def _sos_args(pts, wts, ids):
    out = []
    for p, w, i in zip(pts, wts, ids):
        out += [float(p[0]), float(p[1]), float(p[2]), float(w), int(i)]
    return out


def test_power_sos_even_permutation_invariant():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(400):
        pts = rng.integers(0, 2, (5, 3)).astype(float)
        wts = rng.integers(0, 2, 5).astype(float) * 0.0
        ids = rng.permutation(10)[:5]
        if ref_orient3d(*pts[:4]) <= 0:
            continue
        s = power_test_sos(*_sos_args(pts, wts, ids))
        perm = [1, 0, 3, 2, 4]  # even permutation of the tet keeps its orientation
        s2 = power_test_sos(*_sos_args(pts[perm], wts[perm], ids[perm]))
        assert s == s2 != 0
        checked += 1
    assert checked > 20


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(-2, 2), st.integers(-2, 2), st.integers(-2, 2)),
                min_size=5, max_size=5, unique=True),
       st.lists(st.integers(0, 3), min_size=5, max_size=5),
       st.permutations(range(5)))
def test_power_sos_hypothesis(points, weights, ids):
    pts = [np.array(p, dtype=float) for p in points]
    if ref_orient3d(*pts[:4]) <= 0:
        pts[0], pts[1] = pts[1], pts[0]
        weights[0], weights[1] = weights[1], weights[0]
    if ref_orient3d(*pts[:4]) <= 0:
        return
    wts = [float(w) for w in weights]
    s = power_test_sos(*_sos_args(pts, wts, ids))
    assert s == ref_power_sos(pts, wts, ids)
    assert s != 0


@pytest.mark.parametrize("scale", [1.0, 0.1, 1e-3, 1e5])
def test_power_near_degenerate_scaled(scale):
    rng = np.random.default_rng(4)
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], dtype=float)
    for _ in range(100):
        pts = base * scale + rng.integers(-2, 3, (5, 3)) * scale * 2.0**-48
        wts = np.zeros(5)
        if ref_orient3d(*pts[:4]) <= 0:
            continue
        assert power_test(*_args(pts, wts)) == ref_power(pts, wts)


def test_double_double_stage_on_sphere_points():
    """The double-double stage decides rounded cospherical points; when it decides, it is
    right (checked against fractions), and it defers on exact ties."""
    from imgmesh.delaunay._predicates import _power_test_dd

    rng = np.random.default_rng(5)
    decided = 0
    for it in range(400):
        v = rng.normal(size=(5, 3))
        pts = v / np.linalg.norm(v, axis=1)[:, None] * (10.0 ** rng.integers(-3, 4))
        wts = np.zeros(5) if it % 2 else rng.normal(size=5) * 1e-17
        if ref_orient3d(*pts[:4]) <= 0:
            pts[[0, 1]] = pts[[1, 0]]
            wts[[0, 1]] = wts[[1, 0]]
        args = _args(pts, wts)
        perm = 1.0 + float(np.abs(pts).max()) ** 5 * 200.0
        s = _power_test_dd(*args, perm)
        ref = ref_power(pts, wts)
        if s != 2:
            decided += 1
            assert s == ref
        assert power_test(*args) == ref
    assert decided > 300
    cube = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], dtype=float) * 0.1
    # exactly cospherical binary fractions: certified zero by the quantum argument
    assert ref_power(cube, np.zeros(5)) == 0
    assert _power_test_dd(*_args(cube * 5.0, np.zeros(5)), 1.0) == 0
    odd = cube * 0.8 - 120.3  # exact ties, but differences too fine-grained to certify
    assert _power_test_dd(*_args(odd, np.zeros(5)), 1e8) in (2, ref_power(odd, np.zeros(5)))


# ------------------------------------------------------------- zero rules, stage compiled late
_any_coordinate = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, allow_subnormal=False)


def _in_exact_range(values, smallest=COORDINATE_MIN):
    """``values`` as the triangulation takes them: magnitudes below ``smallest`` become 0 (the
    predicates are exact from COORDINATE_MIN up, WEIGHT_MIN for weights; see their module)."""
    values = np.asarray(values, dtype=np.float64)
    return np.where(np.abs(values) < smallest, 0.0, values)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_any_coordinate, _any_coordinate, _any_coordinate), min_size=4, max_size=4), st.integers(0, 2),
       st.sampled_from(["plane", "pair", "none"]), st.integers(0, 3), st.integers(0, 3))
def test_orient3d_zero_rules_against_fractions(points, axis, kind, i, j):
    """Four points sharing one coordinate exactly (an axis-aligned plane), or two points equal,
    give 0 (the zero rules before the double-double stage); anything else the exact sign."""
    pts = [list(_in_exact_range(p)) for p in points]
    if kind == "plane":
        for p in pts:
            p[axis] = pts[0][axis]
    elif kind == "pair" and i != j:
        pts[j] = list(pts[i])
    a, b, c, d = pts
    assert orient3d(*a, *b, *c, *d) == ref_orient3d(a, b, c, d)


@pytest.mark.parametrize("rational_calls", [10**9, 0])
def test_expansion_stage_through_object_mode_against_fractions(monkeypatch, rational_calls):
    """Inputs that only the exact stage decides (non-dyadic, cospherical or coplanar to the
    last bit, not caught by the zero rules): compiled code reaches it through object mode, and
    it decides them exactly, in rational arithmetic (a process's first calls) and by the
    compiled expansion kernels (later ones)."""
    from imgmesh.delaunay import _predicates as P

    monkeypatch.setattr(P, "RATIONAL_CALLS", rational_calls)
    before = P._stage_calls[0]
    assert orient3d(0.0, 0.0, 0.0, 0.3, 0.1, 0.7, 0.6, 0.2, 1.4, 0.1, 0.5, 0.2) == ref_orient3d(
        (0.0, 0.0, 0.0), (0.3, 0.1, 0.7), (0.6, 0.2, 1.4), (0.1, 0.5, 0.2))
    assert P._stage_calls[0] > before  # (the stage ran)
    if rational_calls == 0:
        assert P.orient3d_expansion.signatures  # (compiled on first use)
    rng = np.random.default_rng(7)
    base = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    for _ in range(40):
        s = float(rng.uniform(0.1, 10.0))  # (not a power of two: the dd certificate fails)
        shift = rng.uniform(-50, 50, 3)
        pts = [list(p * s + shift) for p in base]
        a, b, c, d, e = pts
        assert orient3d(*a, *b, *c, *d) == ref_orient3d(a, b, c, d)
        if ref_orient3d(a, b, c, d) > 0:  # (the unit cube's corner (1, 1, 1) is on the orthosphere)
            assert power_test(*_args(pts, np.zeros(5))) == ref_power(pts, np.zeros(5)) == 0
        # and a midpoint: coplanar with a face, non-dyadic
        m = [(a[k] + b[k]) / 2 for k in range(3)]
        assert orient3d(*a, *b, *c, *m) == ref_orient3d(a, b, c, m)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-100, 100, allow_nan=False, allow_subnormal=False)] * 4), min_size=5, max_size=5),
       st.integers(0, 3))
def test_rational_stage_equals_the_expansion_stage(rows, snap):
    """The two forms of the exact stage give the same signs (the rational one against the
    compiled expansions), on points snapped to a grid of 2**-snap (cospherical and coplanar
    cases) and as drawn."""
    from imgmesh.delaunay import _predicates as P

    pts = np.array(rows, dtype=np.float64)
    if snap:
        pts = np.round(pts * 2.0**snap) / 2.0**snap
    pts = _in_exact_range(pts)
    weights = _in_exact_range(pts[:, 3], WEIGHT_MIN)
    coords = [float(x) for x in pts[:4, :3].reshape(-1)]
    assert P.orient3d_rational(*coords) == int(P.orient3d_expansion(*coords))
    args = [float(x) for k in range(5) for x in (*pts[k, :3], weights[k])]
    assert P.power_test_rational(*args) == int(P.power_test_expansion(*args))


@settings(max_examples=200, deadline=None)
@given(st.tuples(_any_coordinate, _any_coordinate, _any_coordinate),
       st.tuples(*[st.floats(1e-3, 1e3) for _ in range(3)]),
       st.lists(st.integers(0, 7), min_size=5, max_size=5), st.floats(-5, 5), st.booleans())
@example(lo=(0.0, 0.0, 5.508054843642055e-289), size=(2.0, 2.3622138502602184, 1.0), picks=[0, 3, 5, 6, 1],
         weight=0.0, equal=False)  # (found by hypothesis: a coordinate of 1e-289 as it is gave -1 for 0)
def test_box_corner_rules_against_fractions(lo, size, picks, weight, equal):
    """Corners of one box (two values per coordinate, not dyadic): orient3d of four of them by
    the box rule (the sign of a matrix of 0 and +-1), the power test of five with equal weights
    exactly zero (cospherical); unequal weights go on to the other stages. All exact, in the
    predicates' range (coordinates and weights as the triangulation takes them)."""
    lo = _in_exact_range(lo)
    weight = float(_in_exact_range(weight, WEIGHT_MIN))
    hi = lo + np.array(size)
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts = box[picks]
    a, b, c, d = pts[:4]
    assert orient3d(*a, *b, *c, *d) == ref_orient3d(a, b, c, d)
    if ref_orient3d(a, b, c, d) > 0:
        wts = np.full(5, weight) if equal else np.array([weight, 0.0, 1.0, -weight, 0.5])
        assert power_test(*_args(pts, wts)) == ref_power(pts, wts)
