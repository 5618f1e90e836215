"""The regular (weighted Delaunay) triangulation: a self-contained component that knows no labels.

- :mod:`imgmesh.delaunay.triangulation`: the facade, :class:`Triangulation` and :func:`delaunay`.
- ``_insert`` (state layout, Bowyer-Watson insertion, weights), ``_simplex`` (the first tet),
  ``_query`` (location, conflict regions, validation), ``_remove`` (star re-triangulation),
  ``_sort`` (BRIO + Hilbert order): the numba kernels of the facade.
- ``_predicates`` (filtered orientation and power tests with symbolic perturbation) over
  ``_predicates_exact`` and ``_expansion`` (Shewchuk-style expansion arithmetic).
"""
from __future__ import annotations

from ..errors import TriangulationError
from .triangulation import INFINITE, InsertResult, MoveResult, Triangulation, delaunay

__all__ = ["INFINITE", "InsertResult", "MoveResult", "Triangulation", "TriangulationError", "delaunay"]
