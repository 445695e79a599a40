"""Evaluation of an energy management policy: rollouts, GB/T 19754 SOC correction, Tables 2-4 (paper Sec. 5.2-5.4).

Paper map
---------
Sec. 5.2, Table 2   execution time per step                       -> ``Trajectory.exec_ms_per_step``
Sec. 5.3, Fig. 7    SOC trajectory of a deterministic run          -> ``rollout`` (``Trajectory.soc``)
Sec. 5.3, Fig. 8    least-squares line of fuel against Delta SOC   -> ``soc_correction`` (``SOCCorrection``)
Sec. 5.3, Table 3   SOC_o, Fuel_o, SOC_e, Fuel_e, Gap, psi         -> ``evaluate``
Sec. 5.4, Table 4   Fuel_e, Gap, psi_Tm, psi_omega, psi_soc        -> ``evaluate`` (``"violations"``)
Eqs. (37)-(38)      violation indicators I(T_m), I(omega), I(SOC)  -> ``hev_model.StepResult`` (counted here)
not in the paper    validation episodes for model selection         -> ``validate``

Symbols (paper -> code, unit)
-----------------------------
SOC_0 -> soc0 [-] (0.6, Table 3 caption); SOC_o -> soc_o [-] (final SOC of the run from SOC_0);
Fuel_o -> fuel_o_kg [kg] = sum_k m_f dot_k * dt; Delta SOC -> dsoc = SOC_final - SOC_initial [-];
equivalent coefficient (slope of Fig. 8) -> k_eq [kg per unit SOC]; SOC_e -> soc_e [-] = DP's final SOC;
Fuel_e -> fuel_e_kg [kg] = Fuel_o + k_eq * (SOC_e - SOC_o); Gap -> gap [-] = Fuel_e / Fuel_DP - 1;
psi_Tm, psi_omega, psi_soc -> psi_tm, psi_omega, psi_soc [steps with the indicator = 1]; psi = their sum.

The policy interface
--------------------
A policy is ``policy(obs (N, 6), env: hev_env.HEVVecEnv) -> action (N, 7)`` (Eq. 34 in, Eq. 35 out as the
composite action of ``hev_model.decode_action``). RL actors ignore ``env`` (wrap them with ``rl_policy``);
real-time baselines may read ``env.idx`` (the interval about to be driven, i.e. only the current demand),
``env.gear``, ``env.soc``, ``env.clutch``, ``env.params`` and ``env.cursor`` at that index.

The SOC correction (Sec. 5.3, GB/T 19754, as the paper describes it)
---------------------------------------------------------------------
Seven deterministic runs from the cycle start, all in one vectorized environment: the nominal run from
SOC_0 = 0.6 and three runs each from inside [SOC_0, SOC_max] and [SOC_min, SOC_0]. A least-squares line
Fuel = k_eq * Delta SOC + b through the seven points gives k_eq; the nominal run's fuel is then moved to DP's
final SOC along that slope. The paper's check (Table 3, PASAC-Lag seed 0): SOC_o 0.6394, Fuel_o 0.7526 kg,
Fuel_e 0.7292 kg at SOC_e 0.5858, i.e. k_eq = 0.44 kg per unit SOC.

Every row says whether its correction can be trusted (``valid``, ``reason``; see ``correction_validity``).
The command line that evaluates a checkpoint or a baseline lives in ``policies.py``, above the algorithms, so
this module imports neither of them.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import cycles as cycles_mod
import hev_env as he
import hev_model as hm

Policy = Callable[[np.ndarray, he.HEVVecEnv], np.ndarray]


@dataclass(frozen=True)
class EvalConfig:
    """Settings of the Sec. 5.3 evaluation."""

    soc0: float = hm.SOC_0
    """Nominal initial SOC SOC_0 [-] (Table 3 caption)."""
    n_side: int = 3
    """Runs per side of SOC_0 for the correction (Sec. 5.3: three in [SOC_0, SOC_max], three in [SOC_min, SOC_0])."""
    fit_nominal: bool = True
    """Our choice: the nominal run is the seventh point of the least-squares fit (the paper fits "the data")."""
    r2_min: float = 0.8
    """Our choice: a fit with R^2 below this explains too little of the fuel's spread for its slope k_eq to be
    trusted; the row is marked invalid (the shipped policies' fits have R^2 >= 0.87)."""
    below_dp: float = 0.005
    """Our choice: a gap below -below_dp (0.5 % under DP's optimum) is marked invalid: more than the DP grid can owe
    a continuous policy (ECMS, the closest, lands 0.1-0.6 % above DP on the five cycles), so the DP reference is not
    this problem's optimum or the SOC correction extrapolates."""


# --- Rollout ------------------------------------------------------------------------------------------------

def rl_policy(actor: Callable[[np.ndarray], np.ndarray]) -> Policy:
    """Wrap an RL actor ``actor(obs (N, 6)) -> action (N, 7)`` into the policy interface (it ignores env)."""
    return lambda obs, env: actor(obs)


@dataclass
class Trajectory:
    """N deterministic runs over one cycle (one per initial SOC). Per-step arrays are (N, K), K = intervals."""

    cycle: str
    soc0: np.ndarray  # (N,) [-] initial SOC of each run
    dt: float  # [s] control interval
    steps: dict[str, np.ndarray]  # every key of the environment's info dict -> (N, K); "gear" is 1..6
    soc: np.ndarray  # (N, K + 1) [-] SOC trajectory including the initial value
    fuel_kg: np.ndarray  # (N,) [kg] sum(fuel_rate * dt)
    psi_tm: np.ndarray  # (N,) steps with I(T_m) = 1 (Eq. 38; includes a battery over-power demand)
    psi_omega: np.ndarray  # (N,) steps with I(omega) = 1
    psi_soc: np.ndarray  # (N,) steps with I(SOC) = 1
    step_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) [ms] policy time, one observation

    @property
    def soc_final(self) -> np.ndarray:
        """(N,) [-] SOC at the end of the cycle."""
        return self.soc[:, -1]

    @property
    def psi(self) -> np.ndarray:
        """(N,) total violations psi = psi_tm + psi_omega + psi_soc (Table 3)."""
        return self.psi_tm + self.psi_omega + self.psi_soc

    @property
    def exec_ms_per_step(self) -> float:
        """Median policy time per step for one observation [ms] (Table 2); NaN when not timed."""
        return float(np.median(self.step_ms)) if self.step_ms.size else float("nan")


def rollout(policy: Policy, cycle_name: str, soc0, params: hm.HEVParams | None = None,
            time_policy: bool = True, start=0) -> Trajectory:
    """Drive ``cycle_name`` once from ``start`` for each initial SOC in ``soc0``, all in one ``HEVVecEnv``.
    policy: ``policy(obs (N, 6), env) -> action (N, 7)``. soc0: a float or a sequence of N initial SOCs.
    start: the interval each run starts at, an int or N of them (0: the cycle's start, Sec. 5.3).
    time_policy: also time the policy on a single observation at every step (Table 2). With N = 1 the real
    calls are timed; with N > 1 a one-environment copy of the first run is driven alongside (same policy,
    same physics) and only its calls are timed, so the batch does not flatter the per-step time."""
    params = params or hm.HEVParams()
    cycles_mod.load(cycle_name)  # raises CycleError naming the valid cycles
    soc0 = np.atleast_1d(np.asarray(soc0, dtype=float))
    if soc0.ndim != 1 or soc0.size == 0:
        raise ValueError(f"soc0: expected a float or a non-empty 1-D sequence, got shape {soc0.shape}")
    if not np.all(np.isfinite(soc0)) or np.any((soc0 < 0.0) | (soc0 > 1.0)):
        raise ValueError(f"soc0: every initial SOC must lie in [0, 1], got {soc0.tolist()}")
    config = he.EnvConfig(cycle=cycle_name, random_reset=False)
    env = he.HEVVecEnv(len(soc0), config, params)
    obs, _ = env.reset(options={"soc0": soc0, "start": start})
    shadow = None
    if time_policy and len(soc0) > 1:
        shadow = he.HEVVecEnv(1, config, params)
        obs1, _ = shadow.reset(options={"soc0": soc0[:1], "start": np.asarray(start).reshape(-1)[:1]})
    n_steps = env.cursor.n_steps
    step_ms = np.zeros(n_steps if time_policy else 0)
    records: dict[str, list[np.ndarray]] = {}
    for k in range(n_steps):
        if shadow is None:
            t0 = time.perf_counter()
            action = policy(obs, env)
            if time_policy:
                step_ms[k] = (time.perf_counter() - t0) * 1e3
        else:
            action = policy(obs, env)
            t0 = time.perf_counter()
            action1 = policy(obs1, shadow)
            step_ms[k] = (time.perf_counter() - t0) * 1e3
            obs1, *_ = shadow.step(action1)
        obs, _, _, _, _, info = env.step(action)
        for key, value in info.items():
            records.setdefault(key, []).append(np.asarray(value))
    steps = {key: np.stack(values, axis=1) for key, values in records.items()}  # (N, K)
    soc = np.concatenate([soc0[:, None], steps["soc"]], axis=1)
    dt = env.cursor.dt
    return Trajectory(cycle=cycle_name, soc0=soc0, dt=dt, steps=steps, soc=soc, step_ms=step_ms,
                      fuel_kg=np.sum(steps["fuel_rate"] * dt, axis=1),  # [kg]
                      **{f"psi_{k}": steps[f"cost_{k}"].sum(axis=1).astype(int) for k in ("tm", "omega", "soc")})

# --- Validation episodes (model selection; not in the paper) --------------------------------------------------

VALIDATION_SEED = 20_240_501  # our choice: a seed no training run draws (training envs use seed * 1000 + i)
N_VALIDATION = 8  # our choice: greedy validation episodes per score


def validate(policy: Policy, cycle: str | tuple[str, ...], params: hm.HEVParams, n: int = N_VALIDATION,
             seed: int = VALIDATION_SEED) -> dict:
    """Greedy ``policy`` (an RL actor as ``rl_policy(actor)``) on ``n`` validation episodes of each of ``cycle`` (a
    name, or several): random start times and SOCs (the reset distribution of Sec. 5.1) drawn from ``seed``, never
    Table 3's nominal run (cycle start, SOC 0.6), its correction runs or a Table 4 cycle. Means over all the
    episodes: fuel [kg], violation steps, and the selection score [kg] = 1 kg per violation step + fuel + K_EQ x
    (SOC_start - SOC_end)."""
    fuel, psi, score, start, soc_start = [], [], [], [], []
    for name in cycle if isinstance(cycle, (tuple, list)) else (cycle,):
        _, drawn = he.HEVVecEnv(n, he.EnvConfig(cycle=name), params).reset(seed=seed)
        traj = rollout(policy, name, drawn["soc"], params, time_policy=False, start=drawn["start"])
        fuel.append(np.cumsum(traj.steps["fuel_rate"] * traj.dt, axis=1)[:, -1])  # [kg] summed in step order
        psi.append(traj.psi)
        score.append(traj.psi + fuel[-1] + hm.K_EQ * (traj.soc0 - traj.soc_final))
        start += drawn["start"].tolist()
        soc_start += traj.soc0.tolist()
    return {"fuel_kg": float(np.concatenate(fuel).mean()), "cost": float(np.concatenate(psi).mean()),
            "score": float(np.concatenate(score).mean()), "start": start, "soc_start": soc_start}


# --- SOC correction (Sec. 5.3, GB/T 19754 as described in the paper) ----------------------------------------

def correction_soc0s(params: hm.HEVParams | None = None, config: EvalConfig | None = None) -> np.ndarray:
    """The initial SOCs of the correction: SOC_0 first, then n_side points on each side. Our choice: evenly spaced
    strictly inside [SOC_0, SOC_max] and [SOC_min, SOC_0] (for 0.4 / 0.6 / 0.8: 0.65, 0.70, 0.75, 0.55, 0.50, 0.45)."""
    params = params or hm.HEVParams()
    config = config or EvalConfig()
    if not params.soc_min < config.soc0 < params.soc_max:
        raise ValueError(f"soc0 {config.soc0} must lie strictly inside [{params.soc_min}, {params.soc_max}]")
    if config.n_side < 1:
        raise ValueError(f"n_side must be >= 1, got {config.n_side}")
    j = np.arange(1, config.n_side + 1) / (config.n_side + 1)
    return np.concatenate([[config.soc0], config.soc0 + (params.soc_max - config.soc0) * j,
                           config.soc0 - (config.soc0 - params.soc_min) * j])


@dataclass
class SOCCorrection:
    """Result of the SOC correction: the fitted line (Fig. 8) and the corrected nominal run (Table 3)."""

    k_eq: float  # [kg per unit SOC] slope of the least-squares line fuel = k_eq * dsoc + intercept
    intercept: float  # [kg] fuel of a charge-neutral run on that line
    soc_o: float  # [-] final SOC of the nominal run
    fuel_o: float  # [kg] fuel of the nominal run
    soc_e: float  # [-] the reference final SOC (DP's)
    fuel_e: float  # [kg] equivalent fuel at soc_e
    dsoc: np.ndarray  # (M,) [-] SOC_final - SOC_initial of the fitted runs (Fig. 8 points)
    fuel: np.ndarray  # (M,) [kg] fuel of the fitted runs
    r2: float  # [-] coefficient of determination of the line

    def line(self, dsoc: np.ndarray) -> np.ndarray:
        """The fitted line [kg] at ``dsoc`` (Fig. 8)."""
        return self.k_eq * np.asarray(dsoc) + self.intercept


def soc_correction(soc_initial, soc_final, fuel_kg, soc_ref: float, nominal: int = 0,
                   fit_nominal: bool = True) -> SOCCorrection:
    """Fit fuel [kg] against dSOC = SOC_final - SOC_initial by least squares and correct the nominal run.
    soc_initial, soc_final, fuel_kg: (M,) runs of one policy on one cycle from different initial SOCs;
    soc_ref: the reference final SOC (DP's); nominal: index of the run from SOC_0 whose fuel is corrected;
    fit_nominal: whether that run is a point of the fit."""
    soc_initial, soc_final, fuel_kg = (np.asarray(x, dtype=float) for x in (soc_initial, soc_final, fuel_kg))
    if not soc_initial.shape == soc_final.shape == fuel_kg.shape or soc_initial.ndim != 1:
        raise ValueError(f"soc_initial, soc_final, fuel_kg: expected equal 1-D shapes, got "
                         f"{soc_initial.shape}, {soc_final.shape}, {fuel_kg.shape}")
    if not 0 <= nominal < len(fuel_kg):
        raise ValueError(f"nominal: index {nominal} outside the {len(fuel_kg)} runs")
    dsoc = soc_final - soc_initial
    keep = (np.arange(len(dsoc)) != nominal) | fit_nominal
    x, y = dsoc[keep], fuel_kg[keep]
    if len(x) < 2 or np.ptp(x) < 1e-9:
        raise ValueError(f"soc_correction: need at least two runs with different dSOC, got dsoc={x.tolist()}")
    k_eq, intercept = np.polyfit(x, y, 1)  # least squares, Fig. 8
    r2 = 1.0 - float(np.sum((y - (k_eq * x + intercept)) ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-300))
    soc_o, fuel_o = float(soc_final[nominal]), float(fuel_kg[nominal])
    fuel_e = fuel_o + k_eq * (soc_ref - soc_o)  # move along the slope to the reference final SOC
    return SOCCorrection(float(k_eq), float(intercept), soc_o, fuel_o, float(soc_ref), float(fuel_e), x, y, r2)


def correction_validity(corr: SOCCorrection, soc_initial, soc_final, params: hm.HEVParams | None = None,
                        r2_min: float = EvalConfig.r2_min) -> tuple[bool, str | None]:
    """(valid, reason): whether Fuel_e is a SOC correction one can trust, else (False, the first failed check).
    Invalid: k_eq <= 0 (charging would save fuel: the runs do not span a line), R^2 < r2_min (poor fit), or a run
    that ends outside [SOC_min, SOC_max] (the line is fitted to runs that broke the SOC constraint)."""
    p = params or hm.HEVParams()
    soc_initial, soc_final = np.asarray(soc_initial, float), np.asarray(soc_final, float)
    where = f"SOC_o {corr.soc_o:.3f}, Fuel_o {corr.fuel_o:.4f} kg"
    if not corr.k_eq > 1e-9:  # [kg per unit SOC]; 1e-9, not 0: a flat line fitted in floating point
        return False, f"k_eq {corr.k_eq:.2f} <= 0 ({where})"
    if not corr.r2 >= r2_min:
        return False, f"R^2 {corr.r2:.2f} < {r2_min} of the SOC fit ({where})"
    if not p.soc_min <= corr.soc_o <= p.soc_max:
        return False, f"SOC_o {corr.soc_o:.3f} outside the window (Fuel_o {corr.fuel_o:.4f} kg)"
    outside = np.flatnonzero((soc_final < p.soc_min) | (soc_final > p.soc_max))
    if outside.size:
        i = int(outside[0])
        return False, f"the run from SOC {soc_initial[i]:.2f} ended at {soc_final[i]:.3f}, outside the window"
    return True, None


# --- Tables 3 and 4 -----------------------------------------------------------------------------------------

def evaluate(policy: Policy, cycle_name: str, dp_result, algo: str = "", seed=None,
             params: hm.HEVParams | None = None, config: EvalConfig | None = None,
             time_policy: bool = True, return_trajectory: bool = False):
    """Sec. 5.3 evaluation of one policy on one cycle: the 7 runs, the SOC correction, the Table 3/4 row.
    dp_result: anything with ``fuel_kg`` [kg] and ``soc_final`` [-] (``dp.DPResult``): the reference.
    Returns a dict with cycle, algo, seed, soc_o, fuel_o_kg, soc_e, fuel_e_kg, gap, violations {tm, omega,
    soc} and psi of the nominal run, exec_ms_per_step (NaN unless ``time_policy``), k_eq_kg_per_soc, r2, the fit
    points (fit_soc0, fit_dsoc, fit_fuel_kg), and valid / reason (``correction_validity``, or a gap below DP's
    optimum by more than ``EvalConfig.below_dp``); with
    ``return_trajectory`` also the 7-run Trajectory. A DP reference solved on other physics
    (``loss_on_regen``) than ``params`` is a ValueError: the gap would compare two different trucks."""
    params = params or hm.HEVParams()
    config = config or EvalConfig()
    for name in ("fuel_kg", "soc_final"):
        if not hasattr(dp_result, name):
            raise TypeError(f"dp_result: needs attribute {name!r} (a dp.DPResult), got {type(dp_result).__name__}")
    if getattr(dp_result, "loss_on_regen", params.loss_on_regen) != params.loss_on_regen:
        raise ValueError(f"dp_result: solved with loss_on_regen={dp_result.loss_on_regen}, but the policy is "
                         f"evaluated with loss_on_regen={params.loss_on_regen}")
    soc0s = correction_soc0s(params, config)
    traj = rollout(policy, cycle_name, soc0s, params, time_policy=time_policy)
    corr = soc_correction(traj.soc0, traj.soc_final, traj.fuel_kg, float(dp_result.soc_final), nominal=0,
                          fit_nominal=config.fit_nominal)
    valid, reason = correction_validity(corr, traj.soc0, traj.soc_final, params, config.r2_min)
    gap = corr.fuel_e / float(dp_result.fuel_kg) - 1.0
    if valid and gap < -config.below_dp:
        valid, reason = False, (f"Fuel_e {corr.fuel_e:.4f} kg is {-gap:.2%} below DP's optimum "
                                f"{float(dp_result.fuel_kg):.4f} kg, beyond the grid's {config.below_dp:.1%}: not "
                                "the optimum of this run's problem, or the SOC correction extrapolates")
    row = {"cycle": cycle_name, "algo": algo, "seed": seed, "soc_o": corr.soc_o, "fuel_o_kg": corr.fuel_o,
           "soc_e": corr.soc_e, "fuel_e_kg": corr.fuel_e, "gap": gap,
           "violations": {"tm": int(traj.psi_tm[0]), "omega": int(traj.psi_omega[0]), "soc": int(traj.psi_soc[0])},
           "psi": int(traj.psi[0]), "exec_ms_per_step": traj.exec_ms_per_step, "k_eq_kg_per_soc": corr.k_eq,
           "r2": corr.r2, "fit_soc0": traj.soc0.tolist(), "fit_dsoc": (traj.soc_final - traj.soc0).tolist(),
           "fit_fuel_kg": traj.fuel_kg.tolist(), "fuel_dp_kg": float(dp_result.fuel_kg), "valid": valid,
           "reason": reason}
    return (row, traj) if return_trajectory else row


def format_row(row: dict) -> str:
    """One human-readable Table 3/4 line (a second line warns when the SOC correction is invalid)."""
    v = row["violations"]
    line = (f"{row['cycle']:<8} {row['algo']:<10} seed={row['seed']!s:<5} SOC_o={row['soc_o']:.4f} "
            f"Fuel_o={row['fuel_o_kg']:.4f} kg SOC_e={row['soc_e']:.4f} Fuel_e={row['fuel_e_kg']:.4f} kg "
            f"gap={row['gap']:+.2%} psi_Tm={v['tm']} psi_omega={v['omega']} psi_soc={v['soc']} "
            f"k_eq={row['k_eq_kg_per_soc']:.3f} kg/SOC exec={row['exec_ms_per_step']:.3f} ms/step")
    return line if row.get("valid", True) else line + "\n" + invalid_warning(row)


def invalid_warning(row: dict) -> str:
    """The warning line of a row whose SOC correction is invalid."""
    return f"warning: invalid SOC correction ({row['reason']}): read Fuel_o and psi, not Fuel_e and the gap"


def jsonable(x):
    """``x`` with numpy types made plain and every non-finite float made None, so ``json.dumps`` writes strict JSON."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x
