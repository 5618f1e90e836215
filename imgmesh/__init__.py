"""imgmesh: consistent multi-domain tetrahedral meshes from segmented volumes.

The one front door is :func:`imgmesh.mesh`; the domain is described by a labeling-function
oracle from the :mod:`oracles` package.
"""
from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger("imgmesh").addHandler(logging.NullHandler())

from .api import MeshingError, mesh  # noqa: E402
from .criteria import CriteriaError, SizingImage  # noqa: E402
from .io import MeshFormatError, read_mesh as read, write_mesh  # noqa: E402
from .mesh import Mesh  # noqa: E402
from . import quality  # noqa: E402  (a callable module: imgmesh.quality(mesh, oracle=None))

__all__ = [
    "CriteriaError",
    "Mesh",
    "MeshFormatError",
    "MeshingError",
    "SizingImage",
    "__version__",
    "mesh",
    "quality",
    "read",
    "write_mesh",
]
