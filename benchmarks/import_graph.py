"""Print each top-level module's imports of other top-level modules (read with ``ast``, nothing is run), whether
they form a cycle, three layering rules, and the training closure (the project's modules that
``import pasac_lag`` loads, measured in a fresh interpreter): ``python benchmarks/import_graph.py``; exit 1 on a
cycle or a broken rule. Imports inside ``if __name__ == "__main__":`` are a script's entry point, not an edge
(``pasac_lag.py`` hands its CLI to ``runner`` by exec, without an import)."""
import argparse
import ast
import subprocess
import sys
from pathlib import Path

argparse.ArgumentParser(description=__doc__.split(": ``python")[0]).parse_args()
root = Path(__file__).resolve().parent.parent
mods = sorted(p.stem for p in root.glob("*.py"))


def is_main_guard(node) -> bool:
    return isinstance(node, ast.If) and "__name__" in ast.unparse(node.test) and "__main__" in ast.unparse(node.test)


def imports(tree) -> set[str]:
    names = set()
    for node in ast.iter_child_nodes(tree):
        if is_main_guard(node):
            continue
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
        else:
            names |= imports(node)
    return names


graph = {}
for m in mods:
    graph[m] = sorted(imports(ast.parse((root / f"{m}.py").read_text())) & set(mods) - {m})
    print(f"{m:12s} -> {', '.join(graph[m]) or '-'}")


def cycle_from(m, path):
    if m in path:
        return path[path.index(m):] + [m]
    return next((c for d in graph[m] if (c := cycle_from(d, path + [m]))), None)


cycle = next((c for m in mods if (c := cycle_from(m, []))), None)
print("cycle: " + " -> ".join(cycle) if cycle else "no cycle")
probe = f"import sys; sys.path.insert(0, {str(root)!r}); import pasac_lag; print(' '.join(sorted(sys.modules)))"
loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split()
closure = sorted(set(loaded) & set(mods) - {"pasac_lag"})
print("training closure (import pasac_lag loads):", ", ".join(closure))
rules = {"evaluation does not import dp": "dp" not in graph["evaluation"],
         "tables does not import the trainer": not {"pasac_lag", "runner"} & set(graph["tables"]),
         "the training closure is cycles, hev_model, hev_env, shield, tracks":
             closure == ["cycles", "hev_env", "hev_model", "shield", "tracks"]}
for rule, ok in rules.items():
    print(f"{'ok  ' if ok else 'FAIL'} {rule}")
sys.exit(1 if cycle or not all(rules.values()) else 0)
