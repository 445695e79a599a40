"""Several runs in one process: K seeds trained by ``pasac_lag.train_many`` against one run, at the same schedule.

Two measurements, each repeated with K = 1 and K = 3 interleaved (the machine may be shared, so only ratios taken
side by side mean anything); medians are reported:
- ``training``: the whole loop (env steps, gradient steps, validation, checkpoints) on the ``tiny`` cycle, rounds
  after the first timed; aggregate updates/s and env steps/s are summed over the K runs.
- ``gradient_step``: ``Agent.update`` against ``Ensemble.update`` alone, on filled buffers.
One torch thread by default; ``--threads N`` gives the single run and the ensemble the same N threads.

    python benchmarks/bench_ensemble.py --json
    python benchmarks/bench_ensemble.py --json --threads 2
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import hev_model as hm  # noqa: E402
import pasac_lag as pl  # noqa: E402


def training(k: int, args: pl.Args) -> tuple[float, float]:
    """K seeds in one ``train_many``; returns aggregate (updates / s, env steps / s) over the rounds after the first."""
    with tempfile.TemporaryDirectory() as tmp:
        runs = [pl.Args(**{**vars(args), "seed": s, "run_dir": f"{tmp}/s{s}"}) for s in range(k)]
        rows = pl.train_many(runs)[0]["log"]
    first, last = rows[args.num_envs - 1], rows[-1]  # the end of round 1 and of the last round
    wall = float(last["wall_s"]) - float(first["wall_s"])
    return (k * (last["updates"] - first["updates"]) / wall, k * (last["env_steps"] - first["env_steps"]) / wall)


def gradient_steps(k: int, args: pl.Args, n: int) -> float:
    """Aggregate gradient steps / s of K runs on filled buffers (``Agent.update`` for K = 1, else ``Ensemble``)."""
    rng = np.random.default_rng(0)
    agents, buffers, gens = [], [], []
    for s in range(k):
        torch.manual_seed(s)
        agents.append(pl.Agent(args))
        buffer = pl.Replay(4096)
        buffer.add(obs=rng.normal(size=(4096, hm.OBS_DIM)) * hm.OBS_SCALE + hm.OBS_OFFSET,
                   act=rng.uniform(-1, 1, (4096, hm.ACTION_DIM)), rew=-rng.uniform(0, 3, 4096),
                   cost=rng.integers(0, 2, 4096).astype(float),
                   obs_next=rng.normal(size=(4096, hm.OBS_DIM)) * hm.OBS_SCALE + hm.OBS_OFFSET)
        buffers.append(buffer)
        gens.append(torch.Generator().manual_seed(s))
    ensemble = pl.Ensemble(agents) if k > 1 else None
    step = ((lambda: agents[0].update(*buffers[0].sample(args.batch_size, gens[0]), gens[0])) if k == 1 else
            (lambda: ensemble.update(buffers, gens, args.batch_size)))
    for _ in range(5):  # warm-up: Adam's state, allocator
        step()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return k * n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one line of JSON")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; medians are reported (default: 3)")
    parser.add_argument("--rounds", type=int, default=4, help="training rounds of num_envs episodes (default: 4)")
    parser.add_argument("--steps", type=int, default=100, help="timed gradient steps per repeat (default: 100)")
    parser.add_argument("--k", type=int, default=3, help="runs in the ensemble (default: 3)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, the same for K = 1 and K (default: 1)")
    ns = parser.parse_args()
    for name, least in (("repeats", 1), ("rounds", 2), ("steps", 1), ("k", 2), ("threads", 1)):
        if getattr(ns, name) < least:
            parser.error(f"--{name} must be at least {least}, got {getattr(ns, name)}")
    torch.set_num_threads(ns.threads)
    base = pl.Args()
    args = pl.Args(cycle="tiny", learning_starts=0, total_episodes=ns.rounds * base.num_envs, progress=False,
                   checkpoint_every=1000, threads=ns.threads)
    ks = (1, ns.k)
    train_rates = {k: ([], []) for k in ks}
    step_rates = {k: [] for k in ks}
    for _ in range(ns.repeats):
        for k in ks:
            upd, env = training(k, args)
            train_rates[k][0].append(upd)
            train_rates[k][1].append(env)
        for k in ks:
            step_rates[k].append(gradient_steps(k, args, ns.steps))
    med = statistics.median
    out = {"training": {}, "gradient_step": {}}
    for k in ks:
        out["training"][f"K={k}"] = {"updates_per_s": round(med(train_rates[k][0]), 1),
                                     "env_steps_per_s": round(med(train_rates[k][1]), 1)}
        out["gradient_step"][f"K={k}"] = {"updates_per_s": round(med(step_rates[k]), 1)}
    for part, rates in (("training", [r[0] for r in train_rates.values()]), ("gradient_step", step_rates.values())):
        one, many = rates
        out[part]["ratio_median"] = round(med(np.array(many) / np.array(one)), 2)  # per interleaved repeat
    out.update(k=ns.k, cycle=args.cycle, num_envs=args.num_envs, updates_per_transition=args.updates_per_transition,
               batch_size=args.batch_size, hidden=args.resolved_hidden(), repeats=ns.repeats, threads=ns.threads)
    print(json.dumps(out) if ns.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
