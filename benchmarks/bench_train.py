"""Training throughput: the project's loop (pasac_lag.train) against a straightforward reference loop.

The reference is what a first implementation of Alg. 1 looks like: one scalar environment, separate nn.Sequential
critics Q_w1, Q_w2, Q_phi with their own targets and Adam optimizers, one gradient update per env step.
The project loop runs twice: at the reference's schedule (one update per transition: the ratio at equal work)
and at the shipped schedule (``Args.updates_per_transition``, whose env-step ratio counts 1/8 of the work).
Both run in this process on the ``tiny`` cycle (the per-step cost does not depend on the cycle), one torch
thread, repeated; medians are reported.

    python benchmarks/bench_train.py --json
    python benchmarks/bench_train.py --json --device cuda    # the project loop on a GPU (the reference stays on CPU)
"""
from __future__ import annotations

import argparse
import copy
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
import torch.nn as nn  # noqa: E402

import hev_model as hm  # noqa: E402
import pasac_lag as pl  # noqa: E402

CYCLE = "tiny"


def mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, n_out))


def reference_loop(n_steps: int, args: pl.Args) -> float:
    """Alg. 1 written plainly: 1 env, separate critics, 1 update per env step. Returns env steps per second."""
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    hidden = args.resolved_hidden()
    actor = pl.Actor(hm.OBS_DIM, hm.ACTION_DIM, hidden, args.obs_offset, args.obs_scale)
    critics = [mlp(hm.OBS_DIM + hm.ACTION_DIM, hidden, 1) for _ in range(3)]
    targets = [copy.deepcopy(c) for c in critics]
    opts = [torch.optim.Adam(c.parameters(), lr=args.lr) for c in critics]
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.lr)
    lam, alpha = 0.0, args.alpha_init
    env = hm.HEVEnv(hm.EnvConfig(cycle=args.cycle))
    obs, _ = env.reset(seed=args.seed)
    buf = pl.Replay(100_000)
    rng = np.random.default_rng(args.seed)
    warm = args.batch_size * 4
    for _ in range(warm):  # fill the buffer first (not timed)
        a = rng.uniform(-1, 1, hm.ACTION_DIM)
        nxt, r, c, _, trunc, _ = env.step(a)
        buf.add(obs=obs[None], act=a[None], rew=np.array([r]), cost=np.array([c]), obs_next=nxt[None])
        obs = env.reset()[0] if trunc else nxt
    t0 = time.perf_counter()
    for _ in range(n_steps):
        with torch.no_grad():
            a_t, _ = actor.sample(torch.as_tensor(obs[None], dtype=torch.float32), gen)
        a = a_t[0].numpy().astype(float)
        nxt, r, c, _, trunc, _ = env.step(a)
        buf.add(obs=obs[None], act=a[None], rew=np.array([r]), cost=np.array([c]), obs_next=nxt[None])
        obs = env.reset()[0] if trunc else nxt
        s, act, rew, cost, s2 = buf.sample(args.batch_size, gen)
        x = torch.cat([actor.normalize(s), act], -1)
        with torch.no_grad():
            a2, logp2 = actor.sample(s2, gen)
            x2 = torch.cat([actor.normalize(s2), a2], -1)
            y = rew + args.gamma * (torch.min(targets[0](x2), targets[1](x2)).squeeze(-1) - alpha * logp2)
            yc = cost + args.gamma * targets[2](x2).squeeze(-1)
        for critic, opt, tgt in zip(critics, opts, (y, y, yc)):
            loss = ((critic(x).squeeze(-1) - tgt) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        a_new, logp = actor.sample(s, gen)
        xn = torch.cat([actor.normalize(s), a_new], -1)
        obj = torch.min(critics[0](xn), critics[1](xn)).squeeze(-1) - alpha * logp
        obj = obj - lam * (critics[2](xn).squeeze(-1) - args.cost_limit)
        actor_opt.zero_grad()
        (-obj.mean() / (1 + lam)).backward()
        actor_opt.step()
        with torch.no_grad():
            for critic, tgt in zip(critics, targets):
                for w, wt in zip(critic.parameters(), tgt.parameters()):
                    wt.mul_(1 - args.tau).add_(args.tau * w)
            qc = float(critics[2](x).mean())
        lam = max(0.0, lam - args.lam_lr * (args.cost_limit - qc))
    return n_steps / (time.perf_counter() - t0)


def project_loop(args: pl.Args) -> tuple[float, float]:
    """pasac_lag.train; rounds after the first are timed. Returns (env steps / s, updates / s)."""
    with tempfile.TemporaryDirectory() as tmp:
        args.run_dir = str(Path(tmp) / "run")
        rows = pl.train(args)["log"]
    first, last = rows[args.num_envs - 1], rows[-1]  # the end of round 1 and of the last round
    t_learn = float(last["wall_s"]) - float(first["wall_s"])
    steps = int(last["env_steps"]) - int(first["env_steps"])
    return steps / t_learn, (int(last["updates"]) - int(first["updates"])) / t_learn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one line of JSON")
    parser.add_argument("--repeats", type=int, default=3, help="repeats; medians are reported (default: 3)")
    parser.add_argument("--reference-steps", type=int, default=500, help="timed steps of the reference loop")
    parser.add_argument("--rounds", type=int, default=4, help="rounds of num_envs episodes of the project loop")
    parser.add_argument("--device", default="cpu", help="device of the project loop (pasac_lag.Args.device)")
    ns = parser.parse_args()
    torch.set_num_threads(1)
    base = pl.Args()
    rates = {"equal": ([], []), "shipped": ([], [])}
    ref_rates = []
    for rep in range(ns.repeats):
        for name, upt in (("equal", 1.0), ("shipped", base.updates_per_transition)):
            args = pl.Args(algo="pasac-lag", cycle=CYCLE, updates_per_transition=upt, learning_starts=0,
                           total_episodes=ns.rounds * base.num_envs, progress=False, seed=rep, checkpoint_every=1000,
                           device=ns.device)
            e, u = project_loop(args)
            rates[name][0].append(e)
            rates[name][1].append(u)
        ref_rates.append(reference_loop(ns.reference_steps, pl.Args(algo="pasac-lag", cycle=CYCLE, seed=rep)))
    med = statistics.median
    ref = med(ref_rates)  # the reference makes one update per env step: its env steps/s = its updates/s
    out = {
        "reference_updates_per_s": round(ref, 1),
        "equal_schedule": {"updates_per_transition": 1.0, "env_steps_per_s": round(med(rates["equal"][0]), 1),
                           "updates_per_s": round(med(rates["equal"][1]), 1),
                           "ratio_to_reference": round(med(rates["equal"][1]) / ref, 2)},
        "shipped_schedule": {"updates_per_transition": base.updates_per_transition,
                             "env_steps_per_s": round(med(rates["shipped"][0]), 1),
                             "updates_per_s": round(med(rates["shipped"][1]), 1),
                             "env_steps_ratio_to_reference_at_one_update_per_step":
                                 round(med(rates["shipped"][0]) / ref, 2)},
        "num_envs": base.num_envs, "cycle": CYCLE, "repeats": ns.repeats, "device": ns.device,
        "card": torch.cuda.get_device_name(ns.device) if ns.device.startswith("cuda") else "cpu",
    }
    print(json.dumps(out) if ns.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
