"""Why Algorithm 1 as printed misses the paper: the paper track's PASAC-Lag with one silent choice changed per arm.

Every arm is the paper preset (``pasac_lag.py train --preset paper``: 3000 episodes, one gradient step per
transition, the last policy, no selection) with exactly one setting changed; seeds 0 and 1 of each; the shipped
paper-track seeds 0 and 1 (``checkpoints/paper/``) are the control. Only PASAC-Lag: every arm is about the
constrained update, and a PASAC run takes 3-4.5 h here against 2.1-2.4 h. Each run is scored on Tables 3-4 with the
code of ``reproduce.py`` (the paper track's physics and DP references), and no arm's result picks anything for the
project track.

The arms, fixed before the first run (value and why):

================  ==========================  =====================================================================
arm               setting = value             why this value
================  ==========================  =====================================================================
gamma0.95         gamma = 0.95                a 20 s horizon: brackets the preset's 0.99 (100 s) from below
gamma0.999        gamma = 0.999               a 1000 s horizon, about WHVC urban's length: brackets 0.99 from above
buffer3M          buffer_size = 3_000_000     no eviction: a run stores 2.7 M transitions, 10^6 forgets 55 rounds
alpha0.01         autotune_alpha = False,     a fixed temperature at the level the tuned one holds over most of the
                  alpha_init = 0.01           shipped runs (0.004-0.011 at their ends), from the first step
entropy-1         target_entropy = -1.0       the other reading of the composite action (Eq. 20): one continuous
                                              action, the torque; the six joint scores count only by their argmax
reward-kg         reward_scale = 1.0          Eq. (36) as printed: kg per 1 s step (the preset: grams, x1000),
                                              which sets how a given lam weighs cost against fuel
lam-lr-x10        lam_lr = 1e-3               the multiplier's step eta of Eq. (26) ten times the preset's 1e-4
lam-lr-x0.1       lam_lr = 1e-5               a tenth of it
qc-clip           qc_clip = True              departure: Q_phi >= 0 where l.14 reads it (c >= 0, so a negative
                                              Q_phi is estimation error, and l.14 turns it into a falling lam)
lam-episode-cost  lam_on_episode_cost = True  departure: lam <- max(0, lam + 0.035 (mean episode cost - eps)) once
                                              a round, as OmniSafe's Lagrangian steps it (its lambda_lr 0.035)
================  ==========================  =====================================================================

    python studies/paper_study.py train --arm reward-kg --seed 0   # one run (resumes its folder), then its export
    python studies/paper_study.py list                             # the arms and where each run stands

A run lives in ``runs/paper_study/<arm>_seed<k>/`` (resumable: rerun the same command) and is exported with its log
to ``checkpoints/history/paper_study/<arm>_seed<k>.pt``, stamped with the command that trains it."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pasac_lag_hev import files  # noqa: E402
from pasac_lag_hev import runner  # noqa: E402

ARMS = {
    "gamma0.95": {"gamma": 0.95},
    "gamma0.999": {"gamma": 0.999},
    "buffer3M": {"buffer_size": 3_000_000},
    "alpha0.01": {"autotune_alpha": False, "alpha_init": 0.01},
    "entropy-1": {"target_entropy": -1.0},
    "reward-kg": {"reward_scale": 1.0},
    "lam-lr-x10": {"lam_lr": 1e-3},
    "lam-lr-x0.1": {"lam_lr": 1e-5},
    "qc-clip": {"qc_clip": True},
    "lam-episode-cost": {"lam_on_episode_cost": True},
}
DEPARTURES = ("qc-clip", "lam-episode-cost")
SEEDS = (0, 1)
RUNS = ROOT / "runs" / "paper_study"
EXPORTS = ROOT / "checkpoints" / "history" / "paper_study"


def run_args(arm: str, seed: int) -> runner.RunArgs:
    return runner.args_for("paper", algo="pasac-lag", seed=seed, run_dir=str(RUNS / f"{arm}_seed{seed}"),
                           **ARMS[arm])


def train(arm: str, seed: int) -> Path:
    """Train (or resume) one run of an arm and export its last policy with its log; returns the export."""
    args = run_args(arm, seed)
    export = EXPORTS / f"{arm}_seed{seed}.pt"
    if export.exists():
        raise FileExistsError(f"{export} exists: this run is done")
    resume = (Path(args.run_dir) / "state.pt").exists()
    result = runner.train(args, resume=resume)
    runner.export_selected(files.load_checkpoint(result["selected"]), (Path(args.run_dir) / "log.csv").read_text(),
                           export, f"python studies/paper_study.py train --arm {arm} --seed {seed}")
    return export


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train one run of an arm (resumes its folder), then export it")
    tr.add_argument("--arm", required=True, choices=tuple(ARMS))
    tr.add_argument("--seed", type=int, required=True, choices=SEEDS)
    sub.add_parser("list", help="the arms and where each run stands")
    ns = parser.parse_args(argv)
    if ns.command == "train":
        print(train(ns.arm, ns.seed))
    else:
        for arm, setting in ARMS.items():
            for seed in SEEDS:
                done = (EXPORTS / f"{arm}_seed{seed}.pt").exists()
                started = (RUNS / f"{arm}_seed{seed}" / "state.pt").exists()
                print(f"{arm:18s} seed {seed}  {setting}  {'done' if done else 'started' if started else '-'}")


if __name__ == "__main__":
    main()
