"""Cohorts: many label images meshed on dask.distributed, resumable, failures isolated.

:func:`run` takes a *manifest*, a CSV file with a header and one row per subject:

=================  ===========================================================================
``input``          the label image, a path relative to the manifest's directory (or absolute)
``output``         the mesh file, a path relative to OUTDIR (subdirectories are created); its
                   extension picks the format (:data:`imgmesh.io.FORMATS`)
``facet_size``,    optional: this row's value of the criterion, overriding the one the call (or
``facet_distance``,the command line) gives; an empty cell keeps that one
``cell_size``,
``facet_angle``,
``radius_edge``
=================  ===========================================================================

The whole manifest is checked before any work (:class:`imgmesh.errors.ManifestError` naming the
line and column: a missing or unknown column, an empty cell, a value that is not a number or
that :meth:`imgmesh.criteria.Criteria.build` refuses, an unknown output format, an output that
leaves OUTDIR or is given twice). A missing or unreadable *input* is not a manifest error: that
subject fails (stage ``read``) and the others go on.

Each subject is one dask task: read the image, :func:`imgmesh.mesh`, measure, write the mesh
atomically (:func:`imgmesh.io.write_mesh`), then record completion. The tasks run on a
``distributed.LocalCluster`` of this machine by default (``n_workers`` processes of
``threads_per_worker`` threads; by default one single-threaded worker per core), or on the
cluster of an existing scheduler (``scheduler="tcp://host:8786"``), whose workers must see the
same files (a shared file system) and import the same imgmesh.

Files in OUTDIR:

- the meshes;
- ``.imgmesh-done/<output>.json``: the completion record of each mesh, written atomically by
  the worker *after* the mesh file was renamed into place; it holds the request (input path,
  criteria, optimizers) and the row of the summary. An output is **skipped** by a later run
  when its file and its record exist and the record's request is the current one; any other
  output is (re)meshed. A run killed at any moment thus leaves complete mesh files only (each
  is written to a temporary file and renamed), and the next run redoes exactly the subjects
  without a record (the temporary files of killed tasks are removed when a run starts, and
  when a run on a local cluster ends);
- ``logs/<output>.log``: the log of each subject's last attempt (the imgmesh and oracles
  loggers at INFO, and the traceback of a failure);
- ``summary.csv`` and ``summary.json``: one row per manifest row, in manifest order (fields
  :data:`SUMMARY_FIELDS`), written atomically at the end of a run.

One run at a time writes an OUTDIR (a lock, ``.imgmesh-done/.lock``, held by the driver).
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import numbers
import os
import re
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from oracles.files import TEMP_PREFIX, atomic_path

from .errors import CriteriaError, ManifestError, MeshFormatError, MeshingError
from .options import CRITERIA
from .parallel import available_cores, check_threads, max_threads

logger = logging.getLogger(__name__)

__all__ = ["SUMMARY_FIELDS", "Subject", "read_manifest", "run", "mesh_subject", "format_table"]

#: Columns every manifest has.
REQUIRED_COLUMNS = ("input", "output")
#: Optional columns: the criteria, by their manifest names (``imgmesh.options.CRITERIA``).
CRITERIA_COLUMNS = tuple(c.column for c in CRITERIA)
#: Manifest column -> keyword of :func:`imgmesh.mesh`.
KEYWORDS = {c.column: c.keyword for c in CRITERIA}
#: The fields of each summary row, in the order of ``summary.csv``.
SUMMARY_FIELDS = ("input", "output", "status", "seconds", "vertices", "tets", "min_dihedral",
                  "worst_volume_error", "stage", "error", "log")
DONE_DIR = ".imgmesh-done"
LOG_DIR = "logs"
_RESERVED = (DONE_DIR, LOG_DIR, "summary.csv", "summary.json")
_TEMP = re.compile(re.escape(TEMP_PREFIX) + r"[0-9a-f]{8}-(.+)\Z")


@dataclass(frozen=True)
class Subject:
    """One manifest row, checked.

    Attributes
    ----------
    line : int
        Line of the manifest (the header is line 1).
    input : str
        The ``input`` cell as written.
    input_path : str
        The absolute path it names.
    output : str
        The ``output`` cell as a normalised relative POSIX path inside OUTDIR.
    criteria : dict
        The criteria of this row as :func:`imgmesh.mesh` keywords: the call's values with the
        row's cells over them (criteria given by neither are left to the mesher's defaults).
    """

    line: int
    input: str
    input_path: str
    output: str
    criteria: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# The manifest


def _check_criteria(criteria: dict, where: str | None) -> None:
    """Check criteria (keywords of imgmesh.mesh) by the library's own rules: CriteriaError, or
    ManifestError naming ``where`` in the manifest."""
    from .criteria import Criteria

    try:
        Criteria.build(
            facet_angle=criteria.get("facet_angle", 25.0),
            facet_size=criteria.get("facet_size"),
            facet_distance=criteria.get("facet_distance"),
            cell_radius_edge_ratio=criteria.get("cell_radius_edge_ratio", 3.0),
            cell_size=criteria.get("cell_size"),
            min_size=1.0,
        )
    except CriteriaError as exc:
        if where is None:
            raise
        raise ManifestError(f"{where}: {exc}") from None


def _cell_number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ManifestError(f"{where}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ManifestError(f"{where}: expected a finite number, got {text!r}")
    return value


def _output_path(text: str, where: str) -> str:
    from .io import mesh_format

    if "\\" in text:
        raise ManifestError(f"{where}: use '/' in output paths, got {text!r}")
    path = PurePosixPath(text)
    parts = [p for p in path.parts if p != "."]
    if path.is_absolute() or not parts or ".." in parts:
        raise ManifestError(f"{where}: {text!r} is not a path inside OUTDIR (no absolute paths, no '..')")
    if parts[0] in _RESERVED or parts[-1].startswith(TEMP_PREFIX):
        raise ManifestError(f"{where}: {text!r} is a name imgmesh batch keeps for itself "
                            f"({', '.join(_RESERVED)})")
    try:
        mesh_format(text)
    except MeshFormatError as exc:
        raise ManifestError(f"{where}: {exc}") from None
    return "/".join(parts)


def read_manifest(manifest, *, criteria: dict | None = None) -> list[Subject]:
    """Read and check a manifest (see the module notes), before any work.

    Parameters
    ----------
    manifest : str or path-like
        The CSV file.
    criteria : dict, optional
        The call's criteria by manifest column name (``facet_size``, ``facet_distance``,
        ``cell_size``, ``facet_angle``, ``radius_edge``); each row's cells override them.

    Returns
    -------
    list of Subject
        In manifest order.

    Raises
    ------
    ManifestError
        Naming the file, line and column.
    """
    path = Path(manifest)
    criteria = dict(criteria or {})
    unknown = sorted(set(criteria) - set(CRITERIA_COLUMNS))
    if unknown:
        raise MeshingError(f"unknown criteria {unknown}; the criteria are {', '.join(CRITERIA_COLUMNS)}")
    base = {KEYWORDS[k]: v for k, v in criteria.items() if v is not None}
    _check_criteria(base, None)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ManifestError(f"manifest {os.fspath(path)!r}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"manifest {os.fspath(path)!r}: cannot be read ({exc})") from None
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as exc:
        raise ManifestError(f"manifest {os.fspath(path)!r}: not a CSV file ({exc})") from None
    name = os.fspath(path)
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise ManifestError(f"manifest {name!r}: empty; it needs a header with the columns input,output")
    header = [cell.strip() for cell in rows[0]]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ManifestError(f"manifest {name!r} line 1: missing column(s) {', '.join(missing)} "
                            f"(the header is {','.join(header)!r})")
    allowed = REQUIRED_COLUMNS + CRITERIA_COLUMNS
    extra = [c for c in header if c not in allowed]
    if extra:
        raise ManifestError(f"manifest {name!r} line 1: unknown column(s) {', '.join(extra)}; "
                            f"the columns are {', '.join(allowed)}")
    twice = sorted({c for c in header if header.count(c) > 1})
    if twice:
        raise ManifestError(f"manifest {name!r} line 1: column(s) {', '.join(twice)} given twice")
    root = path.resolve().parent
    subjects, seen = [], {}
    for number, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue  # blank line
        if len(row) != len(header):
            raise ManifestError(f"manifest {name!r} line {number}: {len(row)} cells for {len(header)} columns")
        cells = {c: v.strip() for c, v in zip(header, row)}
        for column in REQUIRED_COLUMNS:
            if not cells[column]:
                raise ManifestError(f"manifest {name!r} line {number}, column {column}: empty")
        output = _output_path(cells["output"], f"manifest {name!r} line {number}, column output")
        if output in seen:
            raise ManifestError(f"manifest {name!r} line {number}, column output: {output!r} is also the "
                                f"output of line {seen[output]}")
        seen[output] = number
        row_criteria = dict(base)
        for column in CRITERIA_COLUMNS:
            if cells.get(column):
                where = f"manifest {name!r} line {number}, column {column}"
                row_criteria[KEYWORDS[column]] = _cell_number(cells[column], where)
                _check_criteria(row_criteria, where)
        subjects.append(Subject(line=number, input=cells["input"],
                                input_path=os.fspath(root / os.path.expanduser(cells["input"])),
                                output=output, criteria=row_criteria))
    if not subjects:
        raise ManifestError(f"manifest {name!r}: no subjects (only a header)")
    return subjects


# ---------------------------------------------------------------------------------------------
# One subject (runs on a worker)

_log_lock = threading.Lock()
_log_users = 0
_log_saved: dict[str, int] = {}


@contextlib.contextmanager
def _subject_log(path: Path):
    """Log records of this thread from the imgmesh and oracles loggers (INFO and up) to ``path``."""
    global _log_users
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    ident = threading.get_ident()
    handler.addFilter(lambda record: record.thread == ident)
    names = ("imgmesh", "oracles")
    with _log_lock:
        if _log_users == 0:
            for name in names:
                _log_saved[name] = logging.getLogger(name).level
                if logging.getLogger(name).getEffectiveLevel() > logging.INFO:
                    logging.getLogger(name).setLevel(logging.INFO)
        _log_users += 1
        for name in names:
            logging.getLogger(name).addHandler(handler)
    try:
        yield
    finally:
        with _log_lock:
            for name in names:
                logging.getLogger(name).removeHandler(handler)
            _log_users -= 1
            if _log_users == 0:
                for name, level in _log_saved.items():
                    logging.getLogger(name).setLevel(level)
        handler.close()


def _measure(mesh, image) -> dict:
    from .geometry import dihedral_angles
    from .metrics import volume_by_label

    with np.errstate(invalid="ignore"):
        angles = dihedral_angles(mesh.points, mesh.tets)
    volumes = volume_by_label(mesh)
    errors = {}
    for label, reference in image.label_volumes().items():
        if reference > 0:
            errors[int(label)] = (volumes.get(int(label), 0.0) - reference) / reference
    worst = max(errors.values(), key=abs) if errors else None
    return {
        "vertices": int(mesh.n_points),
        "tets": int(mesh.n_tets),
        "min_dihedral": float(np.nanmin(angles)) if angles.size and not np.isnan(angles).all() else None,
        "worst_volume_error": None if worst is None else float(worst),
        "volume_errors": errors,
        "complete": bool(mesh.info.get("complete", True)),
    }


def mesh_subject(task: dict) -> dict:
    """Mesh one subject; the dask task of :func:`run` (any exception becomes a failed row).

    Parameters
    ----------
    task : dict
        ``input`` and ``output`` (as in the manifest), ``input_path``, ``output_path``,
        ``record_path`` and ``log_path`` (absolute), ``options`` (keywords of
        :func:`imgmesh.mesh`) and ``request`` (what the completion record must match).

    Returns
    -------
    dict
        The summary row (:data:`SUMMARY_FIELDS`, plus ``volume_errors`` and ``complete`` for
        meshes): status ``ok`` or ``failed``; a failure has the ``stage`` it happened in
        (``read``, ``mesh``, ``write``) and the ``error`` message.
    """
    from oracles.image import LabeledImage

    from . import api
    from .io import write_mesh

    row = {name: None for name in SUMMARY_FIELDS}
    row.update(input=task["input"], output=task["output"], log=task["log_relative"])
    start = time.perf_counter()
    stage = "read"
    with _subject_log(Path(task["log_path"])):
        try:
            logger.info("subject %s -> %s", task["input_path"], task["output_path"])
            image = LabeledImage.from_file(task["input_path"])
            stage = "mesh"
            logger.info("meshing with %s", task["options"])
            mesh = api.mesh(image, **task["options"])
            if mesh.n_tets == 0:
                raise MeshingError("the mesher returned no tetrahedra")
            measured = _measure(mesh, image)
            stage = "write"
            output = Path(task["output_path"])
            output.parent.mkdir(parents=True, exist_ok=True)
            write_mesh(mesh, output)
            row.update(measured, status="ok", seconds=time.perf_counter() - start)
            record = Path(task["record_path"])
            record.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(record) as tmp:
                tmp.write_text(json.dumps({"request": task["request"], "row": row}, indent=1, default=str))
            logger.info("done in %.1f s: %d vertices, %d tets", row["seconds"], row["vertices"], row["tets"])
        except Exception as exc:  # noqa: BLE001 - one subject's failure is a row of the summary
            message = str(exc) or type(exc).__name__
            logger.error("failed while %s: %s: %s\n%s", {"read": "reading", "mesh": "meshing",
                                                          "write": "writing"}[stage],
                         type(exc).__name__, message, traceback.format_exc())
            row.update(status="failed", stage=stage, error=f"{type(exc).__name__}: {message}",
                       seconds=time.perf_counter() - start)
    return row


# ---------------------------------------------------------------------------------------------
# The driver


def _positive_int(value, name: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise MeshingError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _jsonable(value):
    return json.loads(json.dumps(value, default=repr))


def _request(subject: Subject, options: dict) -> dict:
    return _jsonable({"input": subject.input_path, "options": options})


def _completed(outdir: Path, subject: Subject, request: dict) -> dict | None:
    """The recorded row of a completed output whose request is ``request``, else None."""
    record = outdir / DONE_DIR / f"{subject.output}.json"
    if not (outdir / subject.output).is_file() or not record.is_file():
        return None
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("request") != request or not isinstance(data.get("row"), dict):
        return None
    return data["row"]


def _remove_stale_temporaries(outdir: Path, subjects) -> int:
    """Remove the temporary files that killed tasks left for these subjects' outputs and records."""
    targets = {}
    for s in subjects:
        for target in (outdir / s.output, outdir / DONE_DIR / f"{s.output}.json"):
            targets.setdefault(target.parent, set()).add(target.name)
    removed = 0
    for directory, names in targets.items():
        if not directory.is_dir():
            continue
        for entry in directory.iterdir():
            match = _TEMP.match(entry.name)
            if match and match.group(1) in names:
                with contextlib.suppress(FileNotFoundError):
                    entry.unlink()
                    removed += 1
    if removed:
        logger.info("removed %d temporary file(s) of interrupted tasks", removed)
    return removed


@contextlib.contextmanager
def _outdir_lock(outdir: Path):
    (outdir / DONE_DIR).mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    fh = open(outdir / DONE_DIR / ".lock", "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise MeshingError(f"outdir {os.fspath(outdir)!r}: another imgmesh batch is writing it") from None
        yield
    finally:
        fh.close()


@contextlib.contextmanager
def _client(scheduler, n_workers, threads_per_worker):
    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler, timeout="60s")
        try:
            yield client
        finally:
            client.close()
        return
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=threads_per_worker, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _write_summary(outdir: Path, rows: list[dict], meta: dict) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=SUMMARY_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in SUMMARY_FIELDS})
    with atomic_path(outdir / "summary.csv") as tmp:
        tmp.write_text(buffer.getvalue(), encoding="utf-8")
    with atomic_path(outdir / "summary.json") as tmp:
        tmp.write_text(json.dumps({**meta, "rows": rows}, indent=1, default=str), encoding="utf-8")


def run(
    manifest,
    outdir,
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    threads_per_worker: int | None = None,
    threads: int | None = None,
    optimize=None,
    time_limit: float | None = None,
    progress=None,
    **criteria,
) -> dict:
    """Mesh every subject of a manifest on dask.distributed (see the module notes).

    Parameters
    ----------
    manifest : str or path-like
        The CSV manifest (columns ``input``, ``output`` and optionally the criteria).
    outdir : str or path-like
        Where the meshes, their records and logs and the summaries go; created if its parent
        exists.
    scheduler : str, optional
        Address of a running dask scheduler (``tcp://host:8786``), or None for a LocalCluster of
        this machine.
    n_workers, threads_per_worker : int, optional
        The LocalCluster's worker processes and threads in each (default: one process per core,
        one thread each, so that they do not oversubscribe the cores). Not with ``scheduler``.
    threads : int, optional
        numba threads of each mesh (``imgmesh.mesh(threads=)``). Default on a LocalCluster:
        the cores left to each task, ``max(1, cores // (n_workers * threads_per_worker))``;
        with ``scheduler``: 1.
    optimize : str, sequence or mapping, optional
        ``imgmesh.mesh(optimize=)``; default the mesher's.
    time_limit : float, optional
        Seconds for each subject's meshing (``imgmesh.mesh(time_limit=)``).
    progress : callable, optional
        ``progress(info: dict)`` once before the first subject finishes and after each subject:
        keys ``stage`` (``"batch"``), ``done``, ``of``, ``ok``, ``skipped``, ``failed`` and, for a
        finished subject, ``output`` and ``status``. An exception it raises stops the run
        (as an interruption does: finished subjects are kept, the rest runs next time).
    **criteria
        ``facet_size``, ``facet_distance``, ``cell_size``, ``facet_angle``, ``radius_edge``:
        the values of every row that does not give its own.

    Returns
    -------
    dict
        ``rows`` (one dict per manifest row, in order: :data:`SUMMARY_FIELDS` plus
        ``volume_errors`` and ``complete`` for meshes), counts ``ok``, ``skipped``,
        ``failed``, ``seconds`` and the paths ``summary_csv``, ``summary_json``.

    Raises
    ------
    ManifestError
        A bad manifest, before any work.
    MeshingError, CriteriaError
        A bad option, before any work; OUTDIR locked by another run.
    """
    t0 = time.perf_counter()
    subjects = read_manifest(manifest, criteria=criteria)
    n_workers = _positive_int(n_workers, "n_workers")
    threads_per_worker = _positive_int(threads_per_worker, "threads_per_worker")
    threads = check_threads(threads)
    if scheduler is not None:
        if not isinstance(scheduler, str) or not scheduler.strip():
            raise MeshingError(f"scheduler must be an address like tcp://host:8786, got {scheduler!r}")
        if n_workers is not None or threads_per_worker is not None:
            raise MeshingError("n_workers and threads_per_worker configure the local cluster; "
                               "with scheduler the cluster's workers are what they are")
    else:
        cores = available_cores()
        n_workers = n_workers or cores
        threads_per_worker = threads_per_worker or 1
        if threads is None:
            threads = min(max(1, cores // (n_workers * threads_per_worker)), max_threads())
        if n_workers * threads_per_worker * threads > cores:
            logger.warning("%d workers x %d threads x %d numba threads is more than the %d cores",
                           n_workers, threads_per_worker, threads, cores)
    if threads is None:
        threads = 1
    if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, numbers.Real)
                                   or not time_limit > 0):
        raise MeshingError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    if optimize is not None:
        _check_optimize(optimize)
    if progress is not None and not callable(progress):
        raise MeshingError("progress must be callable")
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise MeshingError(f"outdir {os.fspath(out)!r} exists and is not a directory")
    if not out.parent.is_dir():
        raise MeshingError(f"outdir {os.fspath(out)!r}: directory {os.fspath(out.parent)!r} does not exist")
    out.mkdir(exist_ok=True)
    out = out.resolve()

    rows: list[dict | None] = [None] * len(subjects)
    tasks = []
    with _outdir_lock(out):
        _remove_stale_temporaries(out, subjects)
        for i, subject in enumerate(subjects):
            options = {**subject.criteria, "threads": threads}
            if optimize is not None:
                options["optimize"] = optimize
            if time_limit is not None:
                options["time_limit"] = float(time_limit)
            request = _request(subject, {k: v for k, v in options.items() if k != "threads"})
            done = _completed(out, subject, request)
            if done is not None:
                rows[i] = {**done, "status": "skipped"}
                continue
            tasks.append((i, {
                "input": subject.input, "output": subject.output, "input_path": subject.input_path,
                "output_path": os.fspath(out / subject.output),
                "record_path": os.fspath(out / DONE_DIR / f"{subject.output}.json"),
                "log_path": os.fspath(out / LOG_DIR / f"{subject.output}.log"),
                "log_relative": f"{LOG_DIR}/{subject.output}.log",
                "options": options, "request": request,
            }))
        counts = {"ok": 0, "skipped": len(subjects) - len(tasks), "failed": 0}

        def report(**extra):
            if progress is not None:
                progress({"stage": "batch", "done": sum(counts.values()), "of": len(subjects), **counts, **extra})

        report()
        if tasks:
            logger.info("%d subjects to mesh, %d skipped", len(tasks), counts["skipped"])
            local = scheduler is None
            try:
                _run_tasks(tasks, rows, counts, report, scheduler, n_workers, threads_per_worker)
            finally:
                if local:  # the cluster's workers are gone: no task can still be writing
                    _remove_stale_temporaries(out, subjects)
        seconds = time.perf_counter() - t0
        summary = {
            "manifest": os.fspath(Path(manifest).resolve()),
            "outdir": os.fspath(out),
            "scheduler": scheduler or f"LocalCluster({n_workers} workers x {threads_per_worker} threads)",
            "threads_per_mesh": threads,
            **counts,
            "seconds": seconds,
        }
        _write_summary(out, rows, summary)
    return {**summary, "rows": rows, "summary_csv": os.fspath(out / "summary.csv"),
            "summary_json": os.fspath(out / "summary.json")}


def _check_optimize(optimize) -> None:
    from .optimize import OPTIMIZERS

    names = [optimize] if isinstance(optimize, str) else list(optimize)
    unknown = [n for n in names if n not in OPTIMIZERS]
    if unknown:
        raise MeshingError(f"optimize={optimize!r}: unknown optimizer(s) {unknown}; "
                           f"available: {', '.join(OPTIMIZERS)}")


def _run_tasks(tasks, rows, counts, report, scheduler, n_workers, threads_per_worker) -> None:
    from distributed import as_completed

    with _client(scheduler, n_workers, threads_per_worker) as client:
        futures = {}
        # largest inputs first (longest-processing-time order): a large subject started last
        # would leave the other workers idle at the end of the batch
        for rank, (i, task) in enumerate(sorted(tasks, key=lambda item: -_input_size(item[1]["input_path"]))):
            future = client.submit(mesh_subject, task, key=f"imgmesh-batch-{i}-{task['output']}", pure=False,
                                   priority=len(tasks) - rank)
            futures[future] = (i, task)
        try:
            for future in as_completed(futures):
                i, task = futures[future]
                if future.status == "finished":
                    row = future.result()
                else:  # the worker itself died (memory, a crash): the task could not report
                    exc = future.exception()
                    row = {name: None for name in SUMMARY_FIELDS}
                    row.update(input=task["input"], output=task["output"], status="failed", stage="worker",
                               error=f"{type(exc).__name__}: {exc}", log=task["log_relative"])
                rows[i] = row
                counts[row["status"]] += 1
                report(output=row["output"], status=row["status"])
        finally:
            client.cancel(list(futures))


def _input_size(path: str) -> int:
    """Bytes of an input file (0 when it cannot be read): the work a subject takes grows with it."""
    try:
        return os.stat(path).st_size
    except OSError:
        return 0


def format_table(summary: dict) -> str:
    """The summary as a text table, one line per row (for the command line)."""
    lines = [f"{'status':<8} {'seconds':>8} {'vertices':>9} {'tets':>9} {'min dih':>8} {'worst vol':>9}  output"]
    for row in summary["rows"]:
        num = lambda v, f: "" if v is None else format(v, f)  # noqa: E731
        err = row.get("worst_volume_error")
        line = (f"{row['status']:<8} {num(row.get('seconds'), '.1f'):>8} {num(row.get('vertices'), 'd'):>9} "
                f"{num(row.get('tets'), 'd'):>9} {num(row.get('min_dihedral'), '.2f'):>8} "
                f"{'' if err is None else format(100 * err, '+.2f') + '%':>9}  {row['output']}")
        if row.get("status") == "failed":
            line += f"  [{row.get('stage')}] {row.get('error')}"
        lines.append(line)
    lines.append(f"{summary['ok']} ok, {summary['skipped']} skipped, {summary['failed']} failed "
                 f"in {summary['seconds']:.1f} s; summary in {summary['summary_csv']}")
    return "\n".join(lines)
