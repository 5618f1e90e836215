"""The import structure of the packages ``imgmesh`` (with its subpackages) and ``oracles``.

The modules are found by walking the source tree and read with :mod:`ast`; nothing is
imported to build the graph, so a broken or cyclic tree is reported rather than crashing.

Rules checked (issue 9):

- **No import cycle.** Every ``import`` statement anywhere in a module counts, also inside
  functions, ``if`` blocks and ``try`` blocks (a function-level import is still a dependency,
  it only hides the cycle until the function runs). ``import a.b.c`` is an edge to ``a.b.c``;
  ``from p import n`` is an edge to ``p.n`` when that is a module of the tree, else to ``p``;
  relative imports are resolved against the importing module's package. Edges from a
  package's ``__init__`` to its own submodules count like any other; importing a submodule
  does *not* add an edge to its parent packages' ``__init__`` (Python runs them, but the
  dependency is on the submodule).
- **No private names across modules.** No module imports a private name (a leading ``_``,
  dunders excepted) of another module, neither ``from .x import _name`` nor ``x._name``
  through a module alias bound by an import.
- **Private modules stay home.** A private module ``_x.py`` (or a private subpackage) is
  imported only by modules in its own directory: ``imgmesh/refine.py`` may import
  ``imgmesh/_refine.py``, ``imgmesh/delaunay/triangulation.py`` may import
  ``imgmesh/delaunay/_insert.py``, but no module outside ``imgmesh/delaunay/`` may import
  ``imgmesh/delaunay/_insert.py`` (and ``imgmesh/__init__.py``, whose directory is
  ``imgmesh/``, may not either).
- ``imgmesh.quality`` and ``imgmesh.mesh`` are plain functions, and no module of those names
  exists (no callable-module trick).

The checking functions are exercised on small synthetic trees written to ``tmp_path`` first,
so that a passing test on the real tree means something.
"""
from __future__ import annotations

import ast
import importlib.util
import sys
import textwrap
import types
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGES = ("imgmesh", "oracles")


# ---------------------------------------------------------------------------- the analysis
@dataclass(frozen=True)
class Module:
    name: str
    path: Path
    is_package: bool
    rel: str  # the file's path from the directory holding the top-level package

    @property
    def directory(self) -> str:
        """Dotted name of the package whose directory holds this module's file."""
        return self.name if self.is_package else self.name.rpartition(".")[0]


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # module of the tree the statement depends on
    line: int
    names: tuple  # the names taken from ``target`` by ``from target import ...`` (not submodules)


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def find_modules(package_dirs) -> dict[str, Module]:
    """Every module of the packages rooted at ``package_dirs`` (directories with an
    ``__init__.py``), subpackages included, by dotted name."""
    modules: dict[str, Module] = {}

    def walk(directory: Path, dotted: str, root: Path) -> None:
        init = directory / "__init__.py"
        modules[dotted] = Module(dotted, init, True, init.relative_to(root).as_posix())
        for entry in sorted(directory.iterdir()):
            if entry.is_dir() and (entry / "__init__.py").is_file():
                walk(entry, f"{dotted}.{entry.name}", root)
            elif entry.is_file() and entry.suffix == ".py" and entry.name != "__init__.py":
                name = f"{dotted}.{entry.stem}"
                modules[name] = Module(name, entry, False, entry.relative_to(root).as_posix())

    for d in package_dirs:
        d = Path(d)
        assert (d / "__init__.py").is_file(), f"{d} is not a package directory"
        walk(d, d.name, d.parent)
    return modules


def _resolve_from(module: Module, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    parts = module.directory.split(".")
    if node.level - 1 >= len(parts):
        raise ImportError(f"{module.path}:{node.lineno}: relative import beyond the top-level package")
    base = ".".join(parts[: len(parts) - (node.level - 1)])
    return f"{base}.{node.module}" if node.module else base


def find_imports(modules: dict[str, Module]):
    """Every import of every module that targets a module of the tree.

    Returns
    -------
    imports : list of Import
    attribute_uses : list of (source, target, line, attribute)
        ``alias.attr`` where ``alias`` was bound by an import to module ``target`` of the tree
        and ``target.attr`` is not itself a module.
    unresolved : list of (source, line, dotted)
        ``import x.y`` of a name under one of the packages that is not a module of the tree.
    """
    tops = {name.split(".")[0] for name in modules}
    imports, attribute_uses, unresolved = [], [], []
    for mod in modules.values():
        tree = ast.parse(mod.path.read_text(encoding="utf-8"), filename=str(mod.path))
        aliases: dict[str, str] = {}  # local name -> module of the tree it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] not in tops:
                        continue
                    if alias.name not in modules:
                        unresolved.append((mod.name, node.lineno, alias.name))
                        continue
                    imports.append(Import(mod.name, alias.name, node.lineno, ()))
                    if alias.asname:
                        aliases[alias.asname] = alias.name
                    else:  # ``import a.b.c`` binds ``a``
                        aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve_from(mod, node)
                in_tree = base in modules
                names = []
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    if sub in modules:
                        imports.append(Import(mod.name, sub, node.lineno, ()))
                        aliases[alias.asname or alias.name] = sub
                    else:
                        names.append(alias.name)
                if names:
                    if in_tree:
                        imports.append(Import(mod.name, base, node.lineno, tuple(names)))
                    else:
                        # outside the tree (numpy, ...): no edge, but the private-name rule holds
                        imports.append(Import(mod.name, "", node.lineno, tuple(f"{base}:{n}" for n in names)))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute):
                chain = []
                value = node
                while isinstance(value, ast.Attribute):
                    chain.append(value.attr)
                    value = value.value
                if not isinstance(value, ast.Name) or value.id not in aliases:
                    continue
                chain.reverse()
                target = aliases[value.id]
                # descend through submodules (``imgmesh.delaunay.triangulation.x``) to the
                # first attribute that is not a module: that is the name used from ``target``
                for attr in chain:
                    if f"{target}.{attr}" not in modules:
                        attribute_uses.append((mod.name, target, node.lineno, attr))
                        break
                    target = f"{target}.{attr}"
    imports = [i for i in imports if i.target != i.source]  # ``from . import x`` inside x
    return imports, attribute_uses, unresolved


def import_graph(modules):
    """``{module: {target: line}}`` over the modules of the tree (first line per edge)."""
    imports, _, _ = find_imports(modules)
    graph: dict[str, dict[str, int]] = {name: {} for name in modules}
    for imp in imports:
        if imp.target:
            graph[imp.source].setdefault(imp.target, imp.line)
    return graph


def find_cycles(graph) -> list[list[str]]:
    """One cycle (a list of modules, first == last) per strongly connected component with more
    than one module, in a deterministic order (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        components.append(sorted(comp))
    cycles = []
    for comp in sorted(components):
        members = set(comp)
        start = comp[0]
        # shortest path start -> ... -> start inside the component (breadth-first)
        parent = {start: None}
        queue = [start]
        found = None
        while queue and found is None:
            nxt = []
            for v in queue:
                for w in sorted(graph[v]):
                    if w not in members:
                        continue
                    if w == start:
                        found = v
                        break
                    if w not in parent:
                        parent[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            queue = nxt
        chain = []
        v = found
        while v is not None:  # found, parent(found), ..., start
            chain.append(v)
            v = parent[v]
        cycles.append(chain[::-1] + [start])
    return cycles


def describe_cycle(cycle, graph, modules) -> str:
    steps = []
    for a, b in zip(cycle, cycle[1:]):
        steps.append(f"{a} -> {b} ({modules[a].rel}:{graph[a][b]})")
    return " ; ".join(steps)


def private_violations(modules) -> list[str]:
    """Imports of private names of other modules and of private modules from elsewhere."""
    imports, attribute_uses, _ = find_imports(modules)
    out = []
    for imp in imports:
        src = modules[imp.source]
        where = f"{src.rel}:{imp.line}"
        for name in imp.names:
            base, _, bare = name.rpartition(":") if ":" in name else (imp.target, "", name)
            if _is_private(bare):
                out.append(f"{where}: private name {bare!r} of {base or imp.target} imported by {imp.source}")
        if imp.target:
            parts = imp.target.split(".")
            for k in range(1, len(parts)):
                if _is_private(parts[k]):
                    owner = ".".join(parts[:k])
                    inside = ".".join(parts[: k + 1])
                    home = src.directory
                    if home != owner and home != inside and not home.startswith(inside + "."):
                        out.append(f"{where}: private module {imp.target} imported by {imp.source} "
                                   f"(outside {owner.replace('.', '/')}/)")
                    break
    for source, target, line, attr in attribute_uses:
        if _is_private(attr) and target != source:
            out.append(f"{modules[source].rel}:{line}: private name {attr!r} of {target} used by {source}")
    return sorted(set(out))


def _package_dirs():
    dirs = []
    for top in PACKAGES:
        spec = importlib.util.find_spec(top)  # a top-level spec: the package is not imported
        assert spec is not None and spec.submodule_search_locations, f"package {top} not found"
        dirs.append(Path(list(spec.submodule_search_locations)[0]))
    return dirs


# ---------------------------------------------------------------------- synthetic trees
def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text), encoding="utf-8")


def test_cycle_finder_on_synthetic_tree(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "from .api import run\n",
        "pkg/api.py": "from . import engine\n",
        "pkg/engine.py": """\
            import numpy as np

            def f():
                from .api import run  # a function-level import closes the cycle
                return run
            """,
        "pkg/sub/__init__.py": "",
        "pkg/sub/leaf.py": "from .. import api\nimport pkg.sub.other\n",
        "pkg/sub/other.py": "from ..errors import E\n",
        "pkg/errors.py": "class E(Exception):\n    pass\n",
    })
    modules = find_modules([tmp_path / "pkg"])
    assert set(modules) == {"pkg", "pkg.api", "pkg.engine", "pkg.errors", "pkg.sub", "pkg.sub.leaf",
                            "pkg.sub.other"}
    graph = import_graph(modules)
    assert graph["pkg"] == {"pkg.api": 1}
    assert graph["pkg.api"] == {"pkg.engine": 1}   # from . import engine -> the submodule
    assert graph["pkg.engine"] == {"pkg.api": 4}   # numpy is outside the tree
    assert graph["pkg.sub.leaf"] == {"pkg.api": 1, "pkg.sub.other": 2}  # no edge to pkg.sub / pkg
    assert graph["pkg.sub.other"] == {"pkg.errors": 1}
    cycles = find_cycles(graph)
    assert cycles == [["pkg.api", "pkg.engine", "pkg.api"]]
    text = describe_cycle(cycles[0], graph, modules)
    assert "pkg/api.py:1" in text and "pkg/engine.py:4" in text

    # no cycle once the function-level import goes
    (tmp_path / "pkg/engine.py").write_text("def f():\n    return 1\n")
    assert find_cycles(import_graph(find_modules([tmp_path / "pkg"]))) == []


def test_cycle_finder_counts_init_edges_and_non_submodule_names(tmp_path):
    # pkg/__init__ -> pkg.a -> pkg (``from pkg import VERSION`` is not a submodule)
    _write(tmp_path, {
        "pkg/__init__.py": "VERSION = 1\nfrom . import a\n",
        "pkg/a.py": "from pkg import VERSION\n",
        "pkg/b.py": "from pkg.c import thing\n",
        "pkg/c.py": "if True:\n    try:\n        from . import b\n    except ImportError:\n        pass\n",
        "pkg/d/__init__.py": "from .e import x\n",
        "pkg/d/e.py": "from . import f\n",
        "pkg/d/f.py": "x = 0\n",
    })
    graph = import_graph(find_modules([tmp_path / "pkg"]))
    assert graph["pkg.a"] == {"pkg": 1}
    assert graph["pkg.d.e"] == {"pkg.d.f": 1}  # importing a sibling is no edge to pkg.d
    assert find_cycles(graph) == [["pkg", "pkg.a", "pkg"], ["pkg.b", "pkg.c", "pkg.b"]]


def test_longer_cycle_is_listed_in_edge_order(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from . import b\n",
        "pkg/b.py": "import pkg.c\n",
        "pkg/c.py": "from .a import z\n",
        "pkg/x.py": "from . import a\n",
    })
    graph = import_graph(find_modules([tmp_path / "pkg"]))
    assert find_cycles(graph) == [["pkg.a", "pkg.b", "pkg.c", "pkg.a"]]


def test_private_rules_on_synthetic_tree(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "__version__ = '1'\n__all__ = []\n",
        "pkg/geo.py": "_EDGES = 1\nEDGES = 2\n",
        "pkg/_geo.py": "",
        "pkg/quality.py": "from .geo import _EDGES, EDGES\nfrom . import _geo\nfrom numpy.core import _umath\n",
        "pkg/uses.py": "from . import geo\nimport pkg.geo as G\nimport pkg\nx = geo._EDGES + G.EDGES + geo.__name__.__len__()\n"
                       "y = G._hidden.real + pkg.geo._deep.x + pkg.sub.tri.run\n",
        "pkg/sub/__init__.py": "from .. import _geo\n",
        "pkg/sub/tri.py": "from . import _ins as K\nfrom ._ins import run\nK.run()\n",
        "pkg/sub/_ins.py": "def run():\n    pass\n",
        "pkg/other.py": "from .sub._ins import run\nfrom .sub import _ins\nfrom . import __version__\n",
    })
    found = private_violations(find_modules([tmp_path / "pkg"]))
    assert found == sorted([
        "pkg/other.py:1: private module pkg.sub._ins imported by pkg.other (outside pkg/sub/)",
        "pkg/other.py:2: private module pkg.sub._ins imported by pkg.other (outside pkg/sub/)",
        "pkg/quality.py:1: private name '_EDGES' of pkg.geo imported by pkg.quality",
        "pkg/quality.py:3: private name '_umath' of numpy.core imported by pkg.quality",
        "pkg/sub/__init__.py:1: private module pkg._geo imported by pkg.sub (outside pkg/)",
        "pkg/uses.py:4: private name '_EDGES' of pkg.geo used by pkg.uses",
        "pkg/uses.py:5: private name '_deep' of pkg.geo used by pkg.uses",
        "pkg/uses.py:5: private name '_hidden' of pkg.geo used by pkg.uses",
    ]), found


# ---------------------------------------------------------------------------- the real tree
@pytest.fixture(scope="module")
def real_modules():
    return find_modules(_package_dirs())


def test_real_tree_is_found(real_modules):
    for name in ("imgmesh", "imgmesh.delaunay", "imgmesh.delaunay.triangulation", "imgmesh.optimize",
                 "imgmesh.refine", "imgmesh._refine", "oracles", "oracles.base", "oracles._kernels"):
        assert name in real_modules, name
    graph = import_graph(real_modules)
    # sanity of the edges the analysis should see
    assert "imgmesh._refine" in graph["imgmesh.refine"]
    assert "imgmesh.delaunay._insert" in graph["imgmesh.delaunay.triangulation"]


def test_no_unresolved_imports(real_modules):
    _, _, unresolved = find_imports(real_modules)
    assert unresolved == [], "\n".join(f"{s}:{line}: import {d} is not a module of the tree"
                                       for s, line, d in unresolved)


def test_no_import_cycle(real_modules):
    graph = import_graph(real_modules)
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(describe_cycle(c, graph, real_modules) for c in cycles)


def test_no_private_imports_across_modules(real_modules):
    found = private_violations(real_modules)
    assert not found, "private imports:\n" + "\n".join(found)


def test_quality_and_mesh_are_functions_not_modules():
    import imgmesh

    assert type(sys.modules["imgmesh"]) is types.ModuleType  # no module-class swap
    for name in ("quality", "mesh"):
        obj = getattr(imgmesh, name)
        assert isinstance(obj, types.FunctionType), (name, type(obj))
        assert f"imgmesh.{name}" not in sys.modules
        assert importlib.util.find_spec(f"imgmesh.{name}") is None, f"a module imgmesh.{name} exists"


def test_every_package_is_distributed():
    """pyproject.toml lists every package directory (a non-editable install would miss one)."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {str(p.parent.relative_to(root)).replace("/", ".") for top in ("imgmesh", "oracles")
             for p in (root / top).rglob("__init__.py")}
    assert found == listed
