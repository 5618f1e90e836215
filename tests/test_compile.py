"""Cold start: a serial mesh compiles every kernel once and no parallel form.

The first run on a machine pays numba's compilation of every kernel it calls, once per
signature. A kernel called with a literal argument (``-1``, ``False``, a counter starting at 0)
from another kernel, or once with int32 and once with int64 arrays, is compiled once per
variant (issue 11: the topology repair's ``_consider`` was compiled six times, 12 s of CPU). In
a child process (so that no other test's calls count) with an empty numba cache (a kernel loaded
from the cache does not load the kernels it calls, so only a compilation shows them all), this
meshes a small three-label image with numba limited to one thread (as ``imgmesh mesh`` runs by
default) and reads every kernel of ``imgmesh`` and ``oracles`` afterwards: each has at most one
signature, no ``parallel=True`` kernel has any, nor the predicates' expansion stage (compiled
on first use). Which kernels compile depends only on which are called, not on the image's size. No timing is involved (the child compiles for about a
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
    # the predicates' expansion stage is compiled on first use only (object mode): the far
    # corners in general position and the zero rules keep a run on a voxel grid out of it
    rare = {r["kernel"]: r["signatures"] for r in rows
            if r["kernel"].rsplit(".", 1)[-1] in ("orient3d_expansion", "power_test_expansion")}
    assert len(rare) == 2, rare
    assert not any(rare.values()), f"the expansion stage was compiled: {rare}"


# ----------------------------------------------------------------------------- Python wrappers
# A kernel that only other kernels call is compiled without numba's CPython wrapper
# (``no_cpython_wrapper=True``): the wrapper, which unboxes Python arguments, is a function of
# its own for LLVM to build and optimise, and skipping it on the 120-odd kernels that never
# see Python cut a cold 2 mm head run's compilation by about 13% (65.6 -> 57.1 s of CPU). Such
# a kernel must never be called from Python: numba then crashes the process (no exception).
# The checks below read the source (no import): every kernel of imgmesh/ and oracles/ that no
# Python code names (outside kernels, in the packages, tests, benchmarks, examples and
# notebooks) goes without the wrapper, and every kernel without it is named by kernels only.

import ast  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _is_kernel(node) -> bool:
    for d in node.decorator_list:
        f = d.func if isinstance(d, ast.Call) else d
        if (f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")) == "njit":
            return True
    return False


def _without_wrapper(node) -> bool:
    return any(isinstance(d, ast.Call) and any(k.arg == "no_cpython_wrapper" and getattr(k.value, "value", False)
                                               for k in d.keywords) for d in node.decorator_list)


def _sources():
    for folder in ("imgmesh", "oracles", "tests", "benchmarks", "examples"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            yield path, path.read_text(encoding="utf-8")
    import json

    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
        code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
        yield path, "\n".join(line for line in code.splitlines() if not line.lstrip().startswith(("%", "!")))


def _kernels_and_python_names():
    """``({name: [(path, without wrapper)]}`` of the packages' module-level kernels, the names
    Python code uses outside kernels, the calls of ``.py_func``)."""
    kernels, python, py_func = {}, set(), []
    for path, text in _sources():
        in_package = path.relative_to(ROOT).parts[0] in ("imgmesh", "oracles")
        tree = ast.parse(text)

        def visit(node, in_kernel, top):
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    kernel = _is_kernel(child)
                    if kernel and in_package and top:
                        kernels.setdefault(child.name, []).append((path, _without_wrapper(child)))
                    visit(child, in_kernel or kernel, False)
                    continue
                if not in_kernel:
                    if isinstance(child, ast.Name):
                        python.add(child.id)
                    elif isinstance(child, ast.Attribute):
                        python.add(child.attr)
                        if child.attr == "py_func" and isinstance(node, ast.Call) and node.func is child:
                            py_func.append(path)
                    elif isinstance(child, ast.ImportFrom) and not in_package:
                        python.update(a.asname or a.name for a in child.names)
                visit(child, in_kernel, top and isinstance(child, (ast.If, ast.Try)))

        visit(tree, False, True)
    return kernels, python, py_func


def test_kernels_called_from_kernels_only_have_no_python_wrapper():
    kernels, python, py_func = _kernels_and_python_names()
    assert len(kernels) > 150
    # a kernel's py_func would call the kernels it names from Python
    assert not py_func, f".py_func called (use NUMBA_DISABLE_JIT, as test_nojit.py does): {py_func}"
    crash = sorted(f"{p.relative_to(ROOT)}::{name}" for name, defs in kernels.items() if name in python
                   for p, bare in defs if bare)
    assert not crash, f"kernels without a Python wrapper that Python code names (numba would crash): {crash}"
    missing = sorted(f"{p.relative_to(ROOT)}::{name}" for name, defs in kernels.items() if name not in python
                     for p, bare in defs if not bare)
    assert not missing, f"kernels only kernels call, compiled with a Python wrapper they never use: {missing}"
