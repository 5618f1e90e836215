"""Implicit oracles: priorities, CSG combinators, generic bisection, seeds, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from oracles import (
    Ellipsoid,
    HalfSpace,
    Implicit,
    LabelOracle,
    OracleError,
    Sphere,
    Torus,
    difference,
    intersection,
    union,
)

BOX = ((-10.0, -10.0, -10.0), (10.0, 10.0, 10.0))


def test_priorities_and_overlaps():
    a = Sphere((-2.0, 0.0, 0.0), 4.0)
    b = Sphere((2.0, 0.0, 0.0), 4.0)
    pts = np.array([[0.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 9.0, 0.0], [20.0, 0.0, 0.0]])
    later_wins = Implicit([a, b], labels=[1, 2], bbox=BOX, resolution=0.5)
    assert isinstance(later_wins, LabelOracle)
    assert later_wins.labels(pts).tolist() == [2, 1, 2, 0, 0]
    first_wins = Implicit([a, b], labels=[1, 2], bbox=BOX, resolution=0.5, priorities=[5, 1])
    assert first_wins.labels(pts).tolist() == [1, 1, 2, 0, 0]
    # outside the bbox everything is 0, even inside a function
    big = Implicit([Sphere((0, 0, 0), 100.0)], labels=[3], bbox=BOX, resolution=1.0)
    assert big.labels([[9.9, 0, 0], [10.1, 0, 0]]).tolist() == [3, 0]
    # a label-0 region carves a hole
    holed = Implicit([Sphere((0, 0, 0), 5.0), Sphere((0, 0, 0), 2.0)], labels=[1, 0], bbox=BOX, resolution=0.5)
    assert holed.labels([[0, 0, 0], [3, 0, 0]]).tolist() == [0, 1]
    assert holed.label_values.tolist() == [1]


def test_combinators():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-8, 8, (5000, 3))
    a = Sphere((-1.0, 0.0, 0.0), 4.0)
    b = Ellipsoid((1.0, 0.5, 0.0), (5.0, 2.0, 3.0), np.eye(3))
    ina, inb = a(pts) < 0, b(pts) < 0
    np.testing.assert_array_equal(union(a, b)(pts) < 0, ina | inb)
    np.testing.assert_array_equal(intersection(a, b)(pts) < 0, ina & inb)
    np.testing.assert_array_equal(difference(a, b)(pts) < 0, ina & ~inb)
    half = HalfSpace((0.0, 0.0, 2.0), 1.0)
    np.testing.assert_array_equal(half(pts) < 0, pts[:, 2] < 1.0)
    t = Torus((0, 0, 0), 5.0, 1.5)
    rho = np.hypot(pts[:, 0], pts[:, 1])
    np.testing.assert_array_equal(t(pts) < 0, (rho - 5.0) ** 2 + pts[:, 2] ** 2 < 1.5**2)
    with pytest.raises(OracleError, match="callable"):
        union(a, 3)


def test_generic_bisection():
    oracle = Implicit([Sphere((0.0, 0.0, 0.0), 5.0)], labels=[4], bbox=BOX, resolution=0.1)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    a = 1.0 * d
    b = 9.0 * d
    pts, la, lb = oracle.intersect(a, b, relative_error=1e-4)
    assert np.all(la == 4) and np.all(lb == 0)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 5.0, atol=0.5e-5 + 1e-12)
    pts, la, lb = oracle.intersect(a, 2 * a)
    assert np.all(np.isnan(pts)) and np.all(la == lb)


def test_seeds_of_a_csg_shape():
    # a ball with a tunnel: the (0, 1) interface is one genus-1 surface; a separate small ball
    ball = difference(Sphere((0, 0, 0), 6.0), intersection(HalfSpace((1, 0, 0), 2.0), HalfSpace((-1, 0, 0), 2.0)))
    oracle = Implicit(
        [ball, Sphere((0.0, 0.0, 8.5), 1.0)], labels=[1, 2], bbox=BOX, resolution=0.5
    )
    points, pairs = oracle.seed_points()
    got = {tuple(p) for p in pairs.tolist()}
    assert got == {(0, 1), (0, 2)}
    # every seed is an interface point of the oracle
    dirs = np.random.default_rng(2).normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    for p, pair in zip(points, pairs):
        around = oracle.labels(p + 2e-3 * 0.5 * dirs)
        assert pair[0] in around and pair[1] in around
    small = pairs[:, 1] == 2
    np.testing.assert_allclose(np.linalg.norm(points[small] - [0, 0, 8.5], axis=1), 1.0, atol=1e-3)


def test_bad_arguments():
    s = Sphere((0, 0, 0), 1.0)
    with pytest.raises(OracleError, match="functions"):
        Implicit([], labels=[], bbox=BOX, resolution=1.0)
    with pytest.raises(OracleError, match="functions"):
        Implicit([1.0], labels=[1], bbox=BOX, resolution=1.0)
    with pytest.raises(OracleError, match="labels"):
        Implicit([s], labels=[1, 2], bbox=BOX, resolution=1.0)
    with pytest.raises(OracleError, match="labels"):
        Implicit([s], labels=[-1], bbox=BOX, resolution=1.0)
    with pytest.raises(OracleError, match="bbox"):
        Implicit([s], labels=[1], bbox=((0, 0, 0), (0, 1, 1)), resolution=1.0)
    with pytest.raises(OracleError, match="resolution"):
        Implicit([s], labels=[1], bbox=BOX, resolution=0.0)
    with pytest.raises(OracleError, match="priorities"):
        Implicit([s], labels=[1], bbox=BOX, resolution=1.0, priorities=[np.nan])
    bad = Implicit([lambda p: np.zeros(3)], labels=[1], bbox=BOX, resolution=1.0)
    with pytest.raises(OracleError, match="entry 0"):
        bad.labels(np.zeros((5, 3)))
    with pytest.raises(OracleError, match="spacing"):
        Implicit([s], labels=[1], bbox=BOX, resolution=1.0).seed_points(spacing=1e-3)
    with pytest.raises(OracleError, match="radius"):
        Sphere((0, 0, 0), -1.0)
    with pytest.raises(OracleError, match="axes"):
        Ellipsoid((0, 0, 0), (1.0, 0.0, 1.0))
