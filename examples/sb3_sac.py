"""Stable-Baselines3 SAC on the registered environment, judged by the project's Sec. 5.3 evaluation.

Not the paper's algorithm: plain SAC (no Lagrangian, the composite action's six scores read by argmax in the
environment) as an outside library would run it, on the same objective and observations the shipped agents use:
``gymnasium.make("HEVTruck-v0", reward="soc_price")`` (Eq. 36 less the SOC price), ``EpisodeCost`` (the episode's
cost and violations per constraint, logged by SB3's ``Monitor``) and ``ScaleObservation`` (the trainer's fixed
physical scales, so the evaluation applies ``hev_gym.scale_observation`` and carries no running statistics).
``policies.score`` then runs the seven SOC-correction runs against DP: ``results/dp_<cycle>.npz`` where it exists,
else DP solved in memory (seconds for ``tiny``, minutes for a long cycle).

Optional dependency: ``pip install -r requirements-sb3.txt``.
CLI: ``python examples/sb3_sac.py --cycle tiny --total-timesteps 300`` prints the evaluation row as JSON.
"""
from __future__ import annotations

import importlib.util
import json
import math
from dataclasses import dataclass
from pathlib import Path


import gymnasium as gym

from pasac_lag_hev import cli
import cycles
from pasac_lag_hev import hev_gym as hg
from pasac_lag_hev import policies


@dataclass
class Args:
    """Settings of the example run."""

    cycle: str = "whvc"
    """Training and evaluation cycle: a name or a time_s,speed_kmh CSV path (Sec. 5.1 trains on the WHVC urban part)."""
    total_timesteps: int = 20_000
    """SAC environment steps (our choice; the shipped PASAC-Lag runs see about 900k)."""
    learning_starts: int = 1_000
    """Steps of random actions before SAC's first update (our choice)."""
    seed: int = 0
    """Seed of SAC, of the environment and of its resets."""
    threads: int = 1
    """torch CPU threads (our choice: 1; SAC's small networks gain nothing from more on a shared CPU)."""
    save: str = ""
    """Write the trained model to this .zip ('' = do not); ``python -m pasac_lag_hev.policies --sb3 FILE`` scores it again."""


def make_env(cycle: str) -> gym.Env:
    """The registered env with the project's training reward, episode statistics and observation scaling."""
    from stable_baselines3.common.monitor import Monitor

    env = hg.EpisodeCost(gym.make("HEVTruck-v0", cycle=cycle, reward="soc_price"))
    return hg.ScaleObservation(Monitor(env, info_keywords=("episode_cost", "episode_psi_tm", "episode_psi_omega",
                                                           "episode_psi_soc", "episode_fuel_kg")))


def run(args: Args) -> dict:
    """Train SAC for ``args.total_timesteps`` steps and return the Sec. 5.3 evaluation row (finite JSON values)."""
    import torch
    from stable_baselines3 import SAC

    for name, low in (("total_timesteps", 1), ("learning_starts", 0), ("threads", 1)):
        if getattr(args, name) < low:
            raise ValueError(f"{name} must be >= {low}, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    env = make_env(args.cycle)
    env.reset(seed=args.seed)
    model = SAC("MlpPolicy", env, learning_starts=args.learning_starts, seed=args.seed, verbose=0)
    model.learn(total_timesteps=args.total_timesteps)
    if args.save:
        model.save(args.save)

    def policy(obs):  # ScaleObservation's observations (N, 6), as the model was trained on
        return model.predict(obs, deterministic=True)[0]

    row = policies.score(policy, args.cycle, observations="scaled", algo="sb3-sac", seed=args.seed)
    row["cycle"] = cycles.load(args.cycle).name
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()}


def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.splitlines()[0])
    cli.add_fields(parser, Args)
    args = cli.build(Args, parser.parse_args(argv))
    if importlib.util.find_spec("stable_baselines3") is None:
        cli.fail("Stable-Baselines3 is not installed: pip install -r requirements-sb3.txt", "sb3_sac.py")
    row = run(args)
    print(json.dumps(row, allow_nan=False))


if __name__ == "__main__":
    cli.guard(main)()
