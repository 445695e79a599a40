"""Speed of dp.solve against a straightforward vectorized DP of the same problem (paper Table 2: 592,077 ms).

The reference does no SOC-independent precompute and no pruning: at every stage it calls
``hev_model.step_physics`` on the full (SOC x gear x input) grid and minimises over it. Both run in this
process on the same cycle and grids; the benchmark asserts that they reach the same optimum (same cost-to-go
tables and boundary lines, same trajectory fuel) before it reports any time.

    python benchmarks/bench_dp.py --json            # {"seconds", "reference_seconds", "ratio", "peak_mb", ...}
    python benchmarks/bench_dp.py                   # the same as text, plus the scaling table
    python benchmarks/bench_dp.py --json --scaling  # JSON with the scaling table under "scaling"

seconds: dp.solve wall time (stage tables + pruning + backward + forward); peak_mb: tracemalloc peak of a
separate dp.solve run (numpy buffers included).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import cycles  # noqa: E402
import dp  # noqa: E402
import hev_model as hm  # noqa: E402

SCALING_SOC = (100, 200, 400, 800)
SCALING_CYCLES = ("whvc", "hd_udds", "chtc_lt", "whvc_full", "je05", "hhddt")


def reference_backward(args: dp.DPArgs, params: hm.HEVParams) -> tuple[dp.CostToGo, float]:
    """The same Bellman recursion as dp.backward, computed the plain way. Returns (J, seconds)."""
    p = params
    cycle = dp._prefix(cycles.load(args.cycle), args.n_steps)
    cur = hm.Cursor(cycle)
    t_e, clutch = dp.input_grid(p, args.te_step)
    grid = dp.soc_grid(p, args.n_soc)
    gear = np.arange(hm.N_GEARS)
    t0 = time.perf_counter()
    n, n_g = cur.n_steps, hm.N_GEARS
    ctg = dp.CostToGo(np.empty((n + 1, n_g, args.n_soc)), np.empty((n + 1, n_g)), np.empty((n + 1, n_g)),
                      np.empty((n + 1, n_g)), np.empty((n + 1, n_g)))
    for field, value in zip(ctg, dp.final_stage(p, grid, args.soc_final_bound)):
        field[n] = value
    for k in range(n - 1, -1, -1):
        nxt = ctg.at(k + 1)
        # (S, 6, U): SOC x new gear x input, the whole drivetrain again at every stage
        r = hm.step_physics(p, cur.v[k], cur.a[k], gear[None, :, None], clutch[None, None, :],
                            t_e[None, None, :], grid[:, None, None], cur.dt)
        ok = (r.cost == 0) & ~r.drive.viol_te
        ctg_next = dp.interp_cost_to_go(nxt, gear[None, :, None], r.soc_next, grid)
        value = np.where(ok, r.drive.fuel_rate * cur.dt + ctg_next, dp.BIG)
        q = value.min(axis=2).T  # (6, S): best input per new gear
        jk = dp._min_over_shift(q)
        ctg.j[k] = np.where(jk >= dp.INFEASIBLE, dp.BIG, jk)
        # boundary lines from every drivetrain-feasible input (no pruning)
        d = r.drive
        feas = ~(d.viol_omega | d.viol_tm | d.viol_te)[0]
        g_idx, u_idx = np.nonzero(feas)
        gears, starts = np.unique(g_idx, return_index=True)
        cand = dp.Candidates(g_idx, u_idx, d.fuel_rate[0][feas] * cur.dt, d.p_batt[0][feas], gears, starts)
        ctg.lo[k], ctg.hi[k], ctg.j_lo[k], ctg.j_hi[k] = dp._boundary_lines(p, cand, nxt, grid, cur.dt)
    return ctg, time.perf_counter() - t0


def reference_forward_fuel(ctg: dp.CostToGo, args: dp.DPArgs, params: hm.HEVParams) -> float:
    """Forward pass of the reference on the continuous SOC, also on the full grid of inputs."""
    p = params
    cycle = dp._prefix(cycles.load(args.cycle), args.n_steps)
    cur = hm.Cursor(cycle)
    t_e, clutch = dp.input_grid(p, args.te_step)
    grid = dp.soc_grid(p, args.n_soc)
    soc, g_prev, fuel = args.soc0, args.gear0, 0.0
    for k in range(cur.n_steps):
        gears = np.arange(max(g_prev - 1, 0), min(g_prev + 1, hm.N_GEARS - 1) + 1)
        r = hm.step_physics(p, cur.v[k], cur.a[k], gears[:, None], clutch[None, :], t_e[None, :],
                            np.asarray(soc), cur.dt)
        ok = (r.cost == 0) & ~r.drive.viol_te
        ctg_next = dp.interp_cost_to_go(ctg.at(k + 1), gears[:, None], r.soc_next, grid)
        value = np.where(ok, ctg_next + r.drive.fuel_rate * cur.dt, dp.BIG)
        gi, ui = np.unravel_index(np.argmin(value), value.shape)
        assert value[gi, ui] < dp.INFEASIBLE, f"reference forward pass stuck at step {k}"
        fuel += float(r.drive.fuel_rate[gi, ui]) * cur.dt
        soc, g_prev = float(r.soc_next[gi, ui]), int(gears[gi])
    return fuel


def time_solve(args: dp.DPArgs, params: hm.HEVParams) -> dict:
    """dp.solve split into its phases [s]."""
    cycle = dp._prefix(cycles.load(args.cycle), args.n_steps)
    t0 = time.perf_counter()
    tables = dp.stage_tables(params, cycle, args.te_step)
    t1 = time.perf_counter()
    cand = [dp.stage_candidates(tables, k) for k in range(tables.n_steps)]
    t2 = time.perf_counter()
    ctg = dp.backward(tables, args, params, cand)
    t3 = time.perf_counter()
    pol = dp.forward(tables, ctg, args, params, cand)
    t4 = time.perf_counter()
    fuel = float(np.sum(tables.fuel[np.arange(tables.n_steps), pol.gear, pol.u]))
    return {"tables_s": t1 - t0, "prune_s": t2 - t1, "backward_s": t3 - t2, "forward_s": t4 - t3,
            "seconds": t4 - t0, "fuel_kg": fuel, "ctg": ctg, "candidates_per_step": float(np.mean([len(c.gear) for c in cand]))}


def peak_mb(args: dp.DPArgs, params: hm.HEVParams) -> float:
    tracemalloc.start()
    dp.solve(args, params)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def scaling(params: hm.HEVParams, te_step: float) -> list[dict]:
    rows = []
    for n_soc in SCALING_SOC:
        r = time_solve(dp.DPArgs(cycle="whvc", n_soc=n_soc, te_step=te_step), params)
        rows.append({"cycle": "whvc", "steps": 900, "n_soc": n_soc, "seconds": round(r["seconds"], 3),
                     "fuel_kg": round(r["fuel_kg"], 5)})
    for name in SCALING_CYCLES:
        if name == "whvc":
            continue
        r = time_solve(dp.DPArgs(cycle=name, te_step=te_step), params)
        rows.append({"cycle": name, "steps": cycles.load(name).n_steps, "n_soc": 400,
                     "seconds": round(r["seconds"], 3), "fuel_kg": round(r["fuel_kg"], 5)})
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycle", default="whvc")
    parser.add_argument("--n-soc", type=int, default=400)
    parser.add_argument("--te-step", type=float, default=5.0)
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--scaling", action="store_true", help="with --json: add the scaling table")
    ns = parser.parse_args(argv)
    params = hm.HEVParams()
    args = dp.DPArgs(cycle=ns.cycle, n_soc=ns.n_soc, te_step=ns.te_step)

    fast = min((time_solve(args, params) for _ in range(3)), key=lambda r: r["seconds"])
    ctg_ref, ref_s = reference_backward(args, params)
    fuel_ref = reference_forward_fuel(ctg_ref, args, params)
    # same optimum: identical cost-to-go tables and boundary lines (feasibility included), same trajectory fuel
    j_diff = 0.0
    for name, got, want in zip(dp.CostToGo._fields, fast["ctg"], ctg_ref):
        is_j = name.startswith("j")
        bad_got = got >= dp.INFEASIBLE if is_j else ~np.isfinite(got)
        bad_want = want >= dp.INFEASIBLE if is_j else ~np.isfinite(want)
        assert np.array_equal(bad_got, bad_want), f"{name}: feasible sets differ"
        diff = float(np.max(np.abs(got[~bad_got] - want[~bad_got]), initial=0.0))
        assert diff < 1e-12, f"{name} differs by {diff}"
        j_diff = max(j_diff, diff)
    assert abs(fuel_ref - fast["fuel_kg"]) < 1e-12, f"fuel {fast['fuel_kg']} vs reference {fuel_ref}"
    out = {"seconds": round(fast["seconds"], 3), "reference_seconds": round(ref_s, 3),
           "ratio": round(ref_s / fast["seconds"], 1), "peak_mb": round(peak_mb(args, params), 1),
           "cycle": args.cycle, "n_soc": args.n_soc, "te_step_nm": args.te_step,
           "fuel_kg": round(fast["fuel_kg"], 6), "reference_fuel_kg": round(fuel_ref, 6),
           "max_abs_diff_vs_reference": j_diff,
           "phases_s": {k: round(fast[k], 3) for k in ("tables_s", "prune_s", "backward_s", "forward_s")},
           "candidates_per_step": round(fast["candidates_per_step"], 1),
           "paper_seconds": dp.PAPER_SOLVE_S}
    if ns.json:
        if ns.scaling:
            out["scaling"] = scaling(params, args.te_step)
        print(json.dumps(out))
        return
    print(json.dumps(out, indent=2))
    print("\nscaling (loss_on_regen default, te_step %.0f Nm)" % args.te_step)
    print(f"{'cycle':<12}{'steps':>7}{'n_soc':>7}{'seconds':>9}{'fuel [kg]':>11}")
    for r in scaling(params, args.te_step):
        print(f"{r['cycle']:<12}{r['steps']:>7}{r['n_soc']:>7}{r['seconds']:>9.3f}{r['fuel_kg']:>11.5f}")


if __name__ == "__main__":
    main()
