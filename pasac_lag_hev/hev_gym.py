"""Gymnasium views of the CMDP (``hev_env``), wrappers, and the registration of ``HEVTruck-v0``.

``GymHEVEnv`` / ``HEVVectorEnv`` are ``HEVEnv`` / ``HEVVecEnv`` as a ``gymnasium.Env`` / ``gymnasium.vector.VectorEnv``
(5-tuple step, the Eq. (37) cost in ``info["cost"]``, float32). ``import hev_gym`` (or
``gymnasium.make("hev_gym:HEVTruck-v0")``) registers ``HEVTruck-v0`` (``gymnasium.make`` and ``make_vec``) and
``HEVTruckSafe-v0`` (the 6-tuple step; Gymnasium's env checker and ``TimeLimit`` expect 5-tuples, so it is
registered with the checker off and without ``max_episode_steps``: episodes truncate at the cycle's end anyway).
The project's training reward is ``reward="soc_price"`` (``hev_env.training_reward``). Wrappers:
``ScaleObservation`` (the trainer's fixed observation scaling), ``EpisodeCost`` (an episode's cost, violations per constraint and fuel in ``info``)."""
from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from pasac_lag_hev.hev_env import EnvConfig, HEVEnv, HEVVecEnv
from pasac_lag_hev.hev_env import training_reward
from pasac_lag_hev.hev_model import ACTION_DIM, HEVParams
from pasac_lag_hev.tracks import OBS_OFFSET, OBS_SCALE

REWARDS = ("eq36", "soc_price")


def _no_render(render_mode) -> None:
    """Gymnasium passes ``render_mode``; these environments draw nothing (notebooks plot ``info`` instead)."""
    if render_mode is not None:
        raise ValueError(f"render_mode: these environments do not render (render_modes []), got {render_mode!r}")


def _gym_config(cycle: str | None, reward: str, config: EnvConfig | None) -> EnvConfig:
    if reward not in REWARDS:
        raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
    config = config or EnvConfig()
    return config if cycle is None else dataclasses.replace(config, cycle=cycle)


def _spaces(p: HEVParams) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """float32 observation (Eq. 34, loose physical bounds) and action (Eq. 35) boxes."""
    t_w_max = 1e5  # [Nm] well above any cycle's demand
    low = np.array([0.0, -10.0, -t_w_max, 0.0, p.gear_ratios.min(), 0.0], dtype=np.float32)
    high = np.array([60.0, 10.0, t_w_max, 1.0, p.gear_ratios.max(), 1.0], dtype=np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32), gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)


def _reward(env, reward: np.ndarray, info: dict) -> np.ndarray:
    """Eq. (36) as the core env gives it, or with the SOC price (``GymHEVEnv`` / ``HEVVectorEnv`` ``reward=``)."""
    if env.reward == "eq36":
        return reward
    return training_reward(env.params, reward, info, env.dt, env.config.reward_scale)


class GymHEVEnv(gym.Env):
    """``HEVEnv`` as a ``gymnasium.Env`` (``HEVTruck-v0``): 5-tuple step, the cost in ``info["cost"]``, float32.
    cycle: a cycle name or CSV path (replaces ``config.cycle``); reward: ``"eq36"`` (-m_f dot * reward_scale) or
    ``"soc_price"`` (the project's training reward, ``hev_env.training_reward``); config, params: as for ``HEVEnv``.
    Picklable; ``reset(seed=s)`` makes the episode reproducible, ``reset(options={"soc0", "start"})`` fixes it."""

    metadata = {"render_modes": []}

    def __init__(self, cycle: str | None = None, reward: str = "eq36", config: EnvConfig | None = None,
                 params: HEVParams | None = None, render_mode: str | None = None):
        _no_render(render_mode)
        self.env = HEVEnv(_gym_config(cycle, reward, config), params)
        self.reward, self.config, self.params, self.dt = reward, self.env.config, self.env.params, self.env.cycle.dt
        self.observation_space, self.action_space = _spaces(self.params)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # the episode is drawn from gymnasium's np_random, so reset() after reset(seed=s) stays reproducible
        obs, info = self.env.reset(seed=int(self.np_random.integers(2**31)), options=options)
        return obs.astype(np.float32), info

    def step(self, action):
        obs, reward, cost, terminated, truncated, info = self.env.step(action)
        info["cost"] = cost
        return obs.astype(np.float32), float(_reward(self, reward, info)), terminated, truncated, info


class SafeGymHEVEnv(GymHEVEnv):
    """``HEVTruckSafe-v0``: ``GymHEVEnv`` with Safety-Gymnasium's step (obs, reward, cost, terminated, truncated,
    info), for safe-RL libraries that read the cost from the step; ``info`` names it ``cost_sum``, as Safety-Gymnasium
does, not ``cost`` (which its converter would warn about). Gymnasium's
    wrappers expect 5-tuples: wrap ``HEVTruck-v0`` and put ``SafeStep`` outermost instead."""

    def step(self, action):
        return _safe_step(*super().step(action))


def _safe_step(obs, reward, terminated, truncated, info):
    """A 5-tuple step whose info holds the Eq. (37) cost -> Safety-Gymnasium's 6-tuple, its info named as
    Safety-Gymnasium's: the constraints' costs ``cost_tm``, ``cost_omega``, ``cost_soc`` and their sum ``cost_sum``."""
    info = {**{k: v for k, v in info.items() if k != "cost"}, "cost_sum": info["cost"]}
    return obs, reward, info["cost_sum"], terminated, truncated, info


class HEVVectorEnv(gym.vector.VectorEnv):
    """``HEVVecEnv`` as a ``gymnasium.vector.VectorEnv`` (``gymnasium.make_vec("HEVTruck-v0", num_envs=N)``).
    Same kwargs as ``GymHEVEnv`` plus ``autoreset_mode``: NEXT_STEP (Gymnasium's default: the step after an
    episode's end only resets, reward 0) or SAME_STEP (the ending step returns the new episode's first observation,
    the true last one in ``info["final_obs"]`` and the step's info in ``info["final_info"]``, with the masks
    ``_final_obs`` / ``_final_info``, as ``SyncVectorEnv`` does). Info is a dict of (N,) arrays, present for every
    env; the Eq. (37) cost is ``info["cost"]``. All episodes have the cycle's length, so all end together."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, cycle: str | None = None, reward: str = "eq36",
                 config: EnvConfig | None = None, params: HEVParams | None = None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, render_mode: str | None = None):
        _no_render(render_mode)
        modes = {"nextstep": AutoresetMode.NEXT_STEP, "samestep": AutoresetMode.SAME_STEP}
        mode = modes.get(str(getattr(autoreset_mode, "value", autoreset_mode)).lower().replace("_", ""))
        if mode is None:
            raise ValueError(f"autoreset_mode must be next_step or same_step, got {autoreset_mode!r}")
        self.env = HEVVecEnv(num_envs, _gym_config(cycle, reward, config), params)
        self.num_envs, self.reward, self.config, self.params = num_envs, reward, self.env.config, self.env.params
        self.dt = self.env.cycle.dt
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.single_observation_space, self.single_action_space = _spaces(self.params)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._ended = False
        self._np_randoms = [gym.utils.seeding.np_random()[0] for _ in range(num_envs)]

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """As ``SyncVectorEnv`` of ``GymHEVEnv``: ``seed`` s seeds env i with s + i (or a list, one each), and every
        env draws its episode from its own ``np_random`` as ``GymHEVEnv.reset`` does, so the episodes are the scalar
        envs' ones, autoresets included."""
        self._ended = False
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else seed
            if len(seeds) != self.num_envs or not all(isinstance(s, (int, np.integer)) and s >= 0 for s in seeds):
                raise ValueError(f"seed: expected a non-negative integer or {self.num_envs} of them, got {seed!r}")
            self._np_randoms = [gym.utils.seeding.np_random(int(s))[0] for s in seeds]
        obs, info = self.env.reset(seed=[int(r.integers(2**31)) for r in self._np_randoms], options=options)
        return obs.astype(np.float32), _masked(info)

    def step(self, actions):
        n = self.num_envs
        if self._ended:  # NEXT_STEP: the call after the end starts the next episodes, the actions are ignored
            obs, info = self.reset()
            return obs, np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), info
        obs, reward, cost, terminated, truncated, info = self.env.step(actions)
        info["cost"] = cost
        reward = _reward(self, reward, info)
        obs = obs.astype(np.float32)
        if truncated[0] or terminated[0]:
            if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
                final_obs = np.empty(n, dtype=object)
                final_obs[:] = list(obs)
                obs, reset_info = self.reset()
                done = np.ones(n, dtype=bool)
                return obs, reward, terminated, truncated, {**reset_info, "final_obs": final_obs, "_final_obs": done,
                                                            "final_info": _masked(info), "_final_info": done}
            self._ended = True
        return obs, reward, terminated, truncated, _masked(info)


def _masked(info: dict) -> dict:
    """Gymnasium's vector info: each key's (N,) array beside its mask ``_key`` (all True: every env has every key)."""
    return {**info, **{f"_{k}": np.ones(len(v), dtype=bool) for k, v in info.items() if not k.startswith("_")}}


class SafeStep(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Safety-Gymnasium's step (obs, reward, cost, terminated, truncated, info) of an ``HEVTruck-v0`` env and its
    wrappers: put it outermost, since Gymnasium's wrappers (``RecordEpisodeStatistics``, ``EpisodeCost``, ...)
    expect the 5-tuple with the cost in ``info["cost"]``."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def step(self, action):
        return _safe_step(*self.env.step(action))


def scale_observation(obs: np.ndarray) -> np.ndarray:
    """(obs - OBS_OFFSET) / OBS_SCALE as float32, for observations of any batch shape (..., 6)."""
    return ((np.asarray(obs) - np.asarray(OBS_OFFSET)) / np.asarray(OBS_SCALE)).astype(np.float32)


class ScaleObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Observations scaled by the trainer's fixed physical scales (``scale_observation``): no running statistics
    (as ``VecNormalize`` keeps) to carry into evaluation; ``scale_observation`` applies the same outside."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(scale_observation(space.low), scale_observation(space.high),
                                                dtype=np.float32)

    def observation(self, obs):
        return scale_observation(obs)


class EpisodeCost(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """At an episode's end ``info`` gains ``episode_cost`` (the summed Eq. 37 cost), ``episode_psi_omega``,
    ``episode_psi_tm``, ``episode_psi_soc`` (violation steps per constraint, Eq. 38) and ``episode_fuel_kg``, in the
    spirit of ``RecordEpisodeStatistics`` (for ``Monitor(info_keywords=...)`` and similar loggers)."""

    KEYS = {"episode_cost": "cost", "episode_psi_omega": "cost_omega", "episode_psi_tm": "cost_tm",
            "episode_psi_soc": "cost_soc"}

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def reset(self, **kwargs):
        self._sums = dict.fromkeys([*self.KEYS, "episode_fuel_kg"], 0.0)
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        for key, name in self.KEYS.items():
            self._sums[key] += float(info[name])
        self._sums["episode_fuel_kg"] += float(info["fuel_rate"]) * self.env.unwrapped.dt
        if terminated or truncated:
            info = {**info, **self._sums}
        return obs, reward, terminated, truncated, info


ENV_ID, SAFE_ENV_ID = "HEVTruck-v0", "HEVTruckSafe-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=f"{__name__}:GymHEVEnv", vector_entry_point=f"{__name__}:HEVVectorEnv")
    gym.register(SAFE_ENV_ID, entry_point=f"{__name__}:SafeGymHEVEnv", disable_env_checker=True)
