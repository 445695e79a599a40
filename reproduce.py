"""Reproduce the paper's Tables 2-4 and Figures 6-9 from the shipped results, or retrain everything.

    python reproduce.py              # evaluate shipped checkpoints + DP results, print Tables 2-4, write figures/
    python reproduce.py --json       # the same as JSON
    python reproduce.py --retrain    # re-solve DP and retrain the 3 seeds x {PASAC, PASAC-Lag} from scratch

Retraining runs two training processes at a time (one per core), each resumable: rerunning the command after an
interruption continues the unfinished runs from their last checkpoint and skips the finished ones.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
SEEDS = (0, 1, 2)
ALGOS = ("pasac-lag", "pasac")
CHECKPOINTS = ROOT / "checkpoints"
RUNS = ROOT / "runs"


def train_command(algo: str, seed: int, cycle: str = "whvc") -> list[str]:
    """The exact command that produces checkpoints/<algo>_seed<k>.pt (defaults of pasac_lag.Args)."""
    run_dir = RUNS / f"{algo}_{cycle}_seed{seed}"
    cmd = [sys.executable, "pasac_lag.py", "train", "--algo", algo, "--cycle", cycle, "--seed", str(seed),
           "--run-dir", str(run_dir.relative_to(ROOT)), "--export",
           str((CHECKPOINTS / f"{algo}_seed{seed}.pt").relative_to(ROOT))]
    if (run_dir / "state.pt").exists():
        cmd.append("--resume")
    return cmd


def retrain(parallel: int = 2) -> None:
    """Re-solve DP on the five cycles, then train every (algo, seed) not yet exported."""
    subprocess.run([sys.executable, "dp.py", "--paper-cycles", "results"], cwd=ROOT, check=True)
    train_all(parallel)


def train_all(parallel: int = 2) -> None:
    """Train every (algo, seed) whose checkpoint is not yet exported, `parallel` processes at a time."""
    queue = [(a, s) for s in SEEDS for a in ALGOS if not (CHECKPOINTS / f"{a}_seed{s}.pt").exists()]
    running: list[tuple[subprocess.Popen, str]] = []
    RUNS.mkdir(exist_ok=True)
    while queue or running:
        while queue and len(running) < parallel:
            algo, seed = queue.pop(0)
            cmd = train_command(algo, seed)
            log = open(RUNS / f"{algo}_seed{seed}.out", "a")
            print("started:", " ".join(cmd[1:]), flush=True)
            running.append((subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=log), f"{algo} seed {seed}"))
        time.sleep(5)
        for proc, name in list(running):
            if proc.poll() is not None:
                running.remove((proc, name))
                print(f"finished: {name} (exit {proc.returncode})", flush=True)
                if proc.returncode != 0:
                    raise SystemExit(f"training {name} failed; see runs/ for its log")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--retrain", action="store_true", help="re-solve DP and retrain all six runs")
    parser.add_argument("--parallel", type=int, default=2, help="training processes at a time (with --retrain)")
    parser.add_argument("--json", action="store_true", help="print the tables as JSON")
    ns = parser.parse_args(argv)
    if ns.retrain:
        retrain(ns.parallel)
        return
    raise SystemExit("table reproduction not written yet")


if __name__ == "__main__":
    main()
