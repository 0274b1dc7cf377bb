"""The package's internal import graph, its cycles, and arrows that point back up the pipeline.

    python scripts/import_graph.py [PACKAGE_DIR]      (default: the cranebench/ beside this script)

Reads the sources only (ast; nothing is imported), so it runs on any checkout, an old commit's
worktree included. For each module of the package it prints the package's modules it imports at
module level (what `import cranebench.<module>` loads, class bodies and top-level try/if
included), separately the lazy ones imported inside functions, and the type-only ones under
`if TYPE_CHECKING:`. Names given as strings (`"cranebench.gym_env:Factory"` entry points,
`importlib.import_module("cranebench.x")`) are listed apart and join no graph.

Checks:

- cycles (strongly connected components) among the module-level imports, and among the
  module-level and lazy imports together;
- arrows pointing back up the pipeline model -> physics -> observation -> env -> perturbations
  -> evaluation/store -> report: a stage that imports a later stage, at module level or lazily
  (modules off the pipeline, such as cli, training or policies, are not ranked);
- the report reads records only: it imports none of env, physics, policies, evaluation, neither
  directly (module level or lazily) nor through the module-level imports of what it imports.

Exit status 1 where a module-level cycle, a back arrow or a forbidden report import is found.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

PACKAGE = "cranebench"
PIPELINE: tuple[tuple[str, ...], ...] = (("model",), ("physics",), ("observation",), ("env",), ("perturbations",),
                                         ("evaluation", "store"), ("report",))
REPORT_FORBIDDEN = ("env", "physics", "policies", "evaluation")
BY_NAME = re.compile(rf"^{PACKAGE}\.([A-Za-z_]\w*)(?:[.:]\w+)*$")


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts) if parts else PACKAGE


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


class _Imports(ast.NodeVisitor):
    """Collects the package modules a module imports, by where the import statement stands."""

    def __init__(self, modules: set[str], here: str, is_package: bool):
        self.modules, self.here, self.is_package = modules, here, is_package
        self.depth = 0  # functions entered
        self.type_only = 0  # `if TYPE_CHECKING:` blocks entered
        self.found: dict[str, set[str]] = {"module": set(), "lazy": set(), "type": set(), "name": set()}

    def _add(self, target: str | None, kind: str | None = None) -> None:
        if target is None or target == self.here:
            return
        if kind is None:
            kind = "type" if self.type_only else ("lazy" if self.depth else "module")
        self.found[kind].add(target)

    def _resolve(self, dotted: str) -> str | None:
        """`cranebench.x.y` -> the package's module it names (`x`), `cranebench` -> `cranebench`."""
        parts = dotted.split(".")
        if parts[0] != PACKAGE:
            return None
        for k in range(len(parts), 0, -1):
            name = ".".join(parts[1:k]) or PACKAGE
            if name in self.modules:
                return name
        return None

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        for d in node.decorator_list:  # decorators and defaults run at definition time
            self.visit(d)
        self.depth += 1
        for stmt in node.body:
            self.visit(stmt)
        self.depth -= 1

    visit_AsyncFunctionDef = visit_FunctionDef  # type: ignore[assignment]

    def visit_Lambda(self, node: ast.Lambda) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            self.type_only += 1
            for stmt in node.body:
                self.visit(stmt)
            self.type_only -= 1
            for stmt in node.orelse:
                self.visit(stmt)
        else:
            self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(self._resolve(alias.name))

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:  # relative: from . import x, from .x import y
            base = self.here.split(".") if self.here != PACKAGE else []
            if not self.is_package:
                base = base[:-1]
            base = base[: len(base) - (node.level - 1)]
            dotted = ".".join([PACKAGE, *base, *([node.module] if node.module else [])])
        else:
            dotted = node.module or ""
        if self._resolve(dotted) is None:
            return
        for alias in node.names:  # `from cranebench import env` imports the module env
            sub = self._resolve(f"{dotted}.{alias.name}")
            self._add(sub if sub is not None and sub != self._resolve(dotted) else self._resolve(dotted))

    def visit_Constant(self, node: ast.Constant) -> None:
        if isinstance(node.value, str):
            m = BY_NAME.match(node.value)
            if m and m.group(1) in self.modules:
                self._add(m.group(1), "name")


def collect(root: Path) -> dict[str, dict[str, set[str]]]:
    """Module -> {"module", "lazy", "type", "name"} -> the package modules it imports so."""
    files = sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    names = {_module_name(p, root.parent) for p in files}
    modules = {n.removeprefix(PACKAGE + ".") if n != PACKAGE else PACKAGE for n in names}
    graph = {}
    for path in files:
        full = _module_name(path, root.parent)
        here = full.removeprefix(PACKAGE + ".") if full != PACKAGE else PACKAGE
        visitor = _Imports(modules, here, path.name == "__init__.py")
        visitor.visit(ast.parse(path.read_text(), filename=str(path)))
        found = visitor.found
        found["lazy"] -= found["module"]  # imported at module level already: not lazy
        found["type"] -= found["module"] | found["lazy"]
        found["name"] -= found["module"] | found["lazy"]
        graph[here] = found
    return graph


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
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
                out.append(sorted(component))

    sys.setrecursionlimit(max(1000, 10 * len(edges)))
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def back_arrows(graph: dict[str, dict[str, set[str]]]) -> list[str]:
    """`a -> b (kind)` for each import of a later pipeline stage b by an earlier stage a."""
    rank = {m: k for k, stage in enumerate(PIPELINE) for m in stage}
    out = []
    for a in sorted(graph):
        for kind in ("module", "lazy"):
            for b in sorted(graph[a][kind]):
                if a in rank and b in rank and rank[b] > rank[a]:
                    out.append(f"{a} -> {b} ({'module level' if kind == 'module' else 'lazy'})")
    return out


def reachable(edges: dict[str, set[str]], start: str) -> dict[str, list[str]]:
    """Module -> one import path from `start` to it, over `edges`."""
    paths = {start: [start]}
    todo = [start]
    while todo:
        v = todo.pop(0)
        for w in sorted(edges.get(v, ())):
            if w not in paths:
                paths[w] = [*paths[v], w]
                todo.append(w)
    return paths


def report_violations(graph: dict[str, dict[str, set[str]]]) -> list[str]:
    if "report" not in graph:
        return []
    out = []
    direct = graph["report"]
    module_edges = {m: g["module"] for m, g in graph.items()}
    paths = reachable(module_edges, "report")
    for m in REPORT_FORBIDDEN:
        if m in direct["module"]:
            out.append(f"report -> {m} (module level)")
        elif m in direct["lazy"]:
            out.append(f"report -> {m} (lazy)")
        elif m in paths:
            out.append(f"{' -> '.join(paths[m])} (module level, through {paths[m][1]})")
        else:
            for lazy in sorted(direct["lazy"]):  # what a lazy import loads with it
                via = reachable(module_edges, lazy)
                if m in via:
                    out.append(f"report -> {' -> '.join(via[m])} (lazy, through {lazy})")
                    break
    return out


def _rows(graph: dict[str, dict[str, set[str]]], kind: str) -> list[str]:
    width = max(len(m) for m in graph)
    return [f"  {m:<{width}} -> {', '.join(sorted(g[kind]))}" for m, g in sorted(graph.items()) if g[kind]]


def main(argv: list[str]) -> int:
    root = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parent.parent / PACKAGE
    if not (root / "__init__.py").is_file():
        print(f"{root} is not a package folder (no __init__.py)", file=sys.stderr)
        return 2
    graph = collect(root.resolve())
    module_edges = {m: g["module"] for m, g in graph.items()}
    all_edges = {m: g["module"] | g["lazy"] for m, g in graph.items()}
    n_module = sum(len(e) for e in module_edges.values())
    n_lazy = sum(len(g["lazy"]) for g in graph.values())
    print(f"{len(graph)} modules in {root.name}/; {n_module} module-level arrows, {n_lazy} lazy ones")
    for title, kind in (("Module level (imported with the module)", "module"), ("Lazy (inside functions only)", "lazy"),
                        ("Type-only (if TYPE_CHECKING)", "type"), ("By name (entry points, import_module strings)", "name")):
        rows = _rows(graph, kind)
        print(f"\n{title}:")
        print("\n".join(rows) if rows else "  none")
    module_cycles, all_cycles = cycles(module_edges), cycles(all_edges)
    print("\nCycles, module level:", "; ".join(" <-> ".join(c) for c in module_cycles) or "none")
    print("Cycles, module level and lazy together:", "; ".join(" <-> ".join(c) for c in all_cycles) or "none")
    pipeline = " -> ".join("/".join(stage) for stage in PIPELINE)
    back = back_arrows(graph)
    print(f"\nBack arrows (an earlier stage importing a later one; {pipeline}):")
    print("\n".join(f"  {b}" for b in back) if back else "  none")
    bad = report_violations(graph)
    print(f"\nThe report's imports of {', '.join(REPORT_FORBIDDEN)}:")
    print("\n".join(f"  {b}" for b in bad) if bad else "  none")
    return 1 if module_cycles or back or bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
