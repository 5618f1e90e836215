"""Numba kernels of the volume fit (:mod:`imgmesh.fit`): the grouping of tets into the pieces
the fit gives a reference volume.

:func:`component_sweep` is, in one compiled pass per sweep, what the numpy grouping did with
gathers over every face-adjacent pair (``tests/test_fit.py`` keeps that as the reference).
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def component_sweep(rows, neighbours, subset, labels, ids, max_sweeps):
    """Face-adjacent tets of one label: components for the tets without one, and the
    component pairs they join.

    The pairs are ``(t, s)`` with ``t`` in ``rows`` (ascending), ``s = neighbours[t, j]`` for
    ``j = 0..3`` in that order, ``s > t``, ``subset[s]`` and ``labels[s] == labels[t]``. A sweep
    gives each tet without a component (``ids < 0``) the component of a pair partner that has
    one, as the numpy statements ``ids[t[a]] = ids[s[a]]; ids[s[b]] = ids[t[b]]`` do with the
    masks ``a = (ids[t] < 0) & (ids[s] >= 0)``, ``b = (ids[s] < 0) & (ids[t] >= 0)`` taken
    before either (the last pair in order wins); sweeps repeat, at most ``max_sweeps``, until
    one changes nothing.

    Parameters
    ----------
    rows : (R,) int64 ascending tet rows
    neighbours : (M, 4) int64, -1 for none
    subset : (M,) bool; labels : (M,) int64
    ids : (M,) int64 component per tet (-1: none), completed in place

    Returns
    -------
    (P, 2) int64 : the pairs' components ``(ids[t], ids[s])`` where both are set and differ,
    in pair order, after the sweeps
    """
    # (room for every face of the rows: one pass reads the neighbours; pages not written to
    # cost nothing)
    pt = np.empty(4 * rows.shape[0], np.int64)
    ps = np.empty(4 * rows.shape[0], np.int64)
    n_pairs = 0
    for r in range(rows.shape[0]):
        t = rows[r]
        for j in range(4):
            s = neighbours[t, j]
            if s > t and subset[s] and labels[s] == labels[t]:
                pt[n_pairs] = t
                ps[n_pairs] = s
                n_pairs += 1
    # per pair: 1 for the first statement, 2 for the second (masks of the sweep's start)
    take = np.empty(n_pairs, np.int8)
    for _ in range(max_sweeps):
        changes = False
        for p in range(n_pairs):
            it = ids[pt[p]]
            js = ids[ps[p]]
            take[p] = 1 if (it < 0 and js >= 0) else (2 if (js < 0 and it >= 0) else 0)
            changes |= take[p] != 0
        if not changes:
            break
        # a source of either statement has a component at the start and no target has one, so
        # the sources read below are as they were at the start, as numpy's gathers read them
        for p in range(n_pairs):
            if take[p] == 1:
                ids[pt[p]] = ids[ps[p]]
        for p in range(n_pairs):
            if take[p] == 2:
                ids[ps[p]] = ids[pt[p]]
    n_join = 0
    for p in range(n_pairs):
        a = ids[pt[p]]
        b = ids[ps[p]]
        if a >= 0 and b >= 0 and a != b:
            n_join += 1
    out = np.empty((n_join, 2), np.int64)
    n_join = 0
    for p in range(n_pairs):
        a = ids[pt[p]]
        b = ids[ps[p]]
        if a >= 0 and b >= 0 and a != b:
            out[n_join, 0] = a
            out[n_join, 1] = b
            n_join += 1
    return out
