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
minute; ``conftest.py`` starts it on the second core after the session's second warm-up).
"""
from __future__ import annotations

import json

import pytest
from _compile_child import CompileChild


@pytest.mark.slow
def test_serial_mesh_compiles_each_kernel_once_and_no_parallel_form(request):
    thread = getattr(request.config, "_imgmesh_compile_thread", None)
    if thread is not None:
        thread.join()  # the child starts after the session's second warm-up (conftest.py)
    child = getattr(request.config, "_imgmesh_compile_child", None) or CompileChild()
    request.config._imgmesh_compile_child = None
    code, out, err = child.result()
    assert code == 0, err
    rows = json.loads(out.strip().splitlines()[-1])
    used = [r for r in rows if r["signatures"]]
    assert len(used) > 80  # the run went through the oracle, triangulation, refinement and repair
    several = {r["kernel"]: r["signatures"] for r in used if len(r["signatures"]) > 1}
    assert not several, f"kernels compiled more than once: {several}"
    parallel = [r["kernel"] for r in used if r["parallel"]]
    assert not parallel, f"parallel forms compiled in a serial run: {parallel}"
