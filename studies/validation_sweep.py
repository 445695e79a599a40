"""A sweep scored on validation episodes only: for each setting, the best validation score (``evaluation.validate``,
the score ``select_best`` ranks rounds by) of each seed's run, read from the runs' ``log.csv``, and the mean over
seeds. No reported run (Table 3's nominal run, its correction runs, a Table 4 cycle) enters.

    python -m studies.validation_sweep "default=checkpoints/history/ablation/pasac-lag_seed?_log.csv" \\
        "warm-up 0=runs/vsweep/warm0_seed?/log.csv" --episodes 512

A setting is ``LABEL=GLOB[@N]``, one log per seed; ``@N`` (or ``--episodes N`` for all) scores each run on its first
N episodes only, i.e. as a run of that length (no setting depends on the total length: the learning rate is
constant). The best of many rounds is an optimistic estimate, the more so the more rounds there are;
``--rescore K`` also scores each run's selected policy (``policy_best.pt`` beside ``log.csv``, ``X.pt`` beside
``X_log.csv``) on K fresh validation episodes of another seed, free of that bias.
"""
from __future__ import annotations

import csv
import glob
import json
import statistics
from pathlib import Path


from pasac_lag_hev import cli
import evaluation
from pasac_lag_hev import files
import hev_model as hm
from pasac_lag_hev import policies

RESCORE_SEED = evaluation.VALIDATION_SEED + 10_000  # fresh episodes: env i of a reset draws seed + i; no training run uses it


def best_round(log: Path, episodes: int = 0) -> dict:
    """The best-scoring round of a run's log (the first one on a tie, as ``select_best`` keeps it)."""
    try:
        rows = list(csv.DictReader(log.open()))
    except OSError as exc:
        raise ValueError(f"{log}: cannot be read ({exc.strerror})") from None
    if not rows or "val_score" not in rows[0]:
        raise ValueError(f"{log}: not a training log (no val_score column)")
    total, rows = len(rows), rows[:episodes] if episodes else rows
    if episodes and len(rows) < episodes:
        raise ValueError(f"{log}: holds {len(rows)} episodes, fewer than --episodes {episodes}")
    per_round = sum(r["env_steps"] == rows[0]["env_steps"] for r in rows)  # a round's episodes share its row values
    scores = [float(r["val_score"]) for r in rows]
    k = min(range(len(scores)), key=scores.__getitem__)
    return {"score": scores[k], "round": k // per_round + 1, "fuel_kg": float(rows[k]["val_fuel_kg"]),
            "psi": float(rows[k]["val_cost"]), "last": scores[-1], "episodes": len(rows),
            "total": total}


def rescore(log: Path, n: int) -> float:
    """The validation score of the run's selected policy on ``n`` episodes of each of its validation cycles (its
    ``validation`` setting, else its training cycle) drawn from ``RESCORE_SEED``."""
    policy = log.with_name("policy_best.pt") if log.name == "log.csv" else log.with_name(log.name[:-8] + ".pt")
    act, meta = policies.load_policy(policy)
    cycles = tuple(files.load_checkpoint(policy)["args"].get("validation") or ()) or meta["cycle"]
    params = hm.HEVParams(loss_on_regen=meta["loss_on_regen"])
    return evaluation.validate(evaluation.rl_policy(act), cycles, params, n, RESCORE_SEED)["score"]


@cli.guard
def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", nargs="+", metavar="LABEL=PATHS", help="a setting and its runs' log.csv files")
    parser.add_argument("--episodes", type=int, default=0, help="score the first N episodes of each run (0: all)")
    parser.add_argument("--rescore", type=int, default=0, metavar="K",
                        help="also score each selected policy on K fresh validation episodes (0: no)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ns = parser.parse_args(argv)
    out = {}
    for spec in ns.settings:
        label, _, paths = spec.partition("=")
        paths, _, episodes = paths.partition("@")
        logs = sorted(glob.glob(paths)) if paths else []
        if not logs or not (episodes or "0").isdigit():
            raise ValueError(f"settings: {spec!r} names no existing log or a bad episode count "
                             "(expected LABEL=GLOB[@EPISODES])")
        runs = [best_round(Path(p), int(episodes or ns.episodes)) for p in logs]
        if ns.rescore and any(int(episodes or ns.episodes or r["episodes"]) < r["total"] for r in runs):
            raise ValueError(f"--rescore: {label!r} is scored on part of its runs, whose selected policy is not saved")
        for log, r in zip(logs, runs):
            r["rescored"] = rescore(Path(log), ns.rescore) if ns.rescore else None
        out[label] = {"mean_score": statistics.fmean(r["score"] for r in runs), "runs": dict(zip(logs, runs)),
                      "mean_rescored": statistics.fmean(r["rescored"] for r in runs) if ns.rescore else None}
    if ns.json:
        print(json.dumps(out, indent=1))
        return
    extra = f" fresh {ns.rescore} episodes, mean |" if ns.rescore else ""
    print(f"| setting | best validation score per seed [kg] (round; psi) | mean | last round, mean |{extra}")
    print("|---|---|---|---|" + ("---|" if ns.rescore else ""))
    for label, s in out.items():
        cells = ", ".join(f"{r['score']:.4f} ({r['round']}; {r['psi']:g}" + (f"; fresh {r['rescored']:.4f})"
                                                                           if ns.rescore else ")")
                          for r in s["runs"].values())
        last = statistics.fmean(r["last"] for r in s["runs"].values())
        fresh = f" {s['mean_rescored']:.4f} |" if ns.rescore else ""
        print(f"| {label} | {cells} | {s['mean_score']:.4f} | {last:.4f} |{fresh}")


if __name__ == "__main__":
    main()
