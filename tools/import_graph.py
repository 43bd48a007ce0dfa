"""The import graph of the `rhjax` package, read from the code with `ast` (nothing is imported).

    python tools/import_graph.py              modules by level, edges, cycles, upward imports
    python tools/import_graph.py --mermaid    the package-level graph as a Mermaid flowchart (README)

An edge A -> B means a module A imports module B, at the top or inside a function (a lazy import is a
dependency too); imports under `if TYPE_CHECKING:` are not edges (they never run), except in the public
API `rhjax/__init__.py`, whose `__getattr__` runs them when a name is first used. A module's level is 0
when it imports no other rhjax module, else one more than the highest level it imports. An import is
*upward* when it closes a cycle between packages (`rhjax.shell.*`, `rhjax.rop.*`, ... and each top-level
module): the packages could then not be stacked in layers. Private names imported across modules
(`from .x import _y`) are listed as well.

Exit status 1 when there is a cycle between modules or packages, else 0.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "rhjax"


def module_name(path: Path) -> str:
    parts = ["rhjax", *path.relative_to(ROOT).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING"


def _imports(tree: ast.AST, *, type_checking: bool = False):
    """Every import node of `tree`; those under `if TYPE_CHECKING:` only with `type_checking`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if _is_type_checking(child) and not type_checking:
                stack.extend(child.orelse)
            elif isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child
            else:
                stack.append(child)


def _resolve(mod: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def read_graph(root: Path = ROOT):
    """`(modules, edges, private)`: `{module: lines}`, `{(a, b)}`, `[(a, b, name)]` of private names."""
    # empty package markers (`mesh/__init__.py`) hold no code: not modules of the graph
    files = {module_name(p): p for p in sorted(root.rglob("*.py")) if p.read_text(encoding="utf-8").strip()}
    edges, private = set(), []
    for mod, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        # the public API's TYPE_CHECKING imports do run: its `__getattr__` imports each name on first use
        for node in _imports(tree, type_checking=mod == "rhjax"):
            if isinstance(node, ast.Import):
                targets = [(a.name, None) for a in node.names if a.name.split(".")[0] == "rhjax"]
            elif node.level == 0 and not (node.module or "").startswith("rhjax"):
                continue
            else:
                src = _resolve(mod, path.name == "__init__.py", node) if node.level else node.module
                # `from pkg import sub` imports the submodule `pkg.sub` when there is one
                targets = [(f"{src}.{a.name}", None) if f"{src}.{a.name}" in files else (src, a.name)
                           for a in node.names]
            for target, name in targets:
                while target not in files and "." in target:  # `import rhjax.x.y.z` -> closest module
                    target = target.rsplit(".", 1)[0]
                if target != mod and target in files:
                    edges.add((mod, target))
                    if name and name.startswith("_") and not name.startswith("__"):
                        private.append((mod, target, name))
    modules = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in files.items()}
    return modules, edges, private


def strongly_connected(nodes, edges) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one node (the cycles)."""
    succ = {n: sorted(b for a, b in edges if a == n) for n in nodes}
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in succ[v]:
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

    sys.setrecursionlimit(10_000)
    for n in sorted(nodes):
        if n not in index:
            visit(n)
    return out


def levels(nodes, edges) -> dict[str, int]:
    """Longest import chain below each module (modules in a cycle get the level of the cycle's exit)."""
    succ = {n: [b for a, b in edges if a == n] for n in nodes}
    level: dict[str, int] = {}

    def of(n, seen=()):
        if n not in level:
            level[n] = 1 + max((of(m, (*seen, n)) for m in succ[n] if m not in seen), default=-1)
        return level[n]

    for n in nodes:
        of(n)
    return level


def package(mod: str) -> str:
    """`rhjax.shell.newton` -> `rhjax.shell`; top-level modules (`rhjax.wall`) are their own package."""
    parts = mod.split(".")
    return ".".join(parts[:2])


def package_graph(modules, edges):
    pkgs = {package(m) for m in modules}
    pedges = {(package(a), package(b)) for a, b in edges if package(a) != package(b)}
    return pkgs, pedges


#: Modules nearly every other imports (errors, specs, the version): drawn once, their edges left out of the
#: Mermaid chart so the rest can be read.
BASE = ("rhjax._version", "rhjax.errors", "rhjax.spec")


def mermaid(modules, edges) -> str:
    pkgs, pedges = package_graph(modules, edges)
    lvl = levels(pkgs, pedges)
    node = {p: "api" if p == "rhjax" else p.removeprefix("rhjax.").strip("_") for p in pkgs}
    label = {p: "rhjax (public API)" if p == "rhjax" else p.removeprefix("rhjax.")
             + ("/" if any(m.startswith(p + ".") for m in modules) else "") for p in pkgs}
    lines = ["flowchart BT", '    subgraph base["imported by (nearly) all"]']
    lines += [f'        {node[p]}["{label[p]}"]' for p in BASE if p in pkgs]
    lines.append("    end")
    lines += [f'    {node[p]}["{label[p]}"]' for p in sorted(pkgs, key=lambda p: (lvl[p], p)) if p not in BASE]
    lines += [f"    {node[a]} --> {node[b]}" for a, b in sorted(pedges) if b not in BASE and a not in BASE]
    return "\n".join(lines)


def report(modules, edges, private) -> tuple[str, bool]:
    lvl = levels(modules, edges)
    cycles = strongly_connected(modules, edges)
    pkgs, pedges = package_graph(modules, edges)
    pcycles = strongly_connected(pkgs, pedges)
    in_pcycle = {p: i for i, comp in enumerate(pcycles) for p in comp}
    upward = sorted((a, b) for a, b in edges if package(a) != package(b)
                    and in_pcycle.get(package(a), -1) == in_pcycle.get(package(b), -2))
    out = [f"{len(modules)} modules, {sum(modules.values())} lines, {len(edges)} import edges, "
           f"{max(lvl.values()) + 1} levels; {len(pkgs)} packages, {len(pedges)} package edges"]
    for k in range(max(lvl.values()) + 1):
        row = sorted(m for m in modules if lvl[m] == k)
        out.append(f"level {k}: " + ", ".join(f"{m.removeprefix('rhjax.')} ({modules[m]})" for m in row))
    out.append("")
    out.append("edges:")
    for a in sorted(modules):
        deps = sorted(b.removeprefix("rhjax.") for x, b in edges if x == a)
        if deps:
            out.append(f"  {a.removeprefix('rhjax.')} -> {', '.join(deps)}")
    out.append("")
    out.append("module cycles: " + ("; ".join(" <-> ".join(c) for c in cycles) if cycles else "none"))
    out.append("package cycles: " + ("; ".join(" <-> ".join(c) for c in pcycles) if pcycles else "none"))
    out.append("upward imports: " + (", ".join(f"{a} -> {b}" for a, b in upward) if upward else "none"))
    out.append("private names imported across modules: "
               + (", ".join(f"{a} -> {b}.{n}" for a, b, n in sorted(private)) if private else "none"))
    return "\n".join(out), bool(cycles or pcycles)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mermaid", action="store_true", help="print the package graph as a Mermaid flowchart")
    args = parser.parse_args(argv)
    modules, edges, private = read_graph()
    text, bad = report(modules, edges, private)
    print(mermaid(modules, edges) if args.mermaid else text)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
