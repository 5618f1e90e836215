"""The cold-start check's child process (:mod:`test_compile`), started early.

The child compiles every kernel a serial mesh uses into an empty numba cache, about a minute of
one core. When the session collects ``test_compile``, ``conftest.py`` starts it on the second core
once the session's second warm-up has ended (so that it compiles beside the tests instead of after
them) and the test, which runs last, waits for it.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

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


class CompileChild:
    """The child running in its own empty numba cache; :meth:`result` waits for its output."""

    def __init__(self):
        self.cache = tempfile.mkdtemp(prefix="imgmesh-compile-test-")
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        env["NUMBA_CACHE_DIR"] = self.cache
        # its output goes to files (a pipe nobody reads before the end could fill and block it)
        self.out = Path(self.cache) / "stdout.txt"
        self.err = Path(self.cache) / "stderr.txt"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.process = subprocess.Popen([sys.executable, "-c", CHILD], env=env, cwd=REPO, stdout=out,
                                            stderr=err, text=True)

    def result(self) -> tuple[int, str, str]:
        """``(returncode, stdout, stderr)`` once the child has ended; its cache is removed."""
        try:
            code = self.process.wait()
            return code, self.out.read_text(), self.err.read_text()
        finally:
            shutil.rmtree(self.cache, ignore_errors=True)

    def stop(self) -> None:
        """End the child if it still runs (a session that never reached the test)."""
        if self.process.poll() is None:
            self.process.kill()
        self.result()
