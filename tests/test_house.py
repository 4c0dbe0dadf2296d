"""The package's own structure: no import cycle, and no private name used across modules.

Both checks read the source with ``ast``: every ``import`` counts, also those inside functions (a lazy import
still ties two modules together), except those under ``if TYPE_CHECKING:``.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_hjsafe"


def module_files(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package at ``root``."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def _under_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports_of(module: str, path: Path, package: str) -> list[tuple[str, str]]:
    """``(imported module, imported name)`` of every import in a module (``name`` is ``""`` for ``import x``)."""
    found: list[tuple[str, str]] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if _under_type_checking(child):
                for other in child.orelse:  # type: ignore[attr-defined]
                    visit_one(other)
            else:
                visit_one(child)

    def visit_one(node: ast.AST) -> None:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.extend((target, alias.name) for alias in node.names if target.split(".")[0] == package)
        elif isinstance(node, ast.Import):
            found.extend((alias.name, "") for alias in node.names if alias.name.split(".")[0] == package)
        visit(node)

    visit(ast.parse(path.read_text()))
    return found


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from pkg import sub`` counts as importing ``pkg.sub``)."""
    modules = module_files(root)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for target, imported in imports_of(name, path, root.name):
            submodule = f"{target}.{imported}"
            graph[name].add(submodule if submodule in modules else target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path ``[a, b, ..., a]``, or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def walk(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in graph:
                continue
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := walk(nxt)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := walk(start)) is not None:
            return cycle
    return None


def private_imports(root: Path) -> list[str]:
    """``"module imports _name from other"`` for every private name imported from another module of the package."""
    modules = module_files(root)
    found = []
    for name, path in modules.items():
        for target, imported in imports_of(name, path, root.name):
            if imported.startswith("_") and f"{target}.{imported}" not in modules and target != name:
                found.append(f"{name} imports {imported} from {target}")
    return found


def private_getattrs(root: Path) -> list[str]:
    """``getattr(obj, "_name")`` calls: reading another object's private member by name."""
    found = []
    for name, path in module_files(root).items():
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("getattr", "hasattr")
                and len(node.args) >= 2
                and isinstance(node.args[1], ast.Constant)
                and str(node.args[1].value).startswith("_")
                and not str(node.args[1].value).startswith("__")
            ):
                found.append(f"{name}:{node.lineno} {ast.unparse(node)}")
    return found


def test_the_package_has_no_import_cycle():
    assert find_cycle(import_graph(PACKAGE)) is None


def test_no_private_name_is_used_across_modules():
    assert private_imports(PACKAGE) == []
    assert private_getattrs(PACKAGE) == []


@pytest.fixture
def toy_package(tmp_path):
    root = tmp_path / "toy"
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "sub" / "__init__.py").write_text("from toy.sub.b import thing\n")
    (root / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from toy import c\n")
    (root / "sub" / "b.py").write_text("def thing():\n    from toy.a import _helper\n    return _helper\n")
    (root / "c.py").write_text("from toy.sub import thing\nx = getattr(thing, '_secret', None)\n")
    return root


def test_the_checks_find_cycles_through_lazy_imports_and_private_names(toy_package):
    graph = import_graph(toy_package)
    assert graph["toy.sub"] == {"toy.sub.b"} and graph["toy.sub.b"] == {"toy.a"} and graph["toy.a"] == set()
    assert find_cycle(graph) is None  # a -> c is only for type checkers
    (toy_package / "a.py").write_text("def f():\n    from toy import c\n")  # a lazy import is still an edge
    assert find_cycle(import_graph(toy_package)) == ["toy.a", "toy.c", "toy.sub", "toy.sub.b", "toy.a"]
    assert private_imports(toy_package) == ["toy.sub.b imports _helper from toy.a"]
    assert private_getattrs(toy_package) == ["toy.c:2 getattr(thing, '_secret', None)"]
