"""imgmesh against CGAL Mesh_3 (through pygalmesh) on a labelled image, side by side.

Usage::

    python benchmarks/mesh_image.py [--case NAME[,NAME...]|all] [--pipeline refine|exude|default]
                                    [--image PATH] [--cgal-python PYTHON] [--no-cgal] [--no-warm]
                                    [--fresh-numba-cache] [--keep DIR] [--json]

Each mesher runs in its own subprocess (pygalmesh usually lives in another virtual
environment, see ``benchmarks/README.md``), times its meshing call only (reading the image file and
writing the result excluded; for ours the oracle's construction, i.e. its volume calibration, is
included), records its peak resident memory (``resource.getrusage``) and
writes a ``.vtu``. This script then measures both files with the same code:
:func:`imgmesh.quality` with the label image as oracle (per-label volume against voxel
volume, non-manifold interface patch edges, image components of >= 8 voxels, 26-connected, that
no tet of their label reaches, dihedral angles, radius ratios), i.e. the definitions of
``../shared/tools/meshcheck.py``.

Cases (criteria in CGAL's names; every case has facet_angle 30 and cell_radius_edge_ratio 3):

- ``2mm``: ``sample_volumes/mni_head_labels_2mm.nii.gz``, facet_size 4, facet_distance 1,
  cell_size 4;
- ``1mm``: ``sample_volumes/mni_head_labels_1mm.nii.gz``, facet_size 2, facet_distance 0.5,
  cell_size 3;
- ``partition``: ``sample_volumes/phantom_partition_48labels_1mm.nii.gz`` (48 Voronoi cells
  filling a box, cut by the image border), facet_size 4, facet_distance 1, cell_size 5;
- ``abdomen``: ``sample_volumes/phantom_abdomen_0.7x1.5mm.nii.gz`` (12.6 M voxels of
  0.7 x 0.7 x 1.5 mm: body, liver, vessel tree of radii 1 to 4 mm, tumour, calcifications),
  facet_size 3, facet_distance 0.5, cell_size 4 (fine enough for the thinnest vessels).

``--case all`` runs every case in turn and ends with one summary table; ``--case a,b`` the
ones named.

Pipelines (``--pipeline``):

- ``refine`` (the default): refinement only, ours ``optimize=()``, CGAL ``perturb=False,
  exude=False``;
- ``exude`` (also ``--exude``): then sliver exudation in both, ours ``optimize=("exude",)``,
  CGAL ``exude=True`` (perturbation off in both);
- ``default``: each mesher's default pipeline, ours ``optimize=("perturb", "exude")`` (passed
  explicitly, whatever ``imgmesh.mesh``'s default is), CGAL ``perturb=True, exude=True``
  (pygalmesh's and Mesh_3's defaults, no time limit, sliver bound 0).

CGAL always runs with ``seed=0``. Times are totals of the meshing call (refinement plus
optimization); for ours the split is read from ``mesh.info["seconds"]``. Ours runs twice in one
process: the first call includes loading (or, with ``--fresh-numba-cache``, compiling) the numba
kernels, the second is warm; the warm time is the one compared with CGAL (``--no-warm``: one
call).

``--cgal-python`` (or ``$IMGMESH_CGAL_PYTHON``) names the interpreter that has pygalmesh; by
default the current one is used if it can import pygalmesh, otherwise CGAL is skipped with a
message. Times are wall clock and process CPU time of the meshing call alone; on a shared machine
the CPU times are the fairer comparison (both meshers are single-threaded).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# benchmarks/oracles.py would shadow the oracles package: keep this directory off the path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

CASES = {
    "2mm": {"image": "sample_volumes/mni_head_labels_2mm.nii.gz",
            "criteria": {"facet_angle": 30.0, "facet_size": 4.0, "facet_distance": 1.0,
                         "cell_radius_edge_ratio": 3.0, "cell_size": 4.0}},
    "1mm": {"image": "sample_volumes/mni_head_labels_1mm.nii.gz",
            "criteria": {"facet_angle": 30.0, "facet_size": 2.0, "facet_distance": 0.5,
                         "cell_radius_edge_ratio": 3.0, "cell_size": 3.0}},
    "partition": {"image": "sample_volumes/phantom_partition_48labels_1mm.nii.gz",
                  "criteria": {"facet_angle": 30.0, "facet_size": 4.0, "facet_distance": 1.0,
                               "cell_radius_edge_ratio": 3.0, "cell_size": 5.0}},
    "abdomen": {"image": "sample_volumes/phantom_abdomen_0.7x1.5mm.nii.gz",
                "criteria": {"facet_angle": 30.0, "facet_size": 3.0, "facet_distance": 0.5,
                             "cell_radius_edge_ratio": 3.0, "cell_size": 4.0}},
}

#: --pipeline -> optimizers, ours' names (CGAL: perturb=, exude= from the same names)
PIPELINES = {"refine": (), "exude": ("exude",), "default": ("perturb", "exude")}


# ---------------------------------------------------------------------------------------------
# Workers (run in their own process; print one JSON line on stdout)


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def _scalars(report: dict) -> dict:
    """The JSON-friendly scalar entries of a pass report."""
    return {k: v for k, v in report.items() if isinstance(v, (bool, int, float, str)) or v is None}


def worker_ours(image_path: str, out: str, criteria: dict, runs: int) -> dict:
    criteria = dict(criteria)
    optimize = tuple(criteria.pop("optimize", ()))
    t0 = time.perf_counter()
    import imgmesh
    from oracles import LabeledImage

    from oracles.io import read_labels

    import_seconds = time.perf_counter() - t0
    array, affine = read_labels(image_path)
    times, cpu, meshes = [], [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        # the oracle is built inside the timed block: its volume calibration is part of the job
        image = LabeledImage(array, affine)
        mesh = imgmesh.mesh(image, optimize=optimize, **criteria)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        meshes.append(mesh)
    identical = None
    if runs > 1:
        import numpy as np

        identical = all(np.array_equal(meshes[0].points, m.points) and np.array_equal(meshes[0].tets, m.tets)
                        and np.array_equal(meshes[0].tet_labels, m.tet_labels) for m in meshes[1:])
    mesh = meshes[-1]
    mesh.write(out)
    stage_seconds = {k: float(v) for k, v in (mesh.info.get("seconds") or {}).items()
                     if isinstance(v, (int, float))}
    passes = mesh.info.get("passes") or {}
    optimizers = {name: _scalars(passes.get(name) or {}) for name in optimize}
    optimization = sum(float(optimizers[name].get("seconds") or 0.0) for name in optimize)
    return {"seconds": times[-1], "seconds_first_call": times[0], "seconds_all_calls": times,
            "cpu_seconds": cpu[-1], "cpu_seconds_first_call": cpu[0],
            "optimization_seconds": optimization, "refinement_seconds": times[-1] - optimization,
            "stage_seconds": stage_seconds, "optimizers": optimizers,
            "import_seconds": import_seconds, "runs_identical": identical,
            "complete": bool(mesh.info.get("complete", True)),
            "stop_reason": str(mesh.info.get("stop_reason", "")), "peak_rss_mb": _peak_rss_mb()}


def worker_cgal(image_path: str, out: str, criteria: dict) -> dict:
    import meshio
    import nibabel as nib
    import numpy as np
    import pygalmesh

    img = nib.load(image_path)
    array = np.asarray(img.dataobj)
    values = np.unique(array)
    values = values[values != 0]
    if len(values) > 255:
        raise ValueError(f"{image_path}: {len(values)} labels do not fit in uint8")
    # Labels renumbered 1..n in increasing order (CGAL reports them back as medit:ref).
    vol = np.zeros(array.shape, np.uint8)
    for k, v in enumerate(values, start=1):
        vol[array == v] = k
    spacing = tuple(float(s) for s in img.header.get_zooms()[:3])
    optimize = set(criteria.get("optimize", ()))
    unknown = optimize - {"perturb", "exude"}
    if unknown:
        raise ValueError(f"CGAL worker: optimizers {sorted(unknown)} have no pygalmesh counterpart here")
    t0, c0 = time.perf_counter(), time.process_time()
    mesh = pygalmesh.generate_from_array(
        vol, spacing,
        min_facet_angle=criteria["facet_angle"],
        max_radius_surface_delaunay_ball=criteria["facet_size"],
        max_facet_distance=criteria["facet_distance"],
        max_circumradius_edge_ratio=criteria["cell_radius_edge_ratio"],
        max_cell_circumradius={"default": criteria["cell_size"]},
        perturb="perturb" in optimize, exude="exude" in optimize, seed=0, verbose=False)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    tets = np.concatenate([b.data for b in mesh.cells if b.type == "tetra"])
    refs = np.concatenate([mesh.cell_data["medit:ref"][i] for i, b in enumerate(mesh.cells) if b.type == "tetra"])
    labels = values[refs.astype(np.int64) - 1].astype(np.int32)
    # CGAL works in voxel-index coordinates scaled by the spacing (voxel centre i at i * spacing);
    # map to the image's world coordinates.
    index = mesh.points / np.asarray(spacing)
    points = index @ img.affine[:3, :3].T + img.affine[:3, 3]
    meshio.Mesh(points, [("tetra", tets)], cell_data={"label": [labels]}).write(out)
    return {"seconds": seconds, "cpu_seconds": cpu, "peak_rss_mb": _peak_rss_mb(),
            "pygalmesh_version": getattr(pygalmesh, "__version__", "?")}


# ---------------------------------------------------------------------------------------------
# Driver


def _run_worker(python: str, kind: str, image: Path, out: Path, criteria: dict, extra=(), env=None) -> dict:
    cmd = [python, os.fspath(Path(__file__).resolve()), "--worker", kind, "--image", os.fspath(image),
           "--out", os.fspath(out), "--criteria", json.dumps(criteria), *extra]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if result.returncode != 0:
        raise RuntimeError(f"{kind} worker failed ({result.returncode}):\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def _cgal_python(requested: str | None) -> tuple[str | None, str]:
    python = requested or os.environ.get("IMGMESH_CGAL_PYTHON") or sys.executable
    probe = subprocess.run([python, "-c", "import pygalmesh, meshio, nibabel; print(pygalmesh.__version__)"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        why = (probe.stderr.strip().splitlines() or ["?"])[-1]
        return None, f"CGAL skipped: {python} cannot import pygalmesh, meshio and nibabel ({why}); " \
                     f"install them in a separate venv (benchmarks/README.md) and pass --cgal-python"
    return python, probe.stdout.strip()


def measure(path: Path, image) -> dict:
    """The same figures for any mesh file written by a worker."""
    import meshio
    import numpy as np

    from imgmesh.metrics import quality, radius_ratio
    from imgmesh.result import Mesh

    m = meshio.read(path)
    tets = np.concatenate([b.data for b in m.cells if b.type == "tetra"])
    labels = np.concatenate([m.cell_data["label"][i] for i, b in enumerate(m.cells) if b.type == "tetra"])
    mesh = Mesh.from_tets(m.points, tets, labels)
    q = quality(mesh, image)
    voxel = q["voxel_volume_by_label"]
    errors = {lab: (q["volume_by_label"].get(lab, 0.0) - ref) / ref for lab, ref in voxel.items()}
    rr = radius_ratio(mesh.points, mesh.tets)
    rr = rr[np.isfinite(rr)]
    return {
        "vertices": q["vertices"], "tets": q["tets"],
        "volume_by_label": q["volume_by_label"], "voxel_volume_by_label": voxel,
        "volume_error_by_label": errors,
        "worst_volume_error": max(abs(e) for e in errors.values()),
        "non_manifold_patch_edges": q["non_manifold_patch_edges"],
        "faces_in_more_than_two_tets": q["faces_in_more_than_two_tets"],
        "components": q["components_of_8_voxels_or_more"],
        "missing_components": q["missing_components"],
        "min_dihedral": q["min_dihedral"],
        "tets_under_5_degrees": q["tets_under_5_degrees"],
        "tets_under_10_degrees": q["tets_under_10_degrees"],
        "inverted_or_flat_tets": q["inverted_or_flat_tets"],
        "radius_ratio": {"min": float(rr.min()) if len(rr) else None,
                         "p1": float(np.percentile(rr, 1)) if len(rr) else None,
                         "median": float(np.median(rr)) if len(rr) else None},
        "radius_edge_ratio_max": q["radius_edge_ratio"]["max"],
    }


def _fmt(value, spec):
    return "-" if value is None else format(value, spec)


def _layout(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(widths[0]) if i == 0 else h.rjust(widths[i]) for i, h in enumerate(header))]
    for r in rows:
        lines.append("  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(r)))
    return "\n".join(lines)


def _rr(r) -> str:
    q = r["radius_ratio"]
    return f"{_fmt(q['min'], '.3f')} / {_fmt(q['p1'], '.3f')} / {_fmt(q['median'], '.3f')}"


def table(results: dict) -> str:
    """One case: a column per mesher."""
    names = list(results)
    rows = []

    def row(title, fn, spec):
        rows.append([title] + [_fmt(fn(results[n]), spec) if results[n] else "-" for n in names])

    row("time, wall (s)", lambda r: r["run"]["seconds"], ".1f")
    row("time, CPU (s)", lambda r: r["run"]["cpu_seconds"], ".1f")
    ours = results.get("ours")
    if ours and ours["run"].get("optimizers"):
        run = ours["run"]
        rows.append(["  ours: refinement + optimization (wall s)",
                     f"{run['refinement_seconds']:.1f} + {run['optimization_seconds']:.1f}"] + ["" for _ in names[1:]])
        for name, rep in run["optimizers"].items():
            before, after = rep.get("min_dihedral_before"), rep.get("min_dihedral_after")
            rows.append([f"  ours: {name} (s, min angle before -> after)",
                         f"{_fmt(rep.get('seconds'), '.1f')}, {_fmt(before, '.2f')} -> {_fmt(after, '.2f')}"
                         + ("" if rep.get("complete", True) else " (stopped)")] + ["" for _ in names[1:]])
    if ours:
        first = ours["run"]
        rows.append(["  ours, first call in a fresh process (wall / CPU s)",
                     f"{first['seconds_first_call']:.1f} / {first['cpu_seconds_first_call']:.1f}"]
                    + ["" for _ in names[1:]])
    row("peak memory (MB)", lambda r: r["run"]["peak_rss_mb"], ".0f")
    row("vertices", lambda r: r["vertices"], ",d")
    row("tets", lambda r: r["tets"], ",d")
    labels = sorted({lab for r in results.values() if r for lab in r["voxel_volume_by_label"]})
    for lab in labels:
        row(f"label {lab} volume mm^3 (vs voxels %)",
            lambda r, lab=lab: (f"{r['volume_by_label'].get(lab, 0.0):,.0f} "
                                f"({100 * r['volume_error_by_label'][lab]:+.2f})"), "s")
    row("worst |volume error| (%)", lambda r: 100 * r["worst_volume_error"], ".2f")
    row("non-manifold patch edges", lambda r: r["non_manifold_patch_edges"], "d")
    row("faces in > 2 tets", lambda r: r["faces_in_more_than_two_tets"], "d")
    row("inverted or flat tets", lambda r: r["inverted_or_flat_tets"], "d")
    row("missing components (>= 8 voxels)",
        lambda r: f"{len(r['missing_components'])} of {r['components']}", "s")
    row("min dihedral (deg)", lambda r: r["min_dihedral"], ".2f")
    row("tets under 5 / 10 deg", lambda r: f"{r['tets_under_5_degrees']} / {r['tets_under_10_degrees']}", "s")
    row("radius ratio min / 1% / median", _rr, "s")
    return _layout(["", *names], rows)


def summary_table(reports: list[dict]) -> str:
    """Several cases: a row per case and mesher."""
    header = ["case / mesher", "time s", "CPU s", "tets", "min dih", "<5 deg", "<10 deg",
              "radius ratio min/1%/med", "worst vol %", "NM edges", "missing"]
    rows = []
    for rep in reports:
        for name, r in rep["results"].items():
            if not r:
                rows.append([f"{rep['case']} / {name}"] + ["-"] * (len(header) - 1))
                continue
            rows.append([f"{rep['case']} / {name}", f"{r['run']['seconds']:.1f}", f"{r['run']['cpu_seconds']:.1f}",
                         f"{r['tets']:,}", _fmt(r["min_dihedral"], ".2f"), str(r["tets_under_5_degrees"]),
                         str(r["tets_under_10_degrees"]), _rr(r), f"{100 * r['worst_volume_error']:.2f}",
                         str(r["non_manifold_patch_edges"]), f"{len(r['missing_components'])} of {r['components']}"])
    return _layout(header, rows)


def run_case(name: str, image_path: Path, criteria: dict, args, cgal_python, cgal_note, log) -> dict:
    from oracles import LabeledImage

    image = LabeledImage.from_file(image_path)
    shown = {k: v for k, v in criteria.items() if k != "optimize"}
    print(f"[{name}] {image_path.name}: {' '.join(f'{k}={v:g}' for k, v in shown.items())}; "
          f"pipeline {args.pipeline} (ours optimize={tuple(criteria['optimize'])!r})", file=log, flush=True)
    results: dict = {"ours": None, "CGAL": None}
    with tempfile.TemporaryDirectory() as tmp:
        outdir = Path(args.keep) / name if args.keep else Path(tmp)
        outdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        if args.fresh_numba_cache:
            env["NUMBA_CACHE_DIR"] = os.path.join(tmp, "numba_cache")
        print(f"[{name}] running ours ...", file=log, flush=True)
        run = _run_worker(sys.executable, "ours", image_path, outdir / "ours.vtu", criteria,
                          extra=["--runs", "1" if args.no_warm else "2"], env=env)
        results["ours"] = {"run": run, **measure(outdir / "ours.vtu", image)}
        if cgal_python:
            print(f"[{name}] running CGAL (pygalmesh {cgal_note}) ...", file=log, flush=True)
            run = _run_worker(cgal_python, "cgal", image_path, outdir / "cgal.vtu", criteria)
            results["CGAL"] = {"run": run, **measure(outdir / "cgal.vtu", image)}
    ours, cgal = results["ours"], results["CGAL"]
    ratios = None
    if cgal:
        ratios = {"time": ours["run"]["seconds"] / cgal["run"]["seconds"],
                  "cpu_time": ours["run"]["cpu_seconds"] / cgal["run"]["cpu_seconds"],
                  "vertices": ours["vertices"] / cgal["vertices"]}
    return {"case": name, "image": os.fspath(image_path), "pipeline": args.pipeline, "criteria": criteria,
            "results": results, "ours_over_cgal": ratios, "cgal": cgal_note}


def print_case(report: dict, args) -> None:
    results = report["results"]
    print(f"== {report['case']}: {Path(report['image']).name}, pipeline {report['pipeline']}")
    print(table({k: v for k, v in results.items() if v is not None or k == "CGAL"}))
    run = results["ours"]["run"]
    print(f"ours: first call {run['seconds_first_call']:.1f} s wall"
          + ("" if len(run["seconds_all_calls"]) < 2 else f", warm call {run['seconds']:.1f} s, identical "
             f"arrays: {run['runs_identical']}") + (", fresh numba cache" if args.fresh_numba_cache else "")
          + ("" if run["complete"] else f"; incomplete: {run['stop_reason']}"))
    if len(run["seconds_all_calls"]) > 1:
        print(f"ours: first call minus warm call (numba {'compilation' if args.fresh_numba_cache else 'loading'}) "
              f"{run['seconds_first_call'] - run['seconds']:.1f} s wall, "
              f"{run['cpu_seconds_first_call'] - run['cpu_seconds']:.1f} s CPU (load average now {os.getloadavg()[0]:.1f}: compare CPU seconds on a busy machine)")
    ratios = report["ours_over_cgal"]
    if ratios:
        print(f"ours / CGAL: time {ratios['time']:.2f} (CPU {ratios['cpu_time']:.2f}), "
              f"vertices {ratios['vertices']:.2f}")
    else:
        print(report["cgal"])
    print(flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", default="2mm",
                        help=f"one of {', '.join(CASES)}, several separated by commas, or 'all' (default 2mm)")
    parser.add_argument("--image", help="label image (default: the case's; only with a single case)")
    parser.add_argument("--pipeline", choices=sorted(PIPELINES), default="refine",
                        help="refine: refinement only (default); exude: then exudation in both; "
                             "default: ours optimize=('perturb', 'exude'), CGAL perturb=True, exude=True")
    parser.add_argument("--cgal-python", help="python interpreter with pygalmesh (default: $IMGMESH_CGAL_PYTHON, else this one if it has it)")
    parser.add_argument("--no-cgal", action="store_true", help="run ours only")
    parser.add_argument("--exude", action="store_true", help="same as --pipeline exude")
    parser.add_argument("--no-warm", action="store_true", help="run ours once (the time then includes numba loading)")
    parser.add_argument("--fresh-numba-cache", action="store_true",
                        help="run ours with an empty NUMBA_CACHE_DIR, so the first call includes full compilation")
    parser.add_argument("--keep", metavar="DIR", help="keep the .vtu files in DIR/CASE/")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--worker", choices=("ours", "cgal"), help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--criteria", help=argparse.SUPPRESS)
    parser.add_argument("--runs", type=int, default=2, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        criteria = json.loads(args.criteria)
        if args.worker == "ours":
            out = worker_ours(args.image, args.out, criteria, args.runs)
        else:
            out = worker_cgal(args.image, args.out, criteria)
        print(json.dumps(out))
        return 0

    if args.exude:
        if args.pipeline not in ("refine", "exude"):
            parser.error(f"--exude contradicts --pipeline {args.pipeline}")
        args.pipeline = "exude"
    names = list(CASES) if args.case == "all" else [c.strip() for c in args.case.split(",") if c.strip()]
    unknown = [c for c in names if c not in CASES]
    if unknown or not names:
        parser.error(f"--case {args.case}: unknown case(s) {unknown}; choose from {', '.join(CASES)} or 'all'")
    if args.image and len(names) > 1:
        parser.error("--image goes with a single --case")
    jobs = []
    for name in names:
        image_path = Path(args.image) if args.image else ROOT / CASES[name]["image"]
        if not image_path.is_file():
            parser.error(f"{'--image' if args.image else 'case ' + name}: {image_path}: no such file"
                         + ("" if args.image else " (python sample_volumes/make_phantoms.py builds the phantoms)"))
        criteria = {**CASES[name]["criteria"], "optimize": list(PIPELINES[args.pipeline])}
        jobs.append((name, image_path, criteria))

    log = sys.stderr
    cgal_python, cgal_note = (None, "CGAL skipped (--no-cgal)") if args.no_cgal else _cgal_python(args.cgal_python)
    if not cgal_python:
        print(cgal_note, file=log)
    reports = []
    for name, image_path, criteria in jobs:
        report = run_case(name, image_path, criteria, args, cgal_python, cgal_note, log)
        reports.append(report)
        if not args.json:
            print_case(report, args)
    if args.json:
        print(json.dumps(reports[0] if len(reports) == 1 else {"cases": reports}, indent=1))
        return 0
    if len(reports) > 1:
        print(f"== summary, pipeline {args.pipeline} (times: ours warm call / CGAL, wall and CPU s)")
        print(summary_table(reports))
    return 0


if __name__ == "__main__":
    sys.exit(main())
