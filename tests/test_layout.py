"""The package's layout rules, read from the source with ``ast`` (nothing is imported):

- no import cycle among the modules of ``casmom`` (ARCHITECTURE: the arrows run one way), each
  import resolved to the module file it loads, imports inside functions included;
- no import inside a function, except of an optional dependency (ARCHITECTURE section 3: it
  is imported where used, with a message naming the extra), so that what a module needs is
  read at its top and a missing core dependency fails at import, not halfway through a run.

Optional dependencies are the extras of pyproject.toml (each one's packages, by import name)
and matplotlib, whose backend a figure chooses where it is drawn (:data:`DEFERRED`).
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "casmom"

#: Import names of the extras' distributions where they differ from the distribution name.
IMPORT_NAMES = {"dask[distributed]": ("dask", "distributed"), "netCDF4": ("netCDF4",), "mkdocs-material": ("material",)}
#: Imported where they are used, by design (the one exception besides the extras): a figure
#: picks matplotlib's backend (``matplotlib.use("Agg")``) where it is drawn, and importing
#: pyplot when casmom is imported would choose one for every user, plotting or not.
DEFERRED = {"matplotlib", "matplotlib.pyplot"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _optional_imports() -> set[str]:
    """Top-level import names of every distribution named in an extra of pyproject.toml."""
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = set()
    for reqs in extras.values():
        for req in reqs:
            dist = re.split(r"[<>=!~ ;]", req, maxsplit=1)[0]
            names.update(IMPORT_NAMES.get(dist, (dist.split("[")[0].replace("-", "_"),)))
    return names


def _core_imports() -> set[str]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    return {re.split(r"[<>=!~ ;\[]", d, maxsplit=1)[0].replace("-", "_") for d in deps}


def _sources() -> dict[str, ast.Module]:
    return {_module_name(p): ast.parse(p.read_text(encoding="utf-8"), str(p)) for p in sorted(PACKAGE.rglob("*.py"))}


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    """The absolute module an ``ImportFrom`` names (``from ..x import y`` inside ``module``)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _internal_edges(modules: dict[str, ast.Module]) -> dict[str, set[str]]:
    """Module -> the casmom modules it imports, each import resolved to the one module file it
    loads: ``from pkg import x`` is the submodule ``pkg.x`` when there is one, else ``pkg``;
    ``from .mod import y`` is ``mod``.  The implicit import of a submodule's parent packages is
    not an edge (so a package ``__init__`` re-exporting its submodules is in a cycle only when a
    submodule imports it back).  Imports inside functions count too: a lazy import hides a
    cycle from the interpreter, not from a reader; those under ``if TYPE_CHECKING:`` do not."""
    packages = {m for m in modules if (PACKAGE.parent / m.replace(".", "/") / "__init__.py").exists()}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for mod, tree in modules.items():
        for node in _runtime_imports(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = _resolve(mod, node, mod in packages)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            edges[mod].update(t for t in targets if t in modules and t != mod)
    return edges


def _runtime_imports(tree: ast.Module):
    """Every import statement of the module but those under ``if TYPE_CHECKING:``."""
    typing_only = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            typing_only.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in typing_only:
            yield node


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, as the list of modules around it, or None."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(edges[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        state[m] = 2
        path.pop()
        return None

    for m in sorted(edges):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def _function_imports(modules: dict[str, ast.Module]) -> list[tuple[str, int, str]]:
    """``(module, line, imported name)`` of every import inside a function."""
    found = []
    for mod, tree in modules.items():
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    found += [(mod, node.lineno, a.name) for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    found.append((mod, node.lineno, "." * node.level + (node.module or "")))
    return sorted(set(found))


def test_no_import_cycle_inside_casmom():
    edges = _internal_edges(_sources())
    assert sum(map(len, edges.values())) > 50  # the walker sees the package's imports at all
    cycle = _cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_imports_inside_functions_are_of_optional_dependencies_only():
    optional = _optional_imports()
    core = _core_imports()
    assert {"dask", "distributed", "xarray", "scipy"} <= optional and {"casadi", "numpy", "tqdm"} <= core
    bad = []
    for mod, line, name in _function_imports(_sources()):
        top = name.split(".")[0]
        if name in DEFERRED:
            continue
        if name.startswith(".") or top == "casmom":
            bad.append(f"{mod}:{line} imports casmom's own {name} inside a function")
        elif top in core or top in sys.stdlib_module_names:
            bad.append(f"{mod}:{line} imports {name} inside a function (a core dependency: import it at the top)")
        elif top not in optional and top not in sys.stdlib_module_names:
            bad.append(f"{mod}:{line} imports {name}, which is neither a dependency nor in an extra of pyproject.toml")
    assert not bad, "\n".join(bad)


def test_the_checks_find_what_they_look_for(tmp_path):
    """The walkers on a made-up package: a cycle through a relative import, a class body and
    a function, one hidden under TYPE_CHECKING (not a cycle), and function-level imports."""
    src = {
        "casmom.a": "from . import b\n",
        "casmom.b": "class C:\n    from .c import x\n",
        "casmom.c": "def f():\n    import numpy\n    from .a import y\n    import xarray\n",
        "casmom.d": "if TYPE_CHECKING:\n    from .a import z\n",
    }
    trees = {k: ast.parse(v) for k, v in src.items()}
    edges = _internal_edges(trees)
    assert _cycle(edges) == ["casmom.a", "casmom.b", "casmom.c", "casmom.a"]
    assert "casmom.a" not in edges["casmom.d"]
    assert sorted(name for _, _, name in _function_imports(trees)) == [".a", "numpy", "xarray"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
