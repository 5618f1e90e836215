"""Array helpers that replace numpy functions which are slow for the arrays the mesher makes.

numpy 2.3 and later find the distinct values of an integer array by hashing (``np.unique``
without ``return_index``, ``return_inverse`` or ``return_counts``). For the large arrays of
vertex and tet ids the mesher deduplicates that is far slower than a sort: measured on this
project's 2-core machine with numpy 2.4, 600,000 int64 ids in a range of 10^7 took 340-420 ms
against 4.6 ms for a sort and a comparison of neighbours (``vertex_dim`` of the 1 mm head spent
0.37 s there). :func:`unique` gives ``np.unique``'s result by the sort.
"""
from __future__ import annotations

import numpy as np

__all__ = ["unique"]


def unique(values) -> np.ndarray:
    """``np.unique(values)``: the sorted distinct values, flattened, in the input's dtype.

    Integer and boolean arrays are sorted and their runs of equal values kept once; other
    dtypes (floats, with their NaN rules) go to ``np.unique``.

    Parameters
    ----------
    values : array_like

    Returns
    -------
    (U,) array
    """
    a = np.asarray(values).reshape(-1)
    if a.dtype.kind not in "iub":
        return np.unique(a)
    s = np.sort(a)
    if len(s) < 2:
        return s
    keep = np.empty(len(s), np.bool_)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]
