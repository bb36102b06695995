"""Lines per module and the longest functions of the package (issue 22's size limits).

``python tools/code_metrics.py [REPO] [--top N]`` prints the N longest modules and functions
and how many exceed 600 and 80 lines.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(root: Path = ROOT):
    mods, funcs = [], []
    for p in sorted((root / "torchsph").rglob("*.py")):
        text = p.read_text()
        rel = str(p.relative_to(root))
        mods.append((len(text.splitlines()), rel))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                funcs.append(
                    (node.end_lineno - node.lineno + 1, f"{rel}:{node.lineno} {node.name}")
                )
    return sorted(mods, reverse=True), sorted(funcs, reverse=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", default=str(ROOT))
    ap.add_argument("--top", type=int, default=5)
    a = ap.parse_args()
    mods, funcs = measure(Path(a.root))
    print("longest modules:")
    for n, name in mods[: a.top]:
        print(f"  {n:5d}  {name}")
    print("longest functions:")
    for n, name in funcs[: a.top]:
        print(f"  {n:5d}  {name}")
    print(
        f"{len(mods)} modules ({sum(n > 600 for n, _ in mods)} over 600 lines), "
        f"{len(funcs)} functions ({sum(n > 80 for n, _ in funcs)} over 80 lines)"
    )


if __name__ == "__main__":
    main()
