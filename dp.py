"""Dynamic-programming optimum of the energy management problem (paper Sec. 5.1, Eqs. 32-33).

Paper map
---------
Sec. 5.1      DP benchmark: SOC grid of 400 points on [0.4, 0.8], inputs T_e (5 Nm grid), shift zeta, clutch rho
Eq. (32)      objective: total fuel sum_k m_f dot * dt                  -> stage cost ``StageTables.fuel``
Eq. (33)      constraints on omega, T_e, T_m (incl. battery power), SOC -> ``StageTables.feasible`` + ``_values``
Eq. (31)      SOC dynamics                                              -> ``hev_model.battery`` on the SOC grid
Table 2       DP run time 592,077 ms (MATLAB DPM toolbox of Sundstrom et al.) -> ``DPResult.solve_s``
Table 3/4     DP fuel 0.6678 (WHVC, SOC 0.6 -> 0.5858), 1.2408, 1.9460, 1.7387, 4.9813 kg -> ``PAPER_FUEL_KG``

Symbols (paper -> code, unit)
-----------------------------
SOC -> soc [-]; i_g -> gear (index 0..5 inside, 1..6 in ``DPResult.gear`` like the env's info); zeta -> shift
{-1, 0, +1}; rho -> clutch {0, 1}; T_e,d -> t_e [Nm]; m_f dot -> fuel_rate [kg/s]; J_k -> cost_to_go [kg];
N -> n_steps (control intervals); dt -> dt [s].

How the recursion, its state and the boundary lines work, and where the time goes: docs/dp.md.

Its result files, the two tracks' folders, ``replay`` and the command line (``python dp.py ...``) are in
``pasac_lag_hev/dp_results.py``.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

import cycles as cycles_mod
import hev_model as hm

#: DP fuel of the paper [kg] (Table 3: WHVC, Table 4: the generalization cycles).
PAPER_FUEL_KG = {"whvc": 0.6678, "hd_udds": 1.2408, "chtc_lt": 1.9460, "je05": 1.7387, "hhddt": 4.9813}
#: Final SOC of the paper's DP on WHVC (Table 3, SOC_0 = 0.6).
PAPER_SOC_FINAL = 0.5858
#: DP run time of the paper [s] (Table 2: 592,077 ms, MATLAB DPM).
PAPER_SOLVE_S = 592.077
#: Our limit on the SOC grid: J is stored as (steps + 1) x 6 x n_soc float64 (HHDDT at 10,000: 0.9 GB).
MAX_N_SOC = 10_000
MIN_TE_STEP = 0.5  # [Nm] our choice: 1151 inputs a stage; the tables grow as 1 / te_step (5 Nm: 117)
#: Steps per ``hev_model.drivetrain`` call in ``stage_tables``: bounds its temporaries (our choice).
STEP_BLOCK = 64
#: Our choice: no P_b up to this fraction of the least E^2 / (4 R_b) on the nodes and on this many points of the
#: SOC window can ask for over-power (the fast paths of ``soc_next_nodes`` and ``_boundary_soc``).
OVER_POWER_MARGIN, OVER_POWER_POINTS = 0.99, 1001

# Our choice: "+inf" is a large finite number, so that linear interpolation with weight exactly 0 on an
# infeasible node stays exact (0 * BIG = 0, where 0 * inf would be NaN) and any positive weight still gives a
# value above INFEASIBLE (BIG / cell width * (>= 1e-17 of SOC) >= 1e26).
BIG = 1e40  # [kg]
INFEASIBLE = 1e20  # [kg] values at or above this are infeasible


class InfeasibleError(RuntimeError, ValueError):
    """No input sequence meets the constraints (e.g. a final-SOC bound out of reach): a user error."""


@dataclass
class DPArgs:
    """Settings of the DP solve."""

    cycle: str = "whvc"
    """Driving cycle: a name of ``cycles.CYCLES`` (any case) or a CSV path; Sec. 5.1 solves the WHVC urban part."""
    n_soc: int = 400
    """Number of SOC grid points on [soc_min, soc_max], 2..10000 (Sec. 5.1: 400 on [0.4, 0.8])."""
    te_step: float = 5.0
    """Engine-torque grid step [Nm], in (0, 575]: up to the largest driving torque of the map (Sec. 5.1: 5 Nm)."""
    soc0: float = hm.HEVParams.soc0
    """Initial SOC [-] in [soc_min, soc_max] (Table 3 caption: SOC_0 = 0.6)."""
    gear0: int = 0
    """Initial gear index 0..5; 0 is what ``HEVEnv.reset`` puts at standstill (``hev_model.initial_gear``)."""
    soc_final_min: float = PAPER_SOC_FINAL
    """Final-SOC constraint SOC_N >= soc_final_min [-] in [soc_min, soc_max]; default the final SOC of the paper's
    DP (Table 3). Our choice: an inequality, exact on the continuous final SOC (it is the last boundary line),
    not an equality band; soc_final_min = soc_min leaves the end free."""
    charge_sustaining: bool = False
    """Our choice (option): if True the final constraint is SOC_N >= soc0 instead of soc_final_min."""
    n_steps: int | None = None
    """Solve only the first n_steps (>= 1) intervals of the cycle (tests, scaling); None = the whole cycle."""

    @property
    def soc_final_bound(self) -> float:
        """The final-SOC lower bound actually imposed [-]."""
        return self.soc0 if self.charge_sustaining else self.soc_final_min


def _te_top(params: hm.HEVParams) -> float:
    """The largest engine driving torque T_e,max - T_e,i anywhere on the map [Nm] (575 Nm)."""
    return float(np.max(hm.max_driving_torque(params, params.maps["te_max_w"])))


def check_args(args: DPArgs, params: hm.HEVParams) -> None:
    """Raise ValueError naming the first bad field of ``args`` and its valid range."""
    def num(x, lo, hi, kind=(int, float, np.number)):
        return isinstance(x, kind) and not isinstance(x, (bool, np.bool_)) and lo <= x <= hi

    window, te_top, i = f"[soc_min, soc_max] = [{params.soc_min}, {params.soc_max}]", _te_top(params), (int, np.integer)
    for name, ok, valid in (
            ("cycle", isinstance(args.cycle, str) and args.cycle != "", "a cycle name or CSV path"),
            ("n_soc", num(args.n_soc, 2, MAX_N_SOC, i), f"an integer in 2..{MAX_N_SOC}"),
            ("te_step", num(args.te_step, MIN_TE_STEP, te_top),
             f"a number of Nm in [{MIN_TE_STEP:g}, {te_top:g}] (above it the grid holds T_e = 0 only; below, the "
             "stage tables outgrow this machine's memory)"),
            ("soc0", num(args.soc0, params.soc_min, params.soc_max), f"within {window}"),
            ("gear0", num(args.gear0, 0, hm.N_GEARS - 1, i), f"a gear index 0..{hm.N_GEARS - 1}"),
            ("soc_final_min", num(args.soc_final_min, params.soc_min, params.soc_max), f"within {window}"),
            ("charge_sustaining", isinstance(args.charge_sustaining, (bool, np.bool_)), "True or False"),
            ("n_steps", args.n_steps is None or num(args.n_steps, 1, np.inf, i), "None or an integer >= 1")):
        if not ok:
            raise ValueError(f"{name} must be {valid}, got {getattr(args, name)!r}")


# --- SOC-independent part: computed once per (step, gear, input) --------------------------------------------

class StageTables(NamedTuple):
    """Everything of a stage that does not depend on SOC, on the grid (step k, new gear g, input u of
    ``input_grid``)."""

    fuel: np.ndarray  # (K, 6, U) [kg] fuel of the interval, fuel_rate * dt
    p_batt: np.ndarray  # (K, 6, U) [W] battery terminal power, > 0 discharging
    feasible: np.ndarray  # (K, 6, U) bool: not viol_omega, viol_tm, viol_te
    t_e: np.ndarray  # (U,) [Nm] engine driving torque of input u
    clutch: np.ndarray  # (U,) {0, 1} clutch of input u
    v: np.ndarray  # (K,) [m/s] interval-mean speed (cycles.Cursor)
    a: np.ndarray  # (K,) [m/s^2]
    dt: float  # [s]
    te_step: float  # [Nm]
    cycle: str

    @property
    def n_steps(self) -> int:
        return self.fuel.shape[0]


def _prefix(cycle: cycles_mod.Cycle, n_steps: int | None) -> cycles_mod.Cycle:
    """The first n_steps intervals of a cycle (all of it for None)."""
    if n_steps is not None and n_steps > cycle.n_steps:
        raise ValueError(f"n_steps = {n_steps} exceeds the {cycle.n_steps} intervals of cycle {cycle.name!r}")
    n = None if n_steps is None else n_steps + 1
    return cycles_mod.Cycle(cycle.name, cycle.time[:n], cycle.speed[:n], cycle.accel[:n])


def input_grid(params: hm.HEVParams, te_step: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """The discrete inputs (t_e [Nm], clutch) of Sec. 5.1: u = 0 clutch open, u >= 1 engaged with
    t_e = (u - 1) * te_step from 0 up to the largest T_e,max - T_e,i of the map (575 Nm: U = 117 at 5 Nm)."""
    if not (np.isfinite(te_step) and te_step > 0):
        raise ValueError(f"te_step must be a positive number of Nm, got {te_step!r}")
    n_torque = int(np.floor(_te_top(params) / te_step + 1e-9)) + 1
    t_e = np.concatenate([[0.0], te_step * np.arange(n_torque)])  # (U,) [Nm]
    clutch = np.concatenate([[0], np.ones(n_torque, dtype=np.intp)])  # (U,)
    return t_e, clutch


def stage_tables(params: hm.HEVParams, cycle: cycles_mod.Cycle | str, te_step: float = 5.0) -> StageTables:
    """``hev_model.drivetrain`` on broadcast arrays (K, 6, U), ``STEP_BLOCK`` steps at a time: fuel, battery power,
    feasibility (grid torques above T_e,max(omega_e) are viol_te). ``cycle``: a ``cycles.Cycle`` or anything
    ``cycles.load`` takes; intervals as ``cycles.Cursor`` defines them, K = cycle.n_steps."""
    cycle = cycles_mod.load(str(cycle)) if isinstance(cycle, (str, Path)) else cycle
    cursor = cycles_mod.Cursor(cycle)
    t_e, clutch = input_grid(params, te_step)
    parts = []
    for k in range(0, cursor.n_steps, STEP_BLOCK):
        d = hm.drivetrain(params, cursor.v[k:k + STEP_BLOCK, None, None], cursor.a[k:k + STEP_BLOCK, None, None],
                          np.arange(hm.N_GEARS)[None, :, None], clutch[None, None, :], t_e[None, None, :])
        parts.append((d.fuel_rate * cursor.dt, d.p_batt, ~(d.viol_omega | d.viol_tm | d.viol_te)))
    fuel, p_batt, feasible = (np.concatenate(x) for x in zip(*parts))
    return StageTables(fuel=fuel, p_batt=p_batt, feasible=feasible, t_e=t_e, clutch=clutch, v=cursor.v, a=cursor.a,
                       dt=cursor.dt, te_step=float(te_step), cycle=cycle.name)


class Candidates(NamedTuple):
    """The inputs of one stage that survive pruning, sorted by gear (flattened over gear x input)."""

    gear: np.ndarray  # (P,) new gear index
    u: np.ndarray  # (P,) input index
    fuel: np.ndarray  # (P,) [kg]
    p_batt: np.ndarray  # (P,) [W]
    gears: np.ndarray  # (G,) gears that have at least one candidate
    starts: np.ndarray  # (G,) first row of each gear's block


def stage_candidates(tables: StageTables, k: int) -> Candidates:
    """Feasible inputs of stage k; of equal (gear, P_b) only the cheapest is kept (same SOC', more fuel).
    ``InfeasibleError`` naming the step where no input meets the limits (a demand beyond the truck: the environment
    would drive it with violations counted, DP has no optimum to offer)."""
    g, u = np.nonzero(tables.feasible[k])
    if g.size == 0:
        raise InfeasibleError(f"cycle {tables.cycle}: step {k} (t = {k * tables.dt:g} s, {tables.v[k] * 3.6:.1f} km/h, "
                              f"{tables.a[k]:+.2f} m/s^2): no gear, clutch and torque meets the limits (engine and "
                              "motor torque, engine speed); the demand is beyond the truck, so DP has no optimum")
    fuel, p_batt = tables.fuel[k, g, u], tables.p_batt[k, g, u]
    order = np.lexsort((fuel, p_batt, g))  # by gear, then P_b, then fuel (stable: then lowest u)
    g, u, fuel, p_batt = g[order], u[order], fuel[order], p_batt[order]
    first = np.concatenate(([True], (g[1:] != g[:-1]) | (p_batt[1:] != p_batt[:-1])))
    g, u, fuel, p_batt = g[first], u[first], fuel[first], p_batt[first]
    gears, starts = np.unique(g, return_index=True)
    return Candidates(g, u, fuel, p_batt, gears, starts)


# --- SOC-dependent part: Bellman recursion on the SOC grid --------------------------------------------------

def soc_grid(params: hm.HEVParams, n_soc: int) -> np.ndarray:
    """The SOC grid [-]: n_soc points spanning exactly [soc_min, soc_max] (Sec. 5.1)."""
    return np.linspace(params.soc_min, params.soc_max, n_soc)


class Stage(NamedTuple):
    """The cost-to-go J_k at one step: values on the grid nodes plus the exact boundary lines (the method of the
    DPM toolbox the paper used): [lo, hi] is the exact set of SOC from which a feasible continuation exists, per
    previous gear, and j_lo, j_hi are J there."""

    j: np.ndarray  # (6, S) [kg] at the grid nodes, BIG where infeasible
    lo: np.ndarray  # (6,) [-] lowest feasible SOC (+inf if none)
    hi: np.ndarray  # (6,) [-] highest feasible SOC (-inf if none)
    j_lo: np.ndarray  # (6,) [kg] J at lo (BIG if none)
    j_hi: np.ndarray  # (6,) [kg] J at hi (BIG if none)


class CostToGo(Stage):
    """J_k for k = 0..K stacked: the ``Stage`` fields with a leading step axis (j: (K + 1, 6, S), others (K + 1, 6))."""

    def at(self, k: int) -> Stage:
        return Stage(*(x[k] for x in self))


def final_stage(params: hm.HEVParams, grid: np.ndarray, soc_final: float) -> Stage:
    """J_N: 0 for SOC_N in [soc_final, soc_max], infeasible below (the final-SOC constraint)."""
    n_g = hm.N_GEARS
    j = np.repeat(np.where(grid >= soc_final, 0.0, BIG)[None, :], n_g, axis=0)
    return Stage(j, np.full(n_g, soc_final), np.full(n_g, params.soc_max), np.zeros(n_g), np.zeros(n_g))


def _min_over_shift(q: np.ndarray, fill: float = BIG) -> np.ndarray:
    """J_k(., g_prev) = min over g in {g_prev - 1, g_prev, g_prev + 1} of Q_k(., g); q: (6, ...) -> (6, ...)."""
    padded = np.full((q.shape[0] + 2,) + q.shape[1:], fill)
    padded[1:-1] = q
    return np.minimum(np.minimum(padded[:-2], padded[1:-1]), padded[2:])


def _knots(nxt: Stage, g: int, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """J_{k+1}(., g) as the knots (SOC, J) of a piecewise-linear function, (lo, j_lo), the nodes strictly inside
    (lo, hi) (BIG where infeasible), (hi, j_hi), for ``np.interp`` with BIG outside; None if none is feasible."""
    lo, hi = nxt.lo[g], nxt.hi[g]
    if not lo <= hi:
        return None
    if lo == hi:
        return np.array([lo]), np.array([nxt.j_lo[g]])
    i0, i1 = int(np.searchsorted(grid, lo, side="right")), int(np.searchsorted(grid, hi, side="left"))
    return np.concatenate(([lo], grid[i0:i1], [hi])), np.concatenate(([nxt.j_lo[g]], nxt.j[g, i0:i1], [nxt.j_hi[g]]))


def interp_cost_to_go(nxt: Stage, gear: np.ndarray, soc_next: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """J_{k+1}(soc_next, gear) [kg] on the ``_knots`` of each gear (gear: integers broadcastable to soc_next); BIG
    where infeasible, i.e. outside [lo, hi] of the gear."""
    soc_next = np.asarray(soc_next, dtype=float)
    gear = np.broadcast_to(gear, soc_next.shape)
    out = np.full(soc_next.shape, BIG)
    for g in np.unique(gear):
        knots = _knots(nxt, int(g), grid)
        if knots is not None:
            at = gear == g
            out[at] = np.interp(soc_next[at], *knots, left=BIG, right=BIG)
    return out


class Nodes(NamedTuple):
    """Eq. (31) on the grid nodes, SOC' = base + gain sqrt(P_max - P_b) (``hev_model.battery_factors``), its SOC-only
    factors computed once per solve."""

    p_max: np.ndarray  # (S,) [W] E^2 / (4 R_b), the pack's maximum power: P_b above it is over-power
    gain: np.ndarray  # (S,) [1/sqrt(W)]
    base: np.ndarray  # (S,) [-]
    p_safe: float  # [W] no P_b up to it can be over-power anywhere in the window (``OVER_POWER_MARGIN``)


def nodes_for(params: hm.HEVParams, grid: np.ndarray, dt: float) -> Nodes:
    """``Nodes`` of the SOC grid for intervals of dt [s]."""
    p_max, gain, base = hm.battery_factors(params, grid, dt)
    window = np.linspace(params.soc_min, params.soc_max, OVER_POWER_POINTS)
    p_window = hm.battery_factors(params, window, dt)[0]
    return Nodes(p_max, gain, base, OVER_POWER_MARGIN * min(float(np.min(p_max)), float(np.min(p_window))))


def soc_next_nodes(nodes: Nodes, p_batt: np.ndarray, out: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """SOC' [-] of Eq. (31) for P_b (n, 1) [W] x the grid nodes into out (n, S) in four passes (equal to
    ``hev_model.battery`` to a few ulps, tested), and the over-power mask (None when no P_b can be over-power)."""
    np.subtract(nodes.p_max, p_batt, out=out)  # [W] < 0: over-power
    over = (out < 0.0) if p_batt.max(initial=-np.inf) > nodes.p_safe else None
    if over is not None:
        np.maximum(out, 0.0, out=out)  # the current is held at E / (2 R_b), as in hev_model.battery
    np.sqrt(out, out=out)
    out *= nodes.gain
    out += nodes.base
    return out, over


def _values(c: Candidates, rows: slice, knots: tuple, soc_next: np.ndarray, over: np.ndarray | None) -> np.ndarray:
    """fuel + J_{k+1}(SOC', g) [kg] for the candidates ``rows`` of one new gear, given their SOC' and over-power
    flags (rows x M); BIG where infeasible. Eq. (33) on the exact SOC': I(SOC) because lo, hi of every stage lie
    in [soc_min, soc_max] (``_knots``), and the battery over-power that the env counts in I(T_m)."""
    value = np.interp(soc_next, *knots, left=BIG, right=BIG)
    value += c.fuel[rows, None]
    if over is not None and over.any():
        np.putmask(value, over, BIG)
    return value


def _inverse_soc(params: hm.HEVParams, p_batt: np.ndarray, target: np.ndarray, dt: float,
                 side: np.ndarray) -> np.ndarray:
    """SOC s with SOC'(s, P_b) = target (Eq. 31 inverted: one step s += target - SOC'(s), which alone contracts by
    |1 - dSOC'/dSOC|, 1e-3 for the shipped pack, then secant steps: SOC' is smooth in SOC, two or three steps in
    all), to a residual of a few ulps, then moved by ulps to the safe side: SOC'(s) >= target where side = +1,
    SOC'(s) <= target where side = -1."""
    s, s_prev, resid_prev = target.copy(), None, None
    for _ in range(60):
        resid = target - hm.battery(params, s, p_batt, dt)[0]
        if np.max(np.abs(resid), initial=0.0) <= 4.0 * np.spacing(1.0):
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = 1.0 if s_prev is None else (resid_prev - resid) / (s - s_prev)  # dSOC'/dSOC
        s_prev, resid_prev = s, resid
        s = s + resid / np.where(slope > 0.5, slope, 1.0)  # a plain step where the secant is undefined
    for i in range(40):
        soc_next = hm.battery(params, s, p_batt, dt)[0]
        bad = (soc_next - target) * side < 0.0
        if not bad.any():
            return s
        step = np.abs(target - soc_next) + np.spacing(s) * 2.0**i  # Newton step plus a growing ulp margin
        s = np.where(bad, s + side * step, s)
    raise RuntimeError("DP boundary line: SOC inversion did not reach the safe side")


def _boundary_soc(params: hm.HEVParams, c: Candidates, nxt: Stage, dt: float, p_safe: float = -np.inf
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of stage k per previous gear [-]. Each input keeps the state feasible for SOC in [a, b] with
    SOC'(a) = lo_{k+1}, SOC'(b) = hi_{k+1} (SOC' increases with SOC); lo_k = min a and hi_k = max b over the inputs
    of the reachable gears. A gap in the union of the [a, b] would show as an infeasible node inside (lo, hi):
    ``interior_holes`` counts them. With no P_b above p_safe [W] (no over-power anywhere) a and b grow with P_b,
    so only the least and the largest P_b of each gear are inverted (all inputs again if one of them fails a check
    after its inversion, e.g. cannot reach [lo_{k+1}, hi_{k+1}] from within the window)."""
    p, n_g = params, hm.N_GEARS
    lo_next, hi_next = nxt.lo[c.gear], nxt.hi[c.gear]
    ok, sel = lo_next <= hi_next, slice(None)
    if len(c.gear) and c.p_batt.max() <= p_safe:
        sel = np.flatnonzero(ok)
        new = np.diff(c.gear[sel]) != 0
        sel = sel[np.concatenate(([True], new)) | np.concatenate((new, [True]))] if len(sel) else sel  # 1st, last
    g, p_b, lo_next, hi_next, ok = c.gear[sel], c.p_batt[sel], lo_next[sel], hi_next[sel], ok[sel]
    n_c = len(g)
    target = np.concatenate([np.where(ok, lo_next, p.soc_min), np.where(ok, hi_next, p.soc_max)])
    p_b = np.concatenate([p_b, p_b])
    ends = np.clip(_inverse_soc(p, p_b, target, dt, np.repeat([1.0, -1.0], n_c)), p.soc_min, p.soc_max)
    soc_next, _, over = hm.battery(p, ends, p_b, dt)
    a, b = ends[:n_c], ends[n_c:]
    # a clipped end must still reach the target interval, and neither end may ask for over-power
    good = ok & (a <= b) & (soc_next[:n_c] >= lo_next) & (soc_next[n_c:] <= hi_next) & ~over[:n_c] & ~over[n_c:]
    if isinstance(sel, np.ndarray) and not good.all():
        return _boundary_soc(params, c, nxt, dt)
    lo_g, hi_g = np.full(n_g, np.inf), np.full(n_g, np.inf)
    np.minimum.at(lo_g, g, np.where(good, a, np.inf))
    np.minimum.at(hi_g, g, np.where(good, -b, np.inf))
    return _min_over_shift(lo_g, np.inf), -_min_over_shift(hi_g, np.inf)  # over the reachable gears


def _stage(params: hm.HEVParams, c: Candidates, nxt: Stage, grid: np.ndarray, dt: float,
           nodes: Nodes | None = None, out: np.ndarray | None = None) -> Stage:
    """The Bellman step J_{k+1} -> J_k: Q_k per new gear on the grid nodes (SOC' by ``soc_next_nodes``) and at the
    boundary points of stage k (SOC' by ``hev_model.battery`` itself: the value ``_inverse_soc`` made safe), then
    the 3-way min over the shift. nodes, out: ``nodes_for(params, grid, dt)`` and a flat buffer of >= P S."""
    n_g, n_soc, n_c = hm.N_GEARS, len(grid), len(c.gear)
    nodes = nodes_for(params, grid, dt) if nodes is None else nodes
    out = np.empty(n_c * n_soc) if out is None else out
    lo, hi = _boundary_soc(params, c, nxt, dt, nodes.p_safe)
    points = np.concatenate([lo, hi])
    at_points = hm.battery(params, np.where(np.isfinite(points), points, params.soc_min), c.p_batt[:, None], dt)
    at_nodes = soc_next_nodes(nodes, c.p_batt[:, None], out[:n_c * n_soc].reshape(n_c, n_soc))
    q = np.full((n_g, n_soc + len(points)), BIG)
    ends = np.append(c.starts, len(c.gear)).tolist()
    for g, a, b in zip(c.gears.tolist(), ends[:-1], ends[1:]):  # each new gear and its candidate rows a:b
        rows, knots = slice(a, b), _knots(nxt, g, grid)
        if knots is None:
            continue
        for cols, (soc_next, *_, over) in ((slice(0, n_soc), at_nodes), (slice(n_soc, None), at_points)):
            over = None if over is None else over[rows]
            q[g, cols] = _values(c, rows, knots, soc_next[rows], over).min(axis=0)  # min over the inputs
    j = _min_over_shift(q)
    np.putmask(j, j >= INFEASIBLE, BIG)
    gears = np.arange(n_g)
    j_lo, j_hi = j[gears, n_soc + gears], j[gears, n_soc + n_g + gears]
    # no boundary, or rounding at the very edge (the point itself infeasible): no boundary
    none_lo, none_hi = ~np.isfinite(lo) | (j_lo >= INFEASIBLE), ~np.isfinite(hi) | (j_hi >= INFEASIBLE)
    lo[none_lo], j_lo[none_lo], hi[none_hi], j_hi[none_hi] = np.inf, BIG, -np.inf, BIG
    return Stage(j[:, :n_soc], lo, hi, j_lo, j_hi)


def backward(tables: StageTables, args: DPArgs, params: hm.HEVParams,
             candidates: list[Candidates] | None = None) -> CostToGo:
    """Backward pass: cost-to-go J_k(SOC, g_prev) [kg] for k = N..0 on the SOC grid plus boundary lines."""
    grid = soc_grid(params, args.n_soc)
    n_steps, n_g = tables.n_steps, hm.N_GEARS
    if candidates is None:
        candidates = [stage_candidates(tables, k) for k in range(n_steps)]
    ctg = CostToGo(np.empty((n_steps + 1, n_g, args.n_soc)), *(np.empty((n_steps + 1, n_g)) for _ in range(4)))
    stage = final_stage(params, grid, args.soc_final_bound)
    nodes, n_c = nodes_for(params, grid, tables.dt), max((len(c.gear) for c in candidates), default=0)
    out = np.empty(n_c * args.n_soc)  # SOC' of a stage's inputs x nodes, reused
    for k in range(n_steps, -1, -1):
        for field_, value in zip(ctg, stage):
            field_[k] = value
        if k:
            stage = _stage(params, candidates[k - 1], stage, grid, tables.dt, nodes, out)
    return ctg


def interior_holes(ctg: CostToGo, grid: np.ndarray) -> int:
    """Infeasible grid nodes strictly inside a boundary interval (0: the assumption of ``_boundary_soc`` held)."""
    inside = (grid[None, None, :] > ctg.lo[:, :, None]) & (grid[None, None, :] < ctg.hi[:, :, None])
    return int(np.sum(inside & (ctg.j >= INFEASIBLE)))


class Policy(NamedTuple):
    """The forward pass: chosen new gear index and input per step, and the SOC trajectory."""

    gear: np.ndarray  # (K,) new gear index 0..5
    u: np.ndarray  # (K,) input index into StageTables.t_e / clutch
    soc: np.ndarray  # (K + 1,) [-]


def forward(tables: StageTables, ctg: CostToGo, args: DPArgs, params: hm.HEVParams,
            candidates: list[Candidates] | None = None) -> Policy:
    """Forward pass from (soc0, gear0) on the continuous SOC: at each step the input minimising
    fuel + J_{k+1}(SOC', g) (interpolated as in the backward pass). Raises if none is feasible."""
    n_steps = tables.n_steps
    if candidates is None:
        candidates = [stage_candidates(tables, k) for k in range(n_steps)]
    grid = soc_grid(params, args.n_soc)
    soc, g_prev = np.full(n_steps + 1, float(args.soc0)), args.gear0
    gear, u = np.empty(n_steps, dtype=np.intp), np.empty(n_steps, dtype=np.intp)
    for k in range(n_steps):
        c = candidates[k]
        near = slice(*np.searchsorted(c.gear, (g_prev - 1, g_prev + 2)))  # one shift command at most
        soc_next, _, over = hm.battery(params, soc[k], c.p_batt[near], tables.dt)  # Eq. (31)
        value = interp_cost_to_go(ctg.at(k + 1), c.gear[near], soc_next, grid) + c.fuel[near]
        value[over] = BIG
        best = int(np.argmin(value)) if len(value) else 0  # ties: the lowest gear, then the lowest P_b
        if not len(value) or value[best] >= INFEASIBLE:
            raise InfeasibleError(f"DP forward pass: no input keeps the problem feasible at step {k} from SOC "
                                  f"{soc[k]:.4f}, gear {g_prev + 1} (cycle {tables.cycle!r}); is the final-SOC "
                                  f"constraint reachable?")
        gear[k], u[k], soc[k + 1] = c.gear[near][best], c.u[near][best], soc_next[best]
        g_prev = gear[k]
    return Policy(gear, u, soc)


# --- Result, solve, replay ----------------------------------------------------------------------------------



@dataclass
class DPResult:
    """The optimal trajectory, one entry per control interval (soc: K + 1 samples)."""

    soc: np.ndarray  # (K + 1,) [-]
    gear: np.ndarray  # (K,) gear 1..6 (as the env's info["gear"])
    clutch: np.ndarray  # (K,) {0, 1}
    shift: np.ndarray  # (K,) {-1, 0, +1}
    t_e: np.ndarray  # (K,) [Nm] engine driving torque
    t_m: np.ndarray  # (K,) [Nm]
    t_b: np.ndarray  # (K,) [Nm] at the wheel
    fuel_rate: np.ndarray  # (K,) [kg/s]
    omega_e: np.ndarray  # (K,) [rad/s]
    v: np.ndarray  # (K,) [m/s] interval-mean speed
    fuel_kg: float  # total fuel of the forward trajectory [kg]
    soc_final: float  # [-]
    value_kg: float  # J_0(soc0, gear0) interpolated: the backward pass's estimate of fuel_kg [kg]
    solve_s: float  # wall time of stage_tables + backward + forward [s]
    n_soc: int
    te_step: float  # [Nm]
    cycle: str  # canonical cycle name (``cycles.load(args["cycle"]).name``)
    args: dict  # the DPArgs used
    loss_on_regen: bool  # HEVParams.loss_on_regen used
    holes: int  # infeasible grid nodes inside the boundary lines (0: the interval assumption held)
    cycle_digest: str = ""  # ``cycles.Cycle.digest`` of the whole trace solved on ('' in results saved before it)

def solve(args: DPArgs, params: hm.HEVParams | None = None) -> DPResult:
    """The optimal trajectory of the DP of Sec. 5.1 for ``args`` on the truck ``params`` (default ``HEVParams()``);
    ValueError on bad arguments, ``InfeasibleError`` if no input sequence meets the constraints."""
    p = params or hm.HEVParams()
    check_args(args, p)
    whole = cycles_mod.load(args.cycle)
    cycle = _prefix(whole, args.n_steps)
    t0 = time.perf_counter()
    tables = stage_tables(p, cycle, args.te_step)
    candidates = [stage_candidates(tables, k) for k in range(tables.n_steps)]
    ctg = backward(tables, args, p, candidates)
    pol = forward(tables, ctg, args, p, candidates)
    solve_s = time.perf_counter() - t0
    grid = soc_grid(p, args.n_soc)
    value = float(interp_cost_to_go(ctg.at(0), np.array([args.gear0]), np.array([args.soc0]), grid)[0])
    gear_prev = np.concatenate([[args.gear0], pol.gear[:-1]])
    clutch = tables.clutch[pol.u]
    d = hm.drivetrain(p, tables.v, tables.a, pol.gear, clutch, tables.t_e[pol.u])
    return DPResult(soc=pol.soc, gear=pol.gear + 1, clutch=clutch, shift=pol.gear - gear_prev, t_e=d.t_e,
                    t_m=d.t_m, t_b=d.t_b, fuel_rate=d.fuel_rate, omega_e=d.omega_e, v=tables.v,
                    fuel_kg=float(np.sum(d.fuel_rate) * tables.dt), soc_final=float(pol.soc[-1]),
                    value_kg=value, solve_s=solve_s, n_soc=args.n_soc, te_step=float(args.te_step),
                    cycle=tables.cycle, args=asdict(args), loss_on_regen=p.loss_on_regen,
                    holes=interior_holes(ctg, grid), cycle_digest=whole.digest)


if __name__ == "__main__":  # the command line lives with the result files: python dp.py --cycle whvc ...
    from pasac_lag_hev.dp_results import main

    main()
