"""oracles: labeling functions that tell the mesher which label is at a point.

- :class:`LabeledImage`: a label map on disk or in memory (nearest / labelled-trilinear /
  Gaussian-smoothed labelings), read by :func:`read_labels`.
- :class:`Implicit`: regions from implicit functions, with :func:`union`,
  :func:`intersection`, :func:`difference` and primitives.
- :mod:`oracles.phantoms`: analytic phantoms with exact volumes, areas and topology.

Every oracle follows :class:`LabelOracle` (``bbox``, ``resolution``, ``label_values``,
``labels``, ``intersect``, ``seed_points``).
"""
from __future__ import annotations

import logging

logging.getLogger("oracles").addHandler(logging.NullHandler())

from . import phantoms  # noqa: E402
from .base import ImageReadError, LabelOracle, Oracle, OracleError  # noqa: E402
from .image import LabeledImage  # noqa: E402
from .implicit import Ellipsoid, HalfSpace, Implicit, Sphere, Torus, difference, intersection, union  # noqa: E402
from .io import read_labels, write_nifti  # noqa: E402

__all__ = [
    "LabelOracle",
    "Oracle",
    "OracleError",
    "ImageReadError",
    "LabeledImage",
    "Implicit",
    "Sphere",
    "Ellipsoid",
    "Torus",
    "HalfSpace",
    "union",
    "intersection",
    "difference",
    "read_labels",
    "write_nifti",
    "phantoms",
]
