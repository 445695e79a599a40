"""Dynamic-programming optimum of the energy management problem (paper Sec. 5.1, Eqs. 32-33).

Paper map
---------
Sec. 5.1      DP benchmark: SOC grid of 400 points on [0.4, 0.8], inputs T_e (5 Nm grid), shift zeta, clutch rho
Eq. (32)      objective: total fuel sum_k m_f dot * dt                  -> stage cost ``StageTables.fuel``
Eq. (33)      constraints on omega, T_e, T_m (incl. battery power), SOC -> ``StageTables.feasible`` + SOC checks
Eq. (31)      SOC dynamics                                              -> ``hev_model.battery`` on the SOC grid
Table 2       DP run time 592,077 ms (MATLAB DPM toolbox of Sundstrom et al.) -> ``DPResult.solve_s``
Table 3/4     DP fuel 0.6678 (WHVC, SOC 0.6 -> 0.5858), 1.2408, 1.9460, 1.7387, 4.9813 kg -> ``PAPER_FUEL_KG``

Symbols (paper -> code, unit)
-----------------------------
SOC -> soc [-]; i_g -> gear (index 0..5 inside, 1..6 in ``DPResult.gear`` like the env's info); zeta -> shift
{-1, 0, +1}; rho -> clutch {0, 1}; T_e,d -> t_e [Nm]; m_f dot -> fuel_rate [kg/s]; J_k -> cost_to_go [kg];
N -> n_steps (control intervals); dt -> dt [s].

The problem as DP sees it
-------------------------
State x_k = (SOC_k, g_{k-1}): the battery charge and the gear engaged during the previous interval. The gear is
a state because a shift moves it by at most one step (Eq. 35: zeta in {down, none, up}); the previous clutch
state is not, because no physics depends on it. Input at step k: (zeta_k, rho_k, T_e,k), giving the new gear
g_k = clip(g_{k-1} + zeta_k, 0, 5) used during interval k. The Bellman recursion is

    J_N(SOC, g)     = 0 if SOC_final,min <= SOC <= SOC_max else +inf             (final-SOC constraint)
    Q_k(SOC, g)     = min_{rho, T_e} [ m_f(k, g, rho, T_e) * dt + J_{k+1}(SOC'(SOC, P_b(k, g, rho, T_e)), g) ]
    J_k(SOC, g_prev) = min_{g in {g_prev - 1, g_prev, g_prev + 1} and 0..5} Q_k(SOC, g)

with +inf for every (rho, T_e) that the environment would count as a violation (I(omega), I(T_m) incl.
battery over-power, I(SOC) of SOC') or that exceeds T_e,max. Splitting the minimisation into Q_k (per new
gear) and the 3-way min over the shift is exact and makes the shift cost nothing.

J_k is stored on the SOC grid nodes and linearly interpolated in SOC. Plain interpolation next to an
infeasible node must either call the whole cell infeasible (then the feasible region shrinks by up to one cell
per stage: with 100 SOC points the start state of WHVC becomes "infeasible") or extrapolate (then plans run
into dead ends). So, like the DPM toolbox the paper used (Sundstrom et al.), we also carry the boundary lines:
the exact lowest and highest feasible SOC per (k, g_prev), found by inverting Eq. (31) for every input, and J
there; a cell that holds a boundary interpolates between the boundary point and its feasible node.

Why it is fast: fuel m_f, battery power P_b and the drivetrain constraints do not depend on SOC (Eqs. 27-30),
so ``stage_tables`` evaluates ``hev_model.drivetrain`` once on a (step, gear, input) grid. Per stage only
the SOC-dependent part is left: ``hev_model.battery`` for the surviving inputs on the SOC grid and the
interpolation of J_{k+1}, on (inputs x SOC) arrays of about 300 x 400 (1 MB) that stay in cache; float64,
since ``hev_model.battery`` computes in float64 anyway and float32 saved only about a quarter of the
interpolation time in a trial while breaking bit-equality with the reference DP. Inputs that
violate a drivetrain limit are dropped before that, and of inputs with equal P_b in the same gear only the
cheapest is kept (they reach the same SOC', e.g. all engine torques at standstill, which the motor absorbs at
zero speed): about 310 of 702 (gear, input) pairs per WHVC step remain.

Only fuel is a stage cost; SOC enters through the constraints and the final-SOC rule. The DP's actions are
replayed through ``hev_model.HEVEnv`` by ``replay``.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, fields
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

# Our choice: "+inf" is a large finite number, so that linear interpolation with weight exactly 0 on an
# infeasible node stays exact (0 * BIG = 0, where 0 * inf would be NaN) and any positive weight (>= ~5e-14
# in float64, SOC values near 0.4..0.8 being 1e-16 apart) still gives a value above INFEASIBLE; such points
# are then resolved by the boundary lines (``interp_cost_to_go``).
BIG = 1e40  # [kg]
INFEASIBLE = 1e20  # [kg] values at or above this are infeasible


@dataclass
class DPArgs:
    """Settings of the DP solve."""

    cycle: str = "whvc"
    """Driving cycle name (``cycles.load``); Sec. 5.1 solves the WHVC urban part."""
    n_soc: int = 400
    """Number of SOC grid points on [soc_min, soc_max] (Sec. 5.1: 400 on [0.4, 0.8])."""
    te_step: float = 5.0
    """Engine-torque grid step [Nm] (Sec. 5.1: 5 Nm)."""
    soc0: float = 0.6
    """Initial SOC [-] (Table 3 caption: SOC_0 = 0.6)."""
    gear0: int = 0
    """Initial gear index 0..5; 0 is what ``HEVEnv.reset`` puts at standstill (``hev_model.initial_gear``)."""
    soc_final_min: float = PAPER_SOC_FINAL
    """Final-SOC constraint SOC_N >= soc_final_min [-]; default the final SOC of the paper's DP (Table 3).
    Our choice: an inequality, exact on the continuous final SOC (it is the last boundary line), not an
    equality band; soc_final_min = soc_min leaves the end free."""
    charge_sustaining: bool = False
    """Our choice (option): if True the final constraint is SOC_N >= soc0 instead of soc_final_min."""
    n_steps: int | None = None
    """Solve only the first n_steps intervals of the cycle (tests, scaling); None = the whole cycle."""

    @property
    def soc_final_bound(self) -> float:
        """The final-SOC lower bound actually imposed [-]."""
        return self.soc0 if self.charge_sustaining else self.soc_final_min


def check_args(args: DPArgs, params: hm.HEVParams) -> None:
    """Raise ValueError naming the first bad field of ``args``."""
    if not isinstance(args.n_soc, (int, np.integer)) or args.n_soc < 2:
        raise ValueError(f"DPArgs.n_soc must be an integer >= 2, got {args.n_soc!r}")
    if not (np.isfinite(args.te_step) and args.te_step > 0):
        raise ValueError(f"DPArgs.te_step must be a positive number of Nm, got {args.te_step!r}")
    if not (params.soc_min <= args.soc0 <= params.soc_max):
        raise ValueError(f"DPArgs.soc0 must lie in [soc_min, soc_max] = [{params.soc_min}, {params.soc_max}], "
                         f"got {args.soc0!r}")
    if not isinstance(args.gear0, (int, np.integer)) or not 0 <= args.gear0 < hm.N_GEARS:
        raise ValueError(f"DPArgs.gear0 must be a gear index 0..{hm.N_GEARS - 1}, got {args.gear0!r}")
    if not (params.soc_min <= args.soc_final_bound <= params.soc_max):
        raise ValueError(f"DPArgs.soc_final_min must lie in [soc_min, soc_max] = [{params.soc_min}, "
                         f"{params.soc_max}], got {args.soc_final_bound!r}")
    if args.n_steps is not None and (not isinstance(args.n_steps, (int, np.integer)) or args.n_steps < 1):
        raise ValueError(f"DPArgs.n_steps must be None or an integer >= 1, got {args.n_steps!r}")


# ----------------------------------------------------------------------------------------------------------
# SOC-independent part: computed once per (step, gear, input)
# ----------------------------------------------------------------------------------------------------------

class StageTables(NamedTuple):
    """Everything of a stage that does not depend on SOC, on the grid (step k, new gear g, input u).

    Input u = 0 is the clutch open (engine idling, t_e = 0); u >= 1 is the clutch engaged with
    t_e = (u - 1) * te_step [Nm].
    """

    fuel: np.ndarray  # (K, 6, U) [kg] fuel of the interval, fuel_rate * dt
    p_batt: np.ndarray  # (K, 6, U) [W] battery terminal power, > 0 discharging
    feasible: np.ndarray  # (K, 6, U) bool: not viol_omega, viol_tm, viol_te
    t_e: np.ndarray  # (U,) [Nm] engine driving torque of input u
    clutch: np.ndarray  # (U,) {0, 1} clutch of input u
    v: np.ndarray  # (K,) [m/s] interval-mean speed (hev_model.Cursor)
    a: np.ndarray  # (K,) [m/s^2]
    dt: float  # [s]
    te_step: float  # [Nm]
    cycle: str

    @property
    def n_steps(self) -> int:
        return self.fuel.shape[0]


def _prefix(cycle: cycles_mod.Cycle, n_steps: int | None) -> cycles_mod.Cycle:
    """The first n_steps intervals of a cycle (all of it for None)."""
    if n_steps is None:
        return cycle
    if n_steps > cycle.n_steps:
        raise ValueError(f"DPArgs.n_steps = {n_steps} exceeds the {cycle.n_steps} intervals of cycle {cycle.name!r}")
    n = n_steps + 1
    return cycles_mod.Cycle(cycle.name, cycle.time[:n], cycle.speed[:n], cycle.accel[:n])


def input_grid(params: hm.HEVParams, te_step: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """The discrete inputs (t_e [Nm], clutch) of Sec. 5.1: u = 0 clutch open, u >= 1 engaged with
    t_e = (u - 1) * te_step from 0 up to the largest T_e,max - T_e,i of the map (575 Nm: U = 117 at 5 Nm)."""
    if not (np.isfinite(te_step) and te_step > 0):
        raise ValueError(f"te_step must be a positive number of Nm, got {te_step!r}")
    t_e_top = float(np.max(params.maps["te_max"])) - params.t_e_idle  # [Nm] largest driving torque anywhere
    n_torque = int(np.floor(t_e_top / te_step + 1e-9)) + 1
    t_e = np.concatenate([[0.0], te_step * np.arange(n_torque)])  # (U,) [Nm]
    clutch = np.concatenate([[0], np.ones(n_torque, dtype=np.intp)])  # (U,)
    return t_e, clutch


def stage_tables(params: hm.HEVParams, cycle: cycles_mod.Cycle | str, te_step: float = 5.0) -> StageTables:
    """One ``hev_model.drivetrain`` call on broadcast arrays (K, 6, U): fuel, battery power, feasibility.

    ``cycle``: a ``cycles.Cycle`` or a name for ``cycles.load``. Intervals as ``hev_model.Cursor`` defines them
    (interval-mean speed v, acceleration a), K = cycle.n_steps. The torque grid runs from 0 to the largest
    T_e,max - T_e,i of the map in steps of te_step; grid points above T_e,max(omega_e) at a given engine speed
    are marked infeasible (viol_te).
    """
    if isinstance(cycle, str):
        cycle = cycles_mod.load(cycle)
    p = params
    cursor = hm.Cursor(cycle)
    t_e, clutch = input_grid(p, te_step)
    gear = np.arange(hm.N_GEARS)
    d = hm.drivetrain(p, cursor.v[:, None, None], cursor.a[:, None, None], gear[None, :, None],
                      clutch[None, None, :], t_e[None, None, :])
    feasible = ~(d.viol_omega | d.viol_tm | d.viol_te)
    return StageTables(fuel=d.fuel_rate * cursor.dt, p_batt=d.p_batt, feasible=feasible, t_e=t_e, clutch=clutch,
                       v=cursor.v, a=cursor.a, dt=cursor.dt, te_step=float(te_step), cycle=cycle.name)


class Candidates(NamedTuple):
    """The inputs of one stage that survive pruning, sorted by gear (flattened over gear x input)."""

    gear: np.ndarray  # (P,) new gear index
    u: np.ndarray  # (P,) input index
    fuel: np.ndarray  # (P,) [kg]
    p_batt: np.ndarray  # (P,) [W]
    gears: np.ndarray  # (G,) gears that have at least one candidate
    starts: np.ndarray  # (G,) first row of each gear's block


def stage_candidates(tables: StageTables, k: int) -> Candidates:
    """Feasible inputs of stage k; of equal (gear, P_b) only the cheapest is kept (same SOC', more fuel)."""
    g, u = np.nonzero(tables.feasible[k])
    fuel = tables.fuel[k, g, u]
    p_batt = tables.p_batt[k, g, u]
    order = np.lexsort((fuel, p_batt, g))  # by gear, then P_b, then fuel (stable: then lowest u)
    g, u, fuel, p_batt = g[order], u[order], fuel[order], p_batt[order]
    first = np.ones(len(g), dtype=bool)
    first[1:] = (g[1:] != g[:-1]) | (p_batt[1:] != p_batt[:-1])
    g, u, fuel, p_batt = g[first], u[first], fuel[first], p_batt[first]
    gears, starts = np.unique(g, return_index=True)
    return Candidates(g, u, fuel, p_batt, gears, starts)


# ----------------------------------------------------------------------------------------------------------
# SOC-dependent part: Bellman recursion on the SOC grid
# ----------------------------------------------------------------------------------------------------------

def soc_grid(params: hm.HEVParams, n_soc: int) -> np.ndarray:
    """The SOC grid [-]: n_soc points spanning exactly [soc_min, soc_max] (Sec. 5.1)."""
    return np.linspace(params.soc_min, params.soc_max, n_soc)


class Stage(NamedTuple):
    """The cost-to-go J_k at one step: values on the grid nodes plus the exact boundary lines.

    Boundary lines (the method of the DPM toolbox the paper used): [lo, hi] is the exact set of SOC from
    which a feasible continuation exists, per previous gear, and j_lo, j_hi are J there. Interpolation in a
    grid cell that holds a boundary uses the boundary point instead of the infeasible node, so the feasible
    region neither shrinks by a cell per stage (conservative interpolation) nor grows (optimistic).
    """

    j: np.ndarray  # (6, S) [kg] at the grid nodes, BIG where infeasible
    lo: np.ndarray  # (6,) [-] lowest feasible SOC (+inf if none)
    hi: np.ndarray  # (6,) [-] highest feasible SOC (-inf if none)
    j_lo: np.ndarray  # (6,) [kg] J at lo (BIG if none)
    j_hi: np.ndarray  # (6,) [kg] J at hi (BIG if none)


class CostToGo(NamedTuple):
    """J_k for k = 0..K stacked: ``Stage`` fields with a leading step axis."""

    j: np.ndarray  # (K + 1, 6, S) [kg]
    lo: np.ndarray  # (K + 1, 6) [-]
    hi: np.ndarray  # (K + 1, 6) [-]
    j_lo: np.ndarray  # (K + 1, 6) [kg]
    j_hi: np.ndarray  # (K + 1, 6) [kg]

    def at(self, k: int) -> Stage:
        return Stage(self.j[k], self.lo[k], self.hi[k], self.j_lo[k], self.j_hi[k])


def final_stage(params: hm.HEVParams, grid: np.ndarray, soc_final: float) -> Stage:
    """J_N: 0 for SOC_N in [soc_final, soc_max], infeasible below (the final-SOC constraint)."""
    n_g = hm.N_GEARS
    j = np.repeat(np.where(grid >= soc_final, 0.0, BIG)[None, :], n_g, axis=0)
    return Stage(j, np.full(n_g, soc_final), np.full(n_g, params.soc_max), np.zeros(n_g), np.zeros(n_g))


def _cell(x: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell index i (int32) and weight w in [0, 1] of x on the uniform grid; x is clamped to the grid."""
    n_soc = grid.shape[0]
    f = x - grid[0]
    f *= (n_soc - 1) / (grid[-1] - grid[0])  # fractional grid index
    np.clip(f, 0.0, n_soc - 1.0, out=f)
    idx = f.astype(np.int32)  # floor (f >= 0); int32 halves the index traffic
    f -= idx
    return idx, f


def interp_cost_to_go(nxt: Stage, gear: np.ndarray, soc_next: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """J_{k+1}(soc_next, gear) by linear interpolation in SOC [kg]; BIG where infeasible.

    nxt: J_{k+1}; gear: integer array broadcastable to soc_next. Between two feasible nodes: linear
    interpolation (J_i + w (J_{i+1} - J_i)). In a cell that holds a boundary line: linear interpolation
    between the boundary point (lo, j_lo) or (hi, j_hi) and the feasible node. Outside [lo, hi]: infeasible.
    Points outside [soc_min, soc_max] are masked by the caller (here they are clamped to the edge nodes).
    """
    n_soc = grid.shape[0]
    j_flat = nxt.j.reshape(-1)  # (6 S,) node (g, i) at g * S + i
    dj = np.diff(j_flat, append=j_flat[-1])  # J_{i+1} - J_i; at i = S - 1 only ever taken with w = 0
    idx, w = _cell(soc_next, grid)
    offset = np.asarray(gear * n_soc, dtype=np.int32)
    idx += offset
    out = dj[idx]
    out *= w  # BIG * 0 = 0 on a feasible node; BIG * w >= 1e26 next to an infeasible one
    out += j_flat[idx]
    # the (at most two) cells per gear that a boundary line runs through: fix the points that fell infeasible
    cell_lo, cell_hi = _boundary_cells(nxt, grid)
    in_cell = idx == cell_lo[gear] + offset
    in_cell |= idx == cell_hi[gear] + offset
    where = np.flatnonzero(in_cell)
    out_flat = out.reshape(-1)
    x = soc_next.reshape(-1)[where]
    g = np.broadcast_to(gear, soc_next.shape).reshape(-1)[where]
    fix = (out_flat[where] >= INFEASIBLE) & (x >= nxt.lo[g]) & (x <= nxt.hi[g])
    if fix.any():
        out_flat[where[fix]] = _interp_boundary_cell(nxt, g[fix], x[fix], grid)
    return out


def _boundary_cells(nxt: Stage, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per gear, the index of the grid cell holding lo and the one holding hi (-1 where there is none)."""
    n_soc = grid.shape[0]
    scale = (n_soc - 1) / (grid[-1] - grid[0])
    has = nxt.lo <= nxt.hi
    cell_lo = np.where(has, np.floor((np.where(has, nxt.lo, grid[0]) - grid[0]) * scale), -1)
    cell_hi = np.where(has, np.floor((np.where(has, nxt.hi, grid[0]) - grid[0]) * scale), -1)
    return (np.minimum(cell_lo, n_soc - 2).astype(np.int32), np.minimum(cell_hi, n_soc - 2).astype(np.int32))


def _interp_boundary_cell(nxt: Stage, gear: np.ndarray, x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Interpolation in cells crossed by a boundary line (1-D arrays gear, x) [kg]."""
    idx, _ = _cell(x.copy(), grid)
    idx = np.minimum(idx, grid.shape[0] - 2)
    a, b = grid[idx], grid[idx + 1]
    j_a, j_b = nxt.j[gear, idx], nxt.j[gear, idx + 1]
    lo, hi = nxt.lo[gear], nxt.hi[gear]
    left_ok, right_ok = j_a < INFEASIBLE, j_b < INFEASIBLE
    x_l = np.where(left_ok, a, lo)
    v_l = np.where(left_ok, j_a, nxt.j_lo[gear])
    x_r = np.where(right_ok, b, hi)
    v_r = np.where(right_ok, j_b, nxt.j_hi[gear])
    # the boundary must lie inside this cell; an infeasible node inside (lo, hi) stays infeasible
    valid = (left_ok | (lo > a)) & (right_ok | (hi < b))
    span = x_r - x_l
    w = np.where(span > 0.0, (x - x_l) / np.where(span > 0.0, span, 1.0), 0.0)
    return np.where(valid, v_l + w * (v_r - v_l), BIG)


def _stage_values(params: hm.HEVParams, c: Candidates, soc: np.ndarray, nxt: Stage, grid: np.ndarray,
                  dt: float) -> tuple[np.ndarray, np.ndarray]:
    """fuel + J_{k+1}(SOC', g) for candidates (P, 1) x SOC -> ((P, S) [kg], soc_next); BIG where infeasible."""
    soc_next, _, over_power = hm.battery(params, soc, c.p_batt[:, None], dt)  # Eq. (31)
    value = interp_cost_to_go(nxt, c.gear[:, None], soc_next, grid)
    value += c.fuel[:, None]
    # Eq. (33) on the exact SOC': the env's I(SOC) and the over-power part of I(T_m)
    bad = np.less(soc_next, params.soc_min)
    bad |= np.greater(soc_next, params.soc_max)
    bad |= over_power
    np.putmask(value, bad, BIG)
    return value, soc_next


def _min_over_shift(q: np.ndarray) -> np.ndarray:
    """J_k(., g_prev) = min over g in {g_prev - 1, g_prev, g_prev + 1} of Q_k(., g); q: (6, ...) -> (6, ...)."""
    padded = np.full((q.shape[0] + 2,) + q.shape[1:], BIG)
    padded[1:-1] = q
    return np.minimum(np.minimum(padded[:-2], padded[1:-1]), padded[2:])


def _inverse_soc(params: hm.HEVParams, p_batt: np.ndarray, target: np.ndarray, dt: float,
                 side: np.ndarray) -> np.ndarray:
    """SOC s with SOC'(s, P_b) = target (Eq. 31 inverted by Newton steps, dSOC'/dSOC = 1 - O(1e-3)), then moved
    by ulps to the safe side: SOC'(s) >= target where side = +1, SOC'(s) <= target where side = -1."""
    s = target.copy()
    for _ in range(3):
        s += target - hm.battery(params, s, p_batt, dt)[0]
    for i in range(40):
        soc_next = hm.battery(params, s, p_batt, dt)[0]
        bad = (soc_next - target) * side < 0.0
        if not bad.any():
            return s
        step = np.abs(target - soc_next) + np.spacing(s) * 2.0**i  # Newton step plus a growing ulp margin
        s = np.where(bad, s + side * step, s)
    raise RuntimeError("DP boundary line: SOC inversion did not reach the safe side")


def _boundary_lines(params: hm.HEVParams, c: Candidates, nxt: Stage, grid: np.ndarray, dt: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lo, hi, j_lo, j_hi) of stage k per previous gear, from the candidates and J_{k+1}.

    Each input keeps the state feasible for SOC in [a, b] with SOC'(a) = lo_{k+1}, SOC'(b) = hi_{k+1} (SOC' is
    increasing in SOC); lo_k = min a and hi_k = max b over the inputs of the reachable gears. This assumes
    the union of these intervals has no gap; a gap shows up as an infeasible node inside (lo, hi), which is
    counted by ``interior_holes`` and treated as infeasible.
    """
    p = params
    n_g = hm.N_GEARS
    n_c = len(c.gear)
    lo_next, hi_next = nxt.lo[c.gear], nxt.hi[c.gear]
    ok = lo_next <= hi_next
    side = np.r_[np.ones(n_c), -np.ones(n_c)]
    ends = _inverse_soc(p, np.r_[c.p_batt, c.p_batt], np.r_[np.where(ok, lo_next, p.soc_min),
                                                            np.where(ok, hi_next, p.soc_max)], dt, side)
    ends = np.clip(ends, p.soc_min, p.soc_max)
    soc_next, _, over = hm.battery(p, ends, np.r_[c.p_batt, c.p_batt], dt)
    a, b = ends[:n_c], ends[n_c:]
    # a clipped end must still reach the target interval, and neither end may ask for over-power
    ok &= (a <= b) & (soc_next[:n_c] >= lo_next) & (soc_next[n_c:] <= hi_next) & ~over[:n_c] & ~over[n_c:]
    lo_g, hi_g = np.full(n_g, np.inf), np.full(n_g, -np.inf)
    np.minimum.at(lo_g, c.gear[ok], a[ok])
    np.maximum.at(hi_g, c.gear[ok], b[ok])
    lo = np.minimum(np.minimum(np.r_[np.inf, lo_g[:-1]], lo_g), np.r_[lo_g[1:], np.inf])  # reachable gears
    hi = np.maximum(np.maximum(np.r_[-np.inf, hi_g[:-1]], hi_g), np.r_[hi_g[1:], -np.inf])
    # J at the boundary points: the Bellman step at SOC = lo(g_prev), hi(g_prev)
    points = np.concatenate([lo, hi])
    has = np.isfinite(points)
    value, _ = _stage_values(p, c, np.where(has, points, p.soc_min)[None, :], nxt, grid, dt)  # (P, 12)
    g_prev = np.tile(np.arange(n_g), 2)
    value[np.abs(c.gear[:, None] - g_prev[None, :]) > 1] = BIG
    j_b = value.min(axis=0) if len(c.gear) else np.full(2 * n_g, BIG)
    j_b[~has] = BIG
    empty = j_b >= INFEASIBLE  # rounding at the very edge: treat as no boundary
    points[empty] = np.r_[np.full(n_g, np.inf), np.full(n_g, -np.inf)][empty]
    j_b[empty] = BIG
    return points[:n_g], points[n_g:], j_b[:n_g], j_b[n_g:]


def backward(tables: StageTables, args: DPArgs, params: hm.HEVParams,
             candidates: list[Candidates] | None = None) -> CostToGo:
    """Backward pass: cost-to-go J_k(SOC, g_prev) [kg] for k = N..0 on the SOC grid plus boundary lines."""
    p = params
    grid = soc_grid(p, args.n_soc)
    n_steps = tables.n_steps
    if candidates is None:
        candidates = [stage_candidates(tables, k) for k in range(n_steps)]
    n_g = hm.N_GEARS
    ctg = CostToGo(np.empty((n_steps + 1, n_g, args.n_soc)), np.empty((n_steps + 1, n_g)),
                   np.empty((n_steps + 1, n_g)), np.empty((n_steps + 1, n_g)), np.empty((n_steps + 1, n_g)))
    for field_, value in zip(ctg, final_stage(p, grid, args.soc_final_bound)):
        field_[n_steps] = value
    soc = grid[None, :]
    for k in range(n_steps - 1, -1, -1):
        c, nxt = candidates[k], ctg.at(k + 1)
        q = np.full((n_g, args.n_soc), BIG)
        if len(c.gear):
            value, _ = _stage_values(p, c, soc, nxt, grid, tables.dt)
            q[c.gears] = np.minimum.reduceat(value, c.starts, axis=0)  # min over inputs, per new gear
        jk = _min_over_shift(q)
        np.putmask(jk, jk >= INFEASIBLE, BIG)
        ctg.j[k] = jk
        ctg.lo[k], ctg.hi[k], ctg.j_lo[k], ctg.j_hi[k] = _boundary_lines(p, c, nxt, grid, tables.dt)
    return ctg


def interior_holes(ctg: CostToGo, grid: np.ndarray) -> int:
    """Number of infeasible grid nodes strictly inside a boundary interval (0 when the interval assumption of
    ``_boundary_lines`` holds)."""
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
    p = params
    n_steps = tables.n_steps
    if candidates is None:
        candidates = [stage_candidates(tables, k) for k in range(n_steps)]
    grid = soc_grid(p, args.n_soc)
    soc = np.empty(n_steps + 1)
    soc[0] = args.soc0
    gear = np.empty(n_steps, dtype=np.intp)
    u = np.empty(n_steps, dtype=np.intp)
    g_prev = args.gear0
    for k in range(n_steps):
        c = candidates[k]
        near = np.abs(c.gear - g_prev) <= 1  # reachable by one shift command
        sub = Candidates(c.gear[near], c.u[near], c.fuel[near], c.p_batt[near], c.gears, c.starts)
        best_value = BIG
        if len(sub.gear):
            value, soc_next = _stage_values(p, sub, np.array([soc[k]]), ctg.at(k + 1), grid, tables.dt)
            best = int(np.argmin(value[:, 0]))
            best_value = value[best, 0]
        if best_value >= INFEASIBLE:
            raise RuntimeError(f"DP forward pass: no input keeps the problem feasible at step {k} from SOC "
                               f"{soc[k]:.4f}, gear {g_prev + 1} (cycle {tables.cycle!r}); is the final-SOC "
                               f"constraint reachable?")
        gear[k], u[k], soc[k + 1] = sub.gear[best], sub.u[best], soc_next[best, 0]
        g_prev = gear[k]
    return Policy(gear, u, soc)


# ----------------------------------------------------------------------------------------------------------
# Result, solve, replay
# ----------------------------------------------------------------------------------------------------------

_ARRAYS = ("soc", "gear", "clutch", "shift", "t_e", "t_m", "t_b", "fuel_rate", "omega_e", "v")
_META = ("fuel_kg", "soc_final", "value_kg", "solve_s", "n_soc", "te_step", "cycle", "args", "loss_on_regen",
         "holes")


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
    cycle: str
    args: dict  # the DPArgs used
    loss_on_regen: bool  # HEVParams.loss_on_regen used
    holes: int  # infeasible grid nodes inside the boundary lines (0: the interval assumption held)

    def save(self, path: str | Path) -> None:
        """Write a .npz of plain arrays plus a small JSON meta (atomic: a failed write leaves no file)."""
        path = Path(path)
        meta = json.dumps({k: getattr(self, k) for k in _META})
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=path.parent)
        os.close(fd)
        try:
            np.savez_compressed(tmp, meta=np.array(meta), **{k: getattr(self, k) for k in _ARRAYS})
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)

    @classmethod
    def load(cls, path: str | Path) -> "DPResult":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such DP result file")
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _ARRAYS + ("meta",) if k not in z.files]
            if missing:
                raise ValueError(f"{path}: not a DP result, missing arrays {missing}")
            meta = json.loads(str(z["meta"]))
            return cls(**{k: z[k] for k in _ARRAYS}, **meta)


def solve(args: DPArgs, params: hm.HEVParams | None = None) -> DPResult:
    """Solve the DP of Sec. 5.1 for ``args.cycle`` and return the optimal trajectory.

    args: grid sizes, torque step, initial state and final-SOC rule (``DPArgs``); params: the truck
    (``hev_model.HEVParams()`` if None). Returns a ``DPResult``; raises ValueError on bad arguments.
    """
    p = params or hm.HEVParams()
    check_args(args, p)
    cycle = _prefix(cycles_mod.load(args.cycle), args.n_steps)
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
                    holes=interior_holes(ctg, grid))


def replay(result: DPResult, params: hm.HEVParams | None = None) -> dict:
    """Drive ``result``'s actions through ``hev_model.HEVEnv`` from (soc0, start 0).

    Returns {"fuel_kg", "soc_final", "violations" (steps with cost > 0), "violations_omega", "violations_tm",
    "violations_soc", "max_soc_error" (|env SOC - DP SOC|)}.
    """
    p = params or hm.HEVParams()
    if p.loss_on_regen != result.loss_on_regen:
        raise ValueError(f"replay: params.loss_on_regen={p.loss_on_regen} but the result was solved with "
                         f"{result.loss_on_regen}")
    env = hm.HEVEnv(hm.EnvConfig(cycle=result.cycle, random_reset=False), p)
    _, info = env.reset(options={"soc0": result.args["soc0"], "start": 0})
    n_steps = len(result.gear)
    env_gear0 = int(hm.initial_gear(p, np.asarray(hm.Cursor(env.cycle).v[0])))  # what HEVEnv.reset puts
    if env_gear0 != result.args["gear0"]:
        raise ValueError(f"replay: the env starts in gear index {env_gear0}, the DP solved from gear index "
                         f"{result.args['gear0']}")
    fuel = 0.0
    counts = {"omega": 0, "tm": 0, "soc": 0, "any": 0}
    soc = [info["soc"]]
    for k in range(n_steps):
        omega_e = hm.engine_speed(p, result.v[k], result.gear[k] - 1, result.clutch[k])
        t_e_frac = result.t_e[k] / hm.max_driving_torque(p, omega_e)
        action = hm.encode_action(p, result.shift[k], result.clutch[k], t_e_frac)
        _, _, cost, _, _, info = env.step(action)
        fuel += info["fuel_rate"] * env.cycle.dt
        counts["omega"] += int(info["cost_omega"] > 0)
        counts["tm"] += int(info["cost_tm"] > 0)
        counts["soc"] += int(info["cost_soc"] > 0)
        counts["any"] += int(cost > 0)
        soc.append(info["soc"])
    return {"fuel_kg": float(fuel), "soc_final": float(soc[-1]), "violations": counts["any"],
            "violations_omega": counts["omega"], "violations_tm": counts["tm"], "violations_soc": counts["soc"],
            "max_soc_error": float(np.max(np.abs(np.array(soc) - result.soc)))}


def summary(result: DPResult) -> dict:
    """The CLI's JSON line for one result."""
    return {"cycle": result.cycle, "fuel_kg": round(result.fuel_kg, 6), "soc_initial": result.args["soc0"],
            "soc_final": round(result.soc_final, 6), "solve_s": round(result.solve_s, 3), "n_soc": result.n_soc,
            "te_step_nm": result.te_step}


def solve_paper_cycles(out_dir: str | Path, args: DPArgs | None = None) -> dict:
    """Solve the five paper cycles with both Eq. (29) readings; write dp_<cycle>.npz (default params) and
    dp_summary.json into out_dir only after every solve succeeded. Returns the summary dict."""
    out_dir = Path(out_dir)
    base = args or DPArgs()
    results, rows = {}, {}
    for name in cycles_mod.PAPER_CYCLES:
        row = {"paper_fuel_kg": PAPER_FUEL_KG[name]}
        for loss_on_regen in (True, False):
            res = solve(DPArgs(**{**asdict(base), "cycle": name}), hm.HEVParams(loss_on_regen=loss_on_regen))
            check = replay(res, hm.HEVParams(loss_on_regen=loss_on_regen))
            key = "loss_on_regen" if loss_on_regen else "paper_eq29"
            row[key] = {**summary(res), "value_kg": round(res.value_kg, 6),
                        "diff_vs_paper_pct": round(100.0 * (res.fuel_kg / PAPER_FUEL_KG[name] - 1.0), 2),
                        "replay_fuel_kg": round(check["fuel_kg"], 6), "replay_violations": check["violations"],
                        "holes": res.holes}
            if loss_on_regen:
                results[name] = res
        rows[name] = row
    out = {"args": {k: v for k, v in asdict(base).items() if k != "cycle"}, "cycles": rows,
           "note": "loss_on_regen: hev_model default (losses in the direction of power flow); paper_eq29: "
                   "HEVParams(loss_on_regen=False), Eq. (29) as printed. npz files hold the default."}
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, res in results.items():
        res.save(out_dir / f"dp_{name}.npz")
    (out_dir / "dp_summary.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


def _parse(argv: list[str] | None = None) -> tuple[DPArgs, argparse.Namespace]:
    parser = argparse.ArgumentParser(description="Dynamic-programming optimum of the HEV energy management "
                                                 "problem (paper Sec. 5.1).")
    defaults = DPArgs()
    for f in fields(DPArgs):
        name = "--" + f.name.replace("_", "-")
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            parser.add_argument(name, action="store_true", help=f"(default {value})")
        elif f.name == "n_steps":
            parser.add_argument(name, type=int, default=None, help="(default: whole cycle)")
        else:
            parser.add_argument(name, type=type(value), default=value, help=f"(default {value})")
    parser.add_argument("--paper-eq29", action="store_true",
                        help="use HEVParams(loss_on_regen=False): Eq. (29) as printed")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--save", type=Path, default=None, help="write the trajectory to this .npz")
    parser.add_argument("--paper-cycles", type=Path, default=None, metavar="DIR",
                        help="solve the five paper cycles (both Eq. 29 readings) into DIR")
    ns = parser.parse_args(argv)
    args = DPArgs(**{f.name: getattr(ns, f.name) for f in fields(DPArgs)})
    return args, ns


if __name__ == "__main__":
    cli_args, ns = _parse()
    if ns.paper_cycles is not None:
        print(json.dumps(solve_paper_cycles(ns.paper_cycles, cli_args), indent=2))
    else:
        res = solve(cli_args, hm.HEVParams(loss_on_regen=not ns.paper_eq29))
        if ns.save is not None:
            res.save(ns.save)
        line = summary(res)
        print(json.dumps(line) if ns.json else "\n".join(f"{k:>12}: {v}" for k, v in line.items()))
