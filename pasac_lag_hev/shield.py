"""A model-based safety layer: the nearest admissible composite action, one interval ahead (Eqs. 33-38).

Beyond the paper. Sec. 4.3 calls direct enforcement "not feasible due to system dynamics", but the three
constraints of Eq. (37) are one-step predictable: omega follows from v, a and the gear (Eq. 28), T_m from T_w,
the gear, the clutch and T_e (Eq. 29), the battery and the next SOC from T_m, omega and SOC (Eq. 31), all known
from the observation (Eq. 34) and the action (Eq. 35). So one batched call of ``hev_model.step_physics`` on
candidate actions says which are admissible; no formula of the powertrain is repeated here.

Paper map
---------
Eq. (34)        observation [v, a, T_w, SOC, i_g, rho]   -> ``obs`` (N, 6); the interval's mean speed is
                v + a * dt / 2 (a = (v_k+1 - v_k) / dt, as ``cycles.Cursor`` drives it)
Eq. (35)        composite action (6 scores, torque)      -> ``action`` (N, 7), read by ``hev_model.decode_action``
Eqs. (37)-(38)  I(omega), I(T_m), I(SOC)                 -> ``hev_model.StepResult`` costs

Symbols: k -> ``choice`` (the joint (shift, clutch) index of Eq. 19, 0..5); the torque entry action[6] -> ``u``
in [-1, 1] (Eq. 35 maps it to T_e,d in [0, T_e,max - T_e,i]).

Definitions
-----------
admissible: decoded from the observed state and stepped through ``step_physics``, I(omega) = I(T_m) = I(SOC) = 0.
nearest: the least (violated indicators, distance of the next SOC outside its window, rank of the choice in the
    actor's scores, |u - u_actor|), compared in that order: the actor's own choice whenever some torque makes it
    admissible, with the torque closest to its own; else its next-ranked choice. Why: argmax makes the scores a
    ranking, so their order is all the actor says about the discrete part; u is the one continuous coordinate it
    chose. The SOC distance is 0 for every admissible action; it matters only where none exists, and SOC is the
    one constraint whose violation carries over to the next interval, so there the way back into the window wins.
infeasible: no candidate is admissible; the action returned is then the nearest one (fewest violations first).

Method: the candidates are the 6 choices x (``n_grid`` values of u evenly on [-1, 1], plus the actor's own u);
a declutched choice takes only the actor's u (its engine idles, the torque is ignored). The least candidate is
then refined towards the actor's u: ``rounds`` times, ``n_refine`` points between it and its neighbour towards
u_actor, keeping the one nearest u_actor that is no worse. A clipped torque thus ends within
2 / (n_grid - 1) / (n_refine + 1)^rounds of the edge of its admissible interval (about 0.07 Nm by default); the
way back into the SOC window is found to the grid's resolution.
Candidates only propose: every action returned is one that ``step_physics`` checked on the observed state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from pasac_lag_hev import hev_env as he, hev_model as hm


@dataclass(frozen=True)
class ShieldConfig:
    """Settings of the safety layer."""

    n_grid: int = 33
    """Our choice: values of u per engaged choice, evenly on [-1, 1] (steps of 1/32 of T_e,d's range, <= 18 Nm)."""
    n_refine: int = 15
    """Our choice: points per refinement round between the chosen torque and its neighbour towards the actor's."""
    rounds: int = 2
    """Our choice: refinement rounds (each narrows the torque's distance to its admissible edge 16-fold)."""

    def __post_init__(self):
        for name, low in (("n_grid", 2), ("n_refine", 1), ("rounds", 0)):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise ValueError(f"ShieldConfig.{name} must be an integer >= {low}, got {value!r}")


class Shield:
    """``Shield(params, dt)(obs (N, 6), action (N, 7)) -> (action, info)``: the action when admissible, else the
    nearest admissible one (module docstring). ``info``: ``changed``, ``infeasible`` (N,) bool and ``cost`` (N,),
    the violated indicators the returned action is predicted to have (0 unless infeasible)."""

    def __init__(self, params: hm.HEVParams | None = None, dt: float = 1.0, config: ShieldConfig | None = None):
        if not (isinstance(dt, (int, float, np.number)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}")
        self.params, self.dt, self.config = params or hm.HEVParams(), float(dt), config or ShieldConfig()
        n_grid = self.config.n_grid
        self.grid = np.linspace(-1.0, 1.0, n_grid)
        # candidate columns: (choice, index into the grid or -1 for the actor's own u)
        cols = [(k, g) for k in range(hm.N_DISCRETE)
                for g in ([*range(n_grid), -1] if hm.CLUTCHES[k] else [-1])]
        self._choice, self._grid_index = (np.array(c) for c in zip(*cols))

    def state(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(interval-mean speed v [m/s], a [m/s^2], gear index, SOC) of an Eq. (34) observation (N, 6)."""
        obs = np.asarray(obs, dtype=float)
        if obs.ndim != 2 or obs.shape[1] != hm.OBS_DIM:
            raise ValueError(f"obs: expected shape (N, {hm.OBS_DIM}), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError(f"obs: row {int(np.argwhere(~np.isfinite(obs))[0, 0])}: NaN or infinite entry")
        ratios = self.params.gear_ratios
        gear = np.argmin(np.abs(obs[:, 4, None] - ratios), axis=1)
        off = ~np.isclose(ratios[gear], obs[:, 4], rtol=1e-6, atol=0.0)  # float32 observations pass
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise ValueError(f"obs: row {i}: i_g = {obs[i, 4]} is none of the gear ratios {ratios.tolist()}")
        return obs[:, 0] + 0.5 * obs[:, 1] * self.dt, obs[:, 1], gear, obs[:, 3]

    def predict(self, state: tuple, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Of candidate actions (N, M, 7) from ``state`` (N,): the violated Eq. (38) indicators (0..3) and the
        distance of the next SOC outside [SOC_min, SOC_max] [-], both (N, M)."""
        p = self.params
        v, a, gear, soc = (x[:, None] for x in state)
        new_gear, clutch, _, t_e = hm.decode_action(p, actions, gear, v)
        res = hm.step_physics(p, v, a, new_gear, clutch, t_e, soc, self.dt)
        return res.cost, hm.soc_outside(p, res.soc_next)

    @staticmethod
    def with_choice(action: np.ndarray, choice: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Copies (N, M, 7) of ``action`` (N, 7) whose argmax is ``choice`` (N, M) and whose torque is ``u``
        (N, M): the top score moves to the choice, the choice's score to the old top (the other scores keep their
        order; one tied with the top drops by one ulp)."""
        scores = action[:, :hm.N_DISCRETE]
        top = np.argmax(scores, axis=1)[:, None, None]
        top_value = np.take_along_axis(scores, top[:, :, 0], axis=1)[:, :, None]  # (N, 1, 1)
        out = np.repeat(scores[:, None, :], choice.shape[1], axis=1)
        np.put_along_axis(out, np.broadcast_to(top, choice.shape + (1,)),
                          np.take_along_axis(scores, choice, axis=1)[..., None], axis=2)
        out = np.minimum(out, np.nextafter(top_value, -np.inf))
        np.put_along_axis(out, choice[..., None], np.broadcast_to(top_value, choice.shape + (1,)), axis=2)
        return np.concatenate([out, u[..., None]], axis=2)

    def __call__(self, obs: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, dict]:
        state = self.state(obs)
        action = he.check_action(action, (len(state[0]),))
        out, cost = action.copy(), self.predict(state, action[:, None])[0][:, 0]
        rows = np.flatnonzero(cost > 0)  # the search runs only where the actor's own action is not admissible
        if rows.size:
            out[rows], cost[rows] = self.nearest(tuple(x[rows] for x in state), action[rows])
        changed = np.any(out != action, axis=1)
        return out, {"changed": changed, "infeasible": cost > 0, "cost": cost}

    def nearest(self, state: tuple, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest candidate (module docstring) to each action (N, 7) and its cost (N,); an action that is
        itself the nearest comes back unchanged."""
        n = len(action)
        rows = np.arange(n)[:, None]
        scores = action[:, :hm.N_DISCRETE]
        choice_a, u_a = np.argmax(scores, axis=1), np.clip(action[:, hm.N_DISCRETE], -1.0, 1.0)
        rank = np.argsort(np.argsort(-scores, axis=1, kind="stable"), axis=1)  # (N, 6) 0 = the actor's argmax

        # all candidates in one physics call; the least (cost, SOC outside, rank, |u - u_a|) wins
        choice = np.broadcast_to(self._choice, (n, len(self._choice)))
        u = np.where(self._grid_index >= 0, self.grid[self._grid_index], u_a[:, None])
        cost, outside = self.predict(state, self.with_choice(action, choice, u))
        best = np.lexsort((np.abs(u - u_a[:, None]), rank[rows, choice], outside, cost), axis=1)[:, :1]
        choice_s, u_s, cost_s, outside_s = (np.take_along_axis(x, best, axis=1) for x in (choice, u, cost, outside))

        # refine towards u_a: the bound (the next grid value towards u_a, or u_a itself) is known to be worse
        step = 2.0 / (self.config.n_grid - 1)
        bound = u_s + np.clip(u_a[:, None] - u_s, -step, step)
        frac = np.arange(1, self.config.n_refine + 1) / (self.config.n_refine + 1)
        nearer = np.broadcast_to(-np.arange(len(frac) + 1), (n, len(frac) + 1))  # sort key: later points lie nearer u_a
        for _ in range(self.config.rounds if np.any(bound != u_s) else 0):
            points = np.concatenate([u_s, u_s + (bound - u_s) * frac, bound], axis=1)  # (N, R + 2) towards u_a
            cost_p, outside_p = self.predict(state, self.with_choice(action, np.repeat(choice_s, len(frac), 1),
                                                                     points[:, 1:-1]))
            cost_p, outside_p = np.concatenate([cost_s, cost_p], 1), np.concatenate([outside_s, outside_p], 1)
            w = np.lexsort((nearer, outside_p, cost_p), axis=1)[:, :1]  # the next point (w + 1) is worse
            u_s, bound = np.take_along_axis(points, w, axis=1), np.take_along_axis(points, w + 1, axis=1)
            cost_s, outside_s = np.take_along_axis(cost_p, w, axis=1), np.take_along_axis(outside_p, w, axis=1)

        same = (choice_s[:, 0] == choice_a) & (u_s[:, 0] == u_a)
        return np.where(same[:, None], action, self.with_choice(action, choice_s, u_s)[:, 0]), cost_s[:, 0]


class Shielded:
    """An evaluation policy ``policy(obs, env) -> action`` with the shield applied to each of its actions.
    The shield runs on ``params`` (default: the env's own) and the env's control interval. ``infeasible`` and
    ``changed`` map each env the policy was called with to its (N,) counts of steps without an admissible action
    and of steps whose action the shield replaced."""

    def __init__(self, policy: Callable, params: hm.HEVParams | None = None, config: ShieldConfig | None = None):
        self.policy, self.params, self.config = policy, params, config or ShieldConfig()
        self._shields, self.infeasible, self.changed = {}, {}, {}  # Shield by (params, dt); counts by env

    def __call__(self, obs: np.ndarray, env: he.HEVVecEnv) -> np.ndarray:
        params = self.params or env.params
        key = (id(params), env.cursor.dt)
        if key not in self._shields:
            self._shields[key] = Shield(params, env.cursor.dt, self.config)
        action, info = self._shields[key](obs, self.policy(obs, env))
        self.infeasible[env] = self.infeasible.get(env, 0) + info["infeasible"].astype(int)
        self.changed[env] = self.changed.get(env, 0) + info["changed"].astype(int)
        return action


def shielded(policy: Callable, params: hm.HEVParams | None = None, config: ShieldConfig | None = None) -> Shielded:
    """``policy(obs, env) -> action`` wrapped by the shield (``Shielded``), counting steps without an admissible
    action."""
    return Shielded(policy, params, config)


if __name__ == "__main__":  # a library module: no command of its own
    print(__doc__.split("\n\n")[0] + "\nA library module, no command: docs/commands.md lists the commands.")
