"""Speed of dp.solve against a straightforward vectorized DP of the same problem (paper Table 2: 592,077 ms).

The reference does no SOC-independent precompute and no pruning: at every stage it calls
``hev_model.step_physics`` on the full (SOC x gear x input) grid, interpolates J_{k+1} with its own code (dp.py's
earlier gather on the uniform grid plus a fix-up of the cells that hold a boundary line, not dp's ``np.interp``
on knots) and minimises over the grid. Both run in this process on the same cycle and grids, interleaved (fast,
reference, fast, ...) so that a change of machine load hits both; the benchmark asserts that they reach the same
optimum (same feasible sets, cost-to-go tables and boundary lines within 1e-12 kg, same trajectory fuel) before
it reports any time.

    python -m benchmarks.bench_dp --json            # {"seconds", "reference_seconds", "ratio", "peak_mb", ...}
    python -m benchmarks.bench_dp --json --cycle hhddt
    python -m benchmarks.bench_dp                   # the same as text, plus the scaling table

seconds, reference_seconds: medians over --repeats runs of wall time (cpu_seconds: of process CPU time, less
sensitive to other processes on a shared machine); ratio = reference_seconds / seconds. peak_mb: tracemalloc
peak of one more dp.solve (numpy registers its buffers with tracemalloc), i.e. the solve's own allocations;
maxrss_mb: resource.getrusage maxrss of the whole benchmark process (reference included).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time
import tracemalloc
from pathlib import Path


import numpy as np

import cycles
import dp
import hev_model as hm

SCALING_SOC = (100, 200, 400, 800)
SCALING_CYCLES = ("whvc", "hd_udds", "chtc_lt", "whvc_full", "je05", "hhddt")


def _ref_cell(x: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell index i (int32) and weight w in [0, 1] of x on the uniform grid; x is clamped to the grid."""
    n_soc = grid.shape[0]
    f = x - grid[0]
    f *= (n_soc - 1) / (grid[-1] - grid[0])  # fractional grid index
    np.clip(f, 0.0, n_soc - 1.0, out=f)
    idx = f.astype(np.int32)  # floor (f >= 0); int32 halves the index traffic
    f -= idx
    return idx, f


def reference_interp(nxt: dp.Stage, gear: np.ndarray, soc_next: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """J_{k+1}(soc_next, gear) by linear interpolation in SOC [kg]; dp.BIG where infeasible. dp.py's gather
    interpolation before it moved to ``np.interp`` on knots, kept verbatim: the reference costs what it did.

    nxt: J_{k+1}; gear: integer array broadcastable to soc_next. Between two feasible nodes: linear
    interpolation (J_i + w (J_{i+1} - J_i)). In a cell that holds a boundary line: linear interpolation
    between the boundary point (lo, j_lo) or (hi, j_hi) and the feasible node. Outside [lo, hi]: infeasible.
    Points outside [soc_min, soc_max] are masked by the caller (here they are clamped to the edge nodes).
    """
    n_soc = grid.shape[0]
    j_flat = nxt.j.reshape(-1)  # (6 S,) node (g, i) at g * S + i
    dj = np.diff(j_flat, append=j_flat[-1])  # J_{i+1} - J_i; at i = S - 1 only ever taken with w = 0
    idx, w = _ref_cell(soc_next, grid)
    offset = np.asarray(gear * n_soc, dtype=np.int32)
    idx += offset
    out = dj[idx]
    out *= w  # dp.BIG * 0 = 0 on a feasible node; dp.BIG * w >= 1e26 next to an infeasible one
    out += j_flat[idx]
    # the (at most two) cells per gear that a boundary line runs through: fix the points that fell infeasible
    cell_lo, cell_hi = _ref_boundary_cells(nxt, grid)
    in_cell = idx == cell_lo[gear] + offset
    in_cell |= idx == cell_hi[gear] + offset
    where = np.flatnonzero(in_cell)
    out_flat = out.reshape(-1)
    x = soc_next.reshape(-1)[where]
    g = np.broadcast_to(gear, soc_next.shape).reshape(-1)[where]
    fix = (out_flat[where] >= dp.INFEASIBLE) & (x >= nxt.lo[g]) & (x <= nxt.hi[g])
    if fix.any():
        out_flat[where[fix]] = _ref_interp_boundary_cell(nxt, g[fix], x[fix], grid)
    return out


def _ref_boundary_cells(nxt: dp.Stage, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per gear, the index of the grid cell holding lo and the one holding hi (-1 where there is none)."""
    n_soc = grid.shape[0]
    scale = (n_soc - 1) / (grid[-1] - grid[0])
    has = nxt.lo <= nxt.hi
    cell_lo = np.where(has, np.floor((np.where(has, nxt.lo, grid[0]) - grid[0]) * scale), -1)
    cell_hi = np.where(has, np.floor((np.where(has, nxt.hi, grid[0]) - grid[0]) * scale), -1)
    return (np.minimum(cell_lo, n_soc - 2).astype(np.int32), np.minimum(cell_hi, n_soc - 2).astype(np.int32))


def _ref_interp_boundary_cell(nxt: dp.Stage, gear: np.ndarray, x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Interpolation in cells crossed by a boundary line (1-D arrays gear, x) [kg]."""
    idx, _ = _ref_cell(x.copy(), grid)
    idx = np.minimum(idx, grid.shape[0] - 2)
    a, b = grid[idx], grid[idx + 1]
    j_a, j_b = nxt.j[gear, idx], nxt.j[gear, idx + 1]
    lo, hi = nxt.lo[gear], nxt.hi[gear]
    left_ok, right_ok = j_a < dp.INFEASIBLE, j_b < dp.INFEASIBLE
    x_l = np.where(left_ok, a, lo)
    v_l = np.where(left_ok, j_a, nxt.j_lo[gear])
    x_r = np.where(right_ok, b, hi)
    v_r = np.where(right_ok, j_b, nxt.j_hi[gear])
    # the boundary must lie inside this cell; an infeasible node inside (lo, hi) stays infeasible
    valid = (left_ok | (lo > a)) & (right_ok | (hi < b))
    span = x_r - x_l
    w = np.where(span > 0.0, (x - x_l) / np.where(span > 0.0, span, 1.0), 0.0)
    return np.where(valid, v_l + w * (v_r - v_l), dp.BIG)


def reference_backward(args: dp.DPArgs, params: hm.HEVParams) -> dp.CostToGo:
    """The same Bellman recursion as dp.backward, computed the plain way."""
    p = params
    cur = cycles.Cursor(dp._prefix(cycles.load(args.cycle), args.n_steps))
    t_e, clutch = dp.input_grid(p, args.te_step)
    grid = dp.soc_grid(p, args.n_soc)
    gear = np.arange(hm.N_GEARS)
    n, n_g = cur.n_steps, hm.N_GEARS
    ctg = dp.CostToGo(np.empty((n + 1, n_g, args.n_soc)), *(np.empty((n + 1, n_g)) for _ in range(4)))
    for field, value in zip(ctg, dp.final_stage(p, grid, args.soc_final_bound)):
        field[n] = value
    for k in range(n - 1, -1, -1):
        nxt = ctg.at(k + 1)
        # (S, 6, U): SOC x new gear x input, the whole drivetrain again at every stage
        r = hm.step_physics(p, cur.v[k], cur.a[k], gear[None, :, None], clutch[None, None, :],
                            t_e[None, None, :], grid[:, None, None], cur.dt)
        ok = (r.cost == 0) & ~r.drive.viol_te
        ctg_next = reference_interp(nxt, gear[None, :, None], r.soc_next, grid)
        value = np.where(ok, r.drive.fuel_rate * cur.dt + ctg_next, dp.BIG)
        jk = dp._min_over_shift(value.min(axis=2).T)  # best input per new gear, then the shift
        ctg.j[k] = np.where(jk >= dp.INFEASIBLE, dp.BIG, jk)
        # boundary lines from every drivetrain-feasible input (no pruning)
        d = r.drive
        feas = ~(d.viol_omega | d.viol_tm | d.viol_te)[0]
        g_idx, u_idx = np.nonzero(feas)
        gears, starts = np.unique(g_idx, return_index=True)
        cand = dp.Candidates(g_idx, u_idx, d.fuel_rate[0][feas] * cur.dt, d.p_batt[0][feas], gears, starts)
        ctg.lo[k], ctg.hi[k], ctg.j_lo[k], ctg.j_hi[k] = dp._stage(p, cand, nxt, grid, cur.dt)[1:]
    return ctg


def reference_forward_fuel(ctg: dp.CostToGo, args: dp.DPArgs, params: hm.HEVParams) -> float:
    """Forward pass of the reference on the continuous SOC, also on the full grid of inputs."""
    p = params
    cur = cycles.Cursor(dp._prefix(cycles.load(args.cycle), args.n_steps))
    t_e, clutch = dp.input_grid(p, args.te_step)
    grid = dp.soc_grid(p, args.n_soc)
    soc, g_prev, fuel = args.soc0, args.gear0, 0.0
    for k in range(cur.n_steps):
        gears = np.arange(max(g_prev - 1, 0), min(g_prev + 1, hm.N_GEARS - 1) + 1)
        r = hm.step_physics(p, cur.v[k], cur.a[k], gears[:, None], clutch[None, :], t_e[None, :],
                            np.asarray(soc), cur.dt)
        ok = (r.cost == 0) & ~r.drive.viol_te
        value = np.where(ok, reference_interp(ctg.at(k + 1), gears[:, None], r.soc_next, grid)
                         + r.drive.fuel_rate * cur.dt, dp.BIG)
        gi, ui = np.unravel_index(np.argmin(value), value.shape)
        assert value[gi, ui] < dp.INFEASIBLE, f"reference forward pass stuck at step {k}"
        fuel += float(r.drive.fuel_rate[gi, ui]) * cur.dt
        soc, g_prev = float(r.soc_next[gi, ui]), int(gears[gi])
    return fuel


def timed(fn, *a):
    """(result, wall seconds, CPU seconds) of fn(*a)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*a)
    return out, time.perf_counter() - w, time.process_time() - c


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
            "seconds": t4 - t0, "fuel_kg": fuel, "ctg": ctg,
            "candidates_per_step": float(np.mean([len(c.gear) for c in cand]))}


def peak_mb(args: dp.DPArgs, params: hm.HEVParams) -> float:
    tracemalloc.start()
    dp.solve(args, params)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def scaling(params: hm.HEVParams, te_step: float) -> list[dict]:
    rows = []
    for name, n_soc in [("whvc", n) for n in SCALING_SOC] + [(c, 400) for c in SCALING_CYCLES if c != "whvc"]:
        r = time_solve(dp.DPArgs(cycle=name, n_soc=n_soc, te_step=te_step), params)
        rows.append({"cycle": name, "steps": cycles.load(name).n_steps, "n_soc": n_soc,
                     "seconds": round(r["seconds"], 3), "fuel_kg": round(r["fuel_kg"], 5)})
    return rows


def compare(ctg: dp.CostToGo, ref: dp.CostToGo) -> float:
    """Assert the same feasible sets and values within 1e-12 kg; return the largest difference."""
    worst = 0.0
    for name, got, want in zip(dp.CostToGo._fields, ctg, ref):
        bad_got = got >= dp.INFEASIBLE if name.startswith("j") else ~np.isfinite(got)
        bad_want = want >= dp.INFEASIBLE if name.startswith("j") else ~np.isfinite(want)
        assert np.array_equal(bad_got, bad_want), f"{name}: feasible sets differ"
        diff = float(np.max(np.abs(got[~bad_got] - want[~bad_got]), initial=0.0))
        assert diff < 1e-12, f"{name} differs by {diff}"
        worst = max(worst, diff)
    return worst


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycle", default="whvc", help="a cycle name or a time_s,speed_kmh CSV (default: whvc)")
    parser.add_argument("--n-soc", type=int, default=400, help="SOC grid points of both solvers (default: 400)")
    parser.add_argument("--te-step", type=float, default=5.0, help="engine torque grid step [Nm] (default: 5.0)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each (median reported; default: 3)")
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--scaling", action="store_true", help="with --json: add the scaling table")
    ns = parser.parse_args(argv)
    if ns.repeats < 1:
        parser.error("--repeats must be >= 1")
    params = hm.HEVParams()
    args = dp.DPArgs(cycle=ns.cycle, n_soc=ns.n_soc, te_step=ns.te_step)
    load = os.getloadavg()[0]
    fast, ref = [], []
    for _ in range(ns.repeats):
        fast.append(timed(time_solve, args, params))
        ref.append(timed(reference_backward, args, params))
    fuel_ref = reference_forward_fuel(ref[0][0], args, params)
    first = fast[0][0]
    j_diff = compare(first["ctg"], ref[0][0])  # same optimum before any time is reported
    assert abs(fuel_ref - first["fuel_kg"]) < 1e-12, f"fuel {first['fuel_kg']} vs reference {fuel_ref}"
    med = statistics.median
    seconds, ref_s = med(r[0]["seconds"] for r in fast), med(r[1] for r in ref)
    out = {"seconds": round(seconds, 3), "reference_seconds": round(ref_s, 3), "ratio": round(ref_s / seconds, 2),
           "cpu_seconds": round(med(r[2] for r in fast), 3), "reference_cpu_seconds": round(med(r[2] for r in ref), 3),
           "cpu_ratio": round(med(r[2] for r in ref) / med(r[2] for r in fast), 2),
           "seconds_all": [round(r[0]["seconds"], 3) for r in fast], "repeats": ns.repeats,
           "peak_mb": round(peak_mb(args, params), 1), "peak_method": "tracemalloc peak of one dp.solve",
           "maxrss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           "load_average_1min": round(load, 2),
           "cycle": args.cycle, "n_soc": args.n_soc, "te_step_nm": args.te_step,
           "fuel_kg": round(first["fuel_kg"], 6), "reference_fuel_kg": round(fuel_ref, 6),
           "max_abs_diff_vs_reference": j_diff,
           "phases_s": {k: round(med(r[0][k] for r in fast), 3)
                        for k in ("tables_s", "prune_s", "backward_s", "forward_s")},
           "candidates_per_step": round(first["candidates_per_step"], 1), "paper_seconds": dp.PAPER_SOLVE_S}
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
