"""Cold start: a serial mesh compiles every kernel once and no parallel form.

The first run on a machine pays numba's compilation of every kernel it calls, once per
signature. A kernel called with a literal argument (``-1``, ``False``, a counter starting at 0)
from another kernel, or once with int32 and once with int64 arrays, is compiled once per
variant (issue 11: the topology repair's ``_consider`` was compiled six times, 12 s of CPU). In
a child process (so that no other test's calls count) with an empty numba cache (a kernel loaded
from the cache does not load the kernels it calls, so only a compilation shows them all), this
meshes a small three-label image with numba limited to one thread (as ``imgmesh mesh`` runs by
default) and reads every kernel of ``imgmesh`` and ``oracles`` afterwards: each has at most one
signature, and no ``parallel=True`` kernel has any. Which kernels compile depends only on which
are called, not on the image's size. No timing is involved (the child compiles for about a
minute).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys
import numba
from numba.core.registry import CPUDispatcher

numba.set_num_threads(1)
import numpy as np
import imgmesh
from oracles import LabeledImage

i, j, k = np.indices((24, 24, 24))
r2 = (i - 11.5) ** 2 + (j - 11.5) ** 2 + (k - 11.5) ** 2
grid = np.zeros((24, 24, 24), np.uint8)
grid[r2 < 10.0 ** 2] = 1
grid[(r2 < 10.0 ** 2) & (i > 16)] = 3
grid[r2 < 5.0 ** 2] = 2
image = LabeledImage(grid, np.diag([2.0, 2.0, 2.0, 1.0]))
imgmesh.mesh(image, facet_size=4, facet_distance=1, cell_size=4, facet_angle=30,
             cell_radius_edge_ratio=3, optimize=())
seen, rows = set(), []
for name, module in list(sys.modules.items()):
    if not name.split(".")[0] in ("imgmesh", "oracles") or module is None:
        continue
    for obj in list(vars(module).values()):
        if isinstance(obj, CPUDispatcher) and id(obj) not in seen:
            seen.add(id(obj))
            rows.append({"kernel": obj.py_func.__module__ + "." + obj.py_func.__qualname__,
                         "signatures": [str(s) for s in obj.signatures],
                         "parallel": bool(obj.targetoptions.get("parallel"))})
print(json.dumps(rows))
"""


@pytest.mark.slow
def test_serial_mesh_compiles_each_kernel_once_and_no_parallel_form(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba_cache")
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, cwd=REPO, capture_output=True,
                         text=True, check=True)
    rows = json.loads(out.stdout.strip().splitlines()[-1])
    used = [r for r in rows if r["signatures"]]
    assert len(used) > 80  # the run went through the oracle, triangulation, refinement and repair
    several = {r["kernel"]: r["signatures"] for r in used if len(r["signatures"]) > 1}
    assert not several, f"kernels compiled more than once: {several}"
    parallel = [r["kernel"] for r in used if r["parallel"]]
    assert not parallel, f"parallel forms compiled in a serial run: {parallel}"
