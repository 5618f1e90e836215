"""Where a cold start's numba compilation goes: per kernel, signatures and seconds.

Usage::

    python benchmarks/compile_profile.py [--case 2mm] [--pipeline refine|default] [--top 20]
                                         [--cache-dir DIR] [--no-warm] [--json PATH]

Runs, in this process, with an empty numba cache (a fresh temporary ``NUMBA_CACHE_DIR``, set
before numba is imported, as ``benchmarks/mesh_image.py --fresh-numba-cache`` does; ``--cache-dir``
names another, e.g. a warm one), the import of imgmesh, then ``imgmesh.mesh`` on a case of
``benchmarks/mesh_image.py`` (the oracle built inside the timed call) and, unless ``--no-warm``, the
same call again (warm). Numba's event API (``numba:compile``, ``numba:llvm_lock``) gives, for every
dispatcher compiled, the number of signatures compiled and its own time (wall and process CPU;
*self* time: the compilation of the kernels it calls, which numba does first, is counted to
those), of which LLVM; the time spent writing each kernel to the cache is counted beside it.

Printed: the top kernels by self CPU time, then the totals: kernels and signatures compiled,
compile CPU/wall (the sum of self times), the first and warm calls (wall / CPU), and the kernels
compiled with more than one signature, or compiled with ``parallel=True``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# benchmarks/oracles.py would shadow the oracles package: keep this directory off the path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))


def _name(dispatcher) -> str:
    fn = dispatcher.py_func
    return f"{fn.__module__}.{fn.__qualname__}"


class CompileProfile:
    """Listener for ``numba:compile`` and ``numba:llvm_lock``: self times per dispatcher."""

    def __init__(self):
        self.stack = []  # [name, wall0, cpu0, child_wall, child_cpu, llvm]
        self.rows = defaultdict(lambda: {"signatures": [], "wall": 0.0, "cpu": 0.0, "llvm": 0.0,
                                         "cache_write": 0.0, "parallel": False})
        self.llvm_stack = []
        self.llvm_outside = 0.0

    # numba.core.event.Listener interface (duck-typed, installed below)
    def on_start(self, event):
        if event.kind == "numba:compile":
            d = event.data["dispatcher"]
            name = _name(d)
            row = self.rows[name]
            row["signatures"].append([str(a) for a in event.data["args"]])
            row["parallel"] = bool(getattr(d, "targetoptions", {}).get("parallel"))  # (object-mode blocks have none)
            self.stack.append([name, time.perf_counter(), time.process_time(), 0.0, 0.0])
        else:
            self.llvm_stack.append(time.process_time())

    def on_end(self, event):
        if event.kind == "numba:compile":
            name, w0, c0, cw, cc = self.stack.pop()
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            row = self.rows[name]
            row["wall"] += wall - cw
            row["cpu"] += cpu - cc
            if self.stack:
                self.stack[-1][3] += wall
                self.stack[-1][4] += cpu
        else:
            dt = time.process_time() - self.llvm_stack.pop()
            if self.stack:
                self.rows[self.stack[-1][0]]["llvm"] += dt
            else:
                self.llvm_outside += dt


def install(profile: CompileProfile):
    """Install ``profile`` for numba's compile and LLVM events, and time cache writes."""
    from numba.core import caching, event

    class _L(event.Listener):
        def on_start(self, ev):
            profile.on_start(ev)

        def on_end(self, ev):
            profile.on_end(ev)

    listener = _L()
    event.register("numba:compile", listener)
    event.register("numba:llvm_lock", listener)
    original = caching.Cache.save_overload

    def save_overload(self, sig, data):
        c0 = time.process_time()
        try:
            return original(self, sig, data)
        finally:
            fn = self._py_func
            profile.rows[f"{fn.__module__}.{fn.__qualname__}"]["cache_write"] += time.process_time() - c0

    caching.Cache.save_overload = save_overload


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", default="2mm")
    parser.add_argument("--pipeline", default="refine", choices=("refine", "exude", "default"))
    parser.add_argument("--top", type=int, default=20)
    parser.add_argument("--cache-dir", help="NUMBA_CACHE_DIR to use (default: a fresh empty one)")
    parser.add_argument("--no-warm", action="store_true", help="one call only")
    parser.add_argument("--json", metavar="PATH", help="also write every row as JSON")
    args = parser.parse_args(argv)
    if "numba" in sys.modules:
        raise SystemExit("numba already imported: NUMBA_CACHE_DIR cannot be set")
    tmp = None
    if args.cache_dir:
        os.environ["NUMBA_CACHE_DIR"] = args.cache_dir
    else:
        tmp = tempfile.TemporaryDirectory(prefix="numba_cache_")
        os.environ["NUMBA_CACHE_DIR"] = tmp.name

    import numba  # noqa: F401  (after NUMBA_CACHE_DIR)

    profile = CompileProfile()
    install(profile)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from mesh_image import CASES, PIPELINES

    sys.path.pop(0)
    case = CASES[args.case]
    w0, c0 = time.perf_counter(), time.process_time()
    import imgmesh
    from oracles import LabeledImage
    from oracles.io import read_labels

    imports = (time.perf_counter() - w0, time.process_time() - c0)
    compiled_at_import = sum(len(r["signatures"]) for r in profile.rows.values())
    array, affine = read_labels(str(ROOT / case["image"]))
    calls = []
    for _ in range(1 if args.no_warm else 2):
        w0, c0 = time.perf_counter(), time.process_time()
        mesh = imgmesh.mesh(LabeledImage(array, affine), optimize=PIPELINES[args.pipeline], **case["criteria"])
        calls.append((time.perf_counter() - w0, time.process_time() - c0))

    rows = sorted(profile.rows.items(), key=lambda kv: -(kv[1]["cpu"] + kv[1]["cache_write"]))
    print(f"case {args.case}, pipeline {args.pipeline}, NUMBA_CACHE_DIR {os.environ['NUMBA_CACHE_DIR']}"
          f"{' (fresh)' if tmp else ''}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    print(f"{'kernel':60s} {'sigs':>4s} {'CPU s':>7s} {'LLVM s':>7s} {'cache s':>7s} {'wall s':>7s}")
    for name, r in rows[:args.top]:
        print(f"{name[-60:]:60s} {len(r['signatures']):4d} {r['cpu']:7.2f} {r['llvm']:7.2f} "
              f"{r['cache_write']:7.2f} {r['wall']:7.2f}" + ("  parallel" if r["parallel"] else ""))
    n_sig = sum(len(r["signatures"]) for r in profile.rows.values())
    cpu = sum(r["cpu"] for r in profile.rows.values())
    wall = sum(r["wall"] for r in profile.rows.values())
    llvm = sum(r["llvm"] for r in profile.rows.values())
    cache = sum(r["cache_write"] for r in profile.rows.values())
    print(f"\n{len(profile.rows)} kernels, {n_sig} signatures compiled ({compiled_at_import} at import); "
          f"compile CPU {cpu:.1f} s (LLVM {llvm:.1f} s) + cache writes {cache:.1f} s, wall {wall:.1f} s")
    print(f"import {imports[0]:.1f} s wall / {imports[1]:.1f} s CPU; first call {calls[0][0]:.1f} s wall / "
          f"{calls[0][1]:.1f} s CPU" + ("" if len(calls) < 2 else
                                         f"; warm call {calls[1][0]:.1f} s / {calls[1][1]:.1f} s; "
                                         f"first - warm {calls[0][0] - calls[1][0]:.1f} s wall / "
                                         f"{calls[0][1] - calls[1][1]:.1f} s CPU"))
    print(f"vertices {mesh.points.shape[0]}, tets {mesh.tets.shape[0]}")
    multi = [(n, r) for n, r in rows if len(r["signatures"]) > 1]
    if multi:
        print("\nkernels compiled with more than one signature (the arguments that differ):")
        for name, r in multi:
            sigs = r["signatures"]
            differ = [i for i in range(max(map(len, sigs)))
                      if len({s[i] if i < len(s) else "-" for s in sigs}) > 1]
            print(f"  {name} ({len(sigs)}, {r['cpu']:.2f} s): " + " | ".join(
                ", ".join(f"#{i} {s[i] if i < len(s) else '-'}" for i in differ) for s in sigs))
    par = [n for n, r in rows if r["parallel"]]
    print("\nparallel forms compiled: " + (", ".join(par) if par else "none"))
    if args.json:
        Path(args.json).write_text(json.dumps({
            "case": args.case, "pipeline": args.pipeline, "load": os.getloadavg()[0],
            "import": imports, "calls": calls, "kernels": {n: dict(r) for n, r in rows}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
