"""Optimizers: passes over a labelled complex after refinement (DESIGN.md, "Passes over the complex").

Each optimizer is ``f(complex_, *, time_limit=None, progress=None, ...) -> report`` and leaves
a valid :class:`imgmesh.complex.LabelledComplex`: every label's volume, every component and
every interface check are kept. :data:`OPTIMIZERS` maps the names accepted by
``imgmesh.mesh(optimize=...)`` and ``imgmesh mesh --optimize`` to them; they run in the order
asked.

- ``"perturb"``: sliver perturbation (:func:`perturb`, module
  :mod:`imgmesh.optimize.perturbation`), which moves interior vertices and interface vertices
  along their interface and keeps every patch's topology.
- ``"insert"``: sliver-driven point insertion (:func:`insert`, module
  :mod:`imgmesh.optimize.insertion`), which puts a point in a sliver's circumball where the
  whole conflict region is of the sliver's label (every region stays the same polyhedron), and
  flips the interface under a sliver carrying two of its triangles when nothing else can.
- ``"exude"``: sliver exudation (:func:`exude`, module :mod:`imgmesh.optimize.exudation`), which
  changes vertex weights only and keeps every label's region exactly the same polyhedron.

- ``"odt"``: ODT smoothing of the interior vertices (:func:`odt`, module
  :mod:`imgmesh.optimize.smoothing`), on request, before perturbation.
- ``"lloyd"``: Lloyd (CVT) smoothing of the interior vertices (:func:`lloyd`, same module), on
  request, before perturbation.

Shared kernels are in ``_kernels``.
"""
from __future__ import annotations

from .exudation import exude
from .insertion import insert
from .perturbation import perturb
from .smoothing import lloyd, odt

__all__ = ["DEFAULT", "OPTIMIZERS", "exude", "insert", "lloyd", "odt", "perturb"]

#: Optimizer name -> pass.
OPTIMIZERS = {"perturb": perturb, "exude": exude, "odt": odt, "lloyd": lloyd, "insert": insert}
#: What ``imgmesh.mesh`` and ``imgmesh mesh`` run after refinement unless told otherwise:
#: perturbation moves vertices (interface vertices along their interface) out of slivers,
#: insertion removes most of what is left (the slivers against interfaces and at junctions that
#: no move may flip), then exudation re-weights the last few. Measured (notes/issue-10): 2 mm
#: head min dihedral 3.70 -> 6.52 deg, tets < 10 deg 111 -> 2; 48-label partition 6.97 -> 10.0,
#: 39 -> 0; abdomen 6.89 -> 8.94, 161 -> 2; about 2-3 s more.
DEFAULT = ("perturb", "insert", "exude")
