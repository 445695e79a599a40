"""The installable package: pasac_lag_hev holds everything beyond the paper's modules, and serves those by its own name."""
import ast
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
# read, not imported: importing the package here would register the Gymnasium ids to its classes for later tests
INIT = {n.targets[0].id: ast.literal_eval(n.value)
        for n in ast.parse((ROOT / "pasac_lag_hev" / "__init__.py").read_text()).body
        if isinstance(n, ast.Assign) and n.targets[0].id in ("PAPER", "__version__")}
PAPER = INIT["PAPER"]
PACKAGE = {p.stem for p in (ROOT / "pasac_lag_hev").glob("*.py")} - {"__init__"}


def top_level_imports(name: str) -> set[str]:
    tree = ast.parse((ROOT / f"{name}.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and not n.level}
    return names & set(PAPER)


def test_the_top_level_is_the_paper_each_module_after_what_it_imports():
    assert set(PAPER) == {p.stem for p in ROOT.glob("*.py")}
    for i, name in enumerate(PAPER):
        assert top_level_imports(name) - {name} <= set(PAPER[:i]), name


def test_the_wheel_maps_exactly_the_modules_and_their_data():
    mapped = PYPROJECT["tool"]["hatch"]["build"]["targets"]["wheel"]["force-include"]
    assert mapped == {**{f"{m}.py": f"pasac_lag_hev/{m}.py" for m in PAPER},
                      "data": "pasac_lag_hev/data", "results": "pasac_lag_hev/results"}


def pins(path: Path) -> set[str]:
    lines = (line.split("#")[0].strip() for line in path.read_text().splitlines())
    return {line for line in lines if line and not line.startswith("-r")}


def test_the_package_pins_what_the_requirements_files_pin():
    project = PYPROJECT["project"]
    test_tools = {"pytest", "nbval", "ipykernel", "nbclient", "nbformat", "nbconvert", "jupyterlab"}
    assert set(project["dependencies"]) == {d for d in pins(ROOT / "requirements.txt")
                                            if d.split("==")[0] not in test_tools}
    for extra in ("sb3", "ray"):
        assert set(project["optional-dependencies"][extra]) == pins(ROOT / f"requirements-{extra}.txt"), extra
    assert project["version"] == INIT["__version__"]
    for script in project["scripts"].values():
        module, function = script.split(":")
        assert module.split(".")[1] in PACKAGE and f"def {function}(" in \
            (ROOT / "pasac_lag_hev" / f"{module.split('.')[1]}.py").read_text(), script


def test_a_users_module_named_like_ours_wins_and_the_paper_modules_are_one_object(tmp_path):
    (tmp_path / "tables.py").write_text("WHOSE = 'the user'\n")  # PyTables, say: a module named like ours
    probe = """
import sys, gymnasium
import tables
import pasac_lag_hev, pasac_lag
from pasac_lag_hev import policies, report as ours
import pasac_lag_hev.runner as runner
env = gymnasium.make("pasac_lag_hev:HEVTruck-v0")
obs, _ = env.reset(seed=0)
print(tables.WHOSE, ours.__name__, runner.pl is pasac_lag is pasac_lag_hev.pasac_lag, policies.dp_results.dp.__name__,
      gymnasium.spec("HEVTruck-v0").entry_point, obs.shape)
"""
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["the", "user", "pasac_lag_hev.report", "True", "dp", "pasac_lag_hev.hev_gym:GymHEVEnv", "(6,)"]
