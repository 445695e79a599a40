"""Every policy of a checkpoint folder on the seven shipped cycles, without and with the shield: per seed the gap to DP
and the violation steps per constraint, per cycle the mean over seeds with its bootstrap 95 % interval, and how many
seeds meet the road targets (no violation step and at most ``GAP_MAX`` above DP on every cycle, shield off).

    python -m studies.road_test                                  # checkpoints/: both algorithms, seeds 0-9
    python -m studies.road_test --checkpoints checkpoints/history/schedule_1in8/paper --seeds 0 1 2
    python -m studies.road_test --json results/road_test.json    # also the rows (refuses to overwrite)

Each policy's rows are kept in runs/road_test/<algo>_seed<k>_<digest>.json, named by the digest of the policy file
they scored: a rerun scores only what is new, and a changed policy is never read under its old rows. DP is on the
policy's own physics (``dp_results.references``: results/, or results/paper for the paper track; solved in memory
where missing). The seven cycles are reported ones: nothing here selects or tunes anything."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

import cycles
import dp
from pasac_lag_hev import dp_results
import evaluation as ev
from pasac_lag_hev import files
from pasac_lag_hev import policies
from pasac_lag_hev import shield
from pasac_lag_hev import report

CYCLES = cycles.PAPER_CYCLES + ("whvc_full", "hhddt_transient")
CONSTRAINTS = ("tm", "omega", "soc")
GAP_MAX = 0.06  # the per-cycle target of a seed, shield off
CACHE = ROOT / "runs" / "road_test"


def seven_cycles(policy: ev.Policy, dps: dict, name: str, seed, params=None) -> list[dict]:
    """``evaluation.evaluate`` of ``policy`` on every cycle of ``CYCLES``, without and with the shield: one row per
    (shield, cycle) with gap, psi, violations, valid, exec_ms_per_step (WHVC only), fuel_e_kg, soc_o, shield and
    infeasible (steps without an admissible action)."""
    rows = []
    for use_shield in (False, True):
        for c in CYCLES:
            pol = shield.shielded(policy, params) if use_shield else policy
            row = ev.evaluate(pol, c, dps[c], algo=name, seed=seed, params=params, time_policy=c == "whvc")
            infeasible = int(next(iter(pol.infeasible.values()))[0]) if use_shield else 0
            rows.append(ev.jsonable({**{k: row[k] for k in ("cycle", "gap", "psi", "violations", "valid",
                                                            "exec_ms_per_step", "fuel_e_kg", "soc_o")},
                                     "shield": use_shield, "infeasible": infeasible}))
            print(f"{name} s{seed} {c} shield={use_shield} gap {row['gap']:+.2%} psi {row['psi']}", file=sys.stderr)
    return rows


def score_folder(checkpoints: Path, algos, seeds, cache: Path = CACHE) -> list[dict]:
    """{"algo", "seed", "track", "policy", "policy_digest", "rows"} of every policy ``<algo>_seed<k>.pt`` found."""
    out, dps = [], {}
    for algo in algos:
        for seed in seeds:
            path = report.checkpoint_path(algo, seed, checkpoints)
            if not path.is_file():
                continue
            digest = files.digest(path.read_bytes())
            kept = cache / f"{algo}_seed{seed}_{digest}.json"
            if kept.is_file():
                out.append(json.loads(kept.read_text()))
                continue
            loaded = policies.load(path)
            if (loaded.meta["algo"], int(loaded.meta["seed"])) != (algo, seed):
                raise files.CheckpointError(f"{path}: holds {loaded.meta['algo']} seed {loaded.meta['seed']}, not "
                                            "what its name says")
            if loaded.track not in dps:
                dps[loaded.track] = dp_results.references(CYCLES, dp_results.results_dir(loaded.track), True,
                                                         loaded.params)[0]
            result = {"algo": algo, "seed": seed, "track": loaded.track, "policy": report.show_path(path),
                      "policy_digest": digest,
                      "rows": seven_cycles(loaded.policy, dps[loaded.track], algo, seed, loaded.params)}
            cache.mkdir(parents=True, exist_ok=True)
            tmp = kept.with_suffix(".tmp")
            tmp.write_text(json.dumps(result) + "\n")
            os.replace(tmp, kept)
            out.append(result)
    return out


def meets_target(result: dict) -> bool:
    """No violation step and a valid gap of at most ``GAP_MAX`` on every cycle, shield off."""
    return all(x["valid"] and x["gap"] <= GAP_MAX and x["psi"] == 0 for x in result["rows"] if not x["shield"])


def per_cycle(results: list[dict], algo: str, use_shield: bool) -> dict:
    """{cycle: {"mean", "ci", "gaps", "invalid" (seeds), "violations" summed over seeds}} of one algorithm."""
    out = {}
    for c in CYCLES:
        here = [x for r in results if r["algo"] == algo for x in r["rows"] if x["cycle"] == c and
                x["shield"] == use_shield]
        gaps = [x["gap"] for x in here]
        out[c] = {"mean": float(np.mean(gaps)), "ci": report.bootstrap_ci(gaps), "gaps": gaps,
                  "invalid": sum(not x["valid"] for x in here),
                  "violations": {k: int(sum(x["violations"][k] for x in here)) for k in CONSTRAINTS}}
    return out


def cell(x: dict) -> str:
    v = x["violations"]
    return f"{x['gap']:.2%}{'' if x['valid'] else ' !'} ({v['tm']}/{v['omega']}/{v['soc']})"


def format_report(results: list[dict]) -> str:
    head = "| algo | seed | shield | " + " | ".join(CYCLES) + " | meets target |"
    lines = [head, "|" + "---|" * (len(CYCLES) + 4)]
    for r in results:
        for use_shield in (False, True):
            rows = {x["cycle"]: x for x in r["rows"] if x["shield"] == use_shield}
            target = ("yes" if meets_target(r) else "no") if not use_shield else ""
            lines.append(f"| {r['algo']} | {r['seed']} | {'on' if use_shield else 'off'} | "
                         + " | ".join(cell(rows[c]) for c in CYCLES) + f" | {target} |")
    lines += ["cells: gap to DP, SOC-corrected (! invalid correction), and violation steps T_m/omega/SOC of the "
              "nominal run", "", "| algo | shield | seeds | " + " | ".join(CYCLES) + " |",
              "|" + "---|" * (len(CYCLES) + 3)]
    algos, met = dict.fromkeys(r["algo"] for r in results), []
    for algo in algos:
        n = sum(r["algo"] == algo for r in results)
        for use_shield in (False, True):
            cells = per_cycle(results, algo, use_shield)
            lines.append(f"| {algo} | {'on' if use_shield else 'off'} | {n} | " + " | ".join(
                f"{x['mean']:.2%} [{x['ci'][0]:.2%}, {x['ci'][1]:.2%}]" + (f" ({x['invalid']} !)" if x["invalid"] else "")
                for x in cells.values()) + " |")
        seeds = [r["seed"] for r in results if r["algo"] == algo and meets_target(r)]
        met.append(f"{algo}: {len(seeds)} of {n} seeds meet the target (0 violations and <= {GAP_MAX:.0%} on every "
                   f"cycle, shield off): {seeds}")
    return "\n".join(lines + ["cells: mean gap over seeds [bootstrap 95 % interval] (k !: k seeds' SOC corrections "
                              "invalid)", ""] + met)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", type=Path, default=report.CHECKPOINTS, help="folder of <algo>_seed<k>.pt")
    parser.add_argument("--algos", nargs="+", default=["pasac-lag", "pasac"], choices=["pasac-lag", "pasac"])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--json", type=Path, default=None, help="also write every policy's rows here")
    ns = parser.parse_args(argv)
    if not ns.checkpoints.is_dir():
        parser.error(f"--checkpoints: {ns.checkpoints} is not a folder")
    if ns.json is not None and ns.json.exists():
        parser.error(f"--json: {ns.json} exists; remove it first")
    results = score_folder(ns.checkpoints, ns.algos, ns.seeds)
    if not results:
        parser.error(f"--checkpoints: no <algo>_seed<k>.pt of {ns.algos} seeds {ns.seeds} in {ns.checkpoints}")
    print(format_report(results))
    if ns.json is not None:
        ns.json.write_text(json.dumps({"checkpoints": report.show_path(ns.checkpoints), "runs": results}) + "\n")


if __name__ == "__main__":
    main()
