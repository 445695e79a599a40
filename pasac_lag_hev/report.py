"""The report: Tables 2-4 of the paper (Sec. 5.2-5.4), the Sec. 5.3 text and Figures 6-9, from the evaluated rows,
the training logs, the trajectories and DP.

Paper map
---------
Sec. 5.2, Table 2   training time [h], execution time [ms]                 -> ``table2``
Sec. 5.3, Table 3   SOC_o, Fuel_o, SOC_e, Fuel_e, Gap, psi on WHVC          -> ``table3``
Sec. 5.4, Table 4   Fuel_e, Gap, psi_Tm / psi_omega / psi_soc, 4 cycles     -> ``table4``
Sec. 5.3 text       "9.32 % and 11.11 % higher than DP"                     -> ``sec53_check``
Sec. 5.2, Fig. 6    reward and cost over episodes, mean +- std of 3 seeds  -> ``plot_fig6`` (from the logs)
Sec. 3.3, Eq. (26)  lambda beside the cost critic's mean, per round       -> ``multiplier_trace``, ``plot_multiplier``
Sec. 5.3, Fig. 7    SOC trajectories, DP vs PASAC vs PASAC-Lag, WHVC        -> ``plot_fig7``
Sec. 5.3, Fig. 8    least-squares line of fuel against Delta SOC           -> ``plot_fig8``
Sec. 5.3, Fig. 9    engine torque, motor torque, gear, clutch, RL vs DP     -> ``plot_fig9``

Symbols (paper -> code, unit): SOC_o -> soc_o [-]; Fuel_o -> fuel_o_kg [kg]; SOC_e -> soc_e [-] (DP's final
SOC); Fuel_e -> fuel_e_kg [kg]; Gap -> gap [-] = Fuel_e / Fuel_DP - 1; psi_Tm, psi_omega, psi_soc ->
violations["tm"], ["omega"], ["soc"] [steps]; psi -> psi [steps]; lambda -> log column ``lam`` [-]; SOC -> soc [-]; T_e,d -> t_e [Nm];
T_m -> t_m [Nm]; Delta SOC -> dsoc [-]; Fuel_o, Fuel_e -> fuel_o, fuel_e [kg].

Every gap is against OUR DP (``results/dp_<cycle>.npz``, this project's physics); the paper's DP fuel
(``dp.PAPER_FUEL_KG``) stands beside it for reference only: compare gaps, not kilograms. Rows come from
``evaluation.evaluate`` (seven runs per policy, SOC-corrected to DP's final SOC); a row whose correction is
invalid (``evaluation.correction_validity``) is marked ``!``. The ECMS and rule-based rows (not in the paper)
are their stored runs (``results/baselines_<cycle>.json``) re-corrected to the current DP. A missing or
unreadable input is listed and skipped; a missing DP result is solved in memory and reported as such.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import pasac_lag_hev
from pasac_lag_hev import baselines, cycles as cycles_mod, dp, dp_results, evaluation as ev, files
from pasac_lag_hev.files import show_path
from pasac_lag_hev import hev_model as hm

ROOT = pasac_lag_hev.ROOT
SEEDS = (0, 1, 2)
ALGOS = ("pasac-lag", "pasac")
CHECKPOINT_ROOT = ROOT / "checkpoints"  #: project/ and paper/ (one folder a track), history/ (studies and variants)
CHECKPOINTS = CHECKPOINT_ROOT / "project"
RESULTS = dp_results.results_dir("project")
GENERALIZATION_CYCLES = ("hd_udds", "chtc_lt", "je05", "hhddt")  # Table 4, Sec. 5.4
TABLE_CYCLES = cycles_mod.PAPER_CYCLES  # ("whvc",) + GENERALIZATION_CYCLES
BASELINES = baselines.NAMES
LABELS = {"dp": "DP", "pasac-lag": "PASAC-Lag", "pasac": "PASAC", "ecms": "ECMS*", "rule": "Rule-based*"}
VIOLATIONS = ("tm", "omega", "soc")  # psi_Tm, psi_omega, psi_soc


# --- The paper's numbers (Tables 2-4 and the Sec. 5.3 text), typed in once from the paper -------------------

#: Table 2: training time [h] and execution time [ms] (DP: one whole-cycle solve; RL: per step).
PAPER_TABLE2 = {"dp": {"train_h": None, "exec_ms": dp.PAPER_SOLVE_S * 1e3},
                "pasac-lag": {"train_h": 4.90, "exec_ms": 0.94},
                "pasac": {"train_h": 3.89, "exec_ms": 0.91}}


PAPER_SOC_E = dp.PAPER_SOC_FINAL  #: [-] the paper's DP final SOC on WHVC (Table 3), SOC_e of every row


def _t3(soc_o, fuel_o, fuel_e, gap_pct, psi, soc_e=PAPER_SOC_E):
    return {"soc_o": soc_o, "fuel_o_kg": fuel_o, "soc_e": soc_e, "fuel_e_kg": fuel_e, "gap": gap_pct / 100.0,
            "psi": psi}


#: Table 3 (WHVC, SOC_0 = 0.6): DP and the three seeds of each algorithm.
PAPER_TABLE3 = {"dp": _t3(PAPER_SOC_E, dp.PAPER_FUEL_KG["whvc"], dp.PAPER_FUEL_KG["whvc"], 0.0, 0),
                "pasac-lag": {0: _t3(0.6394, 0.7526, 0.7292, 9.19, 0), 1: _t3(0.7221, 0.8138, 0.7521, 12.62, 0),
                              2: _t3(0.4892, 0.6979, 0.7447, 11.51, 0)},
                "pasac": {0: _t3(0.4751, 0.6871, 0.7329, 9.74, 1), 1: _t3(0.5468, 0.7076, 0.7290, 9.17, 0),
                          2: _t3(0.5402, 0.7054, 0.7282, 9.05, 0)}}


def _t4(fuel_e, gap_pct, tm, omega, soc):
    return {"fuel_e_kg": fuel_e, "gap": gap_pct / 100.0, "violations": {"tm": tm, "omega": omega, "soc": soc}}


#: Table 4: DP fuel [kg] (``dp.PAPER_FUEL_KG``) and one row per algorithm (the paper does not say which seed).
PAPER_TABLE4 = {name: {"dp": dp.PAPER_FUEL_KG[name], "pasac-lag": _t4(*lag), "pasac": _t4(*pasac)}
                for name, lag, pasac in (("hd_udds", (1.3058, 5.24, 17, 0, 0), (1.3453, 8.42, 2, 8, 60)),
                                         ("chtc_lt", (2.0861, 7.20, 4, 0, 0), (2.1112, 8.49, 1, 4, 192)),
                                         ("je05", (1.8644, 7.23, 4, 0, 0), (1.8914, 8.78, 2, 3, 156)),
                                         ("hhddt", (5.1889, 4.17, 0, 0, 44), (5.2949, 6.29, 0, 32, 1352)))}


#: Sec. 5.3 text: "the average fuel consumption of PASAClag and PASAC is 9.32% and 11.11% higher than that of DP".
PAPER_TEXT_MEAN_GAP = {"pasac-lag": 0.0932, "pasac": 0.1111}


# --- Statistics over seeds (not in the paper, which prints three seeds and their mean) ----------------------

N_BOOTSTRAP = 10_000  #: our choice: resamples of the percentile bootstrap over seeds
BOOTSTRAP_SEED = 0  #: our choice: its fixed seed, so the same rows print the same interval
SPREAD_KEYS = ("gap", "psi")  #: the columns whose mean row carries an interval and an IQM


def bootstrap_ci(values, level: float = 0.95, n_resamples: int = N_BOOTSTRAP, seed: int = BOOTSTRAP_SEED
                 ) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean over seeds: draw the n values with replacement ``n_resamples``
    times, take the (1 - level) / 2 and (1 + level) / 2 quantiles of the resampled means (one value: [x, x])."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0 or not 0.0 < level < 1.0:
        raise ValueError(f"bootstrap_ci: expected a non-empty list of values and 0 < level < 1, got {values!r}, "
                         f"{level}")
    resampled = x[np.random.default_rng(seed).integers(0, x.size, (n_resamples, x.size))].mean(axis=1)
    lo, hi = np.quantile(resampled, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def iqm(values) -> float:
    """Interquartile mean: the mean of the middle half of the sorted values, an order statistic that straddles a
    quartile weighted by its fraction inside (n = 4k: the mean of the middle 2k). rliable's IQM
    (``scipy.stats.trim_mean(x, 0.25)``) drops whole values instead, so the two differ when 4 does not divide n."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"iqm: expected a non-empty list of values, got {values!r}")
    x, n, i = np.sort(x), x.size, np.arange(x.size)
    # the overlap of [i, i + 1) with [n / 4, 3 n / 4]
    weight = np.clip(np.minimum(i + 1, 0.75 * n) - np.maximum(i, 0.25 * n), 0.0, None)
    return float(weight @ x / (0.5 * n))


def _mean(rows, key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


# --- Inputs: shipped checkpoints, their training logs, DP results, stored baseline runs ---------------------

def checkpoint_path(algo: str, seed: int, checkpoints: Path = CHECKPOINTS) -> Path:
    """checkpoints/<track>/<algo>_seed<k>.pt"""
    return Path(checkpoints) / f"{algo}_seed{seed}.pt"


def log_path(algo: str, seed: int, checkpoints: Path = CHECKPOINTS) -> Path:
    """checkpoints/<track>/<algo>_seed<k>_log.csv, the training log exported beside the policy."""
    return Path(checkpoints) / f"{algo}_seed{seed}_log.csv"


def _find(path_of, load, checkpoints: Path, seeds) -> tuple[dict, list[str]]:
    """{(algo, seed): load(path)} for every path_of(algo, seed, checkpoints) that exists and loads, and the
    missing ones (an unreadable file is listed with its reason: ``load`` raised a ValueError naming it)."""
    found, missing = {}, []
    for algo, seed in itertools.product(ALGOS, seeds):
        path = path_of(algo, seed, checkpoints)
        if not path.is_file():
            missing.append(show_path(path))
            continue
        try:
            found[algo, seed] = load(path)
        except ValueError as exc:
            missing.append(f"{exc}; skipped")
    return found, missing


def find_checkpoints(checkpoints: Path = CHECKPOINTS, seeds=SEEDS) -> tuple[dict, list[str]]:
    """The shipped policies that exist -> ({(algo, seed): path}, [missing paths, as strings])."""
    return _find(checkpoint_path, lambda path: path, checkpoints, seeds)


def read_log(path: Path) -> dict[str, np.ndarray]:
    """One training log (files.LOG_FIELDS, one row per episode) as float arrays; a malformed one is a
    ValueError naming the file and, where it is bad, the row and column."""
    path, name = Path(path), show_path(path)
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            absent = [k for k in files.LOG_FIELDS if k not in (reader.fieldnames or [])
                      and k not in files.LOG_DEFAULTS]
            if absent:
                raise ValueError(f"training log {name}: missing columns {absent}")
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"training log {name}: not a CSV text file ({type(exc).__name__})") from None
    if not rows:
        raise ValueError(f"training log {name}: no episodes")
    out = {k: np.empty(len(rows)) for k in files.LOG_FIELDS}
    for i, r in enumerate(rows):  # row i + 2 of the file (the header is row 1)
        for k in files.LOG_FIELDS:
            value = r.get(k, files.LOG_DEFAULTS.get(k))  # None: the row is cut short
            try:
                out[k][i] = float(value)
                if not (math.isfinite(out[k][i]) or k in ("qc_buffer", "qc_policy")):  # NaN there: not logged
                    raise ValueError
            except (TypeError, ValueError):
                what = "cut short" if value is None else f"{value!r} is not a finite number"
                raise ValueError(f"training log {name}: row {i + 2}, column {k!r}: {what}") from None
    return out


def find_logs(checkpoints: Path = CHECKPOINTS, seeds=SEEDS) -> tuple[dict, list[str]]:
    """The exported training logs that exist -> ({(algo, seed): log arrays}, [missing paths]); a log that is not the
    one its checkpoint was exported with is listed as missing, with the reason (``read_exported_log``)."""
    return _find(log_path, read_exported_log, checkpoints, seeds)


def read_exported_log(path: Path) -> dict[str, np.ndarray]:
    """``read_log`` of ``<algo>_seed<k>_log.csv`` once it is checked against the digest its checkpoint beside records
    (``meta["log_digest"]``, written by ``runner.export_selected``): another run's log under the name is refused."""
    path = Path(path)
    ckpt = path.with_name(path.name.removesuffix("_log.csv") + ".pt")
    want = files.load_checkpoint(ckpt)["meta"].get("log_digest") if ckpt.is_file() else None
    got = files.digest(path.read_bytes())
    if want is not None and got != want:
        raise ValueError(f"{show_path(path)}: not the log {show_path(ckpt)} was exported with (its digest {got}, the "
                         f"checkpoint records {want}: another run's log?)")
    return read_log(path)


def baseline_rows(dps: dict, results: Path = RESULTS, cycle_names=TABLE_CYCLES) -> tuple[list[dict], list[str]]:
    """ECMS and rule-based rows from results/baselines_<cycle>.json, their seven stored runs re-corrected
    (``evaluation.soc_correction``) to the current DP's final SOC -> (rows, [missing or invalid files, why])."""
    rows, missing = [], []
    for name in (c for c in cycle_names if c in dps):
        path = Path(results) / f"baselines_{name}.json"
        if not path.is_file():
            missing.append(show_path(path))
            continue
        try:
            stored = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            missing.append(f"{show_path(path)}: not valid JSON ({exc}); skipped")
            continue
        if not isinstance(stored, dict) or stored.get("cycle") != name:  # another cycle's runs under this name
            recorded = stored.get("cycle") if isinstance(stored, dict) else None
            missing.append(f"{show_path(path)}: records cycle {recorded!r}, not {name!r}; skipped")
            continue
        for algo in BASELINES:
            try:
                r = dict(stored[algo])  # our choice: reuse the stored runs (ECMS is slow to re-run), re-correct them
                soc0, dsoc = np.asarray(r["fit_soc0"], float), np.asarray(r["fit_dsoc"], float)
                corr = ev.soc_correction(soc0, soc0 + dsoc, r["fit_fuel_kg"], float(dps[name].soc_final))
                r.update(violations={k: int(r["violations"][k]) for k in VIOLATIONS}, soc_o=float(r["soc_o"]),
                         fuel_o_kg=float(r["fuel_o_kg"]))
            except (KeyError, TypeError, ValueError) as exc:
                missing.append(f"{show_path(path)}: invalid {algo!r} entry ({type(exc).__name__}: {exc}); skipped")
                continue
            valid, reason = ev.correction_validity(corr, soc0, soc0 + dsoc)
            r.update(cycle=name, algo=algo, seed=None, soc_e=corr.soc_e, fuel_e_kg=corr.fuel_e,
                     k_eq_kg_per_soc=corr.k_eq, gap=corr.fuel_e / float(dps[name].fuel_kg) - 1.0,
                     fuel_dp_kg=float(dps[name].fuel_kg), r2=corr.r2, valid=valid, reason=reason)
            rows.append(r)
    return rows, missing


# --- Tables 2-4 ---------------------------------------------------------------------------------------------

def _table_row(r: dict, paper: dict | None) -> dict:
    v = r["violations"]
    return {"strategy": r["algo"], "seed": r["seed"], "cycle": r["cycle"], "soc_o": r["soc_o"],
            "fuel_o_kg": r["fuel_o_kg"], "soc_e": r["soc_e"], "fuel_e_kg": r["fuel_e_kg"], "gap": r["gap"],
            "violations": {k: v[k] for k in VIOLATIONS}, "psi": v["tm"] + v["omega"] + v["soc"],
            "k_eq_kg_per_soc": r.get("k_eq_kg_per_soc"), "flag": None if r.get("valid", True) else r["reason"],
            "paper": paper}


def _mean_row(rows: list[dict], paper: dict | None) -> dict:
    """Mean over seeds of the per-seed table rows (violations become mean counts)."""
    out = {"strategy": rows[0]["strategy"], "seed": "mean", "cycle": rows[0]["cycle"],
           "seeds": [r["seed"] for r in rows], "paper": paper}
    out.update({k: _mean(rows, k)
                for k in ("soc_o", "fuel_o_kg", "soc_e", "fuel_e_kg", "gap", "psi", "k_eq_kg_per_soc")})
    out["violations"] = {k: _mean([r["violations"] for r in rows], k) for k in VIOLATIONS}
    out["ci95"] = {k: list(bootstrap_ci([r[k] for r in rows])) for k in SPREAD_KEYS}
    out["iqm"] = {k: iqm([r[k] for r in rows]) for k in SPREAD_KEYS}
    flagged = [str(r["seed"]) for r in rows if r.get("flag")]
    out["flag"] = f"includes flagged seed(s) {','.join(flagged)}" if flagged else None
    return out


def _dp_row(name: str, dp_result, paper: dict | None) -> dict:
    """DP as a table row: its own final SOC is the reference, so SOC_o = SOC_e and Fuel_o = Fuel_e."""
    soc, fuel = float(dp_result.soc_final), float(dp_result.fuel_kg)
    return {"strategy": "dp", "seed": None, "cycle": name, "flag": None, "soc_o": soc, "fuel_o_kg": fuel, "soc_e": soc,
            "fuel_e_kg": fuel, "gap": 0.0, "psi": 0, "violations": dict.fromkeys(VIOLATIONS, 0), "paper": paper}


def _algo_rows(rows: list[dict], name: str, algo: str) -> list[dict]:
    return sorted((r for r in rows if r["cycle"] == name and r["algo"] == algo), key=lambda r: r["seed"])


def _paper_mean3(algo: str, seeds) -> dict:
    """Mean of the paper's Table 3 rows over the same seeds as ours."""
    rows = [PAPER_TABLE3[algo][s] for s in seeds if s in PAPER_TABLE3[algo]]
    return {k: _mean(rows, k) for k in rows[0]} if rows else None


def _cycle_table(rows: list[dict], name: str, dp_row: dict, paper_seed, paper_mean) -> list[dict]:
    """One cycle: DP, each seed of both algorithms and their seed mean (paper rows from ``paper_seed(algo, seed)``
    and ``paper_mean(algo, seeds)``), then the baselines."""
    out = [dp_row]
    for algo in ALGOS:
        per_seed = [_table_row(r, paper_seed(algo, r["seed"])) for r in _algo_rows(rows, name, algo)]
        out += per_seed + ([_mean_row(per_seed, paper_mean(algo, [r["seed"] for r in per_seed]))] if per_seed else [])
    return out + [_table_row(r, None) for algo in BASELINES for r in _algo_rows(rows, name, algo)]


def table3(rows: list[dict], dp_whvc) -> list[dict]:
    """Table 3 (WHVC, SOC_0 = 0.6): DP, each seed and the seed mean of both algorithms, then the baselines."""
    return _cycle_table(rows, "whvc", _dp_row("whvc", dp_whvc, PAPER_TABLE3["dp"]),
                        lambda algo, seed: PAPER_TABLE3[algo].get(seed), _paper_mean3)


def table4(rows: list[dict], dps: dict, cycle_names=GENERALIZATION_CYCLES) -> dict[str, list[dict]]:
    """Table 4 per cycle: DP, each seed and the seed mean, baselines. Our choice: the paper names no seed for
    Table 4, so its row stands beside our seed mean."""
    return {name: _cycle_table(rows, name, _dp_row(name, dps[name], {"fuel_e_kg": PAPER_TABLE4[name]["dp"], "gap": 0.0,
                                                                      "violations": None}),
                               lambda algo, seed: None, lambda algo, seeds: PAPER_TABLE4[name][algo])
            for name in cycle_names if name in dps}


def tables34(rows: list[dict], dps: dict) -> dict:
    """Tables 3 and 4 of ``rows`` on the cycles of ``dps`` and their per-algorithm means."""
    t3 = table3(rows, dps["whvc"]) if "whvc" in dps else []
    t4 = table4(rows, dps)
    return {"table3": t3, "table4": t4, "means": means(t3, t4)}


def table2(logs: dict, rows: list[dict], dp_whvc, dp_source: str = "") -> list[dict]:
    """Table 2: training time = logged wall_s of the last episode [h]; execution time = median policy time per
    step on WHVC for one observation [ms], averaged over seeds; DP = one whole-cycle solve of WHVC [ms]."""
    out = [{"strategy": "dp", "train_h": None, "exec_ms": float(dp_whvc.solve_s) * 1e3 if dp_whvc else None,
            "what": "one whole-cycle DP solve of WHVC", "source": dp_source, "paper": PAPER_TABLE2["dp"]}]
    for algo in ALGOS:
        mine = {s: log for (a, s), log in sorted(logs.items()) if a == algo}
        train_h = {s: float(log["wall_s"][-1]) / 3600.0 for s, log in mine.items()}
        exec_ms = {r["seed"]: r["exec_ms_per_step"] for r in _algo_rows(rows, "whvc", algo)}
        out.append({"strategy": algo, "train_h": float(np.mean(list(train_h.values()))) if train_h else None,
                    "train_h_per_seed": train_h,
                    "episodes_per_seed": {s: int(log["episode"][-1]) for s, log in mine.items()},
                    "exec_ms": float(np.mean(list(exec_ms.values()))) if exec_ms else None,
                    "exec_ms_per_seed": exec_ms, "what": "policy forward pass per step, one observation",
                    "paper": PAPER_TABLE2[algo]})
    return out


def sec53_check(paper_table3: dict = PAPER_TABLE3, text_gap: dict = PAPER_TEXT_MEAN_GAP) -> dict:
    """The Sec. 5.3 text against the paper's own Table 3 -> {"table_mean_gap": {algo: mean printed gap},
    "table_mean_gap_from_fuel": {algo: mean(Fuel_e) / Fuel_DP - 1}, "text_gap", "text_swaps_them": whether the
    text's number for each algorithm is the table's mean of the other (to 0.05 %)}."""
    means = {a: _mean(paper_table3[a].values(), "gap") for a in ALGOS}
    from_fuel = {a: _mean(paper_table3[a].values(), "fuel_e_kg") / paper_table3["dp"]["fuel_e_kg"] - 1.0 for a in ALGOS}
    lag, pasac = ALGOS
    swapped = (abs(text_gap[lag] - means[pasac]) < 5e-4 and abs(text_gap[pasac] - means[lag]) < 5e-4
               and abs(means[lag] - means[pasac]) >= 5e-4)
    return {"table_mean_gap": means, "table_mean_gap_from_fuel": from_fuel, "text_gap": dict(text_gap),
            "text_swaps_them": bool(swapped)}


def means(t3: list[dict], t4: dict[str, list[dict]]) -> dict:
    """Per-algorithm means: Table 3 gap and psi over seeds; Table 4 gap and violations over cycles and seeds,
    each with the paper's mean over the same cycles beside it; the gap's bootstrap 95 % interval and IQM over
    seeds (Table 4: of each seed's gap averaged over its cycles)."""
    out = {"table3": {}, "table4": {}}
    for algo in ALGOS + BASELINES:
        rows3 = [r for r in t3 if r["strategy"] == algo and r["seed"] != "mean"]
        rows4 = [r for table in t4.values() for r in table if r["strategy"] == algo and r["seed"] != "mean"]
        if rows3:
            paper = _paper_mean3(algo, [r["seed"] for r in rows3]) if algo in ALGOS else None
            out["table3"][algo] = {"gap": _mean(rows3, "gap"), "psi": _mean(rows3, "psi"), "n_rows": len(rows3),
                                   "n_flagged": sum(bool(r.get("flag")) for r in rows3),
                                   "paper_gap": paper and paper["gap"], "paper_psi": paper and paper["psi"],
                                   **_spread([r["gap"] for r in rows3])}
        if rows4:
            names = sorted({r["cycle"] for r in rows4})
            valid = [r for r in rows4 if not r.get("flag")]
            entry = out["table4"][algo] = {
                "gap": _mean(rows4, "gap"), "n_rows": len(rows4), "cycles": names,
                "n_flagged": len(rows4) - len(valid), "gap_valid": _mean(valid, "gap") if valid else None,
                "violations": {k: _mean([r["violations"] for r in rows4], k) for k in VIOLATIONS}}
            if algo in ALGOS:  # the seeds are the independent draws: each seed's gap averaged over the cycles first
                entry.update(_spread([_mean([r for r in rows4 if r["seed"] == s], "gap")
                                      for s in sorted({r["seed"] for r in rows4})]))
                paper = [PAPER_TABLE4[n][algo] for n in names]
                entry["paper_gap"] = _mean(paper, "gap")
                entry["paper_violations"] = {k: _mean([p["violations"] for p in paper], k) for k in VIOLATIONS}
    return out


def _spread(gaps: list[float]) -> dict:
    """The bootstrap 95 % interval and IQM of the per-seed ``gaps`` and their count."""
    return {"gap_ci95": list(bootstrap_ci(gaps)), "gap_iqm": iqm(gaps), "n_seeds": len(gaps)}


# --- Printing -----------------------------------------------------------------------------------------------

def _pair(ours, paper, spec, width: int = 18) -> str:
    """'ours (paper)' left-aligned in ``width``, '-' for a missing value; ``spec``: a format spec or a function."""
    f = spec if callable(spec) else lambda x: format(x, spec)
    return f"{('-' if ours is None else f(ours)) + ('' if paper is None else f' ({f(paper)})'):<{width}}"


def _num(x) -> str:
    """A violation count: integer as is, a mean over seeds with one decimal."""
    return str(int(x)) if float(x).is_integer() else f"{x:.1f}"


def _lines(rows: list[dict], lead, cells, indent: int) -> list[str]:
    """One line per row: ``lead(i, row)``, ``cells(row, paper row)``, its flag; below a mean row its spread."""
    L = []
    for i, r in enumerate(rows):
        L.append(f"{lead(i, r)}{cells(r, r['paper'] or {})}{'  ! ' + r['flag'] if r.get('flag') else ''}".rstrip())
        if "ci95" in r:  # the bootstrap 95 % interval of the mean and the IQM over its seeds (not in the paper)
            (g0, g1), (p0, p1) = r["ci95"]["gap"], r["ci95"]["psi"]
            L.append(f"{'':<{indent}}over {len(r['seeds'])} seed(s): Gap 95 % CI [{g0:.2%}, {g1:.2%}], IQM "
                     f"{r['iqm']['gap']:.2%}; psi 95 % CI [{_num(p0)}, {_num(p1)}], IQM {_num(r['iqm']['psi'])} "
                     "(bootstrap over seeds)")
    return L


def _flag_note(rows: list[dict]) -> list[str]:
    return ["! Fuel_e of this row is not a valid SOC correction (evaluation.correction_validity: a non-positive "
            "slope, a poor fit, or a run that ended outside the SOC window): read its Fuel_o and psi, not its gap"
            ] if any(r.get("flag") for r in rows) else []


def _lead(i: int, r: dict) -> str:
    return f"{LABELS[r['strategy']]:<12}{'-' if r['seed'] is None else str(r['seed']):<6}"


def format_table2(t2: list[dict], track: str = "project") -> str:
    """Table 2 in the paper's layout, cells 'ours (paper)'."""
    L = [f"Table 2 ({track} track). Training time and execution time; cells: ours (paper)",
         f"{'Strategy':<12}{'Training time [h]':<20}{'Execution time [ms]':<22}note"]
    for r in t2:
        p, name = r["paper"], LABELS[r["strategy"]]
        if r["strategy"] == "dp":
            L.append(f"{name:<12}{'N/A (N/A)':<20}{_pair(r['exec_ms'], p['exec_ms'], ',.0f', 22)}{r['what']} "
                     f"({r['source']})")
            continue
        eps = "/".join(map(str, sorted(set(r["episodes_per_seed"].values()))))
        note = (f"logged wall_s, seeds {seeds_text(sorted(r['train_h_per_seed']))}, {eps} episodes (paper 3000); "
                f"exec: {r['what']}, seeds {seeds_text(sorted(r['exec_ms_per_seed']))}") if r["train_h"] else r["what"]
        L.append(f"{name:<12}{_pair(r['train_h'], p['train_h'], '.2f', 20)}"
                 f"{_pair(r['exec_ms'], p['exec_ms'], '.3f', 22)}{note}")
    return "\n".join(L)


def format_table3(t3: list[dict], track: str = "project") -> str:
    """Table 3 in the paper's layout, cells 'ours (paper)', psi split as [Tm/omega/soc]."""
    def cells(r, p):
        return ("".join(_pair(r[k], p.get(k), ".4f") for k in ("soc_o", "fuel_o_kg", "soc_e", "fuel_e_kg"))
                + _pair(r["gap"], p.get("gap"), ".2%") + _pair(r["psi"], p.get("psi"), _num, 0)
                + f"  [{'/'.join(_num(r['violations'][k]) for k in VIOLATIONS)}]")

    head = "".join(f"{h:<18}" for h in ("SOC_o", "Fuel_o [kg]", "SOC_e", "Fuel_e [kg]", "Gap"))
    return "\n".join([f"Table 3 ({track} track). WHVC (SOC_0 = 0.6); cells: ours (paper); Gap = Fuel_e / "
                      f"Fuel_DP(ours) - 1", f"{'Strategy':<12}{'Seed':<6}{head}psi [Tm/omega/soc]",
                      *_lines(t3, _lead, cells, 18), *_flag_note(t3)])


def format_table4(t4: dict[str, list[dict]], track: str = "project") -> str:
    """Table 4 in the paper's layout, cells 'ours (paper)'; the paper's row stands beside our seed mean."""
    def cells(r, p):
        pv = p.get("violations") or {}
        return (_pair(r["fuel_e_kg"], p.get("fuel_e_kg"), ".4f") + _pair(r["gap"], p.get("gap"), ".2%")
                + "".join(f"{'-':<{w}}" if r["strategy"] == "dp" else _pair(r["violations"][k], pv.get(k), _num, w)
                          for k, w in zip(VIOLATIONS, (13, 13, 15))))

    L = [f"Table 4 ({track} track). Generalization (none of these cycles trained or validated on); cells: ours "
         "(paper); the paper's row is beside our seed mean",
         f"{'Cycle':<9}{'Strategy':<12}{'Seed':<6}{'Fuel_e [kg]':<18}{'Gap':<18}{'psi_Tm':<13}{'psi_omega':<13}psi_soc"]
    for table in t4.values():
        L += _lines(table, lambda i, r: f"{r['cycle'] if i == 0 else '':<9}{_lead(i, r)}", cells, 27)
    return "\n".join(L + _flag_note([r for table in t4.values() for r in table]))


def format_tables34(report: dict, track: str) -> list[str]:
    """Tables 3 and 4 where they have rows, then the means where given, each after a blank line."""
    L = ["", format_table3(report["table3"], track)] if report.get("table3") else []
    L += ["", format_table4(report["table4"], track)] if report.get("table4") else []
    return L + (["", format_means(report["means"], track)] if "means" in report else [])


def format_means(m: dict, track: str = "project") -> str:
    """The per-algorithm means of gap and violations, ours (paper)."""
    L = [f"Per-algorithm means ({track} track); ours (paper)"]
    for n in ("3", "4"):
        for algo, e in m["table" + n].items():
            pv = e.get("paper_violations") or {}
            what = (f"psi {_pair(e['psi'], e['paper_psi'], '.2f', 12)} over {e['n_rows']} seed(s)" if n == "3" else
                    "violations per cycle: " + ", ".join(f"{k} {_pair(e['violations'][k], pv.get(k), '.1f', 0)}"
                                                         for k in VIOLATIONS)
                    + f"; over {e['n_rows']} (cycle, seed) rows")
            L.append(f"  Table {n} {LABELS[algo]:<12} gap {_pair(e['gap'], e.get('paper_gap'), '.2%')}{what}"
                     f"{_notes(e)}")
    return "\n".join(L)


def _notes(entry: dict) -> str:
    """The flagged rows and the gap without them; the gap's 95 % interval and IQM over two or more seeds."""
    out = ""
    if entry.get("n_flagged"):
        valid = entry.get("gap_valid")
        out += f" ({entry['n_flagged']} flagged !" + ("" if valid is None else f"; gap without them {valid:.2%}") + ")"
    if entry.get("n_seeds", 0) >= 2:
        (lo, hi), n = entry["gap_ci95"], entry["n_seeds"]
        out += f"; gap 95 % CI [{lo:.2%}, {hi:.2%}], IQM {entry['gap_iqm']:.2%} over {n} seeds"
    return out


def format_sec53(check: dict, ours: dict | None = None) -> str:
    """The Sec. 5.3 text against the paper's Table 3 (``sec53_check``), and our Table 3 means if given."""
    tm, tf, tt = check["table_mean_gap"], check["table_mean_gap_from_fuel"], check["text_gap"]
    L = ["Sec. 5.3 text vs the paper's own Table 3:",
         f"  text: PASAC-Lag {tt['pasac-lag']:.2%}, PASAC {tt['pasac']:.2%} above DP",
         f"  Table 3 seed means of the printed gaps: PASAC-Lag {tm['pasac-lag']:.2%}, PASAC {tm['pasac']:.2%} "
         f"(from mean Fuel_e / {PAPER_TABLE3['dp']['fuel_e_kg']} - 1: {tf['pasac-lag']:.2%}, {tf['pasac']:.2%})",
         "  -> the text swaps the two averages: by its own table PASAC-Lag is further from DP on WHVC than PASAC"
         if check["text_swaps_them"] else "  -> the text agrees with the table"]
    if ours and "pasac-lag" in ours and "pasac" in ours:
        lag, pasac = ours["pasac-lag"], ours["pasac"]
        better = "PASAC-Lag" if lag["gap"] < pasac["gap"] else "PASAC"
        L.append(f"  ours (WHVC, {lag['n_rows']} and {pasac['n_rows']} seeds): PASAC-Lag {lag['gap']:.2%} "
                 f"(psi {lag['psi']:.2f}), PASAC {pasac['gap']:.2%} (psi {pasac['psi']:.2f}): "
                 f"{better} has the lower mean gap")
    return "\n".join(L)


def seeds_text(seeds) -> str:
    return ",".join(str(s) for s in seeds)


# --- The ablation study's tables (studies/ablation.py) ----------------------------------------------------

def ablation_table(rows: list[dict], baselines: tuple = ("ecms", "rule")) -> str:
    """The ablation study's table (``studies/ablation.py table``) from its summary rows, as markdown."""
    lines = ["| variant | shield | seeds | budget: transitions / gradient steps | validation score [kg] (violation "
             "steps per episode) | WHVC gap | Table 4 gap | whvc_full + hhddt_transient gap | "
             "violations per seed, 7 cycles (T_m/omega/SOC) | no admissible action | train s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    million = lambda x: "" if x is None else f"{x / 1e6:.2f} M"  # noqa: E731
    for r in rows:
        p = r["psi"]
        budget = "" if r.get("env_steps") is None else f"{million(r['env_steps'])} / {million(r['updates'])}"
        val = "" if r.get("val_score") is None else f"{r['val_score']:.2f} ({r['val_cost']:.2f})"
        lines.append(f"| {r['variant']} | {'yes' if r['shield'] else 'no'} | "
                     f"{'-' if r['variant'] in baselines else len(r['seeds'])} | {budget} | {val} | "
                     f"{r['whvc_gap']:.2%} | {r['table4_gap']:.2%} | {r['extra_gap']:.2%} | {r['psi_per_seed']:.1f} "
                     f"({p['tm']}/{p['omega']}/{p['soc']}) | {r['infeasible']} | "
                     f"{'' if r['train_s'] is None else round(r['train_s'])}{'' if r['all_valid'] else ' *'} |")
    return "\n".join(lines + ["gaps: means over seeds and cycles, SOC-corrected against DP; * some SOC correction "
                              "invalid; violations: nominal runs, summed over cycles; validation: the micro-trip set "
                              "(MICRO) without the shield, means over seeds"])


def _ablation_cells(results: list[dict], variant: str, use_shield: bool) -> dict:
    """{cycle: (mean gap over seeds, violation steps {tm, omega, soc} summed over seeds, median exec ms or None)}."""
    rows = [x for r in results if r["variant"] == variant for x in r["rows"] if x["shield"] == use_shield]
    out = {}
    for c in dict.fromkeys(x["cycle"] for x in rows):
        here = [x for x in rows if x["cycle"] == c]
        ms = [x["exec_ms_per_step"] for x in here if x["exec_ms_per_step"] is not None]
        out[c] = (float(np.mean([x["gap"] for x in here])),
                  {k: sum(x["violations"][k] for x in here) for k in ("tm", "omega", "soc")},
                  float(np.median(ms)) if ms else None)
    return out


def ablation_cycles(results: list[dict], order) -> str:
    """Per variant and cycle: mean gap over seeds and violation steps T_m/omega/SOC summed over seeds."""
    present = [v for v in order if any(r["variant"] == v for r in results)]
    lines = ["| variant | shield | " + " | ".join(_ablation_cells(results, present[0], False)) + " | ms/step (WHVC) |", "|---|---|" + "---|" * (len(_ablation_cells(results, present[0], False)) + 1)]
    for v in present:
        for use_shield in (False, True):
            cells = _ablation_cells(results, v, use_shield)
            ms = cells["whvc"][2]
            lines.append(f"| {v} | {'yes' if use_shield else 'no'} | " + " | ".join(
                f"{g:.2%} ({p['tm']}/{p['omega']}/{p['soc']})" for g, p, _ in cells.values())
                + f" | {'' if ms is None else f'{ms:.3f}'} |")
    return "\n".join(lines + ["cells: mean gap over seeds (violation steps T_m/omega/SOC of the nominal runs, summed "
                              "over seeds)"])


# --- Figures 6-9 -------------------------------------------------------------------------------------------

COLORS = {"dp": "black", "pasac-lag": "tab:blue", "pasac": "tab:orange"}


def multiplier_trace(log: dict, lam_lr: float, cost_limit: float = 0.0) -> dict[str, np.ndarray]:
    """Per round of a PASAC-Lag log: its last episode, lambda, and the round's mean Q_phi at the buffer's actions a_i
    and at the policy's actions a~_i (Alg. 1, l.14's two readings; NaN where not logged). A log written before Q_phi
    was logged still gives the reading its multiplier stepped on: Eq. (26) summed over the round's n steps, lambda
    positive throughout, is mean Q_phi = eps + (lam_end - lam_start) / (eta n) (NaN where lambda touched 0)."""
    last = np.flatnonzero(np.diff(log["env_steps"], append=np.inf) != 0)  # each round's last row
    lam, n = log["lam"][last], np.diff(log["updates"][last], prepend=0.0)
    lam_start = np.concatenate([[np.nan], lam[:-1]])  # the first round starts from lam_init: not in the log
    stepped = cost_limit + (lam - lam_start) / (lam_lr * np.where(n > 0, n, np.nan))
    stepped[(lam <= 0) | (lam_start <= 0)] = np.nan
    return {"episode": log["episode"][last], "lam": lam, "qc_buffer": log["qc_buffer"][last],
            "qc_policy": log["qc_policy"][last], "qc_stepped": stepped}


def plot_multiplier(traces: dict, buffer_rounds: float | None = None):
    """lambda and the cost critic's mean Q_phi per round, one line per run; ``traces``: {label: multiplier_trace}.
    Q_phi is drawn at the buffer's actions as logged, else as read from the multiplier's step (dashed), and at the
    policy's actions (dotted) where logged. ``buffer_rounds``: the episode where D is full and starts forgetting."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.6))
    for (label, t), color in zip(traces.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4):
        axes[0].plot(t["episode"], t["lam"], color=color, lw=1.2, label=label)
        logged = np.isfinite(t["qc_buffer"]).any()
        axes[1].plot(t["episode"], t["qc_buffer"] if logged else t["qc_stepped"], color=color, lw=1.0,
                     ls="-" if logged else "--", label=f"{label}: a_i" + ("" if logged else " (from lambda's step)"))
        if np.isfinite(t["qc_policy"]).any():
            axes[1].plot(t["episode"], t["qc_policy"], color=color, lw=0.8, ls=":", label=f"{label}: a~_i")
    axes[0].set(xlabel="episode", ylabel="lambda", title="multiplier (Eq. 26)")
    axes[1].axhline(0.0, color="grey", lw=0.6)
    axes[1].set(xlabel="episode", ylabel="mean Q_phi", title="cost critic on the minibatch, mean per round")
    for ax in axes:
        if buffer_rounds is not None:
            ax.axvline(buffer_rounds, color="grey", lw=0.6, ls="--")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of x[max(0, i - window + 1) : i + 1] for every i (the first points average what exists)."""
    if window < 1:
        raise ValueError(f"window: must be >= 1, got {window}")
    c, i = np.concatenate([[0.0], np.cumsum(np.asarray(x, dtype=float))]), np.arange(1, len(x) + 1)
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
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for column, ax, title in (("return", axes[0], "reward per episode (penalty excluded)"),
                              ("cost", axes[1], "cost per episode (Eq. 37 sum)")):
        for algo in ALGOS:
            ep, mean, std, seeds = seed_band(logs, algo, column, window)
            if not seeds:
                continue
            ax.plot(ep, mean, color=COLORS[algo], lw=1.2, label=f"{LABELS[algo]} (seeds {seeds_text(seeds)})")
            low = np.maximum(mean - std, 0.0) if column == "cost" else mean - std  # a cost is never negative
            ax.fill_between(ep, low, mean + std, color=COLORS[algo], alpha=0.25, lw=0)
        ax.set(xlabel="episode", title=title)
        ax.legend(fontsize=8)
    for (algo, seed), episode in sorted((selected or {}).items()):
        axes[0].plot([episode], [0.0], "^", color=COLORS[algo], ms=7, clip_on=False,
                     transform=axes[0].get_xaxis_transform())  # at the bottom edge of the axes
    axes[1].set_yscale("symlog", linthresh=10.0)
    axes[1].set_ylim(bottom=0.0)
    for (algo, seed), log in sorted(logs.items()):
        if algo == "pasac-lag":
            axes[2].plot(log["episode"], log["lam"], lw=1.2, label=f"seed {seed}")
    axes[2].set(xlabel="episode", ylabel="lambda", title="PASAC-Lag multiplier (Eq. 26)")
    if axes[2].lines:
        axes[2].legend(fontsize=8)
    fig.suptitle(f"Fig. 6: training on WHVC, {window}-episode moving average, mean +- std over seeds"
                 + ("; triangles: round of the shipped actor" if selected else ""), fontsize=10)
    fig.tight_layout()
    return fig


def figure_seeds(trajs: dict, seed: int = 0, cycle: str = "whvc") -> dict:
    """The seed shown per algorithm: ``seed`` if its trajectory exists, else the lowest available one."""
    have = {algo: sorted(s for (a, s, c) in trajs if a == algo and c == cycle) for algo in ALGOS}
    return {algo: seed if seed in seeds else seeds[0] for algo, seeds in have.items() if seeds}


def plot_fig7(trajs: dict, dp_result, seeds: dict, cycle: str = "whvc"):
    """Fig. 7: SOC over time of DP and the nominal runs (SOC_0 = 0.6) of PASAC and PASAC-Lag."""
    p = hm.HEVParams()
    fig, ax = plt.subplots(figsize=(8, 3.6))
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
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    t = np.arange(len(dp_result.gear)) * traj.dt  # [s]
    panels = (("t_e", "(a) engine torque T_e,d [Nm]", False), ("t_m", "(b) motor torque T_m [Nm]", False),
              ("gear", "(c) gear [-]", True), ("clutch", "(d) clutch (0 open, 1 engaged)", True))
    for ax, (key, title, step) in zip(axes, panels):
        draw = ax.step if step else ax.plot
        kw = {"where": "post"} if step else {}
        draw(t, getattr(dp_result, key), color=COLORS["dp"], lw=1.0, label="DP", **kw)
        rl = traj.steps[key][0]  # the nominal run
        draw(np.arange(len(rl)) * traj.dt, rl, color="tab:red", lw=0.9, alpha=0.8, label=label, **kw)
        ax.set_ylabel(title, fontsize=8)
    axes[2].set_yticks(range(1, 7))
    axes[3].set_yticks([0, 1])
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Fig. 9: power split and hybrid action, DP vs {label} on WHVC", fontsize=10)
    fig.tight_layout()
    return fig


def save_figure(fig, path: Path, dpi: int, force: bool, skipped: list[str]) -> str | None:
    """Write ``fig`` as PNG to ``path`` (atomically) and return the path shown; a file there that the figure would
    change is kept unless ``force``: then None, and ``skipped`` says so. An equal file is left untouched."""
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    if path.is_file() and path.read_bytes() != buf.getvalue():
        if not force:
            skipped.append(f"{path.stem}: {show_path(path)} exists and would change; kept (--force replaces it)")
            return None
    if not path.is_file() or path.read_bytes() != buf.getvalue():
        path.parent.mkdir(parents=True, exist_ok=True)
        files.atomic_write(path, lambda tmp: Path(tmp).write_bytes(buf.getvalue()))
    return show_path(path)


def write_figures(out_dir: Path, logs: dict, rows: list[dict], trajs: dict, dps: dict, seed: int = 0,
                  window: int = 50, dpi: int = 100, suffix: str = "", force: bool = False
                  ) -> tuple[dict, dict, list[str]]:
    """Write Figs. 6-9 as PNG into out_dir (file names end in ``suffix``: '_paper' for the paper track)
    -> ({figure: path}, {algo: seed shown}, [figures skipped, why]). A file there that the new figure would change
    (drawn from other checkpoints, say) is kept and listed unless ``force``; an equal one is left untouched."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written, skipped = {}, []
    seeds = figure_seeds(trajs, seed)

    def save(name, fig):
        path = save_figure(fig, out_dir / f"{name}{suffix}.png", dpi, force, skipped)
        if path:
            written[name.split("_")[0]] = path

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


if __name__ == "__main__":  # a library module: no command of its own
    print(__doc__.split("\n\n")[0] + "\nA library module, no command: docs/commands.md lists the commands.")


if __name__ == "__main__":  # a library module: no command of its own
    print(__doc__.split("\n\n")[0] + "\nA library module, no command: docs/commands.md lists the commands.")


# --- The README's headline: both tracks on Tables 3-4, beside the paper ---------------------------------------

#: The methods of the headline, in order: (label, track whose report holds it, algo); track None = the paper.
HEADLINE = (("PASAC-Lag, paper", None, "pasac-lag"), ("PASAC-Lag, paper track", "paper", "pasac-lag"),
            ("PASAC-Lag, project track", "project", "pasac-lag"), ("PASAC, paper", None, "pasac"),
            ("PASAC, paper track", "paper", "pasac"), ("PASAC, project track", "project", "pasac"),
            ("ECMS*", "project", "ecms"), ("Rule-based*", "project", "rule"))


def headline(reports: dict) -> dict:
    """{cycle: {label: {"gap", "psi", "flag"}}} over Tables 3-4 from ``reproduce``'s reports of both tracks: the
    seed mean of each algorithm (one row for a baseline), the paper's Table 3 mean over seeds 0-2 and its Table 4
    row; psi = the three violation counts summed (a mean over seeds). A method a report lacks is left out."""
    out = {}
    for name in TABLE_CYCLES:
        cells = {}
        for label, track, algo in HEADLINE:
            if track is None:
                paper = _paper_mean3(algo, SEEDS) if name == "whvc" else PAPER_TABLE4[name][algo]
                psi = paper["psi"] if name == "whvc" else sum(paper["violations"].values())
                cells[label] = {"gap": paper["gap"], "psi": psi, "flag": None}
                continue
            report = reports.get(track, {})
            table = report.get("table3", []) if name == "whvc" else report.get("table4", {}).get(name, [])
            row = next((r for r in table if r["strategy"] == algo and r["seed"] in ("mean", None)), None)
            if row:
                cells[label] = {"gap": row["gap"], "psi": row["psi"], "flag": row["flag"]}
        if len(cells) > 2:
            out[name] = cells
    return out


def _cell(c: dict | None) -> str:
    return "-" if c is None else f"{c['gap']:.2%}{'!' if c['flag'] else ''} ({_num(round(c['psi'], 1))})"


def format_headline(h: dict) -> str:
    """The README's two tables (markdown), one row per method: Table 3 (WHVC urban) and Table 4 (its cycles and
    their mean), each cell 'gap to DP (psi)', '!' where the SOC correction is not valid."""
    names = [n for n in GENERALIZATION_CYCLES if n in h]
    L = ["| Table 3 | whvc: gap (psi) |", "|---|---|"]
    L += [f"| {label} | {_cell(h['whvc'].get(label))} |" for label, _, _ in HEADLINE if "whvc" in h]
    L += ["", "| Table 4 | " + " | ".join(names + ["mean"]) + " |", "|---" * (len(names) + 2) + "|"]
    for label, _, _ in HEADLINE:
        cells = [h[n].get(label) for n in names]
        mean = None if None in cells or not cells else {
            "gap": _mean(cells, "gap"), "psi": _mean(cells, "psi"), "flag": any(c["flag"] for c in cells)}
        L.append(f"| {label} | " + " | ".join(_cell(c) for c in cells + [mean]) + " |")
    return "\n".join(L)


def plot_headline(h: dict):
    """The gap to DP of every method on Tables 3-4's cycles, both tracks beside the paper's numbers; the number
    over a bar is its violations psi (a mean over seeds) where not zero, '!' an invalid SOC correction."""
    labels = [label for label, _, _ in HEADLINE]
    names = list(h)
    colors = {"PASAC-Lag": "tab:red", "PASAC": "tab:blue", "ECMS*": "tab:green", "Rule-based*": "tab:gray"}
    width = 0.8 / len(labels)
    fig, ax = plt.subplots(figsize=(11, 4.6))
    for i, label in enumerate(labels):
        algo, _, track = label.partition(", ")
        x = [j + (i - (len(labels) - 1) / 2) * width for j, n in enumerate(names) if label in h[n]]
        cells = [h[n][label] for n in names if label in h[n]]
        style = {"paper": dict(fill=False, hatch="///"), "paper track": dict(alpha=0.55), "project track": {},
                 "": {}}[track]
        ax.bar(x, [100 * c["gap"] for c in cells], width, color=colors[algo], edgecolor=colors[algo], label=label,
               **style)
        for xi, c in zip(x, cells):
            mark = ("!" if c["flag"] else "") + (_num(round(c["psi"], 1)) if c["psi"] else "")
            if mark:
                ax.text(xi, 100 * max(c["gap"], 0) + 0.2, mark, ha="center", va="bottom", fontsize=6, rotation=90)
    ax.set_xticks(range(len(names)), [n.upper().replace("_", "-") for n in names])
    ax.set(ylabel="fuel gap to DP after SOC correction [%]",
           title="Gap to DP on Tables 3-4: both tracks beside the paper (hatched); over a bar: violations psi, "
                 "'!' = SOC correction not valid; * not in the paper")
    ax.title.set_fontsize(10)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylim(top=ax.get_ylim()[1] * 1.2)  # room for the violation counts
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    fig.tight_layout()
    return fig
