"""The ``imgmesh`` command line.

::

    imgmesh info INPUT [--json]
    imgmesh mesh INPUT OUTPUT [criteria and options]
    imgmesh report MESH [--image INPUT] [--out DIR]
    imgmesh convert MESH OUTPUT [--msh-version V] [--surfaces DIR]
    imgmesh phantom NAME OUTPUT [--spacing S]
    imgmesh batch MANIFEST.csv OUTDIR [--scheduler ADDRESS] [--workers N] [--threads-per-worker K]

Exit codes (:data:`imgmesh.safety.EXIT_CODES`): 0 success; 1 an internal failure (a one-line
message; the traceback only with ``--debug``); 2 a user error (bad path, unknown format, bad option
value, an output that is the input or cannot be written, labels not in the image, criteria the
image cannot resolve or that would make more than ``--max-vertices``) reported as one line
``imgmesh: error: ...`` before any work; 3 stopped by a limit (``--time-limit``,
``--max-vertices``) with the criteria not met, the mesh written only with ``--allow-partial``;
129 / 130 / 143 hang-up / interrupted (Ctrl-C) / terminated. Outputs are written atomically: a
failed or interrupted run leaves no partial file and an existing output untouched, and the
message says whether the output was written.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from oracles.files import checkpoint
from oracles.image import MAX_SMOOTH_SIGMA

from . import safety
from .batch_cli import add_parser as add_batch_parser
from .errors import CriteriaError, Interrupted, MeshFormatError, MeshingError, MeshReadError, OracleError, UsageError
from .options import add_criteria_arguments, add_threads_argument, parse_optimize
from .parallel import limited_threads

__all__ = ["main", "build_parser", "UsageError"]

PHANTOMS = ("nested_spheres", "torus", "three_junction", "shepp_logan")
#: Largest ``--time-limit``, seconds (30 days).
MAX_TIME_LIMIT = 30 * 86400.0
#: The hard time limit of a run with ``--time-limit T`` is ``HARD_FACTOR * T + HARD_SLACK``
#: seconds after it started: past it the run stops wherever it is and writes nothing.
HARD_FACTOR = 1.1
HARD_SLACK = 0.25
#: Share of the time left after reading the input that writing the output is kept.
WRITE_SHARE = 0.15
#: The clock of time limits (tests replace it).
clock = time.monotonic


class _Stopped(Exception):
    """The run stopped at a limit before it had a mesh to write (exit code 3)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # noqa: D401 - argparse hook
        raise UsageError(message)


# ---------------------------------------------------------------------------------------------
# Option values


def _finite_float(text: str, option: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{option}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise UsageError(f"{option}: expected a finite number, got {text!r}")
    return value


def _positive(text, option: str, *, maximum: float | None = None) -> float | None:
    if text is None:
        return None
    value = _finite_float(text, option)
    if value <= 0:
        raise UsageError(f"{option}: must be positive, got {text}")
    if maximum is not None and value > maximum:
        raise UsageError(f"{option}: at most {maximum:g}, got {text}")
    return value


def _count(text, option: str, *, minimum: int) -> int | None:
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise UsageError(f"{option}: expected an integer, got {text!r}") from None
    if value < minimum:
        raise UsageError(f"{option}: at least {minimum}, got {text}")
    return value


def _label_list(text, option: str) -> list[int] | None:
    if text is None:
        return None
    items = [t.strip() for t in text.split(",")]
    try:
        labels = [int(t) for t in items]
    except ValueError:
        raise UsageError(f"{option}: expected comma-separated integer labels like 1,2,3, got {text!r}") from None
    if not labels or any(lab <= 0 for lab in labels):
        raise UsageError(f"{option}: labels must be positive integers, got {text!r}")
    return labels


def _size_map(text, option: str) -> dict[int, float] | None:
    if text is None:
        return None
    sizes = {}
    for item in text.split(","):
        label, sep, size = item.partition("=")
        try:
            lab = int(label)
        except ValueError:
            lab = None
        if not sep or lab is None:
            raise UsageError(f"{option}: expected LABEL=SIZE[,LABEL=SIZE...] like 4=2,5=3, got {text!r}")
        if lab <= 0:
            raise UsageError(f"{option}: labels must be positive integers, got {label!r}")
        sizes[lab] = _positive(size, f"{option} {lab}")
    return sizes


def _threads(text) -> int | None:
    from .parallel import max_threads

    if text is None:
        from .parallel import DEFAULT_THREADS

        return DEFAULT_THREADS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= max_threads():
        raise UsageError(f"--threads: expected an integer from 1 to {max_threads()}, got {text!r}")
    return value


def _input_file(text: str, what: str = "INPUT") -> Path:
    path = Path(text)
    if not path.exists():
        raise UsageError(f"{what} {text!r}: no such file or directory")
    return path


def _output_target(text: str, what: str = "OUTPUT", *, inputs=()) -> Path:
    return safety.check_output(text, inputs=inputs, what=what)


def _output_directory(text: str, what: str) -> Path:
    return safety.check_output_directory(text, what=what)


def _load_image(path: Path, **kwargs):
    from oracles.base import OracleError
    from oracles.image import LabeledImage

    try:
        return LabeledImage.from_file(path, **kwargs)
    except (OracleError, OSError) as exc:
        if isinstance(exc, BrokenPipeError):
            raise
        raise UsageError(f"INPUT {os.fspath(path)!r}: {exc}") from exc


def _meshed_labels(image, labels, exclude) -> set[int]:
    """The labels that ``imgmesh.mesh(image, labels=labels, exclude=exclude)`` meshes (the
    library checks that they are the image's and that some are left)."""
    kept = set(labels) if labels is not None else set(int(v) for v in image.label_values)
    return kept - set(exclude or ())


# ---------------------------------------------------------------------------------------------
# info


def _image_summary(path: Path, image) -> dict:
    volumes = image.label_volumes()
    counts = image.voxel_counts()
    components = image.components()
    labels = []
    calibration = image.calibration
    offsets = image.label_offsets
    for lab in (int(v) for v in image.label_values):
        sizes = np.asarray(components.get(lab, []))
        labeling = {}
        if calibration is not None:
            labeling = {
                "labeling_offset": offsets[lab],
                "labeling_volume_error_uncalibrated": calibration["relative_error_before"][lab],
                "labeling_volume_error": calibration["relative_error_after"][lab],
            }
        labels.append({
            "label": lab,
            "voxels": int(counts[lab]),
            "volume_mm3": float(volumes[lab]),
            "components": int(len(sizes)),
            "largest_component": int(sizes.max()) if len(sizes) else 0,
            "single_voxel_components": int(np.sum(sizes == 1)),
            **labeling,
        })
    lo, hi = image.bbox
    return {
        "path": os.fspath(path),
        "shape": [int(s) for s in image.shape],
        "spacing": [float(s) for s in image.spacing],
        "origin": [float(s) for s in image.origin],
        "affine": np.asarray(image.affine, float).tolist(),
        "bbox": [np.asarray(lo, float).tolist(), np.asarray(hi, float).tolist()],
        "voxel_volume_mm3": float(abs(np.linalg.det(np.asarray(image.affine)[:3, :3]))),
        "labels": labels,
        "component_connectivity": "6 (face-sharing voxels)",
        "interpolation": image.interpolation,
        "volume_calibrated": bool(image.preserve_volumes),
    }


def _cmd_info(args) -> int:
    path = _input_file(args.input)
    image = _load_image(path)
    summary = _image_summary(path, image)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    fmt = lambda xs: " x ".join(f"{x:g}" for x in xs)  # noqa: E731
    print(f"file     {summary['path']}")
    print(f"shape    {fmt(summary['shape'])} voxels")
    print(f"spacing  {fmt(summary['spacing'])} mm  (voxel volume {summary['voxel_volume_mm3']:g} mm^3)")
    print(f"origin   {fmt(summary['origin'])} mm")
    print("affine   (voxel centre (i, j, k) -> world (x, y, z), RAS)")
    for row in summary["affine"]:
        print("         " + " ".join(f"{v:10.4f}" for v in row))
    print(f"labels   {len(summary['labels'])}; components are {summary['component_connectivity']}")
    print(f"{'label':>8} {'voxels':>10} {'volume mm^3':>14} {'components':>11} {'largest':>10} {'1-voxel':>8}")
    for row in summary["labels"]:
        print(f"{row['label']:>8} {row['voxels']:>10} {row['volume_mm3']:>14.1f} {row['components']:>11} "
              f"{row['largest_component']:>10} {row['single_voxel_components']:>8}")
    if summary["volume_calibrated"]:
        print(f"labeling {summary['interpolation']}, volume-calibrated (labeling volume vs voxels, sampled)")
        print(f"{'label':>8} {'offset':>10} {'uncalibrated':>14} {'calibrated':>11}")
        pct = lambda x: round(100 * x, 2) + 0.0  # noqa: E731  (no "-0.00")
        for row in summary["labels"]:
            print(f"{row['label']:>8} {row['labeling_offset']:>+10.4f} "
                  f"{pct(row['labeling_volume_error_uncalibrated']):>+13.2f}% {pct(row['labeling_volume_error']):>+10.2f}%")
    else:
        print(f"labeling {summary['interpolation']}")
    return 0


# ---------------------------------------------------------------------------------------------
# mesh


class _Progress:
    """Turns the mesher's progress callback into a tqdm bar on stderr.

    The bar appears at the first report, so that a run the library refuses while validating
    its arguments prints its one-line error only.
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar = None
        self._last = 0.0
        # a terminal gets a live bar; a log file or pipe gets a line every few seconds
        self._interval = 0.1 if sys.stderr.isatty() else 5.0

    def __call__(self, info: dict) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=None, unit=" vertices", file=sys.stderr, dynamic_ncols=True,
                            mininterval=self._interval,
                            bar_format="{desc}: {n_fmt}{unit} [{elapsed}{postfix}]")
        self.bar.set_description_str(str(info.get("stage", "meshing")), refresh=False)
        vertices = info.get("vertices")
        if isinstance(vertices, (int, np.integer)):
            self.bar.n = int(vertices)
        postfix = {k: info[k] for k in ("bad_facets", "bad_cells", "iteration", "slivers") if k in info}
        if "done" in info and "of" in info:
            postfix["done"] = f"{info['done']}/{info['of']}"
        self.bar.set_postfix(postfix, refresh=False)
        now = time.monotonic()
        if now - self._last >= self._interval or info.get("stage") == "done":
            self._last = now
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _logging_through(progress: "_Progress"):
    """While the bar may be shown, route log records through tqdm so they do not break its line."""
    if not progress.enabled:
        return contextlib.nullcontext()
    from tqdm.contrib.logging import logging_redirect_tqdm

    return logging_redirect_tqdm()


def _mesh_options(args) -> dict:
    """Parse the options of ``imgmesh mesh`` into the library's values.

    Only their form is checked here; :func:`imgmesh.mesh` validates the values (criteria by
    :meth:`imgmesh.criteria.Criteria.build`, labels against the image), and its errors become
    usage errors.
    """
    options = {
        "facet_size": _positive(args.facet_size, "--facet-size"),
        "facet_distance": _positive(args.facet_distance, "--facet-distance"),
        "cell_size": _positive(args.cell_size, "--cell-size"),
        "sizes": _size_map(args.sizes, "--sizes"),
        "labels": _label_list(args.labels, "--labels"),
        "exclude": _label_list(args.exclude, "--exclude"),
        "smooth": _positive(args.smooth, "--smooth", maximum=MAX_SMOOTH_SIGMA),
        "time_limit": _positive(args.time_limit, "--time-limit", maximum=MAX_TIME_LIMIT),
        "max_vertices": _count(args.max_vertices, "--max-vertices", minimum=8),
        "optimize": parse_optimize(args.optimize),
        "facet_angle": _finite_float(args.facet_angle, "--facet-angle"),
        "radius_edge": _finite_float(args.radius_edge, "--radius-edge"),
        "threads": _threads(args.threads),
    }
    return options


def _deadline_left(args) -> float | None:
    """Seconds left of ``--time-limit`` (None without one)."""
    limit = getattr(args, "time_limit_seconds", None)
    return None if limit is None else args.started + limit - clock()


def _run_progress(progress: "_Progress", guard):
    """The progress callback given to the mesher: the bar, the ``refine`` test checkpoint, and a
    signal that something below swallowed is raised again here."""
    state = {"refining": False}

    def report(info: dict) -> None:
        if guard is not None and guard.received is not None:
            raise Interrupted(guard.received, safety.signal_name(guard.received))
        if not state["refining"] and info.get("stage") in ("seeds", "facets", "cells"):
            state["refining"] = True
            checkpoint("refine")
        progress(info)

    return report


def _cmd_mesh(args) -> int:
    # --threads holds for the whole command: the image's volume calibration runs on them too
    with limited_threads(_threads(args.threads)):
        return _mesh_command(args)


def _mesh_command(args) -> int:
    from . import io as mesh_io

    options = _mesh_options(args)
    input_path = _input_file(args.input)
    output = _output_target(args.output, inputs=[input_path])
    try:
        mesh_io.mesh_format(output)
    except MeshFormatError as exc:
        raise UsageError(f"OUTPUT {exc}") from None
    surfaces = _output_directory(args.surfaces, "--surfaces") if args.surfaces else None
    args.outputs = safety.Outputs([output])
    limit = options["time_limit"]
    guard = getattr(args, "guard", None)
    if limit is not None:
        args.time_limit_seconds = limit
        if guard is not None:  # past this, the run stops wherever it is (SIGALRM) and writes nothing
            guard.arm(args.started + HARD_FACTOR * limit + HARD_SLACK - clock())

    image_options = {"smooth": options["smooth"]} if options["smooth"] else {}
    if args.no_volume_calibration:
        image_options["preserve_volumes"] = False
    image = _load_image(input_path, **image_options)
    meshed = _meshed_labels(image, options["labels"], options["exclude"])
    left = _deadline_left(args)
    if left is not None and left <= 0:
        raise _Stopped(f"the time limit of {limit:g} s ran out while reading {os.fspath(input_path)!r}")

    from . import api
    from .geometry import dihedral_angles
    from .metrics import volume_by_label

    cell_size = options["cell_size"]
    if options["sizes"]:
        default = cell_size if cell_size is not None else api.default_sizes(image)["cell_size"]
        if isinstance(default, dict):  # per-label defaults of the labels meshed: --sizes overrides them
            cell_size = {**{k: v for k, v in default.items() if k == "default" or k in meshed},
                         **options["sizes"]}
        else:
            cell_size = {**options["sizes"], "default": default}
    progress = _Progress(enabled=not args.quiet)
    start = time.perf_counter()
    try:
        with _logging_through(progress):
            result = api.mesh(
                image,
                facet_angle=options["facet_angle"],
                facet_size=options["facet_size"],
                facet_distance=options["facet_distance"],
                cell_radius_edge_ratio=options["radius_edge"],
                cell_size=cell_size,
                labeling=args.labeling,
                labels=options["labels"],
                exclude=options["exclude"],
                optimize=options["optimize"],
                progress=_run_progress(progress, guard),
                time_limit=None if left is None else left * (1.0 - WRITE_SHARE),
                max_vertices=options["max_vertices"],
                threads=options["threads"],
                thin_structures=not args.no_thin_structures,
                fit_volumes=not args.no_volume_fit,
            )
    except (MeshingError, CriteriaError, OracleError) as exc:
        raise UsageError(str(exc)) from exc
    finally:
        progress.close()
    seconds = time.perf_counter() - start
    complete = bool(result.info.get("complete", True))
    if not complete:
        reason = result.info.get("stop_reason") or "a limit was reached"
        if result.n_tets == 0:
            raise _Stopped(f"{reason}; no tetrahedra were made")
        if not args.allow_partial:
            raise _Stopped(f"{reason}; the criteria are not all met (--allow-partial writes such a mesh)")
    elif result.n_tets == 0:
        raise RuntimeError("the mesher returned no tetrahedra")
    # the summary first: writing is the run's last step, and the time limit's hard stop ends
    # with it
    dihedral = dihedral_angles(result.points, result.tets)
    reference = {lab: vol for lab, vol in image.label_volumes().items() if int(lab) in meshed}
    volumes = volume_by_label(result)
    summary = {
        "input": os.fspath(input_path),
        "output": os.fspath(output),
        "vertices": int(result.n_points),
        "tets": int(result.n_tets),
        "interface_triangles": int(len(result.faces)),
        "min_dihedral": float(np.nanmin(dihedral)),
        "max_dihedral": float(np.nanmax(dihedral)),
        "seconds": seconds,
        "complete": complete,
        "stop_reason": result.info.get("stop_reason", ""),
        "labels": [
            {"label": lab, "volume": volumes.get(lab, 0.0), "voxel_volume": ref,
             "relative_error": (volumes.get(lab, 0.0) - ref) / ref if ref else None}
            for lab, ref in sorted((int(k), float(v)) for k, v in reference.items())
        ],
    }
    if surfaces is not None:
        summary["surfaces"] = os.fspath(surfaces)
    checkpoint("write")
    mesh_io.write_mesh(result, output, msh_version=args.msh_version, surfaces_dir=surfaces)
    if guard is not None:
        guard.disarm()
    if args.json:
        print(json.dumps(summary, indent=1))
    elif not args.quiet:
        print(f"wrote {summary['output']}: {summary['vertices']} vertices, {summary['tets']} tets, "
              f"{summary['interface_triangles']} interface triangles in {seconds:.1f} s")
        print(f"dihedral angles {summary['min_dihedral']:.2f} to {summary['max_dihedral']:.2f} degrees")
        if not summary["complete"]:
            print(f"stopped: {result.info.get('stop_reason') or 'a limit was reached'}; the criteria are not all met")
        print(f"{'label':>8} {'mesh mm^3':>14} {'voxels mm^3':>14} {'error':>8}")
        for row in summary["labels"]:
            err = "" if row["relative_error"] is None else f"{100 * row['relative_error']:+.2f}%"
            print(f"{row['label']:>8} {row['volume']:>14.1f} {row['voxel_volume']:>14.1f} {err:>8}")
    return 0 if summary["complete"] else safety.EXIT_INCOMPLETE


# ---------------------------------------------------------------------------------------------
# report, phantom


def _read_mesh(path: Path):
    from .result import Mesh

    try:
        return Mesh.read(path)
    except (MeshReadError, ValueError) as exc:
        raise UsageError(f"MESH {exc}") from exc


def _cmd_report(args) -> int:
    from . import io as mesh_io

    mesh_path = _input_file(args.mesh, "MESH")
    try:
        mesh_io.mesh_format(mesh_path)
    except MeshFormatError as exc:
        raise UsageError(f"MESH {exc}") from None
    image = None
    if args.image:
        image = _load_image(_input_file(args.image, "--image"))
    out = args.out if args.out else os.fspath(mesh_path.with_name(mesh_path.name.split(".")[0] + "_report"))
    out_dir = _output_directory(out, "--out")
    mesh = _read_mesh(mesh_path)

    from .report import write_report

    written = write_report(mesh, out_dir, oracle=image)
    figures = json.loads(Path(written["json"]).read_text())
    if not args.quiet:
        print(f"{mesh_path}: {figures['vertices']} vertices, {figures['tets']} tets, dihedral angles "
              f"{figures['min_dihedral']:.2f} to {figures['max_dihedral']:.2f} degrees, "
              f"{figures['non_manifold_patch_edges']} non-manifold patch edges")
        if image is not None:
            print(f"missing image components: {len(figures['missing_components'])}")
        for kind, path in written.items():
            print(f"wrote {path}")
    return 0


def _cmd_convert(args) -> int:
    from . import io as mesh_io

    mesh_path = _input_file(args.mesh, "MESH")
    output = _output_target(args.output, inputs=[mesh_path])
    for what, path in (("MESH", mesh_path), ("OUTPUT", output)):
        try:
            mesh_io.mesh_format(path)
        except MeshFormatError as exc:
            raise UsageError(f"{what} {exc}") from None
    surfaces = _output_directory(args.surfaces, "--surfaces") if args.surfaces else None
    mesh = _read_mesh(mesh_path)
    mesh_io.write_mesh(mesh, output, msh_version=args.msh_version, surfaces_dir=surfaces)
    if not args.quiet:
        print(f"wrote {output}: {mesh.n_points} vertices, {mesh.n_tets} tets")
    return 0


def _cmd_phantom(args) -> int:
    if args.name not in PHANTOMS:
        raise UsageError(f"NAME: unknown phantom {args.name!r}; use one of {', '.join(PHANTOMS)}")
    spacing = _positive(args.spacing, "--spacing")
    output = _output_target(args.output)
    if not (output.name.endswith(".nii") or output.name.endswith(".nii.gz")):
        raise UsageError(f"OUTPUT {args.output!r}: phantoms are written as NIfTI; use .nii or .nii.gz")
    from oracles import phantoms

    phantom = getattr(phantoms, args.name)()
    phantom.save(output, spacing=spacing)
    if not args.quiet:
        print(f"wrote {output} ({args.name}, spacing {spacing:g})")
    return 0


# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (errors raise :class:`UsageError` instead of exiting)."""
    from . import __version__
    from .gmsh import MSH_VERSIONS
    from .optimize import DEFAULT as DEFAULT_OPTIMIZE, OPTIMIZERS

    parser = _Parser(prog="imgmesh", description="Tetrahedral meshes from segmented volumes.")
    parser.add_argument("--version", action="version", version=f"imgmesh {__version__}")
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    common.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    info = sub.add_parser("info", parents=[common], help="describe a label image",
                          description="Shape, spacing, affine, labels with voxel counts, volumes and "
                                      "connected components of a label image.")
    info.add_argument("input", metavar="INPUT", help="label image (.nii/.nii.gz, .nrrd, .mha, .mhd, "
                                                     ".inr, .npy/.npz, or a DICOM directory)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_cmd_info)

    mesh = sub.add_parser("mesh", parents=[common], help="mesh a label image",
                          description="Mesh a label image; the output format follows OUTPUT's extension "
                                      "(.vtu .vtk .mesh .msh .inp .xdmf .npz).")
    mesh.add_argument("input", metavar="INPUT", help="label image")
    mesh.add_argument("output", metavar="OUTPUT", help="mesh file")
    add_criteria_arguments(mesh)  # the same options as imgmesh batch
    add_threads_argument(mesh, help="numba threads of the mesher's parallel kernels (default 1)")
    mesh.add_argument("--sizes", metavar="L=S,...", help="per-label cell size, e.g. 4=2,5=3")
    mesh.add_argument("--labels", metavar="L,...", help="mesh only these labels")
    mesh.add_argument("--exclude", metavar="L,...", help="mesh all labels but these")
    mesh.add_argument("--optimize", metavar="NAMES", default=",".join(DEFAULT_OPTIMIZE),
                      help="optimizers after refinement, comma-separated, run in the order given: none "
                           f"or some of {', '.join(OPTIMIZERS)} (default {','.join(DEFAULT_OPTIMIZE)})")
    mesh.add_argument("--smooth", metavar="SIGMA", help="label the image by Gaussian-smoothed indicators "
                                                        "(sigma in voxels)")
    mesh.add_argument("--labeling", choices=("volume", "circumcenter"), default="volume",
                      help="tet labels: circumcentre labels plus volume-faithful relabelling (default), "
                           "or circumcentre labels only")
    mesh.add_argument("--no-volume-calibration", action="store_true",
                      help="do not calibrate the labelled-trilinear labeling to the voxel volumes")
    mesh.add_argument("--no-thin-structures", action="store_true",
                      help="mesh at the sizes given even where a label that loses volume is thinner than "
                           "the sampling (by default such places are sampled more finely)")
    mesh.add_argument("--no-volume-fit", action="store_true",
                      help="keep every surface vertex on the image's interface (by default interface "
                           "vertices move a little along their normals so that every piece of every "
                           "label has its voxel volume)")
    mesh.add_argument("--time-limit", metavar="SECONDS",
                      help="bound the whole run, reading to writing (a run stopped by it exits 3 and "
                           "writes nothing unless --allow-partial)")
    mesh.add_argument("--max-vertices", metavar="N",
                      help="refuse criteria estimated to make more vertices, and stop refinement there "
                           "(default: what half of this machine's memory holds)")
    mesh.add_argument("--allow-partial", action="store_true",
                      help="write the mesh of a run stopped by --time-limit or --max-vertices (exit code 3)")
    mesh.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    mesh.add_argument("--msh-version", choices=MSH_VERSIONS, default=MSH_VERSIONS[0],
                      help="Gmsh file version")
    mesh.add_argument("--surfaces", metavar="DIR", help="also write one STL per interface patch into DIR")
    mesh.set_defaults(func=_cmd_mesh)

    report = sub.add_parser("report", parents=[common], help="quality report of a mesh",
                            description="Quality JSON and PNG figures of a mesh file.")
    report.add_argument("mesh", metavar="MESH", help="mesh file written by imgmesh")
    report.add_argument("--image", metavar="INPUT", help="the label image it was made from")
    report.add_argument("--out", metavar="DIR", help="output directory (default: MESH_report beside it)")
    report.set_defaults(func=_cmd_report)

    convert = sub.add_parser("convert", parents=[common], help="convert a mesh file to another format",
                             description="Read a mesh (any format imgmesh writes) and write it in the "
                                         "format of OUTPUT's extension.")
    convert.add_argument("mesh", metavar="MESH")
    convert.add_argument("output", metavar="OUTPUT")
    convert.add_argument("--msh-version", choices=MSH_VERSIONS, default=MSH_VERSIONS[0],
                      help="Gmsh file version")
    convert.add_argument("--surfaces", metavar="DIR", help="also write one STL per interface patch into DIR")
    convert.set_defaults(func=_cmd_convert)

    phantom = sub.add_parser("phantom", parents=[common], help="write a phantom label map",
                             description=f"Write a phantom label map as NIfTI; NAME is one of "
                                         f"{', '.join(PHANTOMS)}.")
    phantom.add_argument("name", metavar="NAME")
    phantom.add_argument("output", metavar="OUTPUT", help=".nii or .nii.gz")
    phantom.add_argument("--spacing", metavar="MM", default="1", help="voxel size (default 1)")
    phantom.set_defaults(func=_cmd_phantom)

    add_batch_parser(sub, parents=[common])
    return parser


def _one_line(text) -> str:
    """A message on one line (some libraries put newlines in theirs)."""
    return " ".join(str(text).split())


def _interrupted_message(args, signum: int) -> str:
    import signal as _signal

    outputs = getattr(args, "outputs", None)
    written = outputs.replaced() if outputs is not None else []
    if signum == getattr(_signal, "SIGALRM", None):
        limit = getattr(args, "time_limit_seconds", None)
        what = f"stopped: the hard time limit ({HARD_FACTOR:g} x {limit:g} s + {HARD_SLACK:g} s) ran out"
    else:
        what = f"interrupted ({safety.signal_name(signum)})"
    if written:
        return f"imgmesh: {what} after {', '.join(map(os.fspath, written))} was written completely"
    return f"imgmesh: {what}; no output written"


def main(argv=None) -> int:
    """Run the command line; returns the exit code (:data:`imgmesh.safety.EXIT_CODES`)."""
    started = clock()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(f"imgmesh: error: {_one_line(exc)}", file=sys.stderr)
        return safety.EXIT_USAGE
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    debug = bool(getattr(args, "debug", False))
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING, stream=sys.stderr,
                        format="imgmesh: %(levelname)s: %(message)s")
    args.started = started
    with safety.SignalGuard() as guard:
        args.guard = guard
        try:
            try:
                return args.func(args)
            finally:
                guard.disarm()
        except BaseException as exc:  # noqa: BLE001 - the one place that turns failures into exit codes
            return _exit_code(args, guard, exc, debug)


def _exit_code(args, guard, exc: BaseException, debug: bool) -> int:
    signum = guard.interruption(exc)
    if signum is not None:
        print(_interrupted_message(args, signum), file=sys.stderr)
        return safety.exit_code_for_signal(signum)
    if isinstance(exc, UsageError):
        print(f"imgmesh: error: {_one_line(exc)}", file=sys.stderr)
        return safety.EXIT_USAGE
    if isinstance(exc, _Stopped):
        print(f"imgmesh: stopped: {_one_line(exc)}; no output written", file=sys.stderr)
        return safety.EXIT_INCOMPLETE
    if isinstance(exc, BrokenPipeError):
        # stdout closed early (``imgmesh info x --json | head``): not a failure of ours.
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return safety.EXIT_OK
    if isinstance(exc, SystemExit):
        raise exc
    if debug:
        traceback.print_exception(type(exc), exc, exc.__traceback__)
    written = getattr(args, "outputs", None)
    written = written.replaced() if written is not None else []
    note = f"; {', '.join(map(os.fspath, written))} was written" if written else ""
    print(f"imgmesh: internal error: {type(exc).__name__}: {_one_line(exc)}{note}"
          + ("" if debug else " (run with --debug for the traceback)"), file=sys.stderr)
    return safety.EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
