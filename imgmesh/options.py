"""Command-line options shared by ``imgmesh mesh`` and ``imgmesh batch``.

Both commands take the meshing criteria through :func:`add_criteria_arguments`, so that their
names, defaults and help cannot drift apart; :data:`CRITERIA` maps each option to the column
name a cohort manifest uses for it (:mod:`imgmesh.batch`) and to the keyword of
:func:`imgmesh.mesh` it becomes. :func:`add_threads_argument` is the ``--threads`` option of
both, and :func:`parse_optimize` reads the value of ``--optimize`` for both.
"""
from __future__ import annotations

from dataclasses import dataclass

from .errors import UsageError

__all__ = ["CRITERIA", "PLANNED_OPTIMIZERS", "Criterion", "add_criteria_arguments", "add_threads_argument",
           "parse_optimize"]

#: Optimizer names the mesher knows or will know (:data:`imgmesh.optimize.OPTIMIZERS` has those
#: available).
PLANNED_OPTIMIZERS = ("perturb", "exude", "insert", "odt", "lloyd")


@dataclass(frozen=True)
class Criterion:
    """One meshing criterion as the command line, a manifest and the library name it."""

    column: str  #: manifest column and argparse ``dest``, e.g. ``facet_size``
    flag: str  #: command-line option, e.g. ``--facet-size``
    keyword: str  #: keyword of :func:`imgmesh.mesh`, e.g. ``cell_radius_edge_ratio``
    metavar: str
    default: str | None  #: the command line's default (text, as argparse gives it)
    help: str


CRITERIA: tuple[Criterion, ...] = (
    Criterion("facet_size", "--facet-size", "facet_size", "MM", None,
              "upper bound on interface surface-ball radius"),
    Criterion("facet_distance", "--facet-distance", "facet_distance", "MM", None,
              "upper bound on interface-to-surface distance"),
    Criterion("cell_size", "--cell-size", "cell_size", "MM", None, "upper bound on tet circumradius"),
    Criterion("radius_edge", "--radius-edge", "cell_radius_edge_ratio", "R", "3",
              "upper bound on tet radius-edge ratio (>= 2, default 3)"),
    Criterion("facet_angle", "--facet-angle", "facet_angle", "DEG", "25",
              "lower bound on interface triangle angles (<= 30, default 25)"),
)


def add_criteria_arguments(parser) -> None:
    """Add ``--facet-size``, ``--facet-distance``, ``--cell-size``, ``--radius-edge`` and
    ``--facet-angle`` to an ``argparse`` parser (values stay text: each command checks them).

    Parameters
    ----------
    parser : argparse.ArgumentParser
    """
    for c in CRITERIA:
        parser.add_argument(c.flag, dest=c.column, metavar=c.metavar, default=c.default, help=c.help)


def add_threads_argument(parser, *, help: str) -> None:
    """Add ``--threads N`` (text, checked by the command) to an ``argparse`` parser."""
    parser.add_argument("--threads", metavar="N", help=help)


def parse_optimize(text: str) -> tuple[str, ...]:
    """The optimizer names of an ``--optimize`` value (``none`` or comma-separated names).

    Raises
    ------
    UsageError
        An unknown name, or a planned one that is not available yet.
    """
    from .optimize import OPTIMIZERS

    available = tuple(OPTIMIZERS)  # the names (keys) of the name -> pass mapping
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    if names == ["none"]:
        return ()
    unknown = [n for n in names if n not in PLANNED_OPTIMIZERS]
    if unknown or not names:
        raise UsageError(f"--optimize: unknown optimizer {', '.join(unknown) or text!r}; "
                         f"use none or {', '.join(available)}")
    missing = [n for n in names if n not in available]
    if missing:
        raise UsageError(f"--optimize {text}: {', '.join(missing)} not available yet; "
                         f"available: {', '.join(available)}")
    return tuple(names)
