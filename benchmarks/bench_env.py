"""Throughput of the environments: HEVEnv, HEVVecEnv, and HEVVectorEnv next to Gymnasium's SyncVectorEnv.

The Gymnasium vector env ``HEVVectorEnv`` (``gymnasium.make_vec("HEVTruck-v0")``) is compared with
``gymnasium.vector.SyncVectorEnv`` of as many ``GymHEVEnv`` (target: >= 10 times as fast).

Not a paper result: the paper reports 0.94 ms per agent step (Table 2) including the networks. This measures the
environment alone, so the training loops can budget for it. Targets: scalar >= 5,000 steps/s, vectorized >=
1,000,000 env-steps/s at 1024 environments.

Each measurement runs whole episodes with fixed seeded random actions drawn before the clock starts, is repeated
``repeats`` times and reported as the median.

CLI: ``python -m benchmarks.bench_env [--json] [--num-envs 1024] [--gym-num-envs 16] [--repeats 5]``.
"""
from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path


import gymnasium as gym
import numpy as np

from pasac_lag_hev import cli
import hev_env as he
from pasac_lag_hev import hev_gym as hg
import hev_model as hm


@dataclass
class Args:
    """Benchmark settings."""

    cycle: str = "whvc"
    """Driving cycle (Sec. 5.1 trains on the WHVC urban part, 900 steps per episode)."""
    num_envs: int = 1024
    """Our choice: environments in the vectorized measurement."""
    scalar_steps: int = 3000
    """Our choice: scalar steps per repeat (crosses episode ends, so resets are included)."""
    vector_steps: int = 900
    """Our choice: vectorized steps per repeat (one WHVC episode; the reset at its end is included)."""
    gym_num_envs: int = 16
    """Environments of the Gymnasium vector comparison (the trainer runs 16)."""
    gym_steps: int = 900
    """Vector steps per repeat of the Gymnasium comparison (one WHVC episode and its autoreset)."""
    repeats: int = 5
    """Our choice: repeats per measurement; the median is reported."""
    seed: int = 0
    """Seed of the environments and of the random actions."""


def bench_scalar(args: Args) -> list[float]:
    """Steps per second of ``HEVEnv``, one value per repeat."""
    env = he.HEVEnv(he.EnvConfig(cycle=args.cycle))
    actions = np.random.default_rng(args.seed).uniform(-1.0, 1.0, (args.scalar_steps, hm.ACTION_DIM))
    rates = []
    for _ in range(args.repeats):
        env.reset(seed=args.seed)
        start = time.perf_counter()
        for action in actions:
            _, _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        rates.append(args.scalar_steps / (time.perf_counter() - start))
    return rates


def _rates(env, actions: list, steps: int, num_envs: int, args: Args, ended=lambda out: False) -> list[float]:
    """Env-steps per second of ``steps`` vector steps through ``actions`` (cycled), one value per repeat; ``env``
    is reset where ``ended(step's output)`` (a Gymnasium vector env resets by itself)."""
    rates = []
    for _ in range(args.repeats):
        env.reset(seed=args.seed)
        start = time.perf_counter()
        for k in range(steps):
            if ended(env.step(actions[k % len(actions)])):
                env.reset()
        rates.append(steps * num_envs / (time.perf_counter() - start))
    return rates


def bench_vector(args: Args) -> list[float]:
    """Env-steps per second of ``HEVVecEnv(num_envs)``, reset at each episode's end, one value per repeat."""
    env = he.HEVVecEnv(args.num_envs, he.EnvConfig(cycle=args.cycle))
    rng = np.random.default_rng(args.seed)
    actions = [rng.uniform(-1.0, 1.0, (args.num_envs, hm.ACTION_DIM)) for _ in range(8)]
    return _rates(env, actions, args.vector_steps, args.num_envs, args, ended=lambda out: out[4][0])


def bench_gym_vector(args: Args, env: gym.vector.VectorEnv) -> list[float]:
    """Env-steps per second of a Gymnasium vector env (NEXT_STEP autoreset), one value per repeat."""
    rng = np.random.default_rng(args.seed)
    actions = [rng.uniform(-1.0, 1.0, (args.gym_num_envs, hm.ACTION_DIM)).astype(np.float32) for _ in range(8)]
    return _rates(env, actions, args.gym_steps, args.gym_num_envs, args)


def run(args: Args) -> dict:
    """Median scalar and vectorized throughput, and the Gymnasium vector env against ``SyncVectorEnv``."""
    for name in ("num_envs", "scalar_steps", "vector_steps", "gym_num_envs", "gym_steps", "repeats"):
        if getattr(args, name) < 1:
            raise ValueError(f"{cli.flag(name)}: must be at least 1, got {getattr(args, name)}")
    n = args.gym_num_envs
    ours = gym.make_vec("HEVTruck-v0", num_envs=n, cycle=args.cycle)
    sync = gym.vector.SyncVectorEnv([lambda: hg.GymHEVEnv(cycle=args.cycle)] * n)
    gym_rate, sync_rate = (statistics.median(bench_gym_vector(args, env)) for env in (ours, sync))
    return {
        "scalar_steps_per_s": round(statistics.median(bench_scalar(args))),
        "vector_steps_per_s": round(statistics.median(bench_vector(args))),
        "num_envs": args.num_envs,
        "gym_vector_steps_per_s": round(gym_rate),
        "sync_vector_steps_per_s": round(sync_rate),
        "gym_vector_ratio": round(gym_rate / sync_rate, 2),
        "gym_num_envs": n,
    }


if __name__ == "__main__":
    parser = cli.Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON only")
    cli.add_fields(parser, Args)
    ns = parser.parse_args()
    result = cli.guard(run)(cli.build(Args, ns))
    if ns.json:
        print(json.dumps(result))
    else:
        print(f"scalar:     {result['scalar_steps_per_s']:>12,d} steps/s     (target >= 5,000)")
        print(f"vectorized: {result['vector_steps_per_s']:>12,d} env-steps/s (target >= 1,000,000, "
              f"{result['num_envs']} envs)")
        print(f"HEVVectorEnv: {result['gym_vector_steps_per_s']:>10,d} env-steps/s, SyncVectorEnv "
              f"{result['sync_vector_steps_per_s']:,d}: {result['gym_vector_ratio']}x (target >= 10x, "
              f"{result['gym_num_envs']} envs)")
