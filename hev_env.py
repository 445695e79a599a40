"""The constrained MDP of paper Sec. 4.3 (Eqs. 34-38) on the physics of ``hev_model``.

Paper map
---------
Eq. (34)      observation s = [v, a, T_w, SOC, i_g, clutch]     -> ``HEVVecEnv._obs``
Eq. (35)      composite action -> gear, clutch, engine torque    -> ``hev_model.decode_action`` in ``HEVVecEnv.step``
Eq. (36)      reward -m_f dot (scaled: ``EnvConfig.reward_scale``) -> ``HEVVecEnv.step``
Eqs. (37)-(38) cost c_t and the violation indicators            -> ``hev_model.StepResult.cost``, ``info["cost_*"]``
Sec. 5.1      reset: SOC_0 ~ U[SOC_min, SOC_max], a random start -> ``HEVVecEnv.reset``

``HEVVecEnv`` runs N episodes in lockstep on numpy arrays; ``HEVEnv`` is its N = 1 view with the Safety-Gymnasium
step ``(obs, reward, cost, terminated, truncated, info)``. ``snapshot`` / ``restore`` (the episodes' state and
their generators) let a trainer stop and continue mid-cycle. Gymnasium views and registration: ``hev_gym``."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import cycles as cycles_mod
import hev_model as hm
from hev_model import (N_GEARS, HEVParams, decode_action, initial_gear, step_physics,
                       wheel_torque)

@dataclass
class EnvConfig:
    """Settings of the environment."""

    cycle: str = "whvc"
    """Driving cycle: a name or a path to a time_s,speed_kmh CSV (``cycles.load``); Sec. 5.1 trains on the WHVC
    urban part."""
    reward_scale: float = 1000.0
    """Our choice: reward = -m_f dot * reward_scale, i.e. grams of fuel per 1 s step (Eq. 36 is in kg/s)."""
    random_reset: bool = True
    """Sec. 5.1: initial SOC ~ U[SOC_min, SOC_max] and start time ~ U over the cycle at each reset."""
    mix: tuple = ()
    """Beyond the paper (our choice, for training off one trace): further cycles of ``cycle``'s length; with
    ``random_reset`` each episode drives one of ``cycle`` and these, drawn uniformly at its reset."""

    def __post_init__(self):
        if not isinstance(self.cycle, (str, Path)) or not str(self.cycle):
            raise ValueError(f"cycle: expected a cycle name or a CSV path, got {self.cycle!r}")
        if not (isinstance(self.reward_scale, (int, float, np.number)) and math.isfinite(self.reward_scale)
                and self.reward_scale > 0):
            raise ValueError(f"reward_scale must be a finite number > 0, got {self.reward_scale!r}")
        if not isinstance(self.random_reset, (bool, np.bool_)):
            raise ValueError(f"random_reset must be True or False, got {self.random_reset!r}")
        n_steps = cycles_mod.load(self.cycle).n_steps  # a CycleError (ValueError) names the cycle, file and row
        for name in self.mix:
            if cycles_mod.load(name).n_steps != n_steps:
                raise ValueError(f"mix: {name!r} has {cycles_mod.load(name).n_steps} intervals, the cycle "
                                 f"{self.cycle!r} {n_steps}: the episodes of one batch end together")


RESET_OPTIONS = ("soc0", "start")


MAX_ENVS = 1_000_000  # our choice: each environment holds a generator of about 1 kB besides its state


def _option(options: dict, key: str, n: int, kind: type) -> np.ndarray:
    """A reset option as n numbers of ``kind`` (one for all, or one each); booleans, strings, non-integers for int,
    NaN and wrong lengths are a ValueError naming the option."""
    v = np.asarray(options[key])
    ok = v.dtype.kind in ("iu" if kind is int else "iuf") and v.shape in ((), (n,)) and np.all(np.isfinite(v))
    if not ok:
        raise ValueError(f"options[{key!r}]: expected one {'integer' if kind is int else 'number'} or {n}, got "
                         f"{options[key]!r}")
    return np.broadcast_to(v, (n,))


def _reset_options(options: dict | None, n: int, n_steps: int) -> dict:
    """``reset``'s options checked: {"soc0": (n,) in [0, 1], "start": (n,) in [0, n_steps)} where given; a bad one is
    a ValueError naming it."""
    options = {} if options is None else options
    if not isinstance(options, dict):
        raise ValueError(f"options: expected a dict; valid keys: {', '.join(RESET_OPTIONS)}, got {options!r}")
    if set(options) - set(RESET_OPTIONS):
        raise ValueError(f"options: unknown key(s) {sorted(set(options) - set(RESET_OPTIONS))}; valid keys: "
                         f"{', '.join(RESET_OPTIONS)}")
    fixed = {k: _option(options, k, n, kind) for k, kind in (("soc0", float), ("start", int)) if k in options}
    if "soc0" in fixed and not np.all((fixed["soc0"] >= 0.0) & (fixed["soc0"] <= 1.0)):
        raise ValueError(f"options['soc0'] must lie in [0, 1], got {options['soc0']}")
    if "start" in fixed and not np.all((fixed["start"] >= 0) & (fixed["start"] < n_steps)):
        raise ValueError(f"options['start'] must lie in [0, {n_steps}), got {options['start']}")
    return fixed


def _seeds(seed, n: int) -> list:
    """``reset``'s seed as n non-negative integers (an int: seed + i for env i; or a list of n)."""
    is_seed = lambda s: isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0  # noqa: E731
    seeds = list(seed) if isinstance(seed, (list, tuple, np.ndarray)) else [seed + i for i in range(n)] \
        if is_seed(seed) else None
    if seeds is not None and len(seeds) != n:
        raise ValueError(f"seed: expected {n} seeds, got {len(seeds)}")
    if seeds is None or not all(map(is_seed, seeds)):
        raise ValueError(f"seed: expected a non-negative integer or a list of {n}, got {seed!r}")
    return seeds


def _check_snapshot(state: dict, n: int, n_steps: int, n_traces: int) -> np.ndarray:
    """``restore``'s state checked, entry by entry (a state no episode can be in is a ValueError naming the entry);
    returns its trace indices (absent: a snapshot taken before ``mix`` existed, all 0)."""
    for k, low, high in (("start", 0, n_steps - 1), ("gear", 0, N_GEARS - 1), ("clutch", 0, 1), ("soc", 0.0, 1.0)):
        v = np.asarray(state[k])
        if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < low) or np.any(v > high):
            raise ValueError(f"restore: state[{k!r}] must be {n} values in [{low}, {high}], got {state[k]!r}")
    if not 0 <= int(state["t"]) < n_steps:
        raise ValueError(f"restore: state['t'] must lie in [0, {n_steps}), got {state['t']!r}")
    trace = np.asarray(state.get("trace", np.zeros(n)))
    if trace.shape != (n,) or np.any(trace < 0) or np.any(trace >= n_traces):
        raise ValueError(f"restore: state['trace'] must be {n} trace indices in [0, {n_traces}), got "
                         f"{state.get('trace')!r}")
    if "rngs" in state and len(state["rngs"]) != n:
        raise ValueError(f"restore: state['rngs'] must hold {n} generator states, got {len(state['rngs'])}")
    return trace.astype(np.intp)


class HEVVecEnv:
    """N independent episodes in lockstep on numpy arrays (same physics calls as the scalar env).
    ``step`` returns ``(obs, reward, cost, terminated, truncated, info)`` with leading dimension N. All episodes
    have the cycle's length, so all end together; the next ``step`` after the end needs a ``reset`` (the trainer
    resets at the cycle's end; ``hev_gym.HEVVectorEnv`` resets by itself)."""

    def __init__(self, num_envs: int, config: EnvConfig | None = None, params: HEVParams | None = None):
        if not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool) and
                1 <= num_envs <= MAX_ENVS):
            raise ValueError(f"num_envs: must be an integer in 1..{MAX_ENVS}, got {num_envs!r}")
        self.num_envs, self.config, self.params = num_envs, config or EnvConfig(), params or HEVParams()
        self.cycle = cycles_mod.load(self.config.cycle)
        self.cursor = cycles_mod.Cursor(self.cycle)
        # the traces an episode may drive (``mix``), stacked: (K, n_steps); env i drives trace ``self.trace[i]``
        traces = [self.cursor, *(cycles_mod.Cursor(cycles_mod.load(name)) for name in self.config.mix)]
        self._v0, self._a, self._v = (np.stack([getattr(t, k) for t in traces]) for k in ("v0", "a", "v"))
        self.trace = np.zeros(num_envs, dtype=np.intp)
        self._rngs = [np.random.default_rng() for _ in range(num_envs)]
        self._needs_reset = True

    # --- state -------------------------------------------------------------------------------------------
    def interval(self) -> tuple[np.ndarray, np.ndarray]:
        """(interval-mean speed [m/s], acceleration [m/s^2]) of the interval each episode is about to drive, on its
        own trace: what ``step`` drives and what a model-based controller may read."""
        return self._v[self.trace, self.idx], self._a[self.trace, self.idx]

    def observation(self) -> np.ndarray:
        """Eq. (34): s = [v, a, T_w, SOC, i_g, clutch] with v, a, T_w of the interval about to be driven (N, 6), in SI
        units and float64: what ``step`` and ``reset`` return, and what a model-based controller reads between them."""
        p, (v, a) = self.params, self.interval()
        return np.stack([self._v0[self.trace, self.idx], a, wheel_torque(p, v, a), self.soc,
                         p.gear_ratios[self.gear], self.clutch.astype(float)], axis=-1)

    def reset(self, seed: int | list | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start N episodes. ``seed``: int (env i gets seed + i) or a list of N seeds.
        ``options``: ``{"soc0": float or (N,), "start": int or (N,)}`` fixes the initial SOC and start index."""
        n, p, c = self.num_envs, self.params, self.cursor
        fixed = _reset_options(options, n, c.n_steps)
        if seed is not None:
            self._rngs = [np.random.default_rng(s) for s in _seeds(seed, n)]
        soc0, start, trace = np.full(n, p.soc0), np.zeros(n, dtype=np.intp), np.zeros(n, dtype=np.intp)
        for i, rng in enumerate(self._rngs if self.config.random_reset else ()):  # the draws of N scalar envs
            soc0[i], start[i] = rng.uniform(p.soc_min, p.soc_max), rng.integers(0, c.n_steps)
            if self.config.mix:
                trace[i] = rng.integers(0, len(self._v))
        soc0[:], start[:] = fixed.get("soc0", soc0), fixed.get("start", start)
        self.start, self.t, self.idx, self.soc, self.trace = start, 0, start.copy(), soc0, trace
        self.gear, self.clutch = initial_gear(p, self._v[trace, start]), np.zeros(n, dtype=np.intp)
        self._needs_reset = False
        info = {"soc": self.soc.copy(), "start": start.copy()}
        return self.observation(), {**info, "trace": trace.copy()} if self.config.mix else info

    def snapshot(self) -> dict:
        """The episodes' state (for resumable training): start index, step, SOC, gear, clutch as arrays, and
        ``rngs``, the state of each environment's generator (the next resets' draws)."""
        return {"start": self.start.copy(), "t": np.array(self.t), "soc": self.soc.copy(),
                "gear": self.gear.copy(), "clutch": self.clutch.copy(), "trace": self.trace.copy(),
                "rngs": [r.bit_generator.state for r in self._rngs]}

    def restore(self, state: dict) -> np.ndarray:
        """Continue from a ``snapshot`` (``rngs`` optional: without it the generators are left as they are); returns
        the observation. A state that no episode can be in is a ValueError naming the entry."""
        trace = _check_snapshot(state, self.num_envs, self.cursor.n_steps, len(self._v))
        self.start, self.gear, self.clutch = (np.asarray(state[k], dtype=np.intp) for k in ("start", "gear", "clutch"))
        self.t, self.soc, self.trace = int(state["t"]), np.asarray(state["soc"], dtype=float), trace
        self.idx = (self.start + self.t) % self.cursor.n_steps
        for r, g in zip(self._rngs, state.get("rngs", ())):
            r.bit_generator.state = g
        self._needs_reset = False
        return self.observation()

    def step(self, action: np.ndarray, _checked: bool = False):
        """One interval for all N: decode the action (Eq. 35), the physics (Eqs. 27-31), reward (Eq. 36), cost
        (Eq. 37); ``info`` holds every physical quantity of the interval as an (N,) array."""
        if self._needs_reset:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset()")
        if not _checked:
            action = check_action(action, (self.num_envs,))
        p, c = self.params, self.cursor
        v, a = self.interval()
        gear, clutch, shift, t_e = decode_action(p, action, self.gear, v)
        res = step_physics(p, v, a, gear, clutch, t_e, self.soc, c.dt)
        d = res.drive
        info = {
            "t_w": d.t_w, "t_e": d.t_e, "t_m": d.t_m, "t_b": d.t_b, "omega": d.omega, "omega_e": d.omega_e,
            "gear": gear + 1, "clutch": clutch, "shift": shift, "fuel_rate": d.fuel_rate, "i_b": res.i_b,
            "p_batt": d.p_batt, "soc": res.soc_next, "soc_prev": self.soc, "v": v, "a": a,
            "cost_omega": res.cost_omega, "cost_tm": res.cost_tm, "cost_soc": res.cost_soc,
        }
        reward = -d.fuel_rate * self.config.reward_scale  # Eq. (36), scaled
        # our choice: SOC is held in [0, 1] (the battery map's range); leaving [SOC_min, SOC_max] is already a
        # violation, and at the physical bounds the energy balance of the pack no longer holds
        self.soc = np.minimum(np.maximum(res.soc_next, 0.0), 1.0)
        self.gear, self.clutch, self.t = gear, clutch, self.t + 1
        self.idx = (self.start + self.t) % c.n_steps
        self._needs_reset = self.t >= c.n_steps  # all episodes end together: truncated at the cycle's end
        return (self.observation(), reward, res.cost, np.zeros(self.num_envs, dtype=bool),  # res.cost: Eq. (37)
                np.full(self.num_envs, self._needs_reset), info)


class HEVEnv:
    """One episode: the Safety-Gymnasium API ``step -> (obs, reward, cost, terminated, truncated, info)``; a thin
    view on ``HEVVecEnv`` with N = 1, so scalar and vectorized runs share every line of physics."""

    def __init__(self, config: EnvConfig | None = None, params: HEVParams | None = None):
        self.vec = HEVVecEnv(1, config, params)  # the state of the episode: what a model-based controller reads
        self.config, self.params, self.cycle = self.vec.config, self.vec.params, self.vec.cycle
        self.n_steps = self.vec.cursor.n_steps

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.vec.reset(seed=None if seed is None else [seed], options=options)
        return obs[0], {k: v[0] for k, v in info.items()}

    def step(self, action: np.ndarray):
        action = check_action(action, ())
        obs, reward, cost, term, trunc, info = self.vec.step(action[None], _checked=True)
        return (obs[0], float(reward[0]), float(cost[0]), bool(term[0]), bool(trunc[0]),
                {k: v[0] for k, v in info.items()})


# --- The reward an agent learns from, and the action check ------------------------------------------------

def check_action(action: np.ndarray, batch_shape: tuple) -> np.ndarray:
    """Validate an action array: shape ``batch_shape + (7,)``, finite. Raises ValueError naming the problem."""
    action = np.asarray(action, dtype=float)
    expected = tuple(batch_shape) + (hm.ACTION_DIM,)
    if action.shape != expected:
        raise ValueError(f"action: expected shape {expected}, got {action.shape}")
    if not np.all(np.isfinite(action)):
        bad = np.argwhere(~np.isfinite(action))[0]
        raise ValueError(f"action: NaN or infinite entry at index {tuple(int(i) for i in bad)}")
    return action


def soc_potential(p: HEVParams, soc: np.ndarray, value: float = hm.K_EQ, slope: float = 1.0) -> np.ndarray:
    """Phi(SOC) [kg]: the fuel-equivalent value of the stored charge, the integral of the price
    value * (1 - slope * (SOC - mid) / half), centred on the SOC window [soc_min, soc_max] (mid 0.6, half 0.2)."""
    mid, half = 0.5 * (p.soc_min + p.soc_max), 0.5 * (p.soc_max - p.soc_min)
    x = np.asarray(soc) - mid
    return value * (x - slope * x * x / (2.0 * half))


def soc_price_reward(p: HEVParams, reward: np.ndarray, soc_prev: np.ndarray, soc: np.ndarray, dt: float,
                     reward_scale: float, value: float = hm.K_EQ, slope: float = 1.0) -> np.ndarray:
    """The project's training reward: Eq. (36)'s ``reward`` less the fuel value of the SOC drawn in the step,
    r - (Phi(SOC_prev) - Phi(SOC)) / dt * reward_scale. Our choice (decision 15, docs/decisions.md): it telescopes,
    so an episode's sum is Eq. (36)'s plus Phi(SOC_end) - Phi(SOC_start), the SOC correction Sec. 5.3 applies after."""
    drawn = soc_potential(p, soc_prev, value, slope) - soc_potential(p, soc, value, slope)  # [kg]
    return reward - drawn / dt * reward_scale


def training_reward(p: HEVParams, reward: np.ndarray, info: dict, dt: float, reward_scale: float,
                    value: float = hm.K_EQ, slope: float = 1.0, p_ref: float | None = None) -> np.ndarray:
    """The reward an agent learns from, the one home of it: Eq. (36)'s ``reward`` less the fuel value of the SOC drawn
    (``soc_price_reward``; value 0: Eq. 36 as printed), less, with ``p_ref`` (PASAC), the penalty of Eqs. (40)-(43)."""
    train_rew = soc_price_reward(p, reward, info["soc_prev"], info["soc"], dt, reward_scale, value, slope)
    if p_ref is not None:  # Eq. (40): the penalty enters PASAC's reward
        penalty = hm.penalty(p, info["soc"], info["cost_omega"], info["cost_tm"], p_ref)  # [kg/s]
        train_rew = train_rew - penalty * reward_scale
    return train_rew
