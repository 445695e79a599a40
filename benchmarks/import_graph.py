"""Print each top-level module's imports of other top-level modules (read with ``ast``, nothing is run) and
whether they form a cycle: ``python benchmarks/import_graph.py``; exit 1 on a cycle."""
import ast
import sys
from pathlib import Path

root = Path(__file__).resolve().parent.parent
mods = sorted(p.stem for p in root.glob("*.py"))
graph = {}
for m in mods:
    tree = ast.parse((root / f"{m}.py").read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    graph[m] = sorted(names & set(mods) - {m})
    print(f"{m:12s} -> {', '.join(graph[m]) or '-'}")


def cycle_from(m, path):
    if m in path:
        return path[path.index(m):] + [m]
    return next((c for d in graph[m] if (c := cycle_from(d, path + [m]))), None)


cycle = next((c for m in mods if (c := cycle_from(m, []))), None)
print("cycle: " + " -> ".join(cycle) if cycle else "no cycle")
sys.exit(1 if cycle else 0)
