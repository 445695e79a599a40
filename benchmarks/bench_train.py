"""Gradient steps per second of ``pasac_lag.update``: eager against compiled for one run, and K runs vmapped.

Every rate is the same work: the paper preset's PASAC-Lag (64 hidden units, three critics) at batch 256 on one
torch thread, on a filled replay buffer, through ``Agent.gradient_step`` (one run) or the vmapped step of
``runner.train_lockstep`` (K runs, each on its own minibatch and noise). The first call of a compiled step
compiles it; its time in the first repeat is reported apart (later repeats find the compiled graph cached) and the
rates are timed after it. Repeated in this one process; medians.

    python -m benchmarks.bench_train --json
    python -m benchmarks.bench_train --json --device cuda    # where a GPU is
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import numpy as np
import torch

import pasac_lag as pl
from pasac_lag_hev import runner


def filled(args: runner.RunArgs, n: int, seed: int) -> pl.Replay:
    """A replay buffer of n random transitions (the rates do not depend on the values)."""
    rng, buf = np.random.default_rng(seed), pl.Replay(n, args.device)
    buf.add(obs=rng.normal(size=(n, 6)) + [10, 0, 0, 0.6, 2, 0.5], act=rng.uniform(-1, 1, (n, 7)),
            rew=-rng.uniform(0, 3, n), cost=(rng.uniform(size=n) < 0.1).astype(float),
            obs_next=rng.normal(size=(n, 6)) + [10, 0, 0, 0.6, 2, 0.5])
    return buf


def rate(args: runner.RunArgs, k: int, compiled: bool, steps: int) -> tuple[float, float]:
    """(aggregate gradient steps / s of K runs, seconds of the first call: compilation included)."""
    agents, runs = [], []
    for seed in range(k):
        torch.manual_seed(seed)
        agents.append(pl.Agent(args, device=args.device))
        runs.append((filled(args, 4096, seed), torch.Generator().manual_seed(seed)))
    if k == 1:
        agent, (buf, gen) = agents[0], runs[0]
        agent.step = runner.step_function(agent, compiled=compiled)
        step = lambda: agent.gradient_step(*buf.sample(args.batch_size, gen), gen)  # noqa: E731
    else:
        stacked = [runner.stack([a.state for a in agents])]
        vstep = runner.step_function(agents[0], runs=k, compiled=compiled)

        def step():
            draws = [(*buf.sample(args.batch_size, gen), *(pl.noise((args.batch_size, 7), gen, args.device)
                                                           for _ in range(2))) for buf, gen in runs]
            stacked[0], logs = vstep(stacked[0], *map(torch.stack, zip(*draws)))
            return {key: v.tolist() for key, v in logs.items()}  # read back, as Agent.gradient_step does
    t0 = time.perf_counter()
    step()
    first = time.perf_counter() - t0
    for _ in range(20):  # warm
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return k * steps / (time.perf_counter() - t0), first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one line of JSON (default: indented)")
    parser.add_argument("--repeats", type=int, default=3, help="repeats of each measurement; medians (default 3)")
    parser.add_argument("--steps", type=int, default=600, help="timed gradient steps per measurement (default 600)")
    parser.add_argument("--k", type=int, default=3, help="runs of the vmapped step (default 3)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--device", default="cpu", help="'cpu' or a CUDA device (default cpu)")
    ns = parser.parse_args()
    for name, low in (("repeats", 1), ("steps", 1), ("k", 2), ("threads", 1)):
        if getattr(ns, name) < low:
            parser.error(f"--{name}: must be at least {low}, got {getattr(ns, name)}")
    torch.set_num_threads(ns.threads)
    args = runner.args_for("paper", algo="pasac-lag", batch_size=256, device=ns.device)
    cases = {"eager": (1, False), "compiled": (1, True), f"vmapped_eager_K={ns.k}": (ns.k, False),
             f"vmapped_compiled_K={ns.k}": (ns.k, True)}
    rates, firsts = {c: [] for c in cases}, {c: [] for c in cases}
    for _ in range(ns.repeats):  # interleaved, so a change of load hits every case alike
        for case, (k, compiled) in cases.items():
            r, first = rate(args, k, compiled, ns.steps)
            rates[case].append(r)
            firsts[case].append(first)
    med = {c: statistics.median(r) for c, r in rates.items()}
    out = {"updates_per_s": {c: round(r, 1) for c, r in med.items()},
           "compiled_over_eager": round(med["compiled"] / med["eager"], 2),
           f"vmapped_compiled_K={ns.k}_over_K=1": round(med[f"vmapped_compiled_K={ns.k}"] / med["compiled"], 2),
           "first_call_s": {c: round(f[0], 1) for c, f in firsts.items() if cases[c][1]},  # later repeats: cached
           "batch_size": args.batch_size, "hidden": args.resolved_hidden(), "algo": args.algo,
           "threads": ns.threads, "repeats": ns.repeats, "steps": ns.steps, "device": ns.device,
           "torch": torch.__version__}
    print(json.dumps(out) if ns.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
