"""The package's modules import one another without a cycle: every import counted, those
inside functions too, but for the ones under ``if TYPE_CHECKING:`` (annotations only). A cycle
is a design where two modules each need the other; the test names one."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "ipower_cvx"


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def import_graph() -> dict[str, set[str]]:
    """Each module of the package and the modules of the package it imports."""
    paths = {_module(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in paths}
    for module, path in paths.items():
        tree = ast.parse(path.read_text())
        skipped = _type_checking_lines(tree)
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(tree):
            if getattr(node, "lineno", None) in skipped:
                continue
            if isinstance(node, ast.ImportFrom):
                base = package
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                target = (f"{base}.{node.module}" if node.module else base) if node.level \
                    else node.module or ""
                # "from . import x" imports the module x where there is one, else the package
                names = [f"{target}.{alias.name}" if f"{target}.{alias.name}" in paths
                         else target for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            graph[module].update(n for n in names if n in paths and n != module)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (a depth-first search's back edge), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = 2
        path.pop()
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_the_graph_is_read():
    graph = import_graph()
    # a module that imports a package's submodule, relative and absolute, is seen doing so
    assert "ipower_cvx.policies" in graph["ipower_cvx.optimizer"]
    assert "ipower_cvx.policies.base" in graph["ipower_cvx.policies.softmax"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_no_module_imports_itself_through_others():
    cycle = _cycle(import_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_no_module_outside_the_families_tests_for_a_concrete_family():
    """What the package asks of a policy is a method of its family (docs/design.md, "How to
    extend"): outside policies/, no isinstance on a concrete family or the greedy wrapper."""
    concrete = ("GaussianPolicy", "GreedyPolicy", "LogisticPolicy", "SoftmaxPolicy")
    found = []
    for path in PACKAGE.rglob("*.py"):
        if "policies" in path.relative_to(PACKAGE).parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance"
                    and len(node.args) == 2
                    and any(name in ast.unparse(node.args[1]) for name in concrete)):
                found.append(f"{path.relative_to(PACKAGE)}:{node.lineno}")
    assert not found, found
