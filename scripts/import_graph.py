"""The import graph of the smv2d package, read with ``ast`` (nothing is imported), and its cycles.

Every ``import`` / ``from ... import`` counts, at module level or inside a function (a lazy import is still a
dependency). ``from smv2d.a import b`` is an edge to the module ``smv2d.a.b`` when that is a module, else to
the package ``smv2d.a`` (its ``__init__``); relative imports are resolved. Prints the module cycles (one per
strongly connected component, the shortest cycle through its first module) and the cycles between the
sub-packages (``smv2d.report`` -> ``smv2d.bench`` -> ``smv2d.report``), each edge with the file and line
that makes it. Exits 1 when there is a cycle, so it can gate a layering rule.

    python scripts/import_graph.py [--root smv2d] [--packages-only]
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
from collections import deque
from pathlib import Path


def module_files(root: Path, package: str) -> dict[str, Path]:
    """``{module name: file}`` under ``root`` (a package folder); symlinked folders (smv2d/cli -> cli/) are followed."""
    out = {}
    paths = [Path(d) / f for d, _, files in os.walk(root, followlinks=True) for f in files if f.endswith(".py")]
    for path in sorted(paths):
        rel = path.relative_to(root).with_suffix("")
        parts = [package, *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(module: str | None, level: int, here: str, is_package: bool) -> str:
    if level == 0:
        return module or ""
    base = here.split(".") if is_package else here.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, module] if module else base)


def _type_checking_only(tree: ast.AST) -> set[int]:
    """The ids of the import nodes under ``if TYPE_CHECKING:`` (annotations only: they never run)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            out |= {
                id(n) for child in node.body for n in ast.walk(child) if isinstance(n, (ast.Import, ast.ImportFrom))
            }
    return out


def imports(name: str, path: Path, modules: dict[str, Path], package: str) -> list[tuple[str, int]]:
    """``[(imported module, line)]`` for one file: only modules inside ``package``; imports under ``if
    TYPE_CHECKING:`` are left out (no runtime dependency)."""
    tree = ast.parse(path.read_text(), str(path))
    is_package = path.name == "__init__.py"
    skip = _type_checking_only(tree)
    found = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module, node.level, name, is_package)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                targets.append(sub if sub in modules else base)
        for target in targets:
            while target and target not in modules:  # `import smv2d.a.b.Name`-like tails, or outside the package
                target = target.rpartition(".")[0]
            if target and (target == package or target.startswith(package + ".")) and target != name:
                found.append((target, node.lineno))
    return found


def build_graph(root: Path, package: str = "smv2d") -> dict[str, dict[str, str]]:
    """``{module: {imported module: "file:line"}}`` (the first line that makes each edge)."""
    modules = module_files(root, package)
    graph: dict[str, dict[str, str]] = {}
    for name, path in modules.items():
        edges = graph.setdefault(name, {})
        for target, line in imports(name, path, modules, package):
            edges.setdefault(target, f"{path.relative_to(root.parent)}:{line}")
    return graph


def package_graph(graph: dict[str, dict[str, str]], package: str = "smv2d") -> dict[str, dict[str, str]]:
    """The graph between first-level sub-packages (``smv2d.report``); a top-level module is its own node."""

    def top(module: str) -> str:
        return ".".join(module.split(".")[:2])

    out: dict[str, dict[str, str]] = {}
    for src, edges in graph.items():
        node = out.setdefault(top(src), {})
        for dst, where in edges.items():
            if top(dst) != top(src) and top(dst) != package:
                node.setdefault(top(dst), where)
    return out


def _components(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, {}))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, {})))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        comp.append(member)
                        if member == node:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))
    return sorted(comps)


def _shortest_cycle(graph: dict[str, dict[str, str]], start: str, members: set[str]) -> list[str]:
    """The shortest path start -> ... -> start inside one component (breadth first)."""
    prev: dict[str, str] = {}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for child in sorted(graph.get(node, {})):
            if child not in members:
                continue
            if child == start:
                path = [node]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, node, start]
            if child not in prev:
                prev[child] = node
                queue.append(child)
    return [start]


def cycles(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """One cycle per strongly connected component: ``[a, b, ..., a]``."""
    return [_shortest_cycle(graph, comp[0], set(comp)) for comp in _components(graph)]


def all_cycles(graph: dict[str, dict[str, str]], limit: int = 200) -> list[list[str]]:
    """Every elementary cycle (each once, starting at its smallest node), shortest first; at most ``limit``
    (for the small graph between sub-packages)."""
    found: list[list[str]] = []
    for comp in _components(graph):
        members = set(comp)
        for start in comp:
            stack = [(start, [start])]
            while stack and len(found) < limit:
                node, path = stack.pop()
                for child in sorted(graph.get(node, {}), reverse=True):
                    if child == start:
                        found.append([*path, start])
                    elif child in members and child > start and child not in path:
                        stack.append((child, [*path, child]))
    return sorted(found, key=lambda c: (len(c), c))


def describe(graph: dict[str, dict[str, str]], cycle: list[str]) -> str:
    return "\n".join(f"    {a} -> {b}  ({graph[a][b]})" for a, b in zip(cycle, cycle[1:]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--root",
        type=Path,
        default=Path(__file__).resolve().parents[1] / "smv2d",
        help="the package folder (default: this checkout's smv2d/)",
    )
    parser.add_argument("--packages-only", action="store_true", help="only the cycles between sub-packages")
    args = parser.parse_args(argv)
    graph = build_graph(args.root, args.root.name)
    found = 0
    if not args.packages_only:
        comps = _components(graph)
        found += len(comps)
        print(f"{len(comps)} import cycle(s) between modules of {args.root.name}/ (one per strongly connected group)")
        for comp, c in zip(comps, cycles(graph)):
            print(f"  group of {len(comp)}: {', '.join(comp)}; e.g. " + " -> ".join(c))
            print(describe(graph, c))
    packages = package_graph(graph, args.root.name)
    cyc = all_cycles(packages)
    found += len(cyc)
    print(f"{len(cyc)} import cycle(s) between sub-packages of {args.root.name}/ (each edge: its first import)")
    for c in cyc:
        print("  " + " -> ".join(c))
        print(describe(packages, c))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
