"""ECMS calibrated on WHVC (the generalization cycles stay unseen), and that grid scored on the validation episodes:
``python -m pasac_lag_hev.calibrate calibrate`` (``pasac-lag-baselines calibrate``), ``... validate``; ``... record``
writes the ECMS and rule-based rows of Tables 3-4 (``results/baselines_<cycle>.json``, read by ``reproduce.py``)."""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from pasac_lag_hev import baselines, cli, dp_results, evaluation, files
from pasac_lag_hev import cycles as cycles_mod, hev_model as hm

@dataclass(frozen=True)
class CalibrationGrid:
    """The WHVC grid search of ECMS (s0, k_p); soc_target fixed at SOC_0."""

    s0: tuple = (1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0)
    """Equivalence factors tried [-] (our choice: around the break-even s of WHVC, where a run with k_p = 0
    turns from depleting to charging, between 1.8 and 2.0)."""
    k_p: tuple = (0.0, 5.0, 10.0, 20.0, 40.0)
    """Feedback gains tried [1 per unit SOC] (our choice)."""
    cycle: str = "whvc"
    """Calibration cycle: the training cycle of Sec. 5.1 only."""
    cs_tol: float = 0.03
    """Charge-sustaining: every one of the 7 runs (initial SOC 0.45..0.75) ends within this of soc_target [-]
    (our choice: what the SOC feedback is for; it rules out k_p = 0, which only works for one cycle)."""


def calibrate_ecms(dp_result, grid: CalibrationGrid | None = None, base: baselines.ECMSParams | None = None,
                   params: hm.HEVParams | None = None) -> tuple[baselines.ECMSParams, list[dict]]:
    """Grid search of (s0, k_p) on WHVC -> (the best parameters, one row per grid point). Each point is evaluated
    like any policy (``evaluation.evaluate``); admissible: no violation in any of the 7 runs, each ending within
    ``cs_tol`` of soc_target; best: the least gap to DP."""
    grid = grid or CalibrationGrid()
    base = base or baselines.ECMSParams()
    rows = []
    for s0 in grid.s0:
        for k_p in grid.k_p:
            cand = replace(base, s0=float(s0), k_p=float(k_p))
            r, traj = evaluation.evaluate(baselines.ECMS(cand), grid.cycle, dp_result, algo="ecms", params=params,
                                          time_policy=False, return_trajectory=True)
            spread = float(np.max(np.abs(traj.soc_final - cand.soc_target)))  # [-] worst of the 7 runs
            ok = int(traj.psi.sum()) == 0 and spread <= grid.cs_tol
            rows.append({"s0": cand.s0, "k_p": cand.k_p, "soc_o": r["soc_o"], "fuel_o_kg": r["fuel_o_kg"],
                         "fuel_e_kg": r["fuel_e_kg"], "gap": r["gap"], "psi_all_runs": int(traj.psi.sum()),
                         "max_final_soc_error": spread, "admissible": bool(ok)})
    admissible = [r for r in rows if r["admissible"]]
    if not admissible:
        raise RuntimeError(f"calibrate_ecms: no grid point is charge-sustaining without violations on {grid.cycle}")
    best = min(admissible, key=lambda r: r["gap"])
    return replace(base, s0=best["s0"], k_p=best["k_p"]), rows


def score_ecms_on_validation(grid: CalibrationGrid | None = None, base: baselines.ECMSParams | None = None,
                             params: hm.HEVParams | None = None, validation: tuple = cycles_mod.VALIDATION,
                             n: int = evaluation.N_VALIDATION) -> tuple[baselines.ECMSParams, list[dict]]:
    """The same (s0, k_p) grid scored on the validation episodes of the project track (``evaluation.validate``,
    never a reported run) -> (the best point, one row per point); best: the least score among the points with no
    violation. It checks how much the WHVC calibration, a choice on a reported run, moves a validation score."""
    grid, base, params = grid or CalibrationGrid(), base or baselines.ECMSParams(), params or hm.HEVParams()
    rows = []
    for s0 in grid.s0:
        for k_p in grid.k_p:
            v = evaluation.validate(baselines.ECMS(replace(base, s0=float(s0), k_p=float(k_p))), validation, params, n=n)
            rows.append({"s0": float(s0), "k_p": float(k_p), "score": v["score"], "fuel_kg": v["fuel_kg"],
                         "violation_steps": v["cost"]})
    clean = [r for r in rows if r["violation_steps"] == 0]
    if not clean:
        raise RuntimeError("score_ecms_on_validation: every grid point violates a constraint on validation")
    best = min(clean, key=lambda r: r["score"])
    return replace(base, s0=best["s0"], k_p=best["k_p"]), rows



@cli.guard
def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description="Real-time baselines: calibrate ECMS on WHVC; score that grid on validation.")
    sub = parser.add_subparsers(dest="cmd", required=True)
    cal = sub.add_parser("calibrate", help="grid search of ECMS (s0, k_p) on WHVC against DP")
    cal.add_argument("--results-dir", default="results", help="folder holding dp_whvc.npz")
    cal.add_argument("--out", default="results/baselines_ecms_calibration.json", help="JSON written here")
    val = sub.add_parser("validate", help="the same grid scored on the project track's validation episodes")
    val.add_argument("--out", default="results/baselines_ecms_validation.json", help="JSON written here")
    rec = sub.add_parser("record", help="the ECMS and rule-based rows of each cycle into results/baselines_<cycle>.json")
    rec.add_argument("--cycles", nargs="+", default=list(cycles_mod.PAPER_CYCLES), help="cycles (default: Tables 3-4)")
    rec.add_argument("--results-dir", default="results", help="folder of dp_<cycle>.npz; the files are written here")
    for p in (cal, val, rec):
        p.add_argument("--force", action="store_true", help="overwrite the output file(s) if they exist")
    args = parser.parse_args(argv)
    if args.cmd == "record":
        return record_rows(args.cycles, Path(args.results_dir), args.force, parser)
    out = Path(args.out)
    if out.is_dir() or (out.exists() and not args.force):
        parser.error(f"--out {out}: {'is a folder' if out.is_dir() else 'exists; add --force to overwrite it'}")
    t0 = time.perf_counter()
    if args.cmd == "validate":
        best, rows = score_ecms_on_validation()
        for r in rows:
            print(f"s0={r['s0']:5.2f} k_p={r['k_p']:5.1f} score={r['score']:.5f} kg fuel={r['fuel_kg']:.5f} kg "
                  f"violation steps/episode={r['violation_steps']:.3f}")
        grid = CalibrationGrid()
        record = {"best": asdict(best), "search": {"s0": grid.s0, "k_p": grid.k_p}, "grid": rows,
                  "validation": {"cycles": list(cycles_mod.VALIDATION), "episodes_per_cycle": evaluation.N_VALIDATION,
                                 "seed": evaluation.VALIDATION_SEED}}
    else:
        dp_result = dp_results.load_dp("whvc", args.results_dir)  # a missing or corrupt file: one line (cli.guard)
        best, rows = calibrate_ecms(dp_result)
        for r in rows:
            print(f"s0={r['s0']:5.2f} k_p={r['k_p']:5.1f} SOC_o={r['soc_o']:.4f} Fuel_o={r['fuel_o_kg']:.4f} "
                  f"Fuel_e={r['fuel_e_kg']:.4f} gap={r['gap']:+.2%} psi(7 runs)={r['psi_all_runs']} "
                  f"max|SOC_f-target|={r['max_final_soc_error']:.4f} {'ok' if r['admissible'] else '-'}")
        record = {"best": asdict(best), "search": asdict(CalibrationGrid()),
                  "dp": {"fuel_kg": float(dp_result.fuel_kg), "soc_final": float(dp_result.soc_final)}, "grid": rows}
    print(f"best: s0={best.s0} k_p={best.k_p} ({time.perf_counter() - t0:.0f} s)")
    out.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write(out, lambda tmp: Path(tmp).write_text(json.dumps(evaluation.jsonable(record), indent=2) + "\n"))


def record_rows(cycle_names, results: Path, force: bool, parser) -> None:
    """ECMS and the rule-based strategy (default settings) on each cycle's Table 3 runs against its DP, written as
    results/baselines_<cycle>.json (every target checked before the first run; atomic)."""
    outs = {name: results / f"baselines_{cycles_mod.load(name).name}.json" for name in cycle_names}
    for out in outs.values():
        if out.is_dir() or (out.exists() and not force):
            parser.error(f"{out}: {'is a folder' if out.is_dir() else 'exists; add --force to overwrite it'}")
    for name, out in outs.items():
        dp_result = dp_results.load_dp(name, results)
        rows = {algo: evaluation.evaluate(baselines.make(algo), name, dp_result, algo=algo) for algo in baselines.NAMES}
        data = {"cycle": cycles_mod.load(name).name, "dp": {"fuel_kg": dp_result.fuel_kg, "soc_final": dp_result.soc_final},
                **rows, "ecms_params": asdict(baselines.ECMSParams()), "rule_params": asdict(baselines.RuleParams())}
        files.atomic_write(out, lambda tmp: Path(tmp).write_text(json.dumps(evaluation.jsonable(data), indent=2) + "\n"))
        print("wrote", files.show_path(out), " ".join(f"{a} gap {r['gap']:+.2%}" for a, r in rows.items()))


if __name__ == "__main__":
    main()
