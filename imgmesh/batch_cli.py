"""``imgmesh batch MANIFEST.csv OUTDIR``: the command line of :mod:`imgmesh.batch`.

:mod:`imgmesh.cli` registers it (:func:`add_parser`); everything the command does is here. It
takes every criteria option of ``imgmesh mesh`` (the same argparse helper,
:func:`imgmesh.options.add_criteria_arguments`), prints the summary table and exits with 0 when
every row is ``ok`` or ``skipped``, 1 when any failed, 2 for a usage error (a bad manifest or
option, reported before any work).
"""
from __future__ import annotations

import json
import logging
import sys

from .errors import CriteriaError, ManifestError, MeshingError, UsageError
from .options import CRITERIA, add_criteria_arguments, add_threads_argument, parse_optimize

__all__ = ["add_parser", "command"]


def add_parser(subparsers, parents) -> None:
    """Add the ``batch`` command to the subparsers of the ``imgmesh`` parser."""
    from .optimize import DEFAULT, OPTIMIZERS

    batch = subparsers.add_parser(
        "batch", parents=parents, help="mesh a cohort listed in a manifest, on dask.distributed",
        description="Mesh every row of MANIFEST (CSV with a header: input, output and optionally "
                    "facet_size, facet_distance, cell_size, facet_angle, radius_edge overriding the "
                    "options below for that row) into OUTDIR, on a local dask cluster or at "
                    "--scheduler. Completed outputs are skipped on a rerun; a failing subject is "
                    "reported and the others go on. Writes OUTDIR/summary.csv, OUTDIR/summary.json "
                    "and a log per subject in OUTDIR/logs.")
    batch.add_argument("manifest", metavar="MANIFEST", help="CSV manifest")
    batch.add_argument("outdir", metavar="OUTDIR", help="output directory (created if missing)")
    batch.add_argument("--scheduler", metavar="ADDRESS", help="address of a running dask scheduler, "
                                                              "e.g. tcp://10.0.0.1:8786 (default: a local cluster)")
    batch.add_argument("--workers", metavar="N", help="local cluster: worker processes (default: one per core)")
    batch.add_argument("--threads-per-worker", metavar="K", help="local cluster: threads per worker (default 1)")
    add_threads_argument(batch, help="numba threads of each mesh (default: the cores left to each task "
                                     "on a local cluster, 1 with --scheduler)")
    add_criteria_arguments(batch)
    batch.add_argument("--optimize", metavar="NAMES", default=",".join(DEFAULT),
                       help=f"optimizers after refinement: none or some of {', '.join(OPTIMIZERS)} "
                            f"(default {','.join(DEFAULT)})")
    batch.add_argument("--time-limit", metavar="SECONDS", help="time limit of each subject's meshing")
    batch.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    batch.set_defaults(func=command)


def _number(text, option: str, *, integer: bool = False):
    if text is None:
        return None
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise UsageError(f"{option}: expected {'an integer' if integer else 'a number'}, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise UsageError(f"{option}: must be positive and finite, got {text}")
    return value


class _Bar:
    """The batch's progress callback as a tqdm bar over subjects on stderr."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar = None

    def __call__(self, info: dict) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=info["of"], unit=" subjects", file=sys.stderr, dynamic_ncols=True)
        self.bar.n = info["done"]
        self.bar.set_postfix({k: info[k] for k in ("ok", "skipped", "failed")}, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _quiet_dask() -> None:
    """Dask's own INFO records (cluster start and stop) are not ours to show: its loggers at
    WARNING (``import distributed`` sets their levels, so it comes first)."""
    import distributed  # noqa: F401

    for name in list(logging.root.manager.loggerDict):
        if name == "distributed" or name.startswith("distributed."):
            logging.getLogger(name).setLevel(logging.WARNING)


def command(args) -> int:
    """Run ``imgmesh batch``; returns the exit code (0 all ok or skipped, 1 any failed)."""
    from . import batch

    criteria = {}
    for c in CRITERIA:
        value = getattr(args, c.column)
        if value is not None:
            try:
                criteria[c.column] = float(value)
            except ValueError:
                raise UsageError(f"{c.flag}: expected a number, got {value!r}") from None
    options = {
        "scheduler": args.scheduler,
        "n_workers": _number(args.workers, "--workers", integer=True),
        "threads_per_worker": _number(args.threads_per_worker, "--threads-per-worker", integer=True),
        "threads": _number(args.threads, "--threads", integer=True),
        "optimize": parse_optimize(args.optimize),
        "time_limit": _number(args.time_limit, "--time-limit"),
    }
    if not args.debug:
        _quiet_dask()
    bar = _Bar(enabled=not args.quiet and not args.json)
    try:
        summary = batch.run(args.manifest, args.outdir, progress=bar, **options, **criteria)
    except (ManifestError, MeshingError, CriteriaError) as exc:
        raise UsageError(str(exc)) from exc
    finally:
        bar.close()
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
    elif not args.quiet:
        print(batch.format_table(summary))
    return 1 if summary["failed"] else 0
