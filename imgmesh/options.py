"""Command-line options shared by ``imgmesh mesh`` and ``imgmesh batch``.

Both commands take the meshing criteria through :func:`add_criteria_arguments`, so that their
names, defaults and help cannot drift apart; :data:`CRITERIA` maps each option to the column
name a cohort manifest uses for it (:mod:`imgmesh.batch`) and to the keyword of
:func:`imgmesh.mesh` it becomes. :func:`add_threads_argument` is the ``--threads`` option of
both.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CRITERIA", "Criterion", "add_criteria_arguments", "add_threads_argument"]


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
