"""What undoes the ECMS clone in Alg. 1's first round (decision 23e): the warm start of the ablation's
``pasac-lag+mix+1to1+imitation+critics+lr1e-4``, then one round of Alg. 1 with one part of the update held or changed
(a probe), scored on the validation set before and after. Validation episodes only: nothing reported is read.

    python benchmarks/warm_start_probe.py --seed 0                            # ~20 min warm start, ~4 min a probe
    python benchmarks/warm_start_probe.py --seed 0 --warm-up-log-std 0 --probes "as printed" "actor step x0.1"

``--warm-up-log-std``: the log sigma at which the clone drives the critics' warm-up (the variant's: -1.3); Alg. 1
then starts from the variant's -1.3 either way."""
from __future__ import annotations

import copy
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cli  # noqa: E402
import evaluation as ev  # noqa: E402
import imitation  # noqa: E402
import pasac_lag as pl  # noqa: E402
import runner  # noqa: E402
from ablation import TRAINED  # noqa: E402

VARIANT = "pasac-lag+mix+1to1+imitation+critics+lr1e-4"
# as printed: Alg. 1's step unchanged; hold: state entries (and their Adam moments) put back after every step;
# actor_step: the actor's step scaled; lam: the multiplier's value when the round starts
PROBES = {
    "as printed": {}, "actor held": {"hold": ("actor",)}, "alpha held": {"hold": ("log_alpha",)},
    "lam held": {"hold": ("lam",)}, "actor step x0.1": {"actor_step": 0.1}, "lam from 1": {"lam": 1.0}}


def probed_step(step, hold=(), actor_step=1.0):
    """``Agent.step`` with ``hold``'s entries kept and the actor's change scaled by ``actor_step`` (a smaller lr)."""
    def probed(state, *batch):
        new, logs = step(state, *batch)
        if actor_step != 1.0:
            new["actor"] = {k: v + actor_step * (new["actor"][k] - v) for k, v in state["actor"].items()}
        return imitation.held(new, state, hold), logs
    return probed


def score(tr: pl.Training) -> dict:
    val = ev.validate(ev.rl_policy(tr.agent.act), tr.args.validation, tr.params)
    return {"score": val["score"], "fuel": val["fuel_kg"], "violations": val["cost"], "alpha": tr.agent.alpha,
            "lam": tr.agent.lam}


@cli.guard
def main(argv=None) -> None:
    p = cli.Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warm-up-log-std", type=float, default=imitation.CLONE_LOG_STD)
    p.add_argument("--probes", nargs="+", default=list(PROBES), choices=list(PROBES))
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    args = pl.args_for("project", seed=a.seed, **TRAINED[VARIANT])
    runner.check_args(args)  # a bad --seed: one line, exit 2
    tr = pl.start(args)
    t0, fit = time.perf_counter(), imitation.warm_start(tr, log_std=a.warm_up_log_std)
    tr.agent.state["actor"]["log_std.bias"].fill_(imitation.CLONE_LOG_STD)  # Alg. 1 starts at the variant's sigma
    print(f"warm start ({time.perf_counter() - t0:.0f} s): {fit}", file=sys.stderr, flush=True)
    rows = [("warm start (round 0)", score(tr))]
    for name in a.probes:
        run, kw = copy.deepcopy(tr), PROBES[name]
        if "lam" in kw:
            run.agent.state["lam"] = torch.tensor(kw["lam"])
        run.agent.step = probed_step(run.agent.step, kw.get("hold", ()), kw.get("actor_step", 1.0))
        pl.train(run.args, run, until=run.round + 1)
        rows.append((f"{name}, after round 1", score(run)))
        print(rows[-1], file=sys.stderr, flush=True)
    print(f"seed {a.seed}, critics' warm-up at log sigma {a.warm_up_log_std:g}; validation (kg, steps per episode)\n")
    print("| start | score | fuel | violation steps | alpha | lam |\n|---|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['score']:.3f} | {r['fuel']:.4f} | {r['violations']:.2f} | {r['alpha']:.4f} | "
              f"{r['lam']:.3f} |")


if __name__ == "__main__":
    main()
