"""Imports inside `bench/` point down only: no module imports (at top level or inside a function) a
module that imports it back, directly or through others."""

import ast
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _graph() -> dict[str, set[str]]:
    mods = {".".join(p.relative_to(ROOT).with_suffix("").parts): p for p in (ROOT / "bench").rglob("*.py")}
    mods = {m.removesuffix(".__init__"): p for m, p in mods.items()}
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            graph[m] |= {n for n in names if n in mods and n != m}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path + [node, nxt]
            if nxt not in state and (found := visit(nxt, path + [node])):
                return found
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node, [])):
            return found
    return None


def test_bench_has_no_import_cycle():
    assert _cycle(_graph()) is None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) is not None


def test_in_tree_methods_and_suites_use_only_the_public_api():
    """Every name methods/ and suites/ take from the harness comes from `bench` itself (its __all__), so an
    outside package can write a method or a suite of the same quality from the public API alone."""
    import bench

    bad = []
    for p in [*(ROOT / "methods").glob("*.py"), *(ROOT / "suites").glob("*.py")]:
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bench"):
                if node.module != "bench":
                    bad.append(f"{p.name}: from {node.module}")
                bad += [f"{p.name}: {a.name}" for a in node.names if a.name not in bench.__all__]
    assert not bad
