"""Print the package's module map from its imports: the modules loose at the package root, the largest
modules by lines, and every import cycle between modules.

    python scripts/module_map.py [PACKAGE_DIR] [--top N]

Imports are read with ``ast`` from every ``.py`` file, at any depth: a function-level (lazy) import
counts like one at the top of the module, and so does one under ``if TYPE_CHECKING:`` (it ties the
modules together for a reader and a type checker). ``from pkg import name`` is an edge to ``pkg.name``
when that is a module, else to ``pkg``; an import of a submodule is an edge to that submodule only (not
to the packages above it). A cycle is a strongly connected component of that graph with more than one
module. The same is printed for the folders at the root (each first-level subpackage one node, each
loose module its own), where e.g. photometric/ -> planesweep/ -> photometric/ shows.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node


def import_graph(root: Path) -> tuple[dict[str, set[str]], dict[str, int]]:
    """``{module: modules it imports inside the package}`` and ``{module: lines}``."""
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    package = root.name
    graph: dict[str, set[str]] = {m: set() for m in files}
    lines: dict[str, int] = {}
    for mod, path in files.items():
        text = path.read_text(encoding="utf-8")
        lines[mod] = len(text.splitlines())
        is_pkg = path.name == "__init__.py"
        for node in _imports(ast.parse(text, filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    if node.module:
                        base = base + node.module.split(".")
                    src = ".".join(base)
                else:
                    src = node.module or ""
                targets = [f"{src}.{a.name}" if f"{src}.{a.name}" in files else src for a in node.names]
            for target in targets:
                while target and target not in files:
                    target = target.rpartition(".")[0]
                if target and target.split(".")[0] == package and target != mod:
                    graph[mod].add(target)
    return graph, lines


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with a cycle (Tarjan, iterative), each sorted, largest first."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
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
                    work.append((child, iter(sorted(graph[child]))))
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
                        found.append(sorted(comp))
    return sorted(found, key=lambda c: (-len(c), c))


def cycle_path(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """One shortest cycle through the component's first module, for reading (a -> b -> a)."""
    members = set(comp)
    start = comp[0]
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start] + path[::-1][1:] + [start] if len(path) > 1 else [start, start]
                if child not in prev:
                    prev[child] = node
                    nxt.append(child)
        frontier = nxt
    return comp


def folder_graph(graph: dict[str, set[str]], package: str) -> dict[str, set[str]]:
    """The import graph between the root's folders (first-level subpackages) and loose modules."""

    def node(mod: str) -> str:
        parts = mod.split(".")
        return ".".join(parts[:2]) if len(parts) > 1 else mod

    out: dict[str, set[str]] = {}
    for mod, targets in graph.items():
        out.setdefault(node(mod), set())
        for target in targets:
            if node(target) != node(mod):
                out[node(mod)].add(node(target))
            out.setdefault(node(target), set())
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("package", nargs="?", default=str(Path(__file__).resolve().parents[1] / "mvs_pipeline"))
    parser.add_argument("--top", type=int, default=10, help="how many of the largest modules to list")
    args = parser.parse_args(argv)
    root = Path(args.package).resolve()
    graph, lines = import_graph(root)
    package = root.name
    loose = sorted(p.name for p in root.glob("*.py"))
    folders = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "__init__.py").is_file())
    edges = sum(len(v) for v in graph.values())
    print(f"{package}: {len(graph)} modules, {edges} imports between them")
    print(f"modules loose at the package root: {len(loose)}  ({', '.join(loose)})")
    print(f"subpackages at the root: {len(folders)}  ({', '.join(folders)})")
    print("largest modules (lines):")
    for mod in sorted(lines, key=lambda m: (-lines[m], m))[: args.top]:
        print(f"  {lines[mod]:5d}  {mod}")
    found = cycles(graph)
    print(f"import cycles (lazy imports included): {len(found)}")
    for comp in found:
        print(f"  {len(comp)} modules: " + " -> ".join(cycle_path(graph, comp)))
        if len(comp) > 2:
            print(f"    all of: {', '.join(comp)}")
    folders_found = cycles(folder_graph(graph, package))
    print(f"import cycles between the root's folders and loose modules: {len(folders_found)}")
    for comp in folders_found:
        print(f"  {len(comp)}: " + " -> ".join(cycle_path(folder_graph(graph, package), comp)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
