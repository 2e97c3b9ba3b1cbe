"""No import circles inside service/vision: every import counts, TYPE_CHECKING ones and those inside
functions too (a circle hidden behind either is still a circle in the design)."""

import ast
from pathlib import Path

import service.vision

ROOT = Path(service.vision.__file__).parent


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT.parent.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """{module: the service.vision modules it imports} (``from pkg import sub`` counts as ``pkg.sub``)."""
    modules = {_module(p): p for p in ROOT.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in modules and t != name}
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected set of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_service_vision_has_no_import_circles():
    assert cycles(import_graph()) == []


def test_the_part_model_knows_neither_the_search_nor_the_refiner():
    graph = import_graph()
    assert not graph["service.vision.part_model"] & {"service.vision.search", "service.vision.refine",
                                                     "service.vision.matching"}
    assert "service.vision.matching" not in graph["service.vision.search"] | graph["service.vision.refine"]
    assert "service.vision.pins.metric" not in graph["service.vision.pins.scores"] | graph["service.vision.pins.pin_view"]


if __name__ == "__main__":  # the picture: python tests/service/vision/test_import_graph.py
    for module, edges in sorted(import_graph().items()):
        print(module, "->", ", ".join(sorted(e.removeprefix("service.vision.") for e in edges)) or "-")
    print("circles:", cycles(import_graph()) or "none")
