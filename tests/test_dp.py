"""Tests of dp.py: the DP against independent oracles on tiny problems, and its trajectory against the env.

Which comparisons are exact, and why:
- ``test_backward_equals_loop_oracle``: a plain-loop Bellman recursion (one scalar ``step_physics`` call per
  node, previous gear, shift and input; inf for infeasible; bisection for the boundary lines; its own
  interpolation code) has the same grid semantics as ``dp.backward``, so the cost-to-go on the nodes and the
  boundary lines must agree to rounding, infeasible nodes included. A narrow SOC window makes the bounds bind.
- ``test_dp_equals_exhaustive_search_loose_end``: exhaustive enumeration of every input sequence on the
  continuous SOC is the exact optimum of the discretised-input problem. The stage cost (fuel) does not depend
  on SOC, so where no SOC constraint binds the true cost-to-go is constant in SOC and linear interpolation of
  it is exact: DP must equal the enumeration.
- ``test_dp_never_below_exhaustive_search``: with a binding final-SOC constraint the true cost-to-go is a step
  function of SOC (finitely many inputs) that interpolation smears over a grid cell, so DP may lose a little,
  never gain: its trajectory is one of the enumerated feasible sequences (exhaustive <= DP).
"""
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pasac_lag_hev import cli
import cycles
import dp
from pasac_lag_hev import dp_results
import hev_env as he
import hev_model as hm

P = hm.HEVParams()


def _slice(first: int, n_steps: int) -> cycles.Cycle:
    """Intervals first .. first + n_steps - 1 of the 'tiny' cycle as a cycle of its own."""
    c = cycles.load("tiny")
    sl = slice(first, first + n_steps + 1)
    return cycles.Cycle("slice", c.time[: n_steps + 1], c.speed[sl], c.accel[sl])


# ------------------------------------------------------------------------------------------------------------
# oracles
# ------------------------------------------------------------------------------------------------------------

def _loop_oracle(p, cycle, te_step, n_soc, soc_final):
    """J_k on the grid nodes and the boundary lines (lo, hi, J(lo), J(hi)) by explicit loops: one scalar
    ``step_physics`` call per node, previous gear, shift and input; bisection for the boundary lines;
    inf = infeasible."""
    cur = cycles.Cursor(cycle)
    t_e, clutch = dp.input_grid(p, te_step)
    grid = np.linspace(p.soc_min, p.soc_max, n_soc)
    h = grid[1] - grid[0]
    n = cur.n_steps
    j = np.full((n + 1, 6, n_soc), math.inf)
    lo, hi = np.full((n + 1, 6), math.inf), np.full((n + 1, 6), -math.inf)
    j_lo, j_hi = np.full((n + 1, 6), math.inf), np.full((n + 1, 6), math.inf)
    j[n][:, grid >= soc_final] = 0.0
    lo[n], hi[n], j_lo[n], j_hi[n] = soc_final, p.soc_max, 0.0, 0.0

    def cost_to_go(k, g, x):  # J_k(x, g): linear between nodes, between boundary point and node at the edges
        if not lo[k, g] <= x <= hi[k, g]:
            return math.inf
        i = min(int(math.floor((x - grid[0]) / h)), n_soc - 2)
        a, b, ja, jb = grid[i], grid[i + 1], j[k, g, i], j[k, g, i + 1]
        if math.isinf(ja):
            if not lo[k, g] > a:
                return math.inf
            a, ja = lo[k, g], j_lo[k, g]
        if math.isinf(jb):
            if not hi[k, g] < b:
                return math.inf
            b, jb = hi[k, g], j_hi[k, g]
        return ja if b <= a else ja + (x - a) / (b - a) * (jb - ja)

    def step(k, g, u, soc):
        return hm.step_physics(p, cur.v[k], cur.a[k], np.array(g), np.array(clutch[u]), np.array(t_e[u]),
                               np.array(soc), cur.dt)

    def bellman(k, g_prev, soc):
        best = math.inf
        for g in {min(max(g_prev + s, 0), 5) for s in (-1, 0, 1)}:
            for u in range(len(t_e)):
                r = step(k, g, u, soc)
                if float(r.cost) == 0 and not bool(r.drive.viol_te):
                    best = min(best, float(r.drive.fuel_rate) * cur.dt + cost_to_go(k + 1, g, float(r.soc_next)))
        return best

    def invert(k, g, u, target, lowest):  # extreme SOC in [soc_min, soc_max] with SOC' >= / <= target
        def f(s):
            return float(step(k, g, u, s).soc_next) - target
        left, right = p.soc_min, p.soc_max
        if lowest:
            if f(left) >= 0:
                return left
            if f(right) < 0:
                return None
        else:
            if f(right) <= 0:
                return right
            if f(left) > 0:
                return None
        for _ in range(60):
            mid = 0.5 * (left + right)
            if f(mid) >= 0 if lowest else f(mid) > 0:
                right = mid
            else:
                left = mid
        return right if lowest else left

    for k in range(n - 1, -1, -1):
        for g_prev in range(6):
            for i, soc in enumerate(grid):
                j[k, g_prev, i] = bellman(k, g_prev, soc)
        lo_g, hi_g = np.full(6, math.inf), np.full(6, -math.inf)
        for g in range(6):
            if lo[k + 1, g] > hi[k + 1, g]:
                continue
            for u in range(len(t_e)):
                d = step(k, g, u, 0.6).drive
                if d.viol_omega or d.viol_tm or d.viol_te:
                    continue
                a = invert(k, g, u, lo[k + 1, g], True)
                b = invert(k, g, u, hi[k + 1, g], False)
                if a is None or b is None or a > b:
                    continue
                if step(k, g, u, a).cost_tm or step(k, g, u, b).cost_tm:  # over-power at an end
                    continue
                lo_g[g], hi_g[g] = min(lo_g[g], a), max(hi_g[g], b)
        for g_prev in range(6):
            near = [min(max(g_prev + s, 0), 5) for s in (-1, 0, 1)]
            lo[k, g_prev], hi[k, g_prev] = min(lo_g[near]), max(hi_g[near])
            if lo[k, g_prev] <= hi[k, g_prev]:
                j_lo[k, g_prev] = bellman(k, g_prev, lo[k, g_prev])
                j_hi[k, g_prev] = bellman(k, g_prev, hi[k, g_prev])
    return j, lo, hi, j_lo, j_hi


def _exhaustive(p, cycle, te_step, soc0, gear0, soc_final):
    """Minimum fuel over every input sequence (3 shifts x U inputs per step) on the continuous SOC."""
    cur = cycles.Cursor(cycle)
    t_e, clutch = dp.input_grid(p, te_step)
    n_u = len(t_e)
    soc, gear, fuel = np.array([soc0]), np.array([gear0]), np.zeros(1)
    for k in range(cur.n_steps):
        g = np.clip(gear[:, None, None] + np.array([-1, 0, 1])[None, :, None], 0, 5)
        g = np.broadcast_to(g, (len(soc), 3, n_u))
        u = np.broadcast_to(np.arange(n_u), g.shape)
        r = hm.step_physics(p, cur.v[k], cur.a[k], g, clutch[u], t_e[u], soc[:, None, None], cur.dt)
        ok = (r.cost == 0) & ~r.drive.viol_te
        fuel = (fuel[:, None, None] + r.drive.fuel_rate * cur.dt)[ok]
        soc, gear = r.soc_next[ok], g[ok]
    return float(np.min(np.where(soc >= soc_final, fuel, np.inf)))


# ------------------------------------------------------------------------------------------------------------
# DP against the oracles
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("first", [0, 17])
def test_backward_equals_loop_oracle(first):
    # a narrow SOC window so that the steps cross grid cells and the window and final bound bind:
    # first = 0 accelerates from rest (the final bound binds), first = 17 cruises and brakes (regeneration
    # runs into soc_max)
    p = hm.HEVParams(soc_min=0.595, soc_max=0.605)
    cycle = _slice(first, 5)
    args = dp.DPArgs(n_soc=11, te_step=100.0, soc0=0.6, soc_final_min=0.6)
    ctg = dp.backward(dp.stage_tables(p, cycle, args.te_step), args, p)
    ref = _loop_oracle(p, cycle, args.te_step, args.n_soc, args.soc_final_min)
    _assert_same(ctg, ref)
    finite = np.isfinite(ref[0][0])
    assert finite.any() and (~finite).any()  # both feasible and infeasible start states occur
    if first == 0:
        assert np.any(ref[1][:-1] > p.soc_min)  # the lower boundary line binds
    else:
        assert np.any(ref[2][:-1] < p.soc_max)  # the upper boundary line binds


def _assert_same(ctg, ref):
    """dp's cost-to-go equals the loop oracle's: same infeasible entries, values to rounding."""
    for name, got, want in zip(("j", "lo", "hi", "j_lo", "j_hi"), ctg, ref):
        if name.startswith("j"):
            got = np.where(got >= dp.INFEASIBLE, np.inf, got)
        assert np.array_equal(np.isinf(got), np.isinf(want)), name
        finite = np.isfinite(want)
        np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9, atol=1e-13, err_msg=name)


def test_battery_over_power_is_infeasible():
    # a 12-cell pack (about 35 kW at SOC 0.6) while accelerating: the motor-heavy inputs ask for more than the
    # pack can give (counted in I(T_m) by the env); the backward pass must match the oracle and the forward pass
    # must never pick such an input
    p = hm.HEVParams(maps=dict(P.maps, n_cells=12))
    cycle = _slice(3, 4)
    args = dp.DPArgs(n_soc=11, te_step=100.0, soc_final_min=0.4)
    tables = dp.stage_tables(p, cycle, args.te_step)
    _, _, over = hm.battery(p, dp.soc_grid(p, args.n_soc)[:, None, None, None], tables.p_batt[None], tables.dt)
    assert (over & tables.feasible[None]).any()  # over-power is on offer
    ctg = dp.backward(tables, args, p)
    _assert_same(ctg, _loop_oracle(p, cycle, args.te_step, args.n_soc, args.soc_final_min))
    pol = dp.forward(tables, ctg, args, p)
    cur, soc = cycles.Cursor(cycle), args.soc0
    for k in range(cycle.n_steps):
        r = hm.step_physics(p, cur.v[k], cur.a[k], pol.gear[k], tables.clutch[pol.u[k]], tables.t_e[pol.u[k]], soc)
        assert r.cost == 0 and r.soc_next == pol.soc[k + 1], k
        soc = r.soc_next


@pytest.mark.parametrize("n_cells", [None, 12])
def test_soc_next_nodes_equals_battery(n_cells):
    # Eq. (31) with the SOC-only factors hoisted (the backward pass's nodes) against hev_model.battery itself:
    # the same SOC' to a few ulps and the same over-power flags, on the shipped pack and on a 12-cell pack whose
    # maximum power (about 35 kW) the discharging inputs exceed
    p = P if n_cells is None else hm.HEVParams(maps=dict(P.maps, n_cells=n_cells))
    grid = dp.soc_grid(p, 57)
    p_batt = np.linspace(-120e3, 120e3, 41)[:, None]  # [W]
    got, over = dp.soc_next_nodes(dp.nodes_for(p, grid, 1.0), p_batt, np.empty((41, 57)))
    want, _, want_over = hm.battery(p, grid[None, :], p_batt, 1.0)
    assert np.max(np.abs(got - want) / np.spacing(want)) <= 4.0
    assert np.array_equal(want_over, np.zeros_like(want_over) if over is None else over)
    assert want_over.any() == (n_cells == 12)


def test_boundary_soc_extreme_inputs_equal_all_inputs(monkeypatch):
    # with no over-power on offer the boundary lines come from each gear's least and largest P_b only (at most
    # 2 x 2 x 6 inversions, no fall-back to all inputs, secant steps: at most 6 battery calls); they must equal
    # the inversion of every input, on real WHVC stages whose lines bind
    args = dp.DPArgs(n_steps=400)
    tables = dp.stage_tables(P, dp._prefix(cycles.load("whvc"), args.n_steps), args.te_step)
    cand = [dp.stage_candidates(tables, k) for k in range(args.n_steps)]
    ctg = dp.backward(tables, args, P, cand)
    p_safe = dp.nodes_for(P, dp.soc_grid(P, args.n_soc), tables.dt).p_safe
    bound = 0
    inverse, battery, sizes, calls = dp._inverse_soc, hm.battery, [], []
    monkeypatch.setattr(dp, "_inverse_soc", lambda p, p_b, *a: sizes.append(len(p_b)) or inverse(p, p_b, *a))
    monkeypatch.setattr(hm, "battery", lambda *a: calls.append(1) or battery(*a))
    for k in range(0, args.n_steps, 7):
        sizes.clear(), calls.clear()
        fast = dp._boundary_soc(P, cand[k], ctg.at(k + 1), tables.dt, p_safe)
        assert len(sizes) == 1 and sizes[0] <= 24 and len(calls) <= 6 + 1, (sizes, calls)
        full = dp._boundary_soc(P, cand[k], ctg.at(k + 1), tables.dt)
        np.testing.assert_allclose(fast, full, rtol=0.0, atol=1e-15)
        lo, hi = full
        bound += int(np.sum((lo > P.soc_min) & np.isfinite(lo)) + np.sum((hi < P.soc_max) & np.isfinite(hi)))
    assert bound > 0


def test_fast_boundary_path_on_a_map_where_fuel_does_not_fall_with_battery_power():
    # the fast path inverts only the first and last candidate of each gear's block, so the block must be sorted
    # by P_b, not by anything that happens to follow P_b: on the shipped maps fuel falls with P_b in every gear,
    # so an order by fuel would agree there. Here fuel is drawn at random over the feasible inputs (a map without
    # that property), and the fast lines must still equal the inversion of every input, on stages whose lines bind
    args = dp.DPArgs(n_steps=120)
    tables = dp.stage_tables(P, dp._prefix(cycles.load("whvc"), args.n_steps), args.te_step)
    rng = np.random.default_rng(0)
    tables = tables._replace(fuel=np.where(tables.feasible, rng.uniform(1e-4, 2e-3, tables.fuel.shape), tables.fuel))
    cand = [dp.stage_candidates(tables, k) for k in range(args.n_steps)]
    for c in cand:  # each gear's block strictly increasing in P_b: sorted, one (the cheapest) per (gear, P_b)
        assert np.all((np.diff(c.p_batt) > 0) | (np.diff(c.gear) != 0))
    ctg = dp.backward(tables, args, P, cand)
    p_safe = dp.nodes_for(P, dp.soc_grid(P, args.n_soc), tables.dt).p_safe
    bound = 0
    for k in range(0, args.n_steps - 1, 3):
        fast = dp._boundary_soc(P, cand[k], ctg.at(k + 1), tables.dt, p_safe)
        full = dp._boundary_soc(P, cand[k], ctg.at(k + 1), tables.dt)
        np.testing.assert_allclose(fast, full, rtol=0.0, atol=1e-15)
        bound += int(np.sum((full[0] > P.soc_min) & np.isfinite(full[0])))
    assert bound > 0


def test_boundary_lines_ignore_inputs_that_cannot_reach():
    # J_{k+1} feasible only on [0.600, 0.601]: an input discharging 0.008 per second cannot get there from
    # anywhere in the window [0.595, 0.605]; it must not widen [lo, hi], which come from the charging input alone
    p = hm.HEVParams(soc_min=0.595, soc_max=0.605)
    grid = dp.soc_grid(p, 11)
    j = np.where((grid >= 0.6) & (grid <= 0.601), 0.0, dp.BIG)[None, :].repeat(6, axis=0)
    nxt = dp.Stage(j, np.full(6, 0.6), np.full(6, 0.601), np.zeros(6), np.zeros(6))
    p_batt = np.array([80e3, -5e3])  # [W] discharging 0.008 SOC/s, charging
    cand = dp.Candidates(np.array([0, 0]), np.array([1, 2]), np.array([1e-3, 2e-3]), p_batt, np.array([0]),
                         np.array([0]))
    lo, hi, j_lo, j_hi = dp._stage(p, cand, nxt, grid, 1.0)[1:]  # the boundary lines and J there
    soc_lo, _, _ = hm.battery(p, lo[0], p_batt[1], 1.0)
    soc_hi, _, _ = hm.battery(p, hi[0], p_batt[1], 1.0)
    assert 0.6 <= soc_lo < 0.6 + 1e-12 and 0.601 - 1e-12 < soc_hi <= 0.601
    assert j_lo[0] == pytest.approx(2e-3) and j_hi[0] == pytest.approx(2e-3)
    assert lo[1] == lo[0] and np.isinf(lo[2]) and np.isinf(-hi[5])  # gear 0 is reachable from gear 1 only


@pytest.mark.parametrize("first, n_steps", [(0, 4), (8, 4), (18, 4)])
def test_dp_equals_exhaustive_search_loose_end(first, n_steps):
    cycle = _slice(first, n_steps)
    gear0 = int(hm.initial_gear(P, cycles.Cursor(cycle).v[:1])[0])  # moving starts need a higher gear
    args = dp.DPArgs(n_soc=50, te_step=100.0, gear0=gear0, soc_final_min=P.soc_min)
    best = _exhaustive(P, cycle, args.te_step, args.soc0, args.gear0, P.soc_min)
    tables = dp.stage_tables(P, cycle, args.te_step)
    pol = dp.forward(tables, dp.backward(tables, args, P), args, P)
    fuel = float(np.sum(tables.fuel[np.arange(n_steps), pol.gear, pol.u]))
    assert fuel == pytest.approx(best, rel=1e-12)


def test_dp_never_below_exhaustive_search():
    cycle = _slice(0, 4)
    for soc_final in (0.6, 0.5995):
        args = dp.DPArgs(n_soc=400, te_step=100.0, soc_final_min=soc_final)
        best = _exhaustive(P, cycle, args.te_step, args.soc0, args.gear0, soc_final)
        tables = dp.stage_tables(P, cycle, args.te_step)
        pol = dp.forward(tables, dp.backward(tables, args, P), args, P)
        fuel = float(np.sum(tables.fuel[np.arange(4), pol.gear, pol.u]))
        assert pol.soc[-1] >= soc_final
        assert best <= fuel + 1e-15
        assert fuel <= 1.2 * best  # a coarse torque grid makes big steps in J; still within one step's fuel


def test_dp_beats_random_feasible_sequences():
    # random policies that pick, at every step, uniformly among the inputs that are feasible at their SOC
    args = dp.DPArgs(cycle="tiny", charge_sustaining=True)
    res = dp.solve(args, P)
    tables = dp.stage_tables(P, "tiny", args.te_step)
    rng = np.random.default_rng(0)
    n_env = 300
    env = he.HEVVecEnv(n_env, he.EnvConfig(cycle="tiny", random_reset=False), P)
    env.reset(options={"soc0": args.soc0, "start": 0})
    fuel = np.zeros(n_env)
    viol = np.zeros(n_env, dtype=bool)
    for k in range(tables.n_steps):
        soc, gear = env.soc, env.gear
        new_gear = np.clip(gear[:, None] + np.array([-1, 0, 1]), 0, 5)  # (N, 3)
        pb = tables.p_batt[k][new_gear]  # (N, 3, U)
        soc_next, _, over = hm.battery(P, soc[:, None, None], pb, tables.dt)
        ok = tables.feasible[k][new_gear] & ~over & (soc_next >= P.soc_min) & (soc_next <= P.soc_max)
        ok = ok.reshape(n_env, -1)
        scores = np.where(ok, rng.random(ok.shape), -1.0)
        pick = np.argmax(scores, axis=1)
        s, u = np.divmod(pick, len(tables.t_e))
        omega_e = hm.engine_speed(P, tables.v[k], new_gear[np.arange(n_env), s], tables.clutch[u])
        action = hm.encode_action(P, s - 1, tables.clutch[u], tables.t_e[u] / hm.max_driving_torque(P, omega_e))
        _, _, cost, _, _, info = env.step(action)
        fuel += info["fuel_rate"] * tables.dt
        viol |= cost > 0
    keep = ~viol & (info["soc"] >= args.soc0)
    assert keep.sum() >= 50
    assert res.fuel_kg <= fuel[keep].min()
    assert res.soc_final >= args.soc0


# ------------------------------------------------------------------------------------------------------------
# trajectory, replay, results
# ------------------------------------------------------------------------------------------------------------

def test_replay_through_env_agrees():
    res = dp.solve(dp.DPArgs(cycle="whvc", n_steps=240), P)
    check = dp_results.replay(res, P)
    assert check["violations"] == 0
    assert check["fuel_kg"] == pytest.approx(res.fuel_kg, rel=5e-3)
    assert abs(check["fuel_kg"] - res.fuel_kg) < 1e-9  # same physics: far tighter than the 0.5 % asked
    assert check["max_soc_error"] < 1e-9
    assert res.soc_final >= dp.PAPER_SOC_FINAL
    assert res.value_kg == pytest.approx(res.fuel_kg, rel=1e-2)  # interpolated estimate vs trajectory


def test_paper_eq29_replay_and_trajectory_fields():
    p = hm.HEVParams(loss_on_regen=False)
    res = dp.solve(dp.DPArgs(cycle="tiny", n_soc=200), p)
    k = len(res.gear)
    assert res.soc.shape == (k + 1,) and res.soc[0] == 0.6
    assert set(np.unique(res.gear)) <= set(range(1, 7)) and set(np.unique(res.shift)) <= {-1, 0, 1}
    assert np.all(np.abs(np.diff(np.concatenate([[1], res.gear]))) <= 1)
    assert np.all(res.t_e[res.clutch == 0] == 0.0)
    assert res.fuel_kg == pytest.approx(float(np.sum(res.fuel_rate)), rel=1e-12)
    with pytest.raises(ValueError, match="loss_on_regen"):
        dp_results.replay(res, P)
    check = dp_results.replay(res, p)
    assert check["violations"] == 0 and abs(check["fuel_kg"] - res.fuel_kg) < 1e-9


def test_save_load_roundtrip(tmp_path):
    res = dp.solve(dp.DPArgs(cycle="tiny", n_soc=100, te_step=25.0), P)
    path = tmp_path / "dp_tiny.npz"
    dp_results.save(res, path)
    back = dp_results.load(path)
    for name in ("soc", "gear", "clutch", "shift", "t_e", "t_m", "t_b", "fuel_rate"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
    assert back.fuel_kg == res.fuel_kg and back.cycle == "tiny" and back.n_soc == 100 and back.te_step == 25.0
    assert back.args == res.args
    with pytest.raises(FileNotFoundError, match="no such DP result"):
        dp_results.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="missing arrays"):
        dp_results.load(tmp_path / "other.npz")


def test_shipped_results_replay_on_current_physics():
    # results/dp_whvc.npz must still be the optimum of today's hev_model: replaying it must give its fuel
    from pathlib import Path
    root = Path(dp.__file__).resolve().parent / "results"
    res = dp_results.load(root / "dp_whvc.npz")
    assert res.n_soc == 400 and res.te_step == 5.0 and len(res.gear) == 900
    check = dp_results.replay(res, hm.HEVParams(loss_on_regen=res.loss_on_regen))
    assert check["violations"] == 0 and abs(check["fuel_kg"] - res.fuel_kg) < 1e-9
    summary = json.loads((root / "dp_summary.json").read_text())
    assert summary["cycles"]["whvc"]["loss_on_regen"]["fuel_kg"] == pytest.approx(res.fuel_kg, abs=1e-6)


def test_stage_tables_layout():
    t = dp.stage_tables(P, "tiny", 5.0)
    c = cycles.load("tiny")
    assert t.fuel.shape == t.p_batt.shape == t.feasible.shape == (c.n_steps, 6, 117)
    assert t.clutch[0] == 0 and np.all(t.clutch[1:] == 1) and t.t_e[0] == 0.0 and t.t_e[-1] == 575.0
    np.testing.assert_allclose(np.diff(t.t_e[1:]), 5.0)
    k, g, u = 5, 1, 40
    d = hm.drivetrain(P, cycles.Cursor(c).v[k], c.accel[k], np.array(g), np.array(1), np.array(t.t_e[u]))
    assert t.fuel[k, g, u] == d.fuel_rate * c.dt and t.p_batt[k, g, u] == d.p_batt
    assert t.feasible[k, g, u] == (not (d.viol_omega or d.viol_tm or d.viol_te))
    assert not t.feasible.all() and t.feasible.any(axis=(1, 2)).all()


def test_initial_gear_matches_env():
    assert dp.DPArgs().gear0 == int(hm.initial_gear(P, np.asarray(0.0)))


@pytest.mark.parametrize("field, value, match", [
    ("n_soc", 1, "n_soc"), ("te_step", 0.0, "te_step"), ("te_step", float("nan"), "te_step"),
    ("soc0", 0.9, "soc0"), ("gear0", 6, "gear0"), ("soc_final_min", 0.3, "soc_final_min"),
    ("n_steps", 0, "n_steps"), ("n_steps", 10_000, "n_steps"),
])
def test_bad_arguments_raise(field, value, match):
    with pytest.raises(ValueError, match=match):
        dp.solve(dp.DPArgs(**{"cycle": "tiny", field: value}), P)


def test_unknown_cycle_raises():
    with pytest.raises(cycles.CycleError, match="unknown cycle"):
        dp.solve(dp.DPArgs(cycle="nope"), P)


def test_cycle_name_is_canonical():
    assert dp.solve(dp.DPArgs(cycle="TINY", n_soc=50, te_step=50.0, n_steps=3), P).cycle == "tiny"


def test_corrupt_result_file_names_it(tmp_path):
    res = dp.solve(dp.DPArgs(cycle="tiny", n_soc=50, te_step=50.0, n_steps=3), P)
    path = tmp_path / "dp_tiny.npz"
    dp_results.save(res, path)
    path.write_bytes(path.read_bytes()[:200])  # truncated
    with pytest.raises(ValueError, match="dp_tiny.npz: not a DP result"):
        dp_results.load(path)


def test_a_reference_is_the_whole_cycle_from_soc_0_6_with_its_own_trajectorys_fuel(tmp_path):
    # a prefix, another start SOC, another final-SOC bound, or a total edited away from its fuel rates has the
    # right shape and the wrong meaning: each is refused by name; the whole cycle passes, and a coarse grid is named
    coarse = {"cycle": "tiny", "n_soc": 41, "te_step": 25.0}
    whole = dp.solve(dp.DPArgs(**coarse), P)
    wrong = {"of the cycle's": dp.solve(dp.DPArgs(**coarse, n_steps=20), P),
             "soc0=0.75": dp.solve(dp.DPArgs(**coarse, soc0=0.75), P),
             "soc_final_min=0.5": dp.solve(dp.DPArgs(**coarse, soc_final_min=0.5), P),
             "differs from its trajectory": dataclasses.replace(whole, fuel_kg=whole.fuel_kg * 0.9)}
    dp_results.save(whole, tmp_path / "dp_tiny.npz")
    assert dp_results.load_dp("tiny", tmp_path).fuel_kg == whole.fuel_kg
    assert "grid n_soc 41, te_step 25" in dp_results.references(["tiny"], tmp_path)[1]["tiny"]
    for why, res in wrong.items():
        dp_results.save(res, tmp_path / "dp_tiny.npz")
        with pytest.raises(ValueError, match=why):
            dp_results.load_dp("tiny", tmp_path)


def test_tracks():
    assert dp_results.params_for("project").loss_on_regen and not dp_results.params_for("paper").loss_on_regen
    assert dp_results.results_dir("paper") == dp_results.results_dir("project") / "paper"
    assert dp_results.results_dir("project") == Path(dp.__file__).resolve().parent / "results"
    for fn in (dp_results.params_for, dp_results.results_dir):
        with pytest.raises(ValueError, match="track"):
            fn("Paper")


@pytest.mark.parametrize("track", ["paper", "project"])
def test_solve_paper_cycles_writes_the_tracks_physics(tmp_path, track):
    out = dp_results.solve_paper_cycles(tmp_path, dp.DPArgs(n_soc=50, te_step=50.0), track=track, names=("tiny",))
    res = dp_results.load(tmp_path / "dp_tiny.npz")
    assert res.loss_on_regen == (track == "project")
    saved = json.loads((tmp_path / "dp_summary.json").read_text())
    assert saved == out and saved["track"] == track
    row = saved["cycles"]["tiny"]
    assert row["paper_eq29"]["loss_on_regen"] is False and row["loss_on_regen"]["loss_on_regen"] is True
    key = "paper_eq29" if track == "paper" else "loss_on_regen"
    assert row[key]["fuel_kg"] == round(res.fuel_kg, 6) and row[key]["replay_violations"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dp_summary.json", "dp_tiny.npz"]  # no temp files left


def test_shipped_paper_track_results():
    root = dp_results.results_dir("paper")
    summary = json.loads((root / "dp_summary.json").read_text())
    assert summary["track"] == "paper" and set(summary["cycles"]) == set(cycles.PAPER_CYCLES)
    res = dp_results.load(root / "dp_whvc.npz")
    assert not res.loss_on_regen and res.n_soc == 400 and res.te_step == 5.0
    check = dp_results.replay(res, dp_results.params_for("paper"))
    assert check["violations"] == 0 and abs(check["fuel_kg"] - res.fuel_kg) < 1e-9
    assert summary["cycles"]["whvc"]["paper_eq29"]["fuel_kg"] == pytest.approx(res.fuel_kg, abs=1e-6)


# ------------------------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------------------------

TINY = ["--cycle", "tiny", "--n-soc", "50", "--te-step", "50", "--n-steps", "5", "--soc-final-min", "0.4"]


def _run(capsys, argv):
    """(exit status, stdout, stderr) of ``dp_results.main(argv)``."""
    code = 0
    try:
        dp_results.main(argv)
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_help_shows_every_field_docstring(capsys):
    code, out, _ = _run(capsys, ["--help"])
    text = " ".join(out.split())
    assert code == 0
    for name, doc in cli.field_docs(dp.DPArgs).items():
        assert cli.flag(name) in text and doc[:40] in text, name


@pytest.mark.parametrize("argv, match", [
    (["--te-step", "1000"], "te_step must be"), (["--n-soc", "1"], "n_soc must be"),
    (["--n-soc", "1.5"], "--n-soc"), (["--charge-sustaining", "maybe"], "--charge-sustaining"),
    (["--soc0", "nan"], "soc0 must be"), (["--cycle", "nope"], "unknown cycle"), (["--preset", "x"], "--preset"),
    (TINY[:-1] + ["0.8"], "no input keeps the problem feasible"),
])
def test_cli_user_errors_exit_2_with_one_line(capsys, argv, match):
    code, out, err = _run(capsys, argv)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and match in err


def test_cli_save_checked_before_the_solve(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(dp, "solve", lambda *a: pytest.fail("solved before checking --save"))
    (tmp_path / "old.npz").write_bytes(b"earlier result")
    for target, match in ((tmp_path, "is a folder"), (tmp_path / "no" / "x.npz", ": no folder"),
                          (tmp_path / "old.npz", "pass --force"), (tmp_path / "x.txt", "must end in .npz")):
        code, _, err = _run(capsys, TINY + ["--save", str(target)])
        assert code == 2 and match in err, target
    assert (tmp_path / "old.npz").read_bytes() == b"earlier result"


def test_cli_save_force_and_paper_preset(capsys, tmp_path):
    path = tmp_path / "dp_tiny.npz"
    code, out, _ = _run(capsys, TINY + ["--save", str(path), "--json"])
    assert code == 0 and json.loads(out)["loss_on_regen"] is True and dp_results.load(path).loss_on_regen
    code, _, err = _run(capsys, TINY + ["--save", str(path), "--preset", "paper"])
    assert code == 2 and "pass --force" in err and dp_results.load(path).loss_on_regen
    code, out, _ = _run(capsys, TINY + ["--save", str(path), "--force", "--json", "--preset", "paper"])
    assert code == 0 and json.loads(out)["loss_on_regen"] is False and not dp_results.load(path).loss_on_regen


def test_cli_paper_cycles_refuses_existing_files_before_solving(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(dp_results, "solve_paper_cycles", lambda *a: pytest.fail("solved before checking the folder"))
    (tmp_path / "dp_summary.json").write_text("{}")
    code, _, err = _run(capsys, ["--paper-cycles", str(tmp_path)])
    assert code == 2 and "dp_summary.json exists; pass --force" in err
    code, _, err = _run(capsys, ["--paper-cycles", str(tmp_path / "dp_summary.json")])
    assert code == 2 and "is a file, not a folder" in err


def test_infeasible_final_constraint_raises():
    # 0.8 cannot be reached from 0.6 in 5 s: the forward pass must say so, not return a violating trajectory
    with pytest.raises(RuntimeError, match="no input keeps the problem feasible"):
        dp.solve(dp.DPArgs(cycle="tiny", n_steps=5, soc_final_min=0.8), P)


def test_a_demand_beyond_the_truck_names_its_step(tmp_path):
    """A car-like trace (16 km/h more every second up to 96 km/h) asks more than engine and motor can give: DP
    refuses in one line naming the step, its speed and acceleration, never a raw IndexError."""
    v = [0, 16, 32, 48, 64, 80, 96, 96, 80, 64, 48, 32, 16, 0]
    path = tmp_path / "hard.csv"
    path.write_text("time_s,speed_kmh\n" + "".join(f"{t},{x}\n" for t, x in enumerate(v)))
    with pytest.raises(dp.InfeasibleError, match=r"step 2 \(t = 2 s, 40.0 km/h, \+4.44 m/s\^2\): no gear, clutch"):
        dp.solve(dp.DPArgs(cycle=str(path)))
