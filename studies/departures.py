"""The project track's departures, one at a time from the paper track: what each one does on its own.

Each run is the paper preset (Alg. 1, Eq. 36 and Eq. 29 as printed; seed 0, 512 episodes, 16 environments, one
gradient step per 8 transitions) with ONE project setting switched on; ``paper`` has none. One seed, for compute.

    python pasac_lag.py train --preset paper --seed 0 --num-envs 16 --total-episodes 512 \
        --updates-per-transition 0.125 --run-dir runs/dep/NAME FLAG

    paper   (no flag)                   select  --select-best true    (ships policy_best.pt, the best validation round)
    soc     --soc-value 0.45            lamon   --lam-on-policy true
    gamma   --gamma 0.5                 warm    --learning-starts 10000

    python -m studies.departures [--runs runs/dep]     # evaluates every run found: WHVC and Table 4 cycles

The gap is SOC-corrected against DP on the same physics (Eq. 29 as printed: results/paper/); the violations are
those of each nominal run. Nothing here chooses anything: the project's defaults were chosen on validation
episodes (docs/paper_track.md, "The two tracks").
"""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from pasac_lag_hev import cli
import cycles as cycles_mod
import dp
from pasac_lag_hev import dp_results
import evaluation as ev
from pasac_lag_hev import files
from pasac_lag_hev import policies

RUNS = {"paper": "", "soc": "--soc-value 0.45", "gamma": "--gamma 0.5", "lamon": "--lam-on-policy true",
        "warm": "--learning-starts 10000", "select": "--select-best true"}


def evaluate_run(run_dir: Path) -> list[dict]:
    """The policy a run ships (the last one, or with ``select_best`` the best validation round's) on the five
    paper cycles."""
    best = files.load_checkpoint(run_dir / "policy.pt")["args"]["select_best"]
    path = run_dir / ("policy_best.pt" if best else "policy.pt")
    loaded = policies.load(path)
    results = dp_results.results_dir("project" if loaded.params.loss_on_regen else "paper")
    return [ev.evaluate(loaded.policy, c, dp_results.load_dp(c, results), algo=loaded.algo, seed=loaded.seed,
                        params=loaded.params, time_policy=False) for c in cycles_mod.PAPER_CYCLES]


@cli.guard
def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default=str(ROOT / "runs" / "dep"), help="folder holding one folder per run")
    ns = parser.parse_args(argv)
    names = [n for n in RUNS if (Path(ns.runs) / n / "policy.pt").is_file()]
    if not names:
        raise FileNotFoundError(f"--runs: no finished run (NAME/policy.pt) in {ns.runs}")
    print("| run | flag | " + " | ".join(cycles_mod.PAPER_CYCLES) + " | Table 4 mean | violations (5 cycles) |")
    print("|---|---|" + "---|" * (len(cycles_mod.PAPER_CYCLES) + 2))
    for name in names:
        rows = evaluate_run(Path(ns.runs) / name)
        gaps = [f"{r['gap']:.2%}" + ("" if r["valid"] else "*") for r in rows]
        t4 = sum(r["gap"] for r in rows[1:]) / len(rows[1:])
        print(f"| {name} | {RUNS[name] or '-'} | " + " | ".join(gaps) + f" | {t4:.2%} | {sum(r['psi'] for r in rows)} |")
    print("* invalid SOC correction (evaluation.correction_validity): read the gap with care")


if __name__ == "__main__":
    main()
