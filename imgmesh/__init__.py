"""imgmesh: consistent multi-domain tetrahedral meshes from segmented volumes.

The one front door is :func:`imgmesh.mesh`; the domain is described by a labeling-function
oracle from the :mod:`oracles` package.
"""
from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger("imgmesh").addHandler(logging.NullHandler())

from .mesh import Mesh  # noqa: E402

__all__ = ["Mesh", "__version__"]
