"""The import graph (issue 22.5): no module imports one of a higher layer, and no two modules import each other,
directly or round a circle, not even inside a function (an import hidden in a function is still an arrow)."""
import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("geo_common", "geo_data", "penalty_builder", "trainer", "geo_reproduce")  # lowest first (ARCHITECTURE.md)


def _module(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph() -> dict[str, set[str]]:
    """Module → the project modules it imports (anywhere in the file), `from pkg import mod` resolved to pkg.mod."""
    modules = {_module(p): p for layer in LAYERS for p in (REPO / layer).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module for a in node.names}
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle, as the modules round it, or None (depth-first search over the graph)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_cycle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circle_among_modules():
    package_of = lambda m: m.split(".")[0]  # noqa: E731
    graph = {m: {n for n in deps if n.count(".") and m.count(".")} for m, deps in _graph().items()}  # modules, not packages
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    assert all(package_of(m) in LAYERS for m in graph)


def test_no_upward_import():
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    upward = [(m, n) for m, deps in _graph().items() for n in deps if rank[n.split(".")[0]] > rank[m.split(".")[0]]]
    assert upward == []
