"""The house rules as tests: no import cycles among the project's modules (function-level imports count: they hide a
cycle, they do not remove it), arrows only point down the rooms of docs/architecture.md, and a function-level import
says on its line why it is not at the top."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "decoders", "models", "suites", "bench", "training", "experiments")

# Which rooms each room may import (besides itself). Read top to bottom: nothing imports a room listed above it.
MAY_IMPORT = {
    "common": set(),
    "decoders": set(),
    "suites": {"common"},
    "models": {"common", "suites.libero_long.camera"},      # the camera basis is the scene's, pure numpy
    "bench.execution": {"common", "decoders", "models", "suites"},
    "bench.report": {"common", "bench.execution"},
    "bench": {"common", "decoders", "models", "suites", "bench.execution", "bench.report"},
    "bench.tools": {"common", "decoders", "models", "suites", "bench", "bench.execution", "bench.report"},
    "training": {"common", "decoders", "models", "suites", "bench", "bench.execution", "bench.report"},
    "experiments": {"common", "decoders", "models", "suites", "bench", "bench.execution", "bench.report",
                    "bench.tools", "training"},
}


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            out[".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")] = p
    return out


def _targets(mod: str, path: Path, node, mods) -> list[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
            base = pkg[: len(pkg) - node.level + 1]
            name = ".".join(base + ([node.module] if node.module else []))
        else:
            name = node.module or ""
        subs = [f"{name}.{a.name}" for a in node.names if f"{name}.{a.name}" in mods]
        names = subs if len(subs) == len(node.names) else [name, *subs]
    out = []
    for n in names:       # `import a.b.c` and `from a.b import c` depend on the longest module that exists
        while n and n not in mods:
            n = n.rpartition(".")[0]
        if n and n != mod:
            out.append(n)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                graph[m].update(_targets(m, p, node, mods))
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def room(mod: str) -> str:
    parts = mod.split(".")
    if parts[0] == "bench" and len(parts) > 1 and parts[1] in ("execution", "report", "tools"):
        return ".".join(parts[:2])
    return parts[0]


def allowed(src: str, dst: str) -> bool:
    a, b = room(src), room(dst)
    return a == b or b in MAY_IMPORT[a] or any(dst == x or dst.startswith(x + ".") for x in MAY_IMPORT[a])


def function_level_imports() -> list[tuple[str, int, str]]:
    """(file, line, text) of every import inside a function body."""
    out = []
    for m, p in modules().items():
        lines = p.read_text().splitlines()
        for fn in ast.walk(ast.parse(p.read_text())):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)):
                        out.append((str(p.relative_to(ROOT)), node.lineno, lines[node.lineno - 1].strip()))
    return sorted(set(out))


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_arrows_point_down():
    graph = import_graph()
    up = sorted(f"{a} -> {b}" for a, deps in graph.items() for b in deps if not allowed(a, b))
    assert up == [], "imports against the direction of docs/architecture.md's rooms"


def test_function_level_imports_say_why():
    """Only a slow or optional dependency may be imported inside a function, and its line says which (a comment)."""
    bare = [f"{f}:{n}: {t}" for f, n, t in function_level_imports() if "#" not in t]
    assert bare == []


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert not allowed("models.checkpoint", "bench.methods") and allowed("bench.run", "models.checkpoint")
