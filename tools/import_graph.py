"""Static import graph of the package: circles and private names imported across modules.

``python tools/import_graph.py [REPO]`` prints every import circle among ``torchsph`` modules (module
level and function level imports alike: an import inside a function hides a circle, it does not
remove it), every import of a private name (``_x``) from another module, and the counts; exit
status 1 when there is either. ``tests/test_imports.py`` asserts both are empty.

A package's ``__init__`` counts as a module; ``from . import x`` is an edge to ``pkg.x``;
importing ``a.b.c`` is also an edge to the package ``a.b`` (Python runs its ``__init__``).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = "torchsph"


def modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for p in sorted((root / PKG).rglob("*.py")):
        rel = p.relative_to(root).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _resolve(mod: str, is_pkg: bool, level: int, name: str | None) -> str:
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join([*base, name] if name else base)


def edges(root: Path = ROOT):
    """(importer, imported module, names, line) for every import of a torchsph module."""
    mods = modules(root)
    out = []
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith(PKG):
                        out.append((mod, a.name, [], node.lineno))
            elif isinstance(node, ast.ImportFrom):
                target = (
                    _resolve(mod, is_pkg, node.level, node.module) if node.level else node.module
                )
                if not target or not target.startswith(PKG):
                    continue
                names = [a.name for a in node.names]
                # from pkg import submodule: an edge to the submodule
                subs = [n for n in names if f"{target}.{n}" in mods]
                for n in subs:
                    out.append((mod, f"{target}.{n}", [], node.lineno))
                rest = [n for n in names if n not in subs]
                if rest or not subs:
                    out.append((mod, target, rest, node.lineno))
    # importing a.b.c runs the __init__ of a and a.b first: an edge to each parent package
    # (outside the importer's own package chain)
    for a, b, _, line in list(out):
        parts = b.split(".")
        for k in range(2, len(parts)):
            parent = ".".join(parts[:k])
            if not a.startswith(parent + ".") and a != parent:
                out.append((a, parent, [], line))
    return [e for e in out if e[1] in mods and e[1] != e[0]]


def cycles(root: Path = ROOT) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {m: set() for m in modules(root)}
    for a, b, _, _ in edges(root):
        graph[a].add(b)
    index, low, stack, on, comps = {}, {}, [], set(), []
    counter = [0]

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
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    return comps


def private_imports(root: Path = ROOT) -> list[str]:
    """'importer:line imports name from module' for private names taken from another module."""
    return [
        f"{a}:{line} imports {n} from {b}"
        for a, b, names, line in edges(root)
        for n in names
        if n.startswith("_") and not n.startswith("__")
    ]


def main(argv: list[str]) -> int:
    root = Path(argv[1]).resolve() if len(argv) > 1 else ROOT
    cyc, priv = cycles(root), private_imports(root)
    for c in cyc:
        print("circle:", " <-> ".join(c))
    for p in priv:
        print("private:", p)
    print(f"{len(modules(root))} modules, {len(cyc)} circle(s), {len(priv)} private import(s)")
    return 1 if cyc or priv else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
