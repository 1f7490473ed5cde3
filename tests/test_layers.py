"""The import graph of the project: no cycles, and every import points down the layer order.

A pure-AST scan (nothing is imported) of every module under jaxschur/ and experiments/. Every
`import` statement counts, at module level or inside a function: function-local imports are for heavy
optional dependencies (MuJoCo, Brax, mediapipe, the renderer) and for keeping `--help` fast, never
a way around an import cycle or a layer, so they obey the same two rules as the rest. `from pkg import
name` is an import of the submodule `pkg.name` when there is one, else of `pkg` itself (its
__init__.py); `import a.b.c` is an import of `a.b.c`.

LAYERS lists the project bottom to top, each layer a list of module prefixes (a prefix names a module
and everything under it; the most specific prefix decides). A module may import its own layer and the
layers below it, never one above. docs/architecture.md ("Layers") says why the order is this one.
"""

from __future__ import annotations

import ast
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxschur", "experiments")

LAYERS: list[tuple[str, list[str]]] = [
    ("core", ["jaxschur", "jaxschur.core", "jaxschur.gl", "jaxschur.results"]),
    ("robot", ["jaxschur.robot"]),
    ("human", ["jaxschur.human"]),
    ("render", ["jaxschur.render"]),
    ("dataset", ["jaxschur.dataset"]),
    ("retarget", ["jaxschur.retarget"]),
    ("text, tokenizer", ["jaxschur.text", "jaxschur.tokenizer"]),
    ("generate", ["jaxschur.generate"]),
    ("evaluate, baselines", ["jaxschur.evaluate", "jaxschur.baselines"]),
    ("envs, curate, tracker", ["jaxschur.envs", "jaxschur.curate", "jaxschur.tracker"]),
    ("demo", ["jaxschur.demo"]),
    ("cli", ["jaxschur.cli", "jaxschur.__main__"]),
    ("experiments", ["experiments"]),
]
# A prefix that covers only the module itself, not its children: the package `jaxschur`'s __init__.py
# (version and glossary) sits at the bottom, but a new subpackage must be given a layer of its own.
EXACT = {"jaxschur"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _imports(modules: dict[str, Path]) -> list[tuple[str, str, Path, int, bool]]:
    """(importer, imported project module, file, line, function-local) for every project import."""

    def project(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    edges = []
    for mod, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]

        def visit(body: list, local: bool):  # statements only: an import is one, expressions hold none
            for stmt in body:
                targets = []
                if isinstance(stmt, ast.Import):
                    targets = [a.name for a in stmt.names]
                elif isinstance(stmt, ast.ImportFrom):
                    if stmt.level:
                        parts = package.split(".")
                        base = ".".join(parts[: len(parts) - (stmt.level - 1)] + ([stmt.module] if stmt.module else []))
                    else:
                        base = stmt.module
                    targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in stmt.names]
                for target in dict.fromkeys(project(t) for t in targets):  # `from m import a, b`: one edge
                    if target is not None and target != mod:
                        edges.append((mod, target, path, stmt.lineno, local))
                inner = local or isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef))
                for field in ("body", "orelse", "finalbody"):
                    sub = getattr(stmt, field, None)
                    if isinstance(sub, list):  # a lambda's body is one expression
                        visit(sub, inner)
                for part in [*getattr(stmt, "handlers", ()), *getattr(stmt, "cases", ())]:  # except, match
                    visit(part.body, inner)

        visit(tree.body, False)
    return edges


def _where(edge) -> str:
    mod, target, path, line, local = edge
    return f"{path.relative_to(ROOT)}:{line}: {mod} imports {target}" + (" (function-local)" if local else "")


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def _layer_of(module: str) -> tuple[int, str] | None:
    """(layer index, the prefix that placed it), or None for a module no prefix covers."""
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            covers = module == p or (p not in EXACT and module.startswith(p + "."))
            if covers and (best is None or len(p) > len(best[1])):
                best = (i, p)
    return best


_start = time.perf_counter()
MODULES = _modules()
EDGES = _imports(MODULES)
SCAN_SECONDS = time.perf_counter() - _start


def test_scan_is_fast_and_sees_the_project():
    assert SCAN_SECONDS < 10.0  # ~0.5 s on an idle core (ast.parse of ~26k lines): a bound, not a benchmark
    assert {"jaxschur.cli", "jaxschur.tokenizer.run", "jaxschur.envs.g1.tracking"} <= set(MODULES)
    # the scan resolves relative and function-local imports (jaxschur/envs/g1 uses `from . import constants`)
    assert any(e[:2] == ("jaxschur.envs.g1.tracking", "jaxschur.envs.g1.constants") for e in EDGES)
    assert any(e[4] for e in EDGES)


def test_no_import_cycles():
    graph: dict[str, set[str]] = {}
    for mod, target, *_ in EDGES:
        graph.setdefault(mod, set()).add(target)
    found = _cycles(graph)
    lines = []
    for comp in found:
        members = set(comp)
        lines.append("cycle among " + ", ".join(comp) + ":")
        lines += ["    " + _where(e) for e in EDGES if e[0] in members and e[1] in members]
    assert not found, (
        "import cycles (an artifact must not import its training module; move the shared "
        "part to a module both import):\n" + "\n".join(lines)
    )


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if _layer_of(m) is None]
    assert not missing, f"modules in no layer of tests/test_layers.py LAYERS: {missing}"


def test_imports_point_down_the_layers():
    bad = []
    for edge in EDGES:
        a, b = _layer_of(edge[0]), _layer_of(edge[1])
        if a is None or b is None:
            continue  # test_every_module_has_a_layer names it
        (low, _), (high, _) = a, b
        if high > low:
            bad.append(f"{_where(edge)}: layer {LAYERS[low][0]!r} imports the higher layer {LAYERS[high][0]!r}")
    order = " < ".join(name for name, _ in LAYERS)
    assert not bad, f"imports up the layer order ({order}):\n" + "\n".join(bad)
