"""The training package's modules import one another in layers: no circle, whether the imports
sit at the top of a file or inside a function (which would only hide one)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    """The `training.*` modules a file imports anywhere in it, absolutely or relatively."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            # `from . import x` and `from training import x` name module x; `from .x import y`
            # and `from training.x import y` module x.
            package = "training" if node.level == 1 else None
            module = node.module if node.level == 0 else ".".join(filter(None, [package, node.module]))
            if not module:
                continue
            names = [f"{module}.{a.name}" for a in node.names] if module == "training" else [module]
        else:
            continue
        found.update(n.split(".")[1] for n in names if n.startswith("training."))
    return found


def test_no_module_of_training_imports_one_that_imports_it_back():
    modules = {p.stem: p for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    graph = {name: imported_modules(path) & modules.keys() - {name} for name, path in modules.items()}
    assert sum(map(len, graph.values())) > 20, graph

    def circle_from(start: str) -> list[str] | None:
        stack = [(start, [start])]
        seen = set()
        while stack:
            at, trail = stack.pop()
            for nxt in sorted(graph[at]):
                if nxt == start:
                    return [*trail, start]
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, [*trail, nxt]))
        return None

    circles = [c for c in map(circle_from, sorted(graph)) if c]
    assert not circles, " ; ".join(" -> ".join(c) for c in circles)
