"""Reproduce the paper's Tables 2-4 and Figures 6-9 from the shipped results, or retrain everything.

    python reproduce.py              # evaluate shipped checkpoints + DP results, print Tables 2-4, write figures/
    python reproduce.py --json       # the same as JSON
    python reproduce.py --retrain    # re-solve DP and retrain the 3 seeds x {PASAC, PASAC-Lag} from scratch

Retraining runs two training processes at a time (one per core), each resumable: rerunning the command after an
interruption continues the unfinished runs from their last checkpoint and skips the finished ones.

Paper map
---------
Sec. 5.2, Fig. 6    reward and cost over episodes, mean +- std of 3 seeds  -> ``plot_fig6`` (from the logs)
Sec. 5.2, Table 2   training time [h], execution time [ms]                 -> ``table2``
Sec. 5.3, Fig. 7    SOC trajectories, DP vs PASAC vs PASAC-Lag, WHVC        -> ``plot_fig7``
Sec. 5.3, Fig. 8    least-squares line of fuel against Delta SOC           -> ``plot_fig8``
Sec. 5.3, Table 3   SOC_o, Fuel_o, SOC_e, Fuel_e, Gap, psi on WHVC          -> ``table3``
Sec. 5.3, Fig. 9    engine torque, motor torque, gear, clutch, RL vs DP     -> ``plot_fig9``
Sec. 5.4, Table 4   Fuel_e, Gap, psi_Tm / psi_omega / psi_soc, 4 cycles     -> ``table4``
Sec. 5.3 text       "9.32 % and 11.11 % higher than DP"                     -> ``sec53_check``

Symbols (paper -> code, unit): SOC_o -> soc_o [-]; Fuel_o -> fuel_o_kg [kg]; SOC_e -> soc_e [-] (DP's final
SOC); Fuel_e -> fuel_e_kg [kg]; Gap -> gap [-] = Fuel_e / Fuel_DP - 1; psi_Tm, psi_omega, psi_soc ->
violations["tm"], ["omega"], ["soc"] [steps]; psi -> psi [steps]; lambda -> log column ``lam`` [-].

What is compared with what
--------------------------
Every gap is against OUR DP (``results/dp_<cycle>.npz``, solved by ``dp.py`` on this project's physics); the
paper's DP fuel is printed beside it for reference only, so compare gaps, not kilograms. Rows come from
``evaluation.evaluate`` (seven runs per policy, GB/T 19754 SOC correction to DP's final SOC). The ECMS and
rule-based rows are extra (not in the paper): their stored runs (``results/baselines_<cycle>.json``) are
re-corrected here against the current DP's final SOC. Missing checkpoints or logs are reported and skipped;
a missing DP result is solved in memory (a few seconds per cycle) and reported as such.
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
SEEDS = (0, 1, 2)
ALGOS = ("pasac-lag", "pasac")
CHECKPOINTS = ROOT / "checkpoints"
RUNS = ROOT / "runs"
RESULTS = ROOT / "results"
FIGURES = ROOT / "figures"
GENERALIZATION_CYCLES = ("hd_udds", "chtc_lt", "je05", "hhddt")  # Table 4, Sec. 5.4
TABLE_CYCLES = ("whvc",) + GENERALIZATION_CYCLES
BASELINES = ("ecms", "rule")
LABELS = {"dp": "DP", "pasac-lag": "PASAC-Lag", "pasac": "PASAC", "ecms": "ECMS*", "rule": "Rule-based*"}

# ----------------------------------------------------------------------------------------------------------
# The paper's numbers (Tables 2-4 and the Sec. 5.3 text), typed in from the paper
# ----------------------------------------------------------------------------------------------------------

#: Table 2: training time [h] and execution time [ms] (DP: one whole-cycle solve; RL: per step).
PAPER_TABLE2 = {"dp": {"train_h": None, "exec_ms": 592077.0},
                "pasac-lag": {"train_h": 4.90, "exec_ms": 0.94},
                "pasac": {"train_h": 3.89, "exec_ms": 0.91}}


def _t3(soc_o, fuel_o, fuel_e, gap_pct, psi, soc_e=0.5858):
    return {"soc_o": soc_o, "fuel_o_kg": fuel_o, "soc_e": soc_e, "fuel_e_kg": fuel_e, "gap": gap_pct / 100.0,
            "psi": psi}


#: Table 3 (WHVC, SOC_0 = 0.6): DP and the three seeds of each algorithm.
PAPER_TABLE3 = {"dp": _t3(0.5858, 0.6678, 0.6678, 0.0, 0),
                "pasac-lag": {0: _t3(0.6394, 0.7526, 0.7292, 9.19, 0), 1: _t3(0.7221, 0.8138, 0.7521, 12.62, 0),
                              2: _t3(0.4892, 0.6979, 0.7447, 11.51, 0)},
                "pasac": {0: _t3(0.4751, 0.6871, 0.7329, 9.74, 1), 1: _t3(0.5468, 0.7076, 0.7290, 9.17, 0),
                          2: _t3(0.5402, 0.7054, 0.7282, 9.05, 0)}}


def _t4(fuel_e, gap_pct, tm, omega, soc):
    return {"fuel_e_kg": fuel_e, "gap": gap_pct / 100.0, "violations": {"tm": tm, "omega": omega, "soc": soc}}


#: Table 4: DP fuel [kg] and one row per algorithm (the paper does not say which seed).
PAPER_TABLE4 = {
    "hd_udds": {"dp": 1.2408, "pasac-lag": _t4(1.3058, 5.24, 17, 0, 0), "pasac": _t4(1.3453, 8.42, 2, 8, 60)},
    "chtc_lt": {"dp": 1.9460, "pasac-lag": _t4(2.0861, 7.20, 4, 0, 0), "pasac": _t4(2.1112, 8.49, 1, 4, 192)},
    "je05": {"dp": 1.7387, "pasac-lag": _t4(1.8644, 7.23, 4, 0, 0), "pasac": _t4(1.8914, 8.78, 2, 3, 156)},
    "hhddt": {"dp": 4.9813, "pasac-lag": _t4(5.1889, 4.17, 0, 0, 44), "pasac": _t4(5.2949, 6.29, 0, 32, 1352)},
}

#: Sec. 5.3 text: "the average fuel consumption of PASAClag and PASAC is 9.32% and 11.11% higher than that of DP".
PAPER_TEXT_MEAN_GAP = {"pasac-lag": 0.0932, "pasac": 0.1111}


@dataclass
class ReproduceConfig:
    """Settings of the table and figure reproduction."""

    checkpoints: Path = CHECKPOINTS
    """Folder of the shipped policies <algo>_seed<k>.pt and their training logs <algo>_seed<k>_log.csv."""
    results: Path = RESULTS
    """Folder of DP's results dp_<cycle>.npz and the baselines' baselines_<cycle>.json."""
    figures: Path | None = FIGURES
    """Where Figs. 6-9 are written; None = no figures."""
    cycles: tuple = TABLE_CYCLES
    """Cycles evaluated: WHVC (Tables 2-3) and the four of Table 4."""
    seeds: tuple = SEEDS
    """Seeds looked for (Sec. 5.2: three)."""
    figure_seed: int = 0
    """Seed shown in Figs. 7-9 (our choice: seed 0; the lowest available seed if it is missing)."""
    smooth_episodes: int = 50
    """Our choice: Fig. 6 curves are a trailing moving average over this many episodes before mean +- std."""
    solve_missing_dp: bool = True
    """Solve DP in memory where results/dp_<cycle>.npz is missing or stale (reported, not written)."""
    baselines: bool = True
    """Add the stored ECMS / rule-based rows (not in the paper) to Tables 3 and 4."""
    dpi: int = 100
    """Resolution of the written figures [dots per inch]."""
    threads: int = 1
    """torch threads for the policy forward passes (one: the small actor is fastest single-threaded)."""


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


def train_all(parallel: int = 2, exclude: tuple = ()) -> None:
    """Train every (algo, seed) whose checkpoint is not yet exported (and not in ``exclude``), `parallel` at a time."""
    queue = [(a, s) for s in SEEDS for a in ALGOS
             if not (CHECKPOINTS / f"{a}_seed{s}.pt").exists() and (a, s) not in exclude]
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


# ----------------------------------------------------------------------------------------------------------
# Inputs: shipped checkpoints, their training logs, DP results
# ----------------------------------------------------------------------------------------------------------

def checkpoint_path(algo: str, seed: int, checkpoints: Path = CHECKPOINTS) -> Path:
    """checkpoints/<algo>_seed<k>.pt"""
    return Path(checkpoints) / f"{algo}_seed{seed}.pt"


def log_path(algo: str, seed: int, checkpoints: Path = CHECKPOINTS) -> Path:
    """checkpoints/<algo>_seed<k>_log.csv, the training log exported beside the policy."""
    return Path(checkpoints) / f"{algo}_seed{seed}_log.csv"


def _find(path_of, load, checkpoints: Path, seeds) -> tuple[dict, list[str]]:
    """{(algo, seed): load(path)} for every path_of(algo, seed, checkpoints) that exists, and the missing ones."""
    found, missing = {}, []
    for algo in ALGOS:
        for seed in seeds:
            path = path_of(algo, seed, checkpoints)
            if path.is_file():
                found[algo, seed] = load(path)
            else:
                missing.append(_show(path))
    return found, missing


def find_checkpoints(checkpoints: Path = CHECKPOINTS, seeds=SEEDS) -> tuple[dict, list[str]]:
    """The shipped policies that exist -> ({(algo, seed): path}, [missing paths, as strings])."""
    return _find(checkpoint_path, lambda path: path, checkpoints, seeds)


def read_log(path: Path) -> dict[str, np.ndarray]:
    """One training log (pasac_lag.LOG_FIELDS, one row per episode) as float arrays; clear error if malformed."""
    import pasac_lag

    path = Path(path)
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        absent = [k for k in pasac_lag.LOG_FIELDS if k not in (reader.fieldnames or [])]
        if absent:
            raise ValueError(f"training log {path}: missing columns {absent}")
        rows = list(reader)
    if not rows:
        raise ValueError(f"training log {path}: no episodes")
    out = {}
    for k in pasac_lag.LOG_FIELDS:
        try:
            out[k] = np.array([float(r[k]) for r in rows])
        except ValueError:
            bad = next(i for i, r in enumerate(rows) if not _is_float(r[k]))
            raise ValueError(f"training log {path}: row {bad + 2}, column {k!r}: {rows[bad][k]!r} "
                             "is not a number") from None
    return out


def find_logs(checkpoints: Path = CHECKPOINTS, seeds=SEEDS) -> tuple[dict, list[str]]:
    """The exported training logs that exist -> ({(algo, seed): log arrays}, [missing paths])."""
    return _find(log_path, read_log, checkpoints, seeds)


def dp_references(cycle_names, results: Path = RESULTS, solve_missing: bool = True) -> tuple[dict, dict]:
    """DP's result per cycle -> ({cycle: dp.DPResult}, {cycle: where it came from}).

    A missing or stale results/dp_<cycle>.npz is solved in memory when ``solve_missing`` (a few seconds per
    cycle, not written), else the cycle is left out and its reason recorded.
    """
    import dp
    import evaluation as ev

    out, source = {}, {}
    for name in cycle_names:
        path = ev.dp_path(name, results)
        try:
            out[name] = ev.load_dp(name, results)
            source[name] = _show(path)
        except (FileNotFoundError, ValueError) as exc:
            if not solve_missing:
                source[name] = f"missing ({exc})"
                continue
            out[name] = dp.solve(dp.DPArgs(cycle=name))
            why = "missing" if isinstance(exc, FileNotFoundError) else "unreadable"
            source[name] = f"solved now, {_show(path)} {why}"
    return out, source


# ----------------------------------------------------------------------------------------------------------
# Evaluation of the shipped policies and the stored baselines
# ----------------------------------------------------------------------------------------------------------

def evaluate_checkpoints(found: dict, dps: dict, cycle_names=TABLE_CYCLES, time_cycles=("whvc",),
                         keep_trajectories=("whvc",)) -> tuple[list[dict], dict, list[str]]:
    """``evaluation.evaluate`` for every shipped policy on every cycle with a DP reference.

    found: {(algo, seed): checkpoint path}; dps: {cycle: DPResult}. The policy is timed (Table 2) only on
    ``time_cycles``. Returns (rows, {(algo, seed, cycle): Trajectory of the 7 runs} for ``keep_trajectories``,
    [problems: checkpoints that could not be loaded or do not match their file name]).
    """
    import evaluation as ev
    import pasac_lag
    import policies

    rows, trajs, problems = [], {}, []
    for (algo, seed), path in sorted(found.items()):
        try:
            loaded = policies.load(path)
        except pasac_lag.CheckpointError as exc:
            problems.append(str(exc))
            continue
        meta = loaded.meta
        if meta.get("algo") != algo or int(meta.get("seed", -1)) != seed:
            problems.append(f"checkpoint {_show(path)}: holds algo={meta.get('algo')!r} seed={meta.get('seed')!r}, "
                            f"not what its name says; skipped")
            continue
        for name in cycle_names:
            if name not in dps:
                continue
            row, traj = ev.evaluate(loaded.policy, name, dps[name], algo=algo, seed=seed, params=loaded.params,
                                    time_policy=name in time_cycles, return_trajectory=True)
            row["train_cycle"] = meta.get("cycle")
            row["policy_meta"] = {k: meta[k] for k in ("round", "final_round", "score", "wall_s") if k in meta}
            rows.append(row)
            if name in keep_trajectories:
                trajs[algo, seed, name] = traj
    return rows, trajs, problems


def baseline_rows(dps: dict, results: Path = RESULTS, cycle_names=TABLE_CYCLES) -> tuple[list[dict], list[str]]:
    """ECMS and rule-based rows from results/baselines_<cycle>.json, re-corrected to the current DP's final SOC.

    The stored seven runs (fit_soc0, fit_dsoc, fit_fuel_kg) go through ``evaluation.soc_correction`` again, so
    a re-solved DP moves Fuel_e and the gap consistently. Returns (rows, [missing files]).
    """
    import evaluation as ev

    rows, missing = [], []
    for name in cycle_names:
        path = Path(results) / f"baselines_{name}.json"
        if name not in dps:
            continue
        if not path.is_file():
            missing.append(_show(path))
            continue
        stored = json.loads(path.read_text())
        for algo in BASELINES:
            if algo not in stored:
                missing.append(f"{_show(path)}: no {algo!r} entry")
                continue
            r = dict(stored[algo])  # our choice: reuse the stored runs (ECMS is slow to re-run), re-correct them
            soc0 = np.asarray(r["fit_soc0"], float)
            corr = ev.soc_correction(soc0, soc0 + np.asarray(r["fit_dsoc"], float), r["fit_fuel_kg"],
                                     float(dps[name].soc_final), nominal=0)
            valid, reason = ev.correction_validity(corr, soc0, soc0 + np.asarray(r["fit_dsoc"], float))
            r.update(cycle=name, algo=algo, seed=None, soc_e=corr.soc_e, fuel_e_kg=corr.fuel_e,
                     k_eq_kg_per_soc=corr.k_eq, gap=corr.fuel_e / float(dps[name].fuel_kg) - 1.0,
                     fuel_dp_kg=float(dps[name].fuel_kg), r2=corr.r2, valid=valid, reason=reason)
            rows.append(r)
    return rows, missing


# ----------------------------------------------------------------------------------------------------------
# Tables 2-4
# ----------------------------------------------------------------------------------------------------------

def _table_row(r: dict, paper: dict | None) -> dict:
    v = r["violations"]
    return {"strategy": r["algo"], "seed": r["seed"], "cycle": r["cycle"], "soc_o": r["soc_o"],
            "fuel_o_kg": r["fuel_o_kg"], "soc_e": r["soc_e"], "fuel_e_kg": r["fuel_e_kg"], "gap": r["gap"],
            "violations": {k: v[k] for k in ("tm", "omega", "soc")}, "psi": v["tm"] + v["omega"] + v["soc"],
            "k_eq_kg_per_soc": r.get("k_eq_kg_per_soc"), "flag": None if r.get("valid", True) else r["reason"],
            "paper": paper}


def _mean_row(rows: list[dict], paper: dict | None) -> dict:
    """Mean over seeds of the per-seed table rows (violations become mean counts)."""
    out = {"strategy": rows[0]["strategy"], "seed": "mean", "cycle": rows[0]["cycle"],
           "seeds": [r["seed"] for r in rows], "paper": paper}
    for k in ("soc_o", "fuel_o_kg", "soc_e", "fuel_e_kg", "gap", "psi", "k_eq_kg_per_soc"):
        out[k] = float(np.mean([r[k] for r in rows]))
    out["violations"] = {k: float(np.mean([r["violations"][k] for r in rows])) for k in ("tm", "omega", "soc")}
    flagged = [str(r["seed"]) for r in rows if r.get("flag")]
    out["flag"] = f"includes flagged seed(s) {','.join(flagged)}" if flagged else None
    return out


def _dp_row(name: str, dp_result, paper: dict | None) -> dict:
    """DP as a table row: its own final SOC is the reference, so SOC_o = SOC_e and Fuel_o = Fuel_e."""
    return {"strategy": "dp", "seed": None, "cycle": name, "flag": None, "soc_o": float(dp_result.soc_final),
            "fuel_o_kg": float(dp_result.fuel_kg), "soc_e": float(dp_result.soc_final),
            "fuel_e_kg": float(dp_result.fuel_kg), "gap": 0.0, "psi": 0,
            "violations": {"tm": 0, "omega": 0, "soc": 0}, "paper": paper}


def _algo_rows(rows: list[dict], name: str, algo: str) -> list[dict]:
    return sorted((r for r in rows if r["cycle"] == name and r["algo"] == algo), key=lambda r: r["seed"])


def _paper_mean3(algo: str, seeds) -> dict:
    """Mean of the paper's Table 3 rows over the same seeds as ours."""
    rows = [PAPER_TABLE3[algo][s] for s in seeds if s in PAPER_TABLE3[algo]]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else None


def table3(rows: list[dict], dp_whvc) -> list[dict]:
    """Table 3 (WHVC, SOC_0 = 0.6): DP, each seed and the seed mean of both algorithms, then the baselines."""
    out = [_dp_row("whvc", dp_whvc, PAPER_TABLE3["dp"])]
    for algo in ALGOS:
        per_seed = [_table_row(r, PAPER_TABLE3[algo].get(r["seed"])) for r in _algo_rows(rows, "whvc", algo)]
        out += per_seed
        if per_seed:
            out.append(_mean_row(per_seed, _paper_mean3(algo, [r["seed"] for r in per_seed])))
    out += [_table_row(r, None) for algo in BASELINES for r in _algo_rows(rows, "whvc", algo)]
    return out


def table4(rows: list[dict], dps: dict, cycle_names=GENERALIZATION_CYCLES) -> dict[str, list[dict]]:
    """Table 4 per cycle: DP, each seed and the seed mean (the paper's row stands beside the mean), baselines."""
    out = {}
    for name in cycle_names:
        if name not in dps:
            continue
        paper = PAPER_TABLE4[name]
        table = [_dp_row(name, dps[name], {"fuel_e_kg": paper["dp"], "gap": 0.0, "violations": None})]
        for algo in ALGOS:
            per_seed = [_table_row(r, None) for r in _algo_rows(rows, name, algo)]
            table += per_seed
            if per_seed:  # our choice: the paper names no seed for Table 4, so its row stands beside our mean
                table.append(_mean_row(per_seed, paper[algo]))
        table += [_table_row(r, None) for algo in BASELINES for r in _algo_rows(rows, name, algo)]
        out[name] = table
    return out


def table2(logs: dict, rows: list[dict], dp_whvc, dp_source: str = "") -> list[dict]:
    """Table 2: training time = logged wall_s of the last episode [h]; execution time = median policy time per
    step on WHVC for one observation [ms], averaged over seeds; DP = one whole-cycle solve of WHVC [ms]."""
    out = [{"strategy": "dp", "train_h": None, "exec_ms": float(dp_whvc.solve_s) * 1e3 if dp_whvc else None,
            "what": "one whole-cycle DP solve of WHVC", "source": dp_source, "paper": PAPER_TABLE2["dp"]}]
    for algo in ALGOS:
        train_h = {s: float(log["wall_s"][-1]) / 3600.0 for (a, s), log in sorted(logs.items()) if a == algo}
        episodes = {s: int(log["episode"][-1]) for (a, s), log in sorted(logs.items()) if a == algo}
        exec_ms = {r["seed"]: r["exec_ms_per_step"] for r in _algo_rows(rows, "whvc", algo)}
        out.append({"strategy": algo, "train_h": float(np.mean(list(train_h.values()))) if train_h else None,
                    "train_h_per_seed": train_h, "episodes_per_seed": episodes,
                    "exec_ms": float(np.mean(list(exec_ms.values()))) if exec_ms else None,
                    "exec_ms_per_seed": exec_ms, "what": "policy forward pass per step, one observation",
                    "paper": PAPER_TABLE2[algo]})
    return out


def sec53_check(paper_table3: dict = PAPER_TABLE3, text_gap: dict = PAPER_TEXT_MEAN_GAP) -> dict:
    """The Sec. 5.3 text against the paper's own Table 3: the seed means of the gap (and of Fuel_e / DP - 1).

    Returns {"table_mean_gap": {algo: mean of the printed gaps}, "table_mean_gap_from_fuel": {algo:
    mean(Fuel_e) / Fuel_DP - 1}, "text_gap": the text's numbers, "text_swaps_them": True if the text's number
    for each algorithm is the table's mean of the other (to 0.05 %)}.
    """
    fuel_dp = paper_table3["dp"]["fuel_e_kg"]
    means = {a: float(np.mean([r["gap"] for r in paper_table3[a].values()])) for a in ALGOS}
    from_fuel = {a: float(np.mean([r["fuel_e_kg"] for r in paper_table3[a].values()])) / fuel_dp - 1.0
                 for a in ALGOS}
    lag, pasac = ALGOS
    swapped = (abs(text_gap[lag] - means[pasac]) < 5e-4 and abs(text_gap[pasac] - means[lag]) < 5e-4
               and abs(means[lag] - means[pasac]) >= 5e-4)
    return {"table_mean_gap": means, "table_mean_gap_from_fuel": from_fuel, "text_gap": dict(text_gap),
            "text_swaps_them": bool(swapped)}


def means(t3: list[dict], t4: dict[str, list[dict]]) -> dict:
    """Per-algorithm means: Table 3 gap and psi over seeds; Table 4 gap and violations over cycles and seeds,
    each with the paper's mean over the same cycles beside it."""
    out = {"table3": {}, "table4": {}}
    for algo in ALGOS + BASELINES:
        rows3 = [r for r in t3 if r["strategy"] == algo and r["seed"] != "mean"]
        if rows3:
            paper = _paper_mean3(algo, [r["seed"] for r in rows3]) if algo in ALGOS else None
            out["table3"][algo] = {"gap": float(np.mean([r["gap"] for r in rows3])),
                                   "psi": float(np.mean([r["psi"] for r in rows3])), "n_rows": len(rows3),
                                   "n_flagged": sum(bool(r.get("flag")) for r in rows3),
                                   "paper_gap": paper["gap"] if paper else None,
                                   "paper_psi": paper["psi"] if paper else None}
        rows4 = [r for name, table in t4.items() for r in table if r["strategy"] == algo and r["seed"] != "mean"]
        if rows4:
            names = sorted({r["cycle"] for r in rows4})
            valid = [r["gap"] for r in rows4 if not r.get("flag")]
            entry = {"gap": float(np.mean([r["gap"] for r in rows4])), "n_rows": len(rows4), "cycles": names,
                     "n_flagged": sum(bool(r.get("flag")) for r in rows4),
                     "gap_valid": float(np.mean(valid)) if valid else None,
                     "violations": {k: float(np.mean([r["violations"][k] for r in rows4]))
                                    for k in ("tm", "omega", "soc")}}
            if algo in ALGOS:
                entry["paper_gap"] = float(np.mean([PAPER_TABLE4[n][algo]["gap"] for n in names]))
                entry["paper_violations"] = {k: float(np.mean([PAPER_TABLE4[n][algo]["violations"][k]
                                                                for n in names])) for k in ("tm", "omega", "soc")}
            out["table4"][algo] = entry
    return out


# ----------------------------------------------------------------------------------------------------------
# Figures 6-9
# ----------------------------------------------------------------------------------------------------------

COLORS = {"dp": "black", "pasac-lag": "tab:blue", "pasac": "tab:orange"}


def trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of x[max(0, i - window + 1) : i + 1] for every i (the first points average what exists)."""
    x = np.asarray(x, dtype=float)
    if window < 1:
        raise ValueError(f"window: must be >= 1, got {window}")
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def seed_band(logs: dict, algo: str, column: str, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Fig. 6 curve of one algorithm: (episode, mean, std) over seeds of the smoothed log column, on the
    episodes every seed has, and the seeds used. std is the population std (0 for one seed)."""
    seeds = sorted(s for (a, s) in logs if a == algo)
    if not seeds:
        return np.zeros(0), np.zeros(0), np.zeros(0), []
    n = min(len(logs[algo, s][column]) for s in seeds)
    curves = np.stack([trailing_mean(logs[algo, s][column][:n], window) for s in seeds])
    return logs[algo, seeds[0]]["episode"][:n], curves.mean(axis=0), curves.std(axis=0), seeds


def selected_episodes(logs: dict, rows: list[dict]) -> dict:
    """{(algo, seed): last episode of the round whose actor was shipped} (``pasac_lag.Args.select_best``)."""
    out = {}
    for r in rows:
        key, rnd = (r["algo"], r["seed"]), r.get("policy_meta", {}).get("round")
        if key in logs and rnd is not None:
            per_round = int(np.sum(logs[key]["env_steps"] == logs[key]["env_steps"][0]))  # episodes per round
            out[key] = int(rnd) * per_round
    return out


def plot_fig6(logs: dict, window: int = 50, selected: dict | None = None):
    """Fig. 6: reward (PASAC's without its penalty: the log's ``return``) and cost over episodes, mean +- std
    over seeds, plus the Lagrange multiplier lambda of PASAC-Lag. ``selected`` {(algo, seed): episode} marks
    where the shipped actor was taken (triangles on the reward panel). Returns the matplotlib Figure."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for column, ax, title in (("return", axes[0], "reward per episode (penalty excluded)"),
                              ("cost", axes[1], "cost per episode (Eq. 37 sum)")):
        for algo in ALGOS:
            ep, mean, std, seeds = seed_band(logs, algo, column, window)
            if not seeds:
                continue
            ax.plot(ep, mean, color=COLORS[algo], lw=1.2, label=f"{LABELS[algo]} (seeds {_seeds(seeds)})")
            low = np.maximum(mean - std, 0.0) if column == "cost" else mean - std  # a cost is never negative
            ax.fill_between(ep, low, mean + std, color=COLORS[algo], alpha=0.25, lw=0)
        ax.set(xlabel="episode", title=title)
        ax.legend(fontsize=8)
    for (algo, seed), episode in sorted((selected or {}).items()):
        axes[0].plot([episode], [0.0], "^", color=COLORS[algo], ms=7, clip_on=False,
                     transform=axes[0].get_xaxis_transform())  # at the bottom edge of the axes
    axes[1].set_yscale("symlog", linthresh=10.0)
    axes[1].set_ylim(bottom=0.0)
    ax = axes[2]
    for (algo, seed), log in sorted(logs.items()):
        if algo == "pasac-lag":
            ax.plot(log["episode"], log["lam"], lw=1.2, label=f"seed {seed}")
    ax.set(xlabel="episode", ylabel="lambda", title="PASAC-Lag multiplier (Eq. 26)")
    if ax.lines:
        ax.legend(fontsize=8)
    fig.suptitle(f"Fig. 6: training on WHVC, {window}-episode moving average, mean +- std over seeds"
                 + ("; triangles: round of the shipped actor" if selected else ""), fontsize=10)
    fig.tight_layout()
    return fig


def figure_seeds(trajs: dict, seed: int = 0, cycle: str = "whvc") -> dict:
    """The seed shown per algorithm: ``seed`` if its trajectory exists, else the lowest available one."""
    out = {}
    for algo in ALGOS:
        have = sorted(s for (a, s, c) in trajs if a == algo and c == cycle)
        if have:
            out[algo] = seed if seed in have else have[0]
    return out


def plot_fig7(trajs: dict, dp_result, seeds: dict, cycle: str = "whvc"):
    """Fig. 7: SOC over time of DP and the nominal runs (SOC_0 = 0.6) of PASAC and PASAC-Lag."""
    import matplotlib.pyplot as plt
    import hev_model as hm

    p = hm.HEVParams()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    import cycles as cycles_mod

    t = np.arange(len(dp_result.soc)) * cycles_mod.load(cycle).dt  # [s]
    ax.plot(t, dp_result.soc, color=COLORS["dp"], lw=1.5, label="DP")
    for algo, seed in seeds.items():
        traj = trajs[algo, seed, cycle]
        ax.plot(np.arange(traj.soc.shape[1]) * traj.dt, traj.soc[0], color=COLORS[algo], lw=1.2,
                label=f"{LABELS[algo]} seed {seed}")
    for bound in (p.soc_min, p.soc_max):
        ax.axhline(bound, color="grey", ls=":", lw=1)
    ax.set(xlabel="time [s]", ylabel="SOC [-]", title=f"Fig. 7: SOC trajectories on {cycle.upper()} (SOC_0 = 0.6)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_fig8(rows: list[dict], seeds: dict, cycle: str = "whvc"):
    """Fig. 8: the seven (Delta SOC, fuel) points of each algorithm, their least-squares line, and the move of
    the nominal run along the slope to DP's final SOC (SOC_o -> SOC_e)."""
    import matplotlib.pyplot as plt
    import evaluation as ev

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for algo, seed in seeds.items():
        r = next(r for r in rows if r["cycle"] == cycle and r["algo"] == algo and r["seed"] == seed)
        soc0, dsoc = np.asarray(r["fit_soc0"]), np.asarray(r["fit_dsoc"])
        corr = ev.soc_correction(soc0, soc0 + dsoc, r["fit_fuel_kg"], r["soc_e"], nominal=0)
        x = np.linspace(dsoc.min() - 0.02, dsoc.max() + 0.02, 2)
        c = COLORS[algo]
        ax.plot(dsoc, r["fit_fuel_kg"], "o", color=c, ms=5)
        ax.plot(x, corr.line(x), "-", color=c, lw=1,
                label=f"{LABELS[algo]} seed {seed}: k_eq = {corr.k_eq:.3f} kg/SOC, R^2 = {corr.r2:.3f}")
        x_e = corr.soc_e - soc0[0]  # Delta SOC of a run from SOC_0 that ends at SOC_e
        ax.annotate("", xy=(x_e, corr.fuel_e), xytext=(dsoc[0], corr.fuel_o),
                    arrowprops=dict(arrowstyle="->", color=c))
        ax.plot([x_e], [corr.fuel_e], "*", color=c, ms=11)
    ax.set(xlabel="Delta SOC = SOC_final - SOC_initial [-]", ylabel="fuel [kg]",
           title="Fig. 8: least-squares line of fuel vs Delta SOC (star: Fuel_e at DP's final SOC)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_fig9(traj, dp_result, label: str):
    """Fig. 9: (a) engine torque T_e,d, (b) motor torque T_m, (c) gear, (d) clutch; RL nominal run vs DP."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    t = np.arange(len(dp_result.gear)) * traj.dt  # [s]
    rl = {k: traj.steps[k][0] for k in ("t_e", "t_m", "gear", "clutch")}
    dpv = {"t_e": dp_result.t_e, "t_m": dp_result.t_m, "gear": dp_result.gear, "clutch": dp_result.clutch}
    panels = (("t_e", "(a) engine torque T_e,d [Nm]", False), ("t_m", "(b) motor torque T_m [Nm]", False),
              ("gear", "(c) gear [-]", True), ("clutch", "(d) clutch (0 open, 1 engaged)", True))
    for ax, (key, title, step) in zip(axes, panels):
        draw = ax.step if step else ax.plot
        kw = {"where": "post"} if step else {}
        draw(t, dpv[key], color=COLORS["dp"], lw=1.0, label="DP", **kw)
        draw(np.arange(len(rl[key])) * traj.dt, rl[key], color="tab:red", lw=0.9, alpha=0.8, label=label, **kw)
        ax.set_ylabel(title, fontsize=8)
    axes[2].set_yticks(range(1, 7))
    axes[3].set_yticks([0, 1])
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Fig. 9: power split and hybrid action, DP vs {label} on WHVC", fontsize=10)
    fig.tight_layout()
    return fig


def write_figures(out_dir: Path, logs: dict, rows: list[dict], trajs: dict, dps: dict, seed: int = 0,
                  window: int = 50, dpi: int = 100) -> tuple[dict, dict, list[str]]:
    """Write Figs. 6-9 as PNG into out_dir -> ({figure: path}, {algo: seed shown}, [figures skipped, why])."""
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written, skipped = {}, []
    seeds = figure_seeds(trajs, seed)

    def save(name, fig):
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        written[name.split("_")[0]] = _show(path)

    if logs:
        save("fig6_training", plot_fig6(logs, window, selected_episodes(logs, rows)))
    else:
        skipped.append("fig6: no training log in the checkpoints folder")
    if "whvc" in dps:
        save("fig7_soc_whvc", plot_fig7(trajs, dps["whvc"], seeds))
    else:
        skipped.append("fig7: no DP result for whvc")
    if seeds:
        save("fig8_soc_correction", plot_fig8(rows, seeds))
        algo = "pasac-lag" if "pasac-lag" in seeds else "pasac"
        if "whvc" in dps:
            save("fig9_actions_whvc", plot_fig9(trajs[algo, seeds[algo], "whvc"], dps["whvc"],
                                                f"{LABELS[algo]} seed {seeds[algo]}"))
    else:
        skipped.append("fig8, fig9: no policy evaluated on whvc")
    return written, seeds, skipped


# ----------------------------------------------------------------------------------------------------------
# The whole reproduction and its printout
# ----------------------------------------------------------------------------------------------------------

def reproduce(config: ReproduceConfig | None = None, keep_trajectories=("whvc",)) -> dict:
    """Evaluate what is shipped and build Tables 2-4, the means, the Sec. 5.3 check and Figs. 6-9.

    Returns the report dict (``format_report`` prints it; ``--json`` dumps it) with the evaluated 7-run
    trajectories under "trajectories" {(algo, seed, cycle): evaluation.Trajectory} for ``keep_trajectories``.
    """
    import torch

    config = config or ReproduceConfig()
    t0 = time.perf_counter()
    torch.set_num_threads(config.threads)
    found, missing = find_checkpoints(config.checkpoints, config.seeds)
    logs, missing_logs = find_logs(config.checkpoints, config.seeds)
    dps, dp_source = dp_references(config.cycles, config.results, config.solve_missing_dp)
    keep = tuple(set(keep_trajectories) | {"whvc"})
    rows, trajs, problems = evaluate_checkpoints(found, dps, config.cycles, keep_trajectories=keep)
    extra, missing_baselines = baseline_rows(dps, config.results, config.cycles) if config.baselines else ([], [])
    t3 = table3(rows + extra, dps["whvc"]) if "whvc" in dps else []
    t4 = table4(rows + extra, dps, [c for c in GENERALIZATION_CYCLES if c in config.cycles])
    report = {
        "checkpoints": {"found": [_show(p) for p in found.values()], "missing": missing, "problems": problems,
                        "policy_meta": {f"{r['algo']}_seed{r['seed']}": r["policy_meta"] for r in rows
                                        if r["cycle"] == config.cycles[0]}},
        "logs": {"found": [_show(log_path(a, s, config.checkpoints)) for a, s in logs], "missing": missing_logs},
        "dp": {name: {"fuel_kg": float(d.fuel_kg), "soc_final": float(d.soc_final), "solve_s": float(d.solve_s),
                      "source": dp_source[name], "paper_fuel_kg": _paper_dp_fuel(name)} for name, d in dps.items()},
        "dp_missing": {name: s for name, s in dp_source.items() if name not in dps},
        "baselines_missing": missing_baselines,
        "table2": table2(logs, rows, dps.get("whvc"), dp_source.get("whvc", "")),
        "table3": t3,
        "table4": t4,
        "means": means(t3, t4),
        "sec53_check": sec53_check(),
        "rows": rows + extra,
    }
    if config.figures is not None:
        report["figures"], report["figure_seed"], report["figures_skipped"] = write_figures(
            config.figures, logs, rows, trajs, dps, config.figure_seed, config.smooth_episodes, config.dpi)
    report["wall_s"] = time.perf_counter() - t0
    report["trajectories"] = trajs
    return report


def _paper_dp_fuel(name: str) -> float | None:
    import dp

    return dp.PAPER_FUEL_KG.get(name)


def _pair(ours, paper, spec: str, width: int = 18) -> str:
    """'ours (paper)' with '-' for a missing value."""
    a = "-" if ours is None else format(ours, spec)
    b = "" if paper is None else f" ({format(paper, spec)})"
    return f"{a + b:<{width}}"


def _seed_label(row: dict) -> str:
    return "-" if row["seed"] is None else str(row["seed"])


def format_table2(t2: list[dict]) -> str:
    """Table 2 in the paper's layout, cells 'ours (paper)'."""
    L = ["Table 2. Training time and execution time; cells: ours (paper)",
         f"{'Strategy':<12}{'Training time [h]':<20}{'Execution time [ms]':<22}note"]
    for r in t2:
        name = LABELS[r["strategy"]]
        if r["strategy"] == "dp":
            ex = _pair(r["exec_ms"], r["paper"]["exec_ms"], ",.0f", 22)
            L.append(f"{name:<12}{'N/A (N/A)':<20}{ex}{r['what']} ({r['source']})")
        else:
            seeds = _seeds(sorted(r["train_h_per_seed"]))
            eps = sorted(set(r["episodes_per_seed"].values()))
            note = (f"logged wall_s, seeds {seeds}, {'/'.join(map(str, eps))} episodes (paper 3000); "
                    f"exec: {r['what']}, seeds {_seeds(sorted(r['exec_ms_per_seed']))}") if r["train_h"] else r["what"]
            L.append(f"{name:<12}{_pair(r['train_h'], r['paper']['train_h'], '.2f', 20)}"
                     f"{_pair(r['exec_ms'], r['paper']['exec_ms'], '.3f', 22)}{note}")
    return "\n".join(L)


def format_table3(t3: list[dict]) -> str:
    """Table 3 in the paper's layout, cells 'ours (paper)', psi split as [Tm/omega/soc]."""
    L = ["Table 3. WHVC (SOC_0 = 0.6); cells: ours (paper); Gap = Fuel_e / Fuel_DP(ours) - 1",
         f"{'Strategy':<12}{'Seed':<6}{'SOC_o':<18}{'Fuel_o [kg]':<18}{'SOC_e':<18}{'Fuel_e [kg]':<18}"
         f"{'Gap':<18}psi [Tm/omega/soc]"]
    for r in t3:
        p = r["paper"] or {}
        v = r["violations"]
        vs = "/".join(_num(v[k]) for k in ("tm", "omega", "soc"))
        L.append(f"{LABELS[r['strategy']]:<12}{_seed_label(r):<6}{_pair(r['soc_o'], p.get('soc_o'), '.4f')}"
                 f"{_pair(r['fuel_o_kg'], p.get('fuel_o_kg'), '.4f')}{_pair(r['soc_e'], p.get('soc_e'), '.4f')}"
                 f"{_pair(r['fuel_e_kg'], p.get('fuel_e_kg'), '.4f')}{_pair(r['gap'], p.get('gap'), '.2%')}"
                 f"{_num(r['psi'])}{'' if p.get('psi') is None else ' (' + _num(p['psi']) + ')'}  [{vs}]"
                 f"{'  ! ' + r['flag'] if r.get('flag') else ''}")
    return "\n".join(L + _flag_note(t3))


def _flag_note(rows: list[dict]) -> list[str]:
    if not any(r.get("flag") for r in rows):
        return []
    return ["! Fuel_e of this row is not a valid SOC correction (evaluation.correction_validity: a non-positive "
            "slope, a poor fit, or a run that ended outside the SOC window): read its Fuel_o and psi, not its gap"]


def format_table4(t4: dict[str, list[dict]]) -> str:
    """Table 4 in the paper's layout, cells 'ours (paper)'; the paper's row stands beside our seed mean."""
    L = ["Table 4. Generalization (trained on WHVC); cells: ours (paper); the paper's row is beside our seed mean",
         f"{'Cycle':<9}{'Strategy':<12}{'Seed':<6}{'Fuel_e [kg]':<18}{'Gap':<18}"
         f"{'psi_Tm':<13}{'psi_omega':<13}psi_soc"]
    for name, table in t4.items():
        for i, r in enumerate(table):
            p = r["paper"] or {}
            pv = p.get("violations") or {}
            cells = "".join(f"{_num(r['violations'][k]) + ('' if k not in pv else ' (' + str(pv[k]) + ')'):<13}"
                            for k in ("tm", "omega"))
            soc = r["violations"]["soc"]
            cells += f"{_num(soc) + ('' if 'soc' not in pv else ' (' + str(pv['soc']) + ')'):<15}"
            if r["strategy"] == "dp":
                cells = f"{'-':<13}{'-':<13}{'-':<15}"
            L.append(f"{(name if i == 0 else ''):<9}{LABELS[r['strategy']]:<12}{_seed_label(r):<6}"
                     f"{_pair(r['fuel_e_kg'], p.get('fuel_e_kg'), '.4f')}"
                     f"{_pair(r['gap'], p.get('gap'), '.2%')}{cells}{'  ! ' + r['flag'] if r.get('flag') else ''}"
                     .rstrip())
    return "\n".join(L + _flag_note([r for table in t4.values() for r in table]))


def format_means(m: dict) -> str:
    """The per-algorithm means of gap and violations, ours (paper)."""
    L = ["Per-algorithm means; ours (paper)"]
    for algo, e in m["table3"].items():
        L.append(f"  Table 3 {LABELS[algo]:<12} gap {_pair(e['gap'], e['paper_gap'], '.2%', 18)}"
                 f"psi {_pair(e['psi'], e['paper_psi'], '.2f', 12)} over {e['n_rows']} seed(s)"
                 f"{_flagged(e)}")
    for algo, e in m["table4"].items():
        pv = e.get("paper_violations") or {}
        vs = ", ".join(f"{k} {_pair(e['violations'][k], pv.get(k), '.1f', 0)}" for k in ("tm", "omega", "soc"))
        L.append(f"  Table 4 {LABELS[algo]:<12} gap {_pair(e['gap'], e.get('paper_gap'), '.2%', 18)}"
                 f"violations per cycle: {vs}; over {e['n_rows']} (cycle, seed) rows"
                 f"{_flagged(e)}")
    return "\n".join(L)


def _flagged(entry: dict) -> str:
    if not entry.get("n_flagged"):
        return ""
    valid = entry.get("gap_valid")
    return (f" ({entry['n_flagged']} flagged !" + ("" if valid is None else f"; gap without them {valid:.2%}") + ")")


def format_sec53(check: dict, ours: dict | None = None) -> str:
    """The Sec. 5.3 text against the paper's Table 3 (``sec53_check``), and our Table 3 means if given."""
    tm, tf, tt = check["table_mean_gap"], check["table_mean_gap_from_fuel"], check["text_gap"]
    L = ["Sec. 5.3 text vs the paper's own Table 3:",
         f"  text: PASAC-Lag {tt['pasac-lag']:.2%}, PASAC {tt['pasac']:.2%} above DP",
         f"  Table 3 seed means of the printed gaps: PASAC-Lag {tm['pasac-lag']:.2%}, PASAC {tm['pasac']:.2%} "
         f"(from mean Fuel_e / 0.6678 - 1: {tf['pasac-lag']:.2%}, {tf['pasac']:.2%})",
         "  -> the text swaps the two averages: by its own table PASAC-Lag is further from DP on WHVC than PASAC"
         if check["text_swaps_them"] else "  -> the text agrees with the table"]
    if ours and "pasac-lag" in ours and "pasac" in ours:
        lag, pasac = ours["pasac-lag"], ours["pasac"]
        better = "PASAC-Lag" if lag["gap"] < pasac["gap"] else "PASAC"
        L.append(f"  ours (WHVC, {lag['n_rows']} and {pasac['n_rows']} seeds): PASAC-Lag {lag['gap']:.2%} "
                 f"(psi {lag['psi']:.2f}), PASAC {pasac['gap']:.2%} (psi {pasac['psi']:.2f}): "
                 f"{better} has the lower mean gap")
    return "\n".join(L)


def format_report(report: dict) -> str:
    """The tables in the paper's layout, every cell 'ours (paper)', plus the notes of what is missing."""
    L = []
    ck = report["checkpoints"]
    L.append(f"Checkpoints: {len(ck['found'])} of {len(ck['found']) + len(ck['missing'])} found"
             + (f"; MISSING: {', '.join(ck['missing'])}" if ck["missing"] else ""))
    L += [f"  problem: {p}" for p in ck["problems"]]
    for name, meta in ck.get("policy_meta", {}).items():
        if "round" in meta and "final_round" in meta:
            L.append(f"  {name}: the shipped actor is round {meta['round']} of {meta['final_round']} "
                     f"(best greedy WHVC score {meta.get('score', float('nan')):.4f})")
    lg = report["logs"]
    L.append(f"Training logs: {len(lg['found'])} found"
             + (f"; MISSING: {', '.join(lg['missing'])}" if lg["missing"] else ""))
    L.append("DP references (every gap is against OUR DP; the paper's numbers stand in parentheses): "
             + "; ".join(f"{n} {d['source']}" for n, d in report["dp"].items()))
    L += [f"  DP missing for {n}: {s}" for n, s in report["dp_missing"].items()]
    L += [f"  baseline missing: {m}" for m in report["baselines_missing"]]
    L += ["", format_table2(report["table2"])]
    if report["table3"]:
        L += ["", format_table3(report["table3"])]
    if report["table4"]:
        L += ["", format_table4(report["table4"])]
    L += ["", format_means(report["means"]), "", format_sec53(report["sec53_check"], report["means"]["table3"])]
    L += ["", "* extra rows, not in the paper: stored runs of results/baselines_<cycle>.json, re-corrected to our DP."]
    if "figures" in report:
        seeds = ", ".join(f"{LABELS[a]} seed {s}" for a, s in report["figure_seed"].items())
        L.append(f"Figures: {', '.join(report['figures'].values())} (Figs. 7-9 show {seeds or 'no policy'})")
        L += [f"  skipped {s}" for s in report["figures_skipped"]]
    L.append(f"Reproduced in {report['wall_s']:.1f} s")
    return "\n".join(L)


def to_json(report: dict) -> str:
    """The report without trajectories as strict JSON (NaN -> null)."""
    import evaluation as ev

    return json.dumps(ev.jsonable({k: v for k, v in report.items() if k != "trajectories"}), indent=1)


def _show(path: Path) -> str:
    """A path relative to the repository where it lies inside it."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _is_float(s) -> bool:
    try:
        float(s)
        return True
    except (TypeError, ValueError):
        return False


def _seeds(seeds) -> str:
    return ",".join(str(s) for s in seeds)


def _num(x) -> str:
    """A violation count: integer as is, a mean over seeds with one decimal."""
    return str(int(x)) if float(x).is_integer() else f"{x:.1f}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--retrain", action="store_true", help="re-solve DP and retrain all six runs")
    parser.add_argument("--parallel", type=int, default=2, help="training processes at a time (with --retrain)")
    parser.add_argument("--json", action="store_true", help="print the tables as JSON")
    parser.add_argument("--figures", type=Path, default=FIGURES, metavar="DIR", help="where Figs. 6-9 go")
    parser.add_argument("--no-figures", action="store_true", help="do not write figures")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINTS, metavar="DIR",
                        help="folder of <algo>_seed<k>.pt and <algo>_seed<k>_log.csv")
    parser.add_argument("--results", type=Path, default=RESULTS, metavar="DIR",
                        help="folder of dp_<cycle>.npz and baselines_<cycle>.json")
    parser.add_argument("--figure-seed", type=int, default=0, help="seed shown in Figs. 7-9")
    parser.add_argument("--cycles", nargs="+", default=list(TABLE_CYCLES), choices=TABLE_CYCLES,
                        help="cycles to evaluate (whvc is needed for Tables 2-3 and Figs. 7-9)")
    ns = parser.parse_args(argv)
    if ns.retrain:
        retrain(ns.parallel)
        return
    if not ns.checkpoints.is_dir():
        parser.error(f"--checkpoints {ns.checkpoints}: no such folder")
    import matplotlib

    matplotlib.use("Agg")
    report = reproduce(ReproduceConfig(checkpoints=ns.checkpoints, results=ns.results,
                                       figures=None if ns.no_figures else ns.figures, figure_seed=ns.figure_seed,
                                       cycles=tuple(ns.cycles)))
    print(to_json(report) if ns.json else format_report(report))


if __name__ == "__main__":
    main()
