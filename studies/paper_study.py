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
lam-episode-cost  lam_episode_lr = 0.035      departure: lam <- max(0, lam + 0.035 (mean episode cost - eps)) once
                                              a round, as OmniSafe's Lagrangian steps it (its lambda_lr 0.035)
================  ==========================  =====================================================================

    python -m studies.paper_study train --arm reward-kg --seed 0   # one run (resumes its folder), then its export
    python -m studies.paper_study list                             # the arms and where each run stands

A run lives in ``runs/paper_study/<arm>_seed<k>/`` (resumable: rerun the same command) and is exported with its log
to ``checkpoints/history/paper_study/<arm>_seed<k>.pt``, stamped with the command that trains it."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import cycles
import evaluation as ev
from pasac_lag_hev import dp_results, files, policies, report, runner

ROOT = Path(__file__).resolve().parents[1]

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
    "lam-episode-cost": {"lam_episode_lr": 0.035},
}
DEPARTURES = ("qc-clip", "lam-episode-cost")
SEEDS = (0, 1)
RUNS = ROOT / "runs" / "paper_study"
EXPORTS = ROOT / "checkpoints" / "history" / "paper_study"
CONTROL = ROOT / "checkpoints" / "paper"  # the shipped paper track: seeds 0 and 1 of PASAC-Lag are the control
SCORES = ROOT / "results" / "paper_study.json"
FIGURE = ROOT / "figures" / "paper_study.png"
TABLE4 = cycles.PAPER_CYCLES[1:]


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
                           export, f"python -m studies.paper_study train --arm {arm} --seed {seed}")
    return export


def score_run(arm: str, seed: int, policy: Path, dps: dict) -> dict:
    """One run on Tables 3-4 (``policies.evaluate_checkpoints``, as ``reproduce.py`` scores the paper track) and its
    log: lambda's peak and end, the mean Q_phi(a_i) of rounds 51-150, the wall time."""
    rows, _, problems = policies.evaluate_checkpoints({("pasac-lag", seed): policy}, dps, cycles.PAPER_CYCLES,
                                                       time_cycles=(), keep_trajectories=(), track="paper")
    if problems:
        raise ValueError(f"{files.show_path(policy)}: {'; '.join(problems)}")
    by = {r["cycle"]: r for r in rows}
    log = report.read_log(policy.with_name(policy.stem + "_log.csv"))
    args = files.load_checkpoint(policy)["args"]
    trace = report.multiplier_trace(log, args["lam_lr"], args["cost_limit"])
    late = trace["qc_buffer"][50:150]
    return {"arm": arm, "setting": ARMS.get(arm, {}), "seed": seed, "policy": files.show_path(policy),
            "whvc_gap": by["whvc"]["gap"], "whvc_psi": by["whvc"]["psi"], "whvc_valid": by["whvc"]["valid"],
            "whvc_soc_end": by["whvc"]["soc_o"],
            "table4_gap": {c: by[c]["gap"] for c in TABLE4}, "table4_valid": {c: by[c]["valid"] for c in TABLE4},
            "table4_mean_gap": float(np.mean([by[c]["gap"] for c in TABLE4])),
            "violations_per_cycle": {k: float(np.mean([by[c]["violations"][k] for c in TABLE4]))
                                     for k in ("tm", "omega", "soc")},
            "lam_peak": float(np.max(trace["lam"])), "lam_end": float(trace["lam"][-1]),
            "qc_buffer_rounds_51_150": float(np.nanmean(late)) if np.isfinite(late).any() else math.nan,
            "wall_s": float(log["wall_s"][-1])}


def score(force: bool = False) -> list[dict]:
    """Every exported run and the control seeds on Tables 3-4 of the paper track -> results/paper_study.json."""
    if SCORES.exists() and not force:
        raise FileExistsError(f"{files.show_path(SCORES)} exists; pass --force to replace it")
    dps, _ = dp_results.references(cycles.PAPER_CYCLES, dp_results.results_dir("paper"),
                                   params=dp_results.params_for("paper"))
    runs = [("control", s, CONTROL / f"pasac-lag_seed{s}.pt") for s in SEEDS]
    runs += [(a, s, EXPORTS / f"{a}_seed{s}.pt") for a in ARMS for s in SEEDS if (EXPORTS / f"{a}_seed{s}.pt").is_file()]
    rows = [score_run(arm, seed, path, dps) for arm, seed, path in runs]
    files.write_json(SCORES, {"runs": [ev.jsonable(r) for r in rows]})
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = ["| arm | seed | WHVC gap | WHVC psi | end SOC | Table 4 gap | T_m / omega / SOC per cycle | lam peak / end "
             "| mean Q_phi(a_i), rounds 51-150 | train h |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = r["violations_per_cycle"]
        lines.append(f"| {r['arm']} | {r['seed']} | {r['whvc_gap']:.2%} | {r['whvc_psi']} | {r['whvc_soc_end']:.3f} | "
                     f"{r['table4_mean_gap']:.2%}{'' if all(r['table4_valid'].values()) else ' !'} | {v['tm']:.1f} / {v['omega']:.1f} / {v['soc']:.1f} | "
                     f"{r['lam_peak']:.1f} / {r['lam_end']:.2f} | {r['qc_buffer_rounds_51_150']:.3f} | "
                     f"{r['wall_s'] / 3600:.2f} |")
    return "\n".join(lines + ["paper: WHVC 11.11 % (seeds 9.19-12.62 %), Table 4 5.96 %, 6.2 / 0 / 11.0 violation steps "
                              "per cycle; !: a Table 4 row with an invalid SOC correction (evaluation.correction_validity)"])


def figure(rows: list[dict], force: bool = False) -> Path:
    """Per arm: WHVC gap (Table 3) against Table 4's violation steps per cycle, the seeds as points; the paper's
    point and the control marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if FIGURE.exists() and not force:
        raise FileExistsError(f"{files.show_path(FIGURE)} exists; pass --force to replace it")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, arm in enumerate(dict.fromkeys(r["arm"] for r in rows)):
        here = [r for r in rows if r["arm"] == arm]
        x = [100 * r["whvc_gap"] for r in here]
        y = [sum(r["violations_per_cycle"].values()) for r in here]
        style = dict(marker="s", color="black", s=60) if arm == "control" else dict(marker="o", color=f"C{k % 10}")
        ax.scatter(x, y, label=arm, **style)
    ax.scatter([11.11], [6.2 + 0 + 11.0], marker="*", s=200, color="red", label="paper")
    ax.set(xlabel="WHVC gap to DP [%] (Table 3)", ylabel="violation steps per cycle, Table 4 (T_m + omega + SOC)",
           yscale="symlog", title="Algorithm 1 as printed, one silent choice changed per arm")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    FIGURE.parent.mkdir(exist_ok=True)
    files.atomic_write(FIGURE, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    return FIGURE


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train one run of an arm (resumes its folder), then export it")
    tr.add_argument("--arm", required=True, choices=tuple(ARMS))
    tr.add_argument("--seed", type=int, required=True, choices=SEEDS)
    sub.add_parser("list", help="the arms and where each run stands")
    for name, what in (("score", "score every exported run and the control -> results/paper_study.json"),
                       ("figure", "figures/paper_study.png from results/paper_study.json")):
        sub.add_parser(name, help=what).add_argument("--force", action="store_true", help="replace the file")
    ns = parser.parse_args(argv)
    if ns.command == "train":
        print(train(ns.arm, ns.seed))
    elif ns.command == "score":
        print(format_rows(score(ns.force)))
    elif ns.command == "figure":
        print(figure(files.read_json(SCORES)["runs"], ns.force))
    else:
        for arm, setting in ARMS.items():
            for seed in SEEDS:
                done = (EXPORTS / f"{arm}_seed{seed}.pt").exists()
                started = (RUNS / f"{arm}_seed{seed}" / "state.pt").exists()
                print(f"{arm:18s} seed {seed}  {setting}  {'done' if done else 'started' if started else '-'}")


if __name__ == "__main__":
    main()
