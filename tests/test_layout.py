"""The package's import graph points one way: no module imports one that imports it back."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "gisnet_jax"


def _module_graph() -> dict[str, set[str]]:
    """module -> the gisnet_jax modules it imports at module level (not inside functions)."""
    mods = {".".join(p.relative_to(PKG.parent).with_suffix("").parts).removesuffix(".__init__"): p
            for p in PKG.rglob("*.py")}
    graph = {}
    for name, path in mods.items():
        deps = set()
        for node in ast.parse(path.read_text()).body:  # top-level statements only
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("gisnet_jax"):
                deps.add(node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("gisnet_jax")}
        graph[name] = {d for d in deps if d in mods and d != name}
    return graph


def test_the_import_graph_has_no_cycles():
    graph = _module_graph()
    state = {}

    def visit(m, path):
        if state.get(m) == "done":
            return
        assert state.get(m) != "open", " -> ".join(path + [m])
        state[m] = "open"
        for d in sorted(graph[m]):
            visit(d, path + [m])
        state[m] = "done"

    for m in sorted(graph):
        visit(m, [])


def test_the_ground_floor_imports_nothing_of_the_package():
    graph = _module_graph()
    assert graph["gisnet_jax.errors"] == set() and graph["gisnet_jax.io"] == set()
    assert not any(d.startswith("gisnet_jax.training") for d in graph["gisnet_jax.evaluate"])
    assert not any(d.startswith(("gisnet_jax.training", "gisnet_jax.models")) for m, ds in graph.items()
                   if m.startswith("gisnet_jax.data") for d in ds)
