"""The package's modules import one another without a cycle (docs/architecture.md, "Layers").

Every import counts, wherever it stands: at the top of a module, inside a function, or under
`if TYPE_CHECKING:`. An import inside a function only defers the cycle to the first call (and
makes the order of first calls matter); it is still one module reaching up into another.
Importing `a.b.c` runs `a/__init__`, `a/b/__init__` and `a/b/c`, so it depends on each of
them, except on the packages that enclose the importing module (they are already running).
"""

from __future__ import annotations

import ast
from pathlib import Path

import bevbuild

PACKAGE = Path(bevbuild.__file__).parent


def _modules() -> dict[str, Path]:
    modules = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _imported(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that importing `name` (the module at `path`) imports."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    targets: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                base = ".".join(base + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            targets.add(base)
            # `from pkg import mod` imports the module pkg.mod where there is one
            targets.update(f"{base}.{alias.name}" for alias in node.names)
    found = set()
    for target in targets:
        parts = target.split(".")
        for i in range(1, len(parts) + 1):
            prefix = ".".join(parts[:i])
            enclosing = name == prefix or name.startswith(prefix + ".")
            if prefix in modules and not enclosing:
                found.add(prefix)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def test_the_walker_sees_imports_inside_functions_and_through_packages(tmp_path):
    # a.x imports a.b.y inside a function; a/b/__init__ imports a.x: a cycle through a.b
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "__init__.py").write_text("")
    (tmp_path / "a" / "x.py").write_text("def f():\n    from .b.y import g\n")
    (tmp_path / "a" / "b" / "__init__.py").write_text("from .. import x\n")
    (tmp_path / "a" / "b" / "y.py").write_text("g = 1\n")
    modules = {"a": None, "a.x": None, "a.b": None, "a.b.y": None}
    paths = {
        "a": tmp_path / "a" / "__init__.py",
        "a.x": tmp_path / "a" / "x.py",
        "a.b": tmp_path / "a" / "b" / "__init__.py",
        "a.b.y": tmp_path / "a" / "b" / "y.py",
    }
    graph = {m: _imported(m, paths[m], modules) for m in modules}
    assert graph["a.x"] == {"a.b", "a.b.y"}
    assert graph["a.b.y"] == set()  # its own package is already running
    assert _cycles(graph) == [["a.b", "a.x"]]


# Cycles known and not yet broken. Each entry must still be a cycle (so a fixed one leaves
# the list); none may be added.
KNOWN: list[list[str]] = []


def test_no_import_cycle_among_the_package_modules():
    modules = _modules()
    graph = {name: _imported(name, path, modules) for name, path in modules.items()}
    assert len(graph) > 50 and graph["bevbuild.cli"]  # the walk found the package
    cycles = _cycles(graph)
    new = [c for c in cycles if c not in KNOWN]
    assert not new, "import cycles: " + "; ".join(" <-> ".join(c) for c in new)
    assert [c for c in KNOWN if c not in cycles] == [], "a known cycle is gone: drop it from KNOWN"


def test_every_package_init_only_re_exports():
    """A package's `__init__.py` holds its docstring, imports and `__all__` (and the top
    package its `__version__`): the work lives in modules named for it."""
    allowed = {"__all__", "__version__"}
    for path in PACKAGE.rglob("__init__.py"):
        for i, node in enumerate(ast.parse(path.read_text()).body):
            docstring = (
                i == 0 and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
            )
            names = [t.id for t in getattr(node, "targets", []) if isinstance(t, ast.Name)]
            ok = isinstance(node, ast.Import | ast.ImportFrom) or docstring
            ok = ok or (isinstance(node, ast.Assign) and set(names) <= allowed and names)
            assert ok, f"{path}:{node.lineno}: {type(node).__name__} in a package __init__"
