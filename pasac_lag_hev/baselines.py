"""Real-time baselines for the parallel hybrid truck: adaptive ECMS and a rule-based electric-assist strategy.

The paper compares PASAC-Lag with DP (offline optimum) and PASAC only. These two controllers are the causal,
real-time references an engineer would ask for next: an adaptive equivalent consumption minimization strategy
(A-ECMS) and the kind of rule-based controller a production truck ships with. Both run through
``evaluation.rollout`` / ``evaluation.evaluate`` as policies ``policy(obs (N, 6), env) -> action (N, 7)`` on
exactly the physics of ``hev_model`` (the candidate physics of ECMS are DP's stage tables, ``dp.stage_tables``).
A third, ``LearnedECMS``, is ECMS with the equivalence factor set, or the A-ECMS factor corrected
(``ECMSParams.s_residual``), at every step by a learned actor (an RL-tuned ECMS); ``FactorAction`` is the Gymnasium
env it learns on, whose action is that number (``studies/ablation.py``, rl-ecms).

Paper map
---------
Eq. (32)           minimize sum of m_f dot                        -> the fuel term of the ECMS Hamiltonian
Eq. (33)           operating constraints                          -> candidates excluded by ECMS / kept by rules
Eq. (31)           battery current and SOC                        -> ``hev_model.battery`` (SOC window, I_b)
Eq. (35)           composite action [T_e, zeta, rho]              -> ``hev_model.encode_action``
Sec. 4.3           regeneration first when braking                -> ``hev_model.drivetrain`` (both policies)
Sec. 5.1           DP input grid: (shift, clutch, T_e in 5 Nm)     -> ``dp.stage_tables`` (reused by ECMS)

Symbols (code, unit)
--------------------
ECMS Hamiltonian per step H = m_f dot * dt + s * P_ch * dt / Q_lhv  [kg]; m_f dot -> fuel [kg/s];
P_ch = E(SOC) * I_b -> p_chem [W] (battery chemical power, > 0 discharging); Q_lhv -> lhv [J/kg];
s -> s [-] equivalence factor, s = s0 + k_p * (soc_target - SOC) (A-ECMS, proportional SOC feedback);
omega -> omega [rad/s] shaft speed; T_e,d -> t_e [Nm]; T_m -> t_m [Nm]; SOC -> soc [-].

Our choices (decisions 32-33, docs/decisions.md) stand where they are made: the chemical power in H
(``hamiltonian``), Q_lhv (``ECMSParams.lhv``), the candidates, their fallback and tie-breaks (``choose``,
``_least_violating``, ``SHIFT_ORDER``), the online stage tables (``stage``), the WHVC-only calibration
(``calibrate.calibrate_ecms``), the range of a learned factor (``ECMSParams.s_range``, decision 32a) and of a learned
correction (``ECMSParams.s_residual``, decision 32b).

ECMS's calibration on WHVC and its command line: ``pasac_lag_hev/calibrate.py``; evaluation:
``python -m pasac_lag_hev.policies --baseline ecms``.
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from pasac_lag_hev import cycles as cycles_mod, dp as dp_mod, hev_env as he, hev_model as hm

#: the baselines by name (``make``)
NAMES = ("ecms", "rule")

#: the shift commands ECMS tries, in tie-break order (our choice: ties go to "no shift")
SHIFT_ORDER = np.array([0, -1, 1])


# --- Adaptive ECMS ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ECMSParams:
    """Settings of the adaptive ECMS (s = s0 + k_p * (soc_target - SOC))."""

    s0: float = 1.9
    """Equivalence factor at the target SOC [-] (calibrated on WHVC by ``calibrate_ecms``)."""
    k_p: float = 5.0
    """Proportional SOC feedback gain [1 per unit SOC] (calibrated on WHVC by ``calibrate_ecms``)."""
    soc_target: float = hm.SOC_0
    """Target SOC [-] (our choice: the nominal SOC_0 of Table 3, so a charge-sustaining run ends near it)."""
    lhv: float = 42.5e6
    """Diesel (C14.4H24.9) lower heating value Q_lhv [J/kg] (Ferguson & Kirkpatrick, *Internal Combustion Engines:
    Applied Thermosciences*, fuel property table); it only sets the unit of s (s / Q_lhv is what is calibrated)."""
    te_step: float = 5.0
    """Engine torque grid step [Nm] (Sec. 5.1, DP's discretization, so ECMS chooses from DP's input grid)."""
    s_range: tuple = (0.0, 4.0)
    """Range of a learned equivalence factor (``LearnedECMS``, ``FactorAction``) [-] (our choice: from free battery
    energy to about twice the calibrated s0)."""
    s_residual: float | None = None
    """Half-width of a learned correction to the A-ECMS factor [-]: s = s(SOC) + a * s_residual, so a = 0 is this
    ECMS (``LearnedECMS``, ``FactorAction``); None: a sets s itself over ``s_range``."""


class ECMS:
    """Adaptive ECMS policy: at every step the DP-grid candidate of least H = fuel + s * P_ch * dt / Q_lhv.
    ``ECMS(params)(obs, env) -> action (N, 7)``; ``choose(obs, env)`` returns the decision itself. It reads the
    current demand (v, a) from the observation and the gear and SOC from the env, nothing of the future."""

    def __init__(self, params: ECMSParams | None = None):
        self.params = params or ECMSParams()

    def stage(self, obs: np.ndarray, env: he.HEVVecEnv) -> dp_mod.StageTables:
        """DP's stage tables of the interval about to be driven, one row per env: (N, 6, U) arrays, computed online
        from the current demand (v0, a of the observation) as a one-interval cycle, so the per-step execution time
        includes the candidate physics; equal demands in a batch are computed once."""
        p, dt = env.params, env.cursor.dt
        demand, inverse = np.unique(np.asarray(obs, dtype=float)[:, :2], axis=0, return_inverse=True)
        rows = []
        for v0, a in demand:
            speed = np.array([v0, v0 + a * dt])  # [m/s] interval start and end
            interval = cycles_mod.Cycle("ecms_step", np.array([0.0, dt]), speed, np.array([a, 0.0]))
            rows.append(dp_mod.stage_tables(p, interval, self.params.te_step))
        inverse = inverse.reshape(-1)  # env i has demand row inverse[i]
        per_env = {k: np.concatenate([getattr(t, k) for t in rows])[inverse]
                   for k in ("fuel", "p_batt", "feasible", "v", "a")}
        return rows[0]._replace(cycle=env.cycle.name, **per_env)

    def equivalence_factor(self, soc: np.ndarray) -> np.ndarray:
        """s(SOC) [-]: the A-ECMS proportional feedback around the target SOC."""
        q = self.params
        return q.s0 + q.k_p * (q.soc_target - soc)

    def learned_factor(self, action: np.ndarray, soc: np.ndarray) -> np.ndarray:
        """s (N,) of an actor's actions a (N, 1) in [-1, 1] at the envs' SOC (N,): ``factor_of`` over ``s_range``, or
        the A-ECMS feedback plus a * ``s_residual``."""
        q = self.params
        if q.s_residual is None:
            return factor_of(action, q.s_range)
        a = np.clip(np.asarray(action, dtype=float).reshape(-1), -1.0, 1.0)
        return self.equivalence_factor(np.asarray(soc, dtype=float).reshape(-1)) + q.s_residual * a

    def hamiltonian(self, obs: np.ndarray, env: he.HEVVecEnv, tab: dp_mod.StageTables | None = None,
                    s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H [kg] over the candidates (N, 3 shifts in SHIFT_ORDER, U inputs), admissible mask, new gears (N, 3).
        ``s``: the equivalence factor of each env (N,), instead of the A-ECMS feedback ``equivalence_factor``."""
        p = env.params
        tab = self.stage(obs, env) if tab is None else tab
        rows = np.arange(len(env.gear))[:, None]
        gears = np.clip(env.gear[:, None] + SHIFT_ORDER[None, :], 0, hm.N_GEARS - 1)  # (N, 3)
        fuel = tab.fuel[rows, gears]  # (N, 3, U) [kg per step]
        p_batt = tab.p_batt[rows, gears]  # (N, 3, U) [W] terminal power
        soc = env.soc[:, None, None]
        soc_next, i_b, over_power = hm.battery(p, soc, p_batt, tab.dt)  # Eq. (31)
        ocv, _ = hm.battery_ocv_r(p, soc)
        p_chem = ocv * i_b  # [W] chemical power E * I_b: E * I_b * dt = -E * Q_max * dSOC exactly (Eq. 31),
        # so s prices the SOC change itself and the resistive loss is charged to the candidate that causes it
        s = self.equivalence_factor(soc) if s is None else np.asarray(s, dtype=float).reshape(-1, 1, 1)
        h = fuel + s * p_chem * tab.dt / self.params.lhv  # [kg] fuel + equivalent fuel of the SOC change
        admissible = tab.feasible[rows, gears] & ~over_power & (soc_next >= p.soc_min) & (soc_next <= p.soc_max)
        return h, admissible, gears

    def choose(self, obs: np.ndarray, env: he.HEVVecEnv, s: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The ECMS decision: (new gear index, shift, clutch, t_e [Nm]), each (N,). Candidates: DP's input grid in the
        three gears reachable in one step; ties go to "no shift", then to the lower input index."""
        tab = self.stage(obs, env)
        h, admissible, gears = self.hamiltonian(obs, env, tab, s)
        n, _, n_u = h.shape
        score = np.where(admissible, h, np.inf).reshape(n, -1)
        best = np.argmin(score, axis=1)  # first minimum: no shift before down/up, lower input first
        for i in np.flatnonzero(~admissible.reshape(n, -1).any(axis=1)):
            best[i] = self._least_violating(env, tab, i, h[i], gears[i])
        j, u = np.divmod(best, n_u)
        return gears[np.arange(n), j], SHIFT_ORDER[j], tab.clutch[u], tab.t_e[u]

    @staticmethod
    def _least_violating(env: he.HEVVecEnv, tab: dp_mod.StageTables, i: int, h: np.ndarray, gears: np.ndarray) -> int:
        """No admissible candidate for env i: fewest Eq. (37) violations, then the SOC closest to the window,
        then least H (flat index). The middle rule keeps a SOC outside the window from drifting further."""
        p = env.params
        res = hm.step_physics(p, tab.v[i], tab.a[i], gears[:, None], tab.clutch[None, :], tab.t_e[None, :],
                              env.soc[i], tab.dt)
        cost = np.where(res.drive.viol_te, np.inf, res.cost)  # (3, U); T_e beyond its maximum cannot be encoded
        outside = hm.soc_outside(p, res.soc_next)  # [-] distance to the window
        order = np.lexsort((h.ravel(), outside.ravel(), cost.ravel()))  # last key first: cost, outside, H
        return int(order[0])

    def __call__(self, obs: np.ndarray, env: he.HEVVecEnv, s: np.ndarray | None = None) -> np.ndarray:
        gear, shift, clutch, t_e = self.choose(obs, env, s)
        v = env.interval()[0]  # [m/s] interval-mean speed of the interval about to be driven
        t_max = hm.max_driving_torque(env.params, hm.engine_speed(env.params, v, gear, clutch))
        return hm.encode_action(env.params, shift, clutch, np.where(clutch > 0, t_e / t_max, 0.0))


# --- ECMS with a learned equivalence factor (an RL-tuned ECMS) ----------------------------------------------

def factor_of(action: np.ndarray, s_range: tuple = ECMSParams.s_range) -> np.ndarray:
    """The equivalence factor s (N,) of actions a (N, 1) in [-1, 1]: s = s_low + (a + 1) / 2 * (s_high - s_low)."""
    lo, hi = s_range
    return lo + (np.clip(np.asarray(action, dtype=float).reshape(-1), -1.0, 1.0) + 1.0) / 2.0 * (hi - lo)


class LearnedECMS:
    """ECMS whose equivalence factor an actor sets at every step: ``LearnedECMS(actor)(obs, env) -> action (N, 7)``
    with ``actor(obs (N, 6)) -> a (N, 1)`` in [-1, 1] (``ECMS.learned_factor``). The one-step choice
    among the admissible candidates stays ECMS's, so the actor prices battery energy and ECMS keeps the constraints."""

    def __init__(self, actor, params: ECMSParams | None = None):
        self.actor, self.ecms = actor, ECMS(params)

    def __call__(self, obs: np.ndarray, env: he.HEVVecEnv) -> np.ndarray:
        return self.ecms(obs, env, self.ecms.learned_factor(self.actor(obs), env.soc))


class FactorAction(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """``HEVTruck-v0`` (``hev_gym.GymHEVEnv``, wrapped directly) with ECMS's equivalence factor as its action,
    a in [-1, 1]^1 (``ECMS.learned_factor``): each step executes ECMS's choice at that factor, so an agent of any
    library learns the factor (the training of ``LearnedECMS``)."""

    def __init__(self, env: gym.Env, params: ECMSParams | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, params=params)
        gym.ActionWrapper.__init__(self, env)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.ecms = ECMS(params)

    def action(self, action: np.ndarray) -> np.ndarray:
        vec = self.env.unwrapped.env.vec  # the episode's state: its exact (float64) demand, gear and SOC
        return self.ecms(vec.observation(), vec, self.ecms.learned_factor(action, vec.soc))[0]


# --- Rule-based electric-assist strategy --------------------------------------------------------------------

@dataclass(frozen=True)
class RuleParams:
    """Thresholds of the rule-based electric-assist strategy (our choice throughout: no rule set in the paper).
    Hand-set from the maps and looked at on WHVC only (the settings tried: docs/project_track.md, "ECMS, the
    RL-tuned ECMS and the rule-based controller")."""

    omega_up: float = 160.0
    """Upshift above this shaft speed [rad/s] (our choice: near the engine's best-BSFC speed of 150 rad/s, and
    90 rad/s of margin to omega_max = 250 for the one second until the next shift)."""
    omega_down: float = 110.0
    """Downshift below this shaft speed [rad/s], if the lower gear stays below omega_up (hysteresis)."""
    v_ev: float = 30.0 / 3.6
    """Motor alone below this speed [m/s] (our choice: 30 km/h, urban launch and creep)."""
    p_ev: float = 25e3
    """Motor alone below this shaft power [W] in the normal SOC band (our choice)."""
    p_ev_high: float = 50e3
    """Motor alone below this shaft power [W] when SOC is above soc_high (our choice: spend surplus charge)."""
    soc_low: float = 0.55
    """Below this SOC the engine charges and the motor drives alone only where the engine cannot engage [-]."""
    soc_high: float = 0.65
    """Above this SOC the engine never charges and the motor assists [-] (band around SOC_0 = 0.6)."""
    t_e_min: float = 100.0
    """Lower edge of the engine's efficient region, driving torque [Nm] (125 Nm brake torque: BSFC about
    230-250 g/kWh on the map; below it the motor charges instead of the engine running at part load)."""
    t_e_opt: float = 375.0
    """Engine driving torque on the efficient line [Nm] (400 Nm brake torque: the map's best BSFC, 186 g/kWh)."""
    tm_margin: float = 0.95
    """Fraction of the motor torque limits the rules plan with [-] (our choice: keeps T_m off its limits)."""


class RuleBased:
    """Rule-based electric-assist policy: acts on the observation, the env's gear and SOC, and the interval about to
    be driven (``env.interval()``).

    Rules, in order: (1) shift schedule by shaft speed with hysteresis, one gear per step;
    (2) braking or standstill: clutch open, regeneration first (``hev_model.drivetrain`` splits the brake);
    (3) motor alone at low speed and low power (or below idle speed) when SOC allows;
    (4) otherwise the engine engages on its efficient region: load following between t_e_min and t_e_opt, the
    motor charging below and assisting above; low SOC band: engine at t_e_opt (charging); high SOC band:
    engine at most the demand (no charging). The engine torque always leaves the motor within its limits.
    """

    def __init__(self, params: RuleParams | None = None):
        self.params = params or RuleParams()

    def __call__(self, obs: np.ndarray, env: he.HEVVecEnv) -> np.ndarray:
        q, p = self.params, env.params
        obs = np.asarray(obs, dtype=float)
        a, t_w, soc = obs[:, 1], obs[:, 2], obs[:, 3]
        v = env.interval()[0]  # [m/s] interval-mean speed of the interval about to be driven
        gear, n = env.gear, len(v)
        rows = np.arange(n)
        # the controller's model of the driveline: the motor-alone operating point in every gear
        ev = hm.drivetrain(p, v[:, None], a[:, None], np.arange(hm.N_GEARS)[None, :], np.zeros((1, 1), int),
                           np.zeros((1, 1)))
        omega_all = np.broadcast_to(ev.omega, (n, hm.N_GEARS))  # (N, 6) [rad/s]

        # (1) shift schedule by shaft speed
        omega_now = omega_all[rows, gear]
        omega_lower = omega_all[rows, np.maximum(gear - 1, 0)]
        up = (omega_now > q.omega_up) & (gear < hm.N_GEARS - 1)
        down = (omega_now < q.omega_down) & (gear > 0) & (omega_lower <= q.omega_up)
        shift = up.astype(int) - down.astype(int)
        new_gear = gear + shift
        t_shaft = np.broadcast_to(ev.t_m, (n, hm.N_GEARS))[rows, new_gear]  # [Nm] shaft torque demand (motor alone)
        omega = omega_all[rows, new_gear]
        t_m_min, t_m_max = hm.motor_limits(p, omega)
        p_shaft = t_shaft * omega  # [W]

        # (2) braking / standstill, (3) motor alone
        low_soc, high_soc = soc < q.soc_low, soc > q.soc_high
        p_ev = np.where(high_soc, q.p_ev_high, q.p_ev)
        motor_can = t_shaft <= q.tm_margin * t_m_max
        below_idle = omega < p.omega_e_idle  # engaging here would slip the clutch
        ev_mode = (t_w <= 0.0) | (motor_can & below_idle) | (motor_can & ~low_soc & (v < q.v_ev) & (p_shaft < p_ev))

        # (4) engine on its efficient region
        omega_e = hm.engine_speed(p, v, new_gear, np.ones(n, int))
        t_e_max = hm.max_driving_torque(p, omega_e)
        t_e = np.clip(t_shaft, q.t_e_min, q.t_e_opt)  # normal band: load following, motor charges / assists
        t_e = np.where(low_soc, np.maximum(t_shaft, q.t_e_opt), t_e)  # low band: efficient line, charging
        t_e = np.where(high_soc, np.clip(t_shaft, 0.0, q.t_e_opt), t_e)  # high band: no charging
        # keep the motor inside its limits: T_m = t_shaft - t_e in [margin * T_m,min, margin * T_m,max]
        t_e = np.clip(t_e, t_shaft - q.tm_margin * t_m_max, t_shaft - q.tm_margin * t_m_min)
        t_e = np.clip(t_e, 0.0, t_e_max)
        clutch = np.where(ev_mode, 0, 1)
        frac = np.where(ev_mode, 0.0, t_e / t_e_max)
        return hm.encode_action(p, shift, clutch, frac)


def make(name: str):
    """A baseline policy by name: 'ecms' (calibrated defaults) or 'rule'."""
    if name not in NAMES:
        raise ValueError(f"unknown baseline {name!r}; valid: {', '.join(NAMES)}")
    return ECMS() if name == "ecms" else RuleBased()
