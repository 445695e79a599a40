"""Bad-input and fault sweep of the command lines: every case is classified, nothing is asserted by hand.

Each case runs a real command in a scratch folder (a copy of what the commands read), then is classified as
``clear`` (exit 2, one line on stderr, no traceback), ``accepted`` (exit 0), ``traceback`` (a raw Python
traceback) or ``other``; a case that guards a file also checks the file is unchanged (``data lost`` otherwise).
A case says what a user should get (``clear`` or ``accepted``); the sweep counts where reality differs.

    python -m benchmarks.fault_sweep [--json]     # exit 1 if any case is silent, traces back or loses data
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY_TRAIN = ["pasac_lag.py", "train", "--cycle", "tiny", "--total-episodes", "8", "--num-envs", "8",
              "--learning-starts", "100", "--batch-size", "32", "--progress", "false"]
PY = [sys.executable, "-c"]

#: (category, what a user does, argv (run in the scratch folder), expected: 'clear' | 'accepted', guarded file)
CASES = [
    ("settings", "--tau 3", TINY_TRAIN + ["--tau", "3", "--run-dir", "r1"], "clear", None),
    ("settings", "--select-best maybe", TINY_TRAIN + ["--select-best", "maybe", "--run-dir", "r1"], "clear", None),
    ("settings", "--gamma 1", TINY_TRAIN + ["--gamma", "1", "--run-dir", "r1"], "clear", None),
    ("settings", "--lr -1", TINY_TRAIN + ["--lr", "-1", "--run-dir", "r1"], "clear", None),
    ("settings", "--reward-scale nan", TINY_TRAIN + ["--reward-scale", "nan", "--run-dir", "r1"], "clear", None),
    ("settings", "--reward-scale 1e300", TINY_TRAIN + ["--reward-scale", "1e300", "--run-dir", "r1"], "clear", None),
    ("settings", "--lam-lr 1e300", TINY_TRAIN + ["--lam-lr", "1e300", "--run-dir", "r1"], "clear", None),
    ("settings", "--hidden 200000", TINY_TRAIN + ["--hidden", "200000", "--run-dir", "r1"], "clear", None),
    ("settings", "--buffer-size 1e12", TINY_TRAIN + ["--buffer-size", "1000000000000", "--run-dir", "r1"], "clear",
     None),
    ("settings", "--obs-scale with 2 numbers", TINY_TRAIN + ["--obs-scale", "1", "2", "--run-dir", "r1"], "clear",
     None),
    ("settings", "--num-envs abc", TINY_TRAIN + ["--num-envs", "abc", "--run-dir", "r1"], "clear", None),
    ("settings", "--total-episodes 0", TINY_TRAIN + ["--total-episodes", "0", "--run-dir", "r1"], "clear", None),
    ("settings", "--preset nope", TINY_TRAIN + ["--preset", "nope", "--run-dir", "r1"], "clear", None),
    ("settings", "--allow-change without --resume", TINY_TRAIN + ["--allow-change", "gamma", "--run-dir", "r1"],
     "clear", None),
    ("cycles", "unknown cycle name", TINY_TRAIN + ["--cycle", "nope", "--run-dir", "r1"], "clear", None),
    ("cycles", "missing CSV path", TINY_TRAIN + ["--cycle", "missing.csv", "--run-dir", "r1"], "clear", None),
    ("cycles", "binary file as a cycle", TINY_TRAIN + ["--cycle", "binary.csv", "--run-dir", "r1"], "clear", None),
    ("cycles", "9999 km/h sample", TINY_TRAIN + ["--cycle", "fast.csv", "--run-dir", "r1"], "clear", None),
    ("cycles", "trace not ending at standstill", TINY_TRAIN + ["--cycle", "moving.csv", "--run-dir", "r1"], "clear",
     None),
    ("cycles", "a cell 1_0 (float() reads 10)", TINY_TRAIN + ["--cycle", "underscore.csv", "--run-dir", "r1"], "clear",
     None),
    ("cycles", "a CSV with a UTF-8 byte-order mark (Excel)", TINY_TRAIN + ["--cycle", "bom.csv", "--learning-starts", "0",
                                                                          "--run-dir", "bom"], "accepted", None),
    ("settings", "--num-envs 3 --total-episodes 4", TINY_TRAIN + ["--num-envs", "3", "--total-episodes", "4",
                                                                   "--run-dir", "r1"], "clear", None),
    ("cycles", "a user's own CSV", TINY_TRAIN + ["--cycle", "own.csv", "--learning-starts", "0", "--run-dir", "own"],
     "accepted", None),
    ("run folders", "--resume with nothing to resume", TINY_TRAIN + ["--resume", "--run-dir", "empty"], "clear", None),
    ("run folders", "a second run into a used folder", TINY_TRAIN + ["--run-dir", "done"], "clear", "done/log.csv"),
    ("run folders", "--resume --gamma 0.9 on a gamma-0.5 run", TINY_TRAIN + ["--resume", "--gamma", "0.9",
                                                                             "--total-episodes", "16",
                                                                             "--run-dir", "half"], "clear",
     "half/log.csv"),
    ("run folders", "--resume --total-episodes below what is done",
     TINY_TRAIN + ["--resume", "--total-episodes", "4", "--allow-change", "total_episodes", "--run-dir", "half"],
     "clear", "half/log.csv"),
    ("run folders", "--resume a run whose state.pt is corrupt", TINY_TRAIN + ["--resume", "--run-dir", "corrupt"],
     "clear", "corrupt/log.csv"),
    ("run folders", "--export onto an existing checkpoint", TINY_TRAIN + ["--run-dir", "r2", "--export", "ship.pt"],
     "clear", "ship.pt"),
    ("run folders", "--export into the run's own folder", TINY_TRAIN + ["--run-dir", "r3", "--export", "r3/state.pt"],
     "clear", None),
    ("run folders", "--resume --allow-change seed", TINY_TRAIN + ["--resume", "--seed", "4", "--allow-change", "seed",
                                                                  "--total-episodes", "16", "--run-dir", "half"],
     "clear", "half/log.csv"),
    ("run folders", "--resume --allow-change cycle", TINY_TRAIN + ["--resume", "--allow-change", "cycle",
                                                                   "--total-episodes", "16", "--run-dir", "half"],
     "clear", "half/log.csv"),
    ("run folders", "--resume --allow-change zzz", TINY_TRAIN + ["--resume", "--allow-change", "zzz",
                                                                 "--total-episodes", "16", "--run-dir", "half"],
     "clear", "half/log.csv"),
    ("run folders", "--resume of a cut log", TINY_TRAIN + ["--resume", "--total-episodes", "16", "--run-dir", "cut"],
     "accepted", None),
    ("dp", "--te-step 1000", ["dp.py", "--cycle", "tiny", "--te-step", "1000"], "clear", None),
    ("dp", "--n-soc 1", ["dp.py", "--cycle", "tiny", "--n-soc", "1"], "clear", None),
    ("dp", "--save into a missing folder", ["dp.py", "--cycle", "tiny", "--save", "nodir/x.npz"], "clear", None),
    ("dp", "--save onto an existing file", ["dp.py", "--cycle", "tiny", "--save", "ship.pt"], "clear", "ship.pt"),
    ("dp", "another cycle's DP result under dp_whvc.npz", ["-m", "pasac_lag_hev.policies", "--baseline", "rule", "--cycle", "whvc",
                                                          "--results-dir", "swapped"], "clear", None),
    ("dp", "a demand beyond the truck (car-like accelerations)", ["dp.py", "--cycle", "hard.csv"], "clear", None),
    ("dp", "--paper-eq29 (an alias removed: --preset paper)", ["dp.py", "--cycle", "tiny", "--paper-eq29"], "clear",
     None),
    ("dp", "cycle name in upper case", ["dp.py", "--cycle", "TINY", "--json"], "accepted", None),
    ("dp", "--charge-sustaining maybe", ["dp.py", "--cycle", "tiny", "--charge-sustaining", "maybe"], "clear", None),
    ("evaluation", "--checkpoint missing", ["-m", "pasac_lag_hev.policies", "--checkpoint", "missing.pt", "--cycle", "whvc"], "clear",
     None),
    ("evaluation", "--checkpoint a corrupt file", ["-m", "pasac_lag_hev.policies", "--checkpoint", "binary.csv", "--cycle", "whvc"],
     "clear", None),
    ("evaluation", "--baseline nope", ["-m", "pasac_lag_hev.policies", "--baseline", "nope"], "clear", None),
    ("evaluation", "--cycle nope", ["-m", "pasac_lag_hev.policies", "--baseline", "rule", "--cycle", "nope"], "clear", None),
    ("main job", "--no-figures with --figures DIR", ["reproduce.py", "--no-figures", "--figures", "figs"], "clear",
     None),
    ("main job", "--figure-seed -1", ["reproduce.py", "--figure-seed", "-1"], "clear", None),
    ("main job", "--parallel 0", ["reproduce.py", "--retrain", "--parallel", "0"], "clear", None),
    ("main job", "--figures is a file", ["reproduce.py", "--figures", "ship.pt"], "clear", "ship.pt"),
    ("main job", "--retrain onto shipped checkpoints", ["reproduce.py", "--retrain"], "clear",
     "checkpoints/project/pasac-lag_seed0.pt"),
    ("main job", "a truncated results/dp_whvc.npz", ["reproduce.py", "--no-figures", "--preset", "project",
                                                    "--results", "badresults", "--cycles", "whvc"], "accepted",
     None),
    ("benchmarks", "mutations.py --only zzz (matches none)", ["-m", "benchmarks.mutations", "--only", "zzz"], "clear",
     None),
    ("environment", "EnvConfig(reward_scale=nan)",
     PY + ["import hev_env as he; he.EnvConfig(reward_scale=float('nan'))"], "clear", None),
    ("environment", "make_vec(num_envs=10**9)",
     PY + ["import gymnasium, pasac_lag_hev; gymnasium.make_vec('HEVTruck-v0', num_envs=10**9)"], "clear", None),
    ("environment", "HEVParams(mass=-5000)", PY + ["import hev_model as hm; hm.HEVParams(mass=-5000)"], "clear", None),
    ("environment", "reset(seed=True)", PY + ["import hev_env as he; he.HEVEnv().reset(seed=True)"], "clear", None),
    ("environment", "reset(options={'start': 2.7})",
     PY + ["import hev_env as he; he.HEVEnv().reset(options={'start': 2.7})"], "clear", None),
    ("environment", "restore with gear 9", PY + ["import numpy as np, hev_env as he; e = he.HEVVecEnv(1); e.reset(); "
                                                 "e.restore({**e.snapshot(), 'gear': np.array([9])})"], "clear", None),
    ("environment", "EnvConfig(cycle=None)", PY + ["import hev_env as he; he.EnvConfig(cycle=None)"], "clear", None),
    ("dp", "--te-step 1e-9 (a grid beyond memory)", ["dp.py", "--cycle", "tiny", "--te-step", "1e-9"], "clear", None),
    ("environment", "reset(options={'soc_0': 0.5})",
     PY + ["import hev_env as he; he.HEVEnv().reset(options={'soc_0': 0.5})"], "clear", None),
]


ENV = "import numpy as np, hev_env as he, hev_model as hm; "
CASES += [  # the raw cases: each now a one-line error naming the argument (library calls: a ValueError)
    ("settings", "--seed -1", TINY_TRAIN + ["--seed", "-1", "--run-dir", "r1"], "clear", None),
    ("settings", "--seed 2**70", TINY_TRAIN + ["--seed", str(2**70), "--run-dir", "r1"], "clear", None),
    ("cycles", "--cycle ''", TINY_TRAIN + ["--cycle", "", "--run-dir", "r1"], "clear", None),
    ("environment", "HEVVecEnv(2.5)", PY + [ENV + "he.HEVVecEnv(2.5)"], "clear", None),
    ("environment", "HEVVecEnv('2')", PY + [ENV + "he.HEVVecEnv('2')"], "clear", None),
    ("environment", "reset(seed='abc')", PY + [ENV + "he.HEVEnv().reset(seed='abc')"], "clear", None),
    ("environment", "reset(seed=-1)", PY + [ENV + "he.HEVEnv().reset(seed=-1)"], "clear", None),
    ("environment", "a wrong-length soc0", PY + [ENV + "he.HEVVecEnv(3).reset(options={'soc0': [0.5, 0.6]})"],
     "clear", None),
    ("environment", "start=NaN", PY + [ENV + "he.HEVEnv().reset(options={'start': float('nan')})"], "clear", None),
    ("environment", "options='soc0'", PY + [ENV + "he.HEVEnv().reset(options='soc0')"], "clear", None),
    ("environment", "an inverted SOC window", PY + [ENV + "hm.HEVParams(soc_min=0.8, soc_max=0.4)"], "clear", None),
    ("environment", "mass=nan", PY + [ENV + "hm.HEVParams(mass=float('nan'))"], "clear", None),
    ("evaluation", "--callable that is not module:function", ["-m", "pasac_lag_hev.policies", "--callable", "nope", "--cycle", "tiny"],
     "clear", None),
]
CASES += [  # files of the right shape and the wrong meaning, and settings that would train nothing
    ("resume", "a state.pt of another run (same seed, gamma 0.9)", TINY_TRAIN + ["--run-dir", "swap", "--total-episodes",
                                                                             "16", "--resume"], "clear", "swap/log.csv"),
    ("resume", "a hand-edited manifest.json (lr)", TINY_TRAIN + ["--run-dir", "edited", "--total-episodes", "16",
                                                                 "--resume"], "clear", "edited/log.csv"),
    ("settings", "--learning-starts beyond every transition", TINY_TRAIN + ["--learning-starts", "328", "--run-dir",
                                                                            "r1"], "clear", None),
    ("evaluation", "--callable with --shield", ["-m", "pasac_lag_hev.policies", "--callable", "mine:coast", "--cycle",
                                                "tiny", "--shield"], "clear", None),
    ("evaluation", "a DP solved on a prefix as the reference", ["-m", "pasac_lag_hev.policies", "--baseline", "rule",
                                                                "--cycle", "tiny", "--results-dir", "prefix"], "clear",
     None),
    ("evaluation", "a DP solved from SOC 0.75 as the reference", ["-m", "pasac_lag_hev.policies", "--baseline", "rule",
                                                                  "--cycle", "tiny", "--results-dir", "soc75"],
     "clear", None),
]
CASES.append(("benchmarks", "bench_env.py --repeats 0", ["-m", "benchmarks.bench_env", "--repeats", "0"], "clear", None))
if importlib.util.find_spec("stable_baselines3") is None:  # the install hint; with SB3 installed the run would train
    CASES.append(("examples", "sb3_sac.py without Stable-Baselines3", ["examples/sb3_sac.py", "--cycle", "tiny"],
                  "clear", None))


def _digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def _prepare(tmp: Path) -> None:
    """The scratch folder: the tracked tree, plus the bad files and half-done runs the cases use."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, tmp / rel)
    (tmp / "binary.csv").write_bytes(bytes(range(256)) * 8)
    (tmp / "fast.csv").write_text("time_s,speed_kmh\n0,0\n1,10\n2,9999\n3,0\n")
    (tmp / "moving.csv").write_text("time_s,speed_kmh\n0,0\n1,5\n2,10\n3,12\n")
    (tmp / "own.csv").write_text("time_s,speed_kmh\n" + "".join(f"{t},{v}\n" for t, v in
                                                                 enumerate([0, 3, 8, 12, 14, 12, 8, 4, 0, 0])))
    (tmp / "ship.pt").write_bytes(b"an earlier result")
    (tmp / "hard.csv").write_text("time_s,speed_kmh\n" + "".join(f"{t},{v}\n" for t, v in enumerate(
        [0, 16, 32, 48, 64, 80, 96, 96, 80, 64, 48, 32, 16, 0])))
    (tmp / "underscore.csv").write_text("time_s,speed_kmh\n0,0\n1,1_0\n2,0\n")
    (tmp / "bom.csv").write_bytes(b"\xef\xbb\xbf" + (tmp / "own.csv").read_bytes())
    shutil.copytree(ROOT / "results", tmp / "badresults")
    (tmp / "swapped").mkdir()
    shutil.copy2(ROOT / "results" / "dp_hd_udds.npz", tmp / "swapped" / "dp_whvc.npz")  # HD-UDDS's under WHVC's name
    whvc = tmp / "badresults" / "dp_whvc.npz"
    whvc.write_bytes(whvc.read_bytes()[:1000])  # truncated
    env = {**os.environ, "PYTHONPATH": str(tmp)}
    for run_dir, extra in (("done", []), ("half", ["--total-episodes", "16"]), ("corrupt", []),
                           ("cut", ["--total-episodes", "16"])):
        cmd = [sys.executable, *TINY_TRAIN, "--run-dir", run_dir, *extra]
        if run_dir in ("half", "cut"):  # interrupted after one of two rounds: train(..., max_rounds=1)
            cmd = PY + [f"from pasac_lag_hev import runner; runner.train(runner.args_for(cycle='tiny', total_episodes=16, "
                        f"num_envs=8, learning_starts=100, batch_size=32, progress=False, run_dir='{run_dir}'), "
                        "max_rounds=1)"]
        subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, check=True)
    (tmp / "corrupt" / "state.pt").write_bytes(b"garbage")
    for run_dir, gamma in (("swap", 0.5), ("other_gamma", 0.9), ("edited", 0.5)):  # each interrupted after a round
        subprocess.run(PY + [f"from pasac_lag_hev import runner; runner.train(runner.args_for(cycle='tiny', "
                             f"total_episodes=16, num_envs=8, learning_starts=100, batch_size=32, progress=False, "
                             f"gamma={gamma}, run_dir='{run_dir}'), max_rounds=1)"], cwd=tmp, env=env,
                       capture_output=True, check=True)
    shutil.copy2(tmp / "other_gamma" / "state.pt", tmp / "swap" / "state.pt")  # same seed, cycle, algo; gamma 0.9
    manifest = tmp / "edited" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"lr": 0.0003', '"lr": 0.001'))
    (tmp / "mine.py").write_text("import numpy as np\n\ndef coast(obs):\n    return np.zeros((len(obs), 7))\n")
    for folder, extra in (("prefix", ["--n-steps", "20"]), ("soc75", ["--soc0", "0.75"])):
        (tmp / folder).mkdir()
        subprocess.run([sys.executable, "dp.py", "--cycle", "tiny", *extra, "--save", f"{folder}/dp_tiny.npz"],
                       cwd=tmp, env=env, capture_output=True, check=True)
    log = tmp / "cut" / "log.csv"
    log.write_text(log.read_text()[:300])  # cut mid-row


def classify(rc: int, err: str) -> str:
    if "Traceback (most recent call last)" in err:
        return "traceback"
    if rc == 0:
        return "accepted"
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return "clear" if rc == 2 and len(lines) == 1 else "other"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print every case as JSON")
    ns = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        _prepare(tmp)
        env = {**os.environ, "PYTHONPATH": str(tmp)}
        for category, what, argv, expected, guarded in CASES:
            before = _digest(tmp / guarded) if guarded else None
            cmd = [sys.executable, *argv] if argv[0] != sys.executable else argv
            out = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=600)
            got = classify(out.returncode, out.stderr)
            if argv[:2] == PY and got == "traceback" and ("ValueError" in out.stderr.splitlines()[-1]):
                got = "clear"  # a library call: a ValueError naming the problem is the clear error
            lost = guarded is not None and _digest(tmp / guarded) != before
            rows.append({"category": category, "case": what, "expected": expected, "got": got, "data_lost": lost,
                         "message": (out.stderr.strip().splitlines() or [""])[-1][:160]})
    counts = {k: sum(r["got"] == k for r in rows) for k in ("clear", "accepted", "traceback", "other")}
    counts["silent"] = sum(r["expected"] == "clear" and r["got"] == "accepted" for r in rows)
    counts["data_lost"] = sum(r["data_lost"] for r in rows)
    counts["as_expected"] = sum(r["expected"] == r["got"] and not r["data_lost"] for r in rows)
    if ns.json:
        print(json.dumps({"cases": rows, "counts": counts}, indent=1))
    else:
        for r in rows:
            flag = "" if r["expected"] == r["got"] and not r["data_lost"] else "  <-- expected " + r["expected"]
            print(f"{r['category']:<12} {r['case']:<46} {r['got']:<10}{' DATA LOST' * r['data_lost']}{flag}\n"
                  f"{'':<12} {r['message']}")
        print(json.dumps(counts))
    return int(counts["silent"] + counts["traceback"] + counts["data_lost"] + counts["other"] > 0)


if __name__ == "__main__":
    sys.exit(main())
