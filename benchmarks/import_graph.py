"""Print each module's imports of the project's other modules (the paper's at the top level, the package's in
``pasac_lag_hev/``; read with ``ast``, nothing is run), its floor (1 + the highest floor it imports), whether they
form a cycle, the layering rules, and the training closure (the project's modules that ``import pasac_lag`` loads,
measured in a fresh interpreter): ``python -m benchmarks.import_graph``; exit 1 on a cycle or a broken rule.
Imports inside ``if __name__ == "__main__":`` are a script's entry point, not an edge (``python pasac_lag.py train``
hands its command line to the package)."""
import argparse
import ast
import subprocess
import sys
from pathlib import Path

argparse.ArgumentParser(description=__doc__.split(": ``python")[0]).parse_args()
root = Path(__file__).resolve().parent.parent
paper = sorted(p.stem for p in root.glob("*.py"))
package = sorted(p.stem for p in (root / "pasac_lag_hev").glob("*.py") if p.stem != "__init__")
path_of = {**{m: root / f"{m}.py" for m in paper}, **{m: root / "pasac_lag_hev" / f"{m}.py" for m in package}}


def is_main_guard(node) -> bool:
    return isinstance(node, ast.If) and "__name__" in ast.unparse(node.test) and "__main__" in ast.unparse(node.test)


def imports(tree) -> set[str]:
    """The modules a tree imports: ``import x``, ``from x import``, ``from pasac_lag_hev import x, y``."""
    names = set()
    for node in ast.iter_child_nodes(tree):
        if is_main_guard(node):
            continue
        if isinstance(node, ast.Import):
            names |= {a.name.removeprefix("pasac_lag_hev.").split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module == "pasac_lag_hev":
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.removeprefix("pasac_lag_hev.").split(".")[0])
        else:
            names |= imports(node)
    return names


graph = {m: sorted(imports(ast.parse(p.read_text())) & set(path_of) - {m}) for m, p in path_of.items()}


def cycle_from(m, path):
    if m in path:
        return path[path.index(m):] + [m]
    return next((c for d in graph[m] if (c := cycle_from(d, path + [m]))), None)


cycle = next((c for m in graph if (c := cycle_from(m, []))), None)
floor = {}


def floor_of(m) -> int:
    if m not in floor:
        floor[m] = 1 + max((floor_of(d) for d in graph[m]), default=0)
    return floor[m]


if not cycle:
    for m in sorted(graph, key=lambda m: (floor_of(m), m)):
        where = "" if m in paper else "pasac_lag_hev."
        print(f"{floor_of(m)}  {where + m:28s} -> {', '.join(graph[m]) or '-'}")
print("cycle: " + " -> ".join(cycle) if cycle else f"no cycle; {max(floor.values())} floors")
probe = "import sys; import pasac_lag; print(' '.join(sorted(sys.modules)))"
loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=root).stdout.split()
closure = sorted({m.removeprefix("pasac_lag_hev.") for m in loaded} & set(path_of) - {"pasac_lag"})
print("training closure (import pasac_lag loads):", ", ".join(closure))
rules = {"no paper module imports the package": not any(set(graph[m]) & set(package) for m in paper
                                                         if m != "reproduce"),
         "hev_model imports nothing of the project": not graph["hev_model"],
         "evaluation does not import dp": "dp" not in graph["evaluation"],
         "the report does not import the trainer": not {"pasac_lag", "runner"} & set(graph["report"]),
         "the training closure is the paper's cycles, hev_model, hev_env, tracks":
             closure == ["cycles", "hev_env", "hev_model", "tracks"]}
for rule, ok in rules.items():
    print(f"{'ok  ' if ok else 'FAIL'} {rule}")
sys.exit(1 if cycle or not all(rules.values()) else 0)
