"""What each piece of the method buys, at equal training budget, selected on validation only (3 seeds where trained).

The first four variants train on the project track's settings and budget before its warm-up and length were
re-chosen on validation episodes (``BUDGET``: WHVC urban, 1024 episodes = 921,600 transitions, 10 000 warm-up
transitions; 1/8 gradient step per transition, gamma 0.5, SOC price, 64 x 64 networks where the variant has no size
of its own) and ship the round with the best score on ``evaluation.validate``'s episodes of WHVC urban. The
others take the project defaults of that time (no warm-up, 1/8; ``PROTOCOL``), at the same 1024 episodes (the
rl-ecms ones at 256, ``RL_ECMS``), and are selected on the micro-trip validation set (``MICRO``: WHVC and micro0-7,
decision 23a). Table 3's nominal run, its correction runs and the other cycles are only reported.

    pasac-lag           Alg. 1 with the project's departures: checkpoints/history/ablation/pasac-lag_seed<k>.pt
    pasac               the penalty (Eq. 40) instead of the Lagrangian (128 x 128, Sec. 5.1): .../pasac_seed<k>.pt
    sac                 plain SAC of Stable-Baselines3 on the same 7-dim box and reward: no cost critic, no
                        multiplier, no penalty (the cost is never seen); its own implementation of everything else
    pasac-lag+shield    PASAC-Lag trained behind ``shield.py`` (``--shield true``): the agent only ever executes
                        admissible actions, and D stores what it executed
    pasac-lag+micro     PASAC-Lag selected on the micro-trip validation set, trained on WHVC alone
    pasac-lag+mix       ... and trained on fifteen further micro-trip cycles too (``MIX``, decision 23b)
    pasac-lag+mix+1to1  ... at Alg. 1's schedule, one gradient step per transition
    pasac-lag+mix+1to1+imitation  ... with the actor first fitted to ECMS's choices (``imitation.py``)
    pasac-lag+mix+1to1+imitation+critics+lr1e-4  ... with the clone's mu bounded, then, with sigma and alpha where
                        the cold runs end, the critics alone fitted to the clone's values on its own episodes before
                        Alg. 1's first step (``imitation.warm_up_critics``; 115,200 more transitions and critic steps),
                        and Alg. 1 at a third of Sec. 5.1's learning rate (1e-4)
    pasac-lag+mix+1to1+imitation+critics+lr3e-5  ... at a tenth (3e-5)
    rl-ecms             an RL-tuned ECMS: SAC of Stable-Baselines3 sets ECMS's equivalence factor at every step
                        (``baselines.LearnedECMS``, ``baselines.FactorAction``) and ECMS makes the one-step choice;
                        trained like pasac-lag+mix (mix, micro-trip validation, 1/8), for ``RL_ECMS`` episodes
    rl-ecms+1to1        ... at one gradient step per transition
    rl-ecms+residual    ... with the actor correcting the A-ECMS factor instead of setting it
                        (``ECMSParams.s_residual``): a = 0 is the ECMS baseline, a warm start by construction
    rl-ecms+small-residual  ... with a quarter of that correction (0.25; better on validation)
    rl-ecms+small-residual+1to1  ... at one gradient step per transition
    rl-ecms+small-residual+val-s0  rl-ecms+small-residual on ECMS's base factor as validation picks it (s0 = 1.8,
                        ``calibrate.score_ecms_on_validation``), not WHVC's (s0 = 1.9): no choice on a reported run

Each is evaluated without and with the shield on the seven cycles (the five of Tables 3-4, whvc_full,
hhddt_transient), by ``evaluation.evaluate`` against DP on the same physics, and on the micro-trip validation set
(its score, ``evaluation.validate``; the baselines' too, for comparison); the table gives each variant's budget (transitions and gradient
steps) from its checkpoints.

    python -m studies.ablation train --variant sac [--seeds 0 1 2]   # a finished run is skipped
    python -m studies.ablation train --variant pasac-lag+mix        # the seeds in one process; resumes
    python -m studies.ablation evaluate                          # every trained run -> runs/ablation/eval/
                                                                    # (unchanged trained ones: results/ablation.json)
    python -m studies.ablation table [--json results/ablation.json]

Stable-Baselines3 (``pip install -r requirements-sb3.txt``) is needed for the ``sac`` and ``rl-ecms`` variants only. An
interrupted SB3 run starts again from its first step (SB3 keeps no resumable state of our vector env); its folder is
moved aside, not overwritten. An evaluation records the digest of the policy file it scored; ``table`` refuses one
whose policy has changed since.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from pasac_lag_hev import baselines
from pasac_lag_hev import cli
import cycles as cycles_mod
from pasac_lag_hev import dp_results
from pasac_lag_hev import files
import evaluation as ev
import hev_env
from pasac_lag_hev import hev_gym as hg
import hev_model as hm
from pasac_lag_hev import policies
from studies import road_test
from pasac_lag_hev import runner
from pasac_lag_hev import sweep
from pasac_lag_hev import report

SEEDS = (0, 1, 2)
CYCLES = road_test.CYCLES
BASELINES = ("ecms", "rule")
RUNS = ROOT / "runs" / "ablation"
SHIPPED = ROOT / "checkpoints" / "history" / "ablation"
SHIPPED_TABLE = ROOT / "results" / "ablation.json"  # the table as shipped: its runs and their digests
# the project track's budget when the first four variants were trained
BUDGET = {"total_episodes": 1024, "learning_starts": 10_000, "updates_per_transition": 0.125}
MICRO = cycles_mod.VALIDATION  # decision 23a's validation set
MIX = cycles_mod.MIX  # decision 23b's further training cycles
PROTOCOL = {"total_episodes": 1024, "learning_starts": 0, "updates_per_transition": 0.125, "validation": MICRO}
TRAINED = {  # the variants this script trains: every setting they vary pinned, on top of the project track's defaults
    "pasac-lag+shield": {"shield": True, "validation": (), "mix": (), **BUDGET},
    "pasac-lag+micro": {**PROTOCOL, "mix": ()},
    "pasac-lag+mix": {**PROTOCOL, "mix": MIX},
    "pasac-lag+mix+1to1": {**PROTOCOL, "mix": MIX, "updates_per_transition": 1.0},
    "pasac-lag+mix+1to1+imitation": {**PROTOCOL, "mix": MIX, "updates_per_transition": 1.0, "warm_start": "ecms"},
    **{f"pasac-lag+mix+1to1+imitation+critics+lr{lr}": {  # alpha_init: our choice, near the cold runs' last alpha
        **PROTOCOL, "mix": MIX, "updates_per_transition": 1.0, "warm_start": "ecms+critics", "alpha_init": 0.01,
        "lr": float(lr)} for lr in ("1e-4", "3e-5")}}  # our choice: a third and a tenth of Sec. 5.1's lr
# our choice, for compute, not on validation: a quarter of the others' episodes at pasac-lag+mix's 1/8 schedule
RL_ECMS = {"total_episodes": 256, "learning_starts": 0, "updates_per_transition": 0.125, "validation": MICRO,
           "mix": MIX}
SB3 = {"sac": {**BUDGET, "mix": (), "validation": ()}, "rl-ecms": RL_ECMS,  # the SB3 variants and what they pin
       "rl-ecms+1to1": {**RL_ECMS, "updates_per_transition": 1.0}, "rl-ecms+residual": RL_ECMS,
       "rl-ecms+small-residual": RL_ECMS, "rl-ecms+small-residual+1to1": {**RL_ECMS, "updates_per_transition": 1.0},
       "rl-ecms+small-residual+val-s0": RL_ECMS}
LEARNED_ECMS = {"rl-ecms": baselines.ECMSParams(), "rl-ecms+1to1": baselines.ECMSParams(),  # act through ECMS
                # our choice, not on any run: a correction of up to half the calibrated s0 either way
                "rl-ecms+residual": baselines.ECMSParams(s_residual=0.95),
                # a quarter of that correction: seed 0 as a pilot, then seeds 1-2 as validation preferred it
                "rl-ecms+small-residual": baselines.ECMSParams(s_residual=0.25),
                "rl-ecms+small-residual+1to1": baselines.ECMSParams(s_residual=0.25),
                # the grid point validation prefers (results/baselines_ecms_validation.json), k_p = 5 as on WHVC
                "rl-ecms+small-residual+val-s0": baselines.ECMSParams(s0=1.8, s_residual=0.25)}
VARIANTS = ("pasac-lag", "pasac", "sac", *TRAINED, *LEARNED_ECMS)
SETTINGS = ("cycle", "mix", "validation", "total_episodes", "num_envs", "updates_per_transition", "learning_starts",
            "batch_size", "lr", "gamma", "tau", "soc_value", "soc_slope")  # what an SB3 run's meta records


def policy_file(variant: str, seed: int) -> Path:
    """Where a variant's selected policy lives."""
    return SHIPPED / f"{variant.replace('+', '-')}_seed{seed}{'.zip' if variant in SB3 else '.pt'}"


def train(variant: str, seeds) -> None:
    """Train the runs of ``variant`` whose policy does not exist yet (a ``TRAINED`` variant: the runs in one process,
    each as trained alone, a finished run folder exported without training, a ``state.pt`` resumed)."""
    if variant not in SB3 and variant not in TRAINED:
        raise ValueError(f"--variant: {variant} is a shipped checkpoint (python pasac_lag.py train --algo {variant} "
                         "--total-episodes 1024 --learning-starts 10000 --updates-per-transition 0.125 --mix "
                         "--validation)")
    todo = [s for s in seeds if not policy_file(variant, s).exists()]
    for s in sorted(set(seeds) - set(todo)):
        print(f"{policy_file(variant, s).relative_to(ROOT)} exists: skipped", file=sys.stderr)
    run_dir = lambda s: RUNS / f"{variant.replace('+', '-')}_seed{s}"  # noqa: E731
    if variant in SB3:
        for s in todo:
            train_sac(s, run_dir(s), policy_file(variant, s), variant)
        return
    jobs = [sweep.Job(runner.args_for("project", seed=s, run_dir=str(run_dir(s)), threads=1, **TRAINED[variant]),
                      policy_file(variant, s), f"python -m studies.ablation train --variant {variant} --seeds {s}")
            for s in todo]
    for job, result in zip(jobs, sweep.train_run(*jobs) if jobs else ()):
        sweep.write_export(job, result, force=False)


def sb3_env(a: runner.RunArgs, variant: str):
    """One env of an SB3 variant: ``HEVTruck-v0`` on ``a``'s cycle and mix with the project's training reward (the SOC
    price) and the trainer's observation scaling; a ``LEARNED_ECMS`` variant acts on ECMS's factor
    (``FactorAction``)."""
    if (a.soc_value, a.soc_slope) != (hm.K_EQ, 1.0):  # the price reward="soc_price" charges
        raise ValueError(f"{variant}: soc_value {a.soc_value} and soc_slope {a.soc_slope}: the SB3 variants learn on "
                         f"reward='soc_price' ({hm.K_EQ}, 1.0)")
    env = hg.GymHEVEnv(reward="soc_price", config=hev_env.EnvConfig(cycle=a.cycle, reward_scale=a.reward_scale,
                                                                    mix=tuple(a.mix)))
    env = baselines.FactorAction(env, LEARNED_ECMS[variant]) if variant in LEARNED_ECMS else env
    return hg.ScaleObservation(env)


def train_sac(seed: int, run_dir: Path, out: Path, variant: str = "sac", **overrides) -> None:
    """Stable-Baselines3 SAC with the settings ``SB3[variant]`` pins and those SAC shares with PASAC-Lag
    (``overrides``: other ``runner.RunArgs`` values, for a short check); ``rl-ecms`` acts through ECMS. An existing
    ``out`` is never overwritten: checked before training and again before the export."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    a = runner.args_for("project", seed=seed, **{**SB3[variant], **overrides})
    runner.check_args(a)
    gradient_steps = a.updates_per_transition * a.num_envs  # SB3: gradient steps per step of the num_envs envs
    if gradient_steps < 1 or gradient_steps != int(gradient_steps):
        raise ValueError(f"updates_per_transition x num_envs must be a whole number >= 1 for SB3, got "
                         f"{a.updates_per_transition} x {a.num_envs}")
    if out.exists():
        raise FileExistsError(f"{report.show_path(out)} exists; not overwritten")
    # one process per run: a second is refused (the lock lives beside the folder an interrupted run is moved from)
    with runner.claimed(run_dir.parent / "locks" / run_dir.name):
        factor = variant in LEARNED_ECMS
        torch.set_num_threads(a.threads)
        if run_dir.exists():  # an interrupted run: kept aside, never overwritten
            os.replace(run_dir, run_dir.with_name(f"{run_dir.name}.interrupted-{time.strftime('%Y%m%d-%H%M%S')}"))
        run_dir.mkdir(parents=True)
        params = hm.HEVParams()
        venv = DummyVecEnv([lambda: sb3_env(a, variant) for _ in range(a.num_envs)])
        venv.seed(seed)  # env i: seed + i (SAC's seed below does the same)
        model = SAC("MlpPolicy", venv, learning_rate=a.lr, buffer_size=a.buffer_size, learning_starts=a.learning_starts,
                    batch_size=a.batch_size, tau=a.tau, gamma=a.gamma, train_freq=1, gradient_steps=int(gradient_steps),
                    ent_coef=f"auto_{a.alpha_init}", target_entropy="auto" if factor else a.target_entropy,
                    policy_kwargs={"net_arch": [64, 64]}, seed=seed, verbose=0)  # rl-ecms: SB3's -1 for its one number
        if factor:  # the runner's env seeds (seed * 1000 + i): no two seeds share an env's episodes
            venv.seed(seed * 1000)
        steps = cycles_mod.load(a.cycle).n_steps
        rows, best, t0 = [], np.inf, time.perf_counter()

        class Validate(BaseCallback):  # after each round of num_envs episodes: the validation score, the best round
            def _on_step(self) -> bool:
                nonlocal best
                if self.n_calls % steps == 0:
                    val = ev.validate(policy_of(sb3_actor(self.model), variant), a.validation or a.cycle, params)
                    rows.append({"round": len(rows) + 1, "env_steps": self.num_timesteps,
                                 "updates": self.model._n_updates, "wall_s": round(time.perf_counter() - t0, 1),
                                 "val_fuel_kg": round(val["fuel_kg"], 5), "val_cost": val["cost"],
                                 "val_score": round(val["score"], 6)})
                    if val["score"] < best:
                        best = val["score"]
                        self.model.save(run_dir / "best.zip")
                    files.atomic_write(run_dir / "log.csv", lambda tmp: write_rows(tmp, rows))
                return True

        model.learn(total_timesteps=a.total_episodes * steps, callback=Validate())
        settings = {**{k: getattr(a, k) for k in SETTINGS}, "gradient_steps": int(gradient_steps),
                    "target_entropy": float(model.target_entropy), "net_arch": [64, 64]}
        meta = {"variant": variant, "seed": seed, "wall_s": round(time.perf_counter() - t0, 1), "best_val_score": best,
                "best_round": min(rows, key=lambda r: r["val_score"])["round"], "updates": model._n_updates,
                "env_steps": model.num_timesteps, "settings": ev.jsonable(settings),
                **({"ecms": dataclasses.asdict(LEARNED_ECMS[variant])} if factor else {}),
                "policy_digest": files.digest((run_dir / "best.zip").read_bytes()),
                "command": f"python -m studies.ablation train --variant {variant} --seeds {seed}"}
        files.write_json(run_dir / "meta.json", meta)
        if out.exists():
            raise FileExistsError(f"{report.show_path(out)}: appeared while the run trained; not overwritten")
        out.parent.mkdir(parents=True, exist_ok=True)
        for src, dst in ((run_dir / "log.csv", out.with_name(out.stem + "_log.csv")),
                         (run_dir / "meta.json", out.with_suffix(".json")), (run_dir / "best.zip", out)):
            data = src.read_bytes()  # the policy last, and only where none appeared meanwhile (``exclusive``)
            files.atomic_write(dst, lambda tmp: Path(tmp).write_bytes(data), exclusive=dst == out)


def write_rows(path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def sb3_actor(model):
    """An SB3 model as an actor on raw observations (N, 6) -> its actions (N, 7), or (N, 1) for rl-ecms."""
    return lambda obs: model.predict(hg.scale_observation(obs), deterministic=True)[0].astype(np.float64)


def policy_of(actor, variant: str, ecms: baselines.ECMSParams | None = None) -> ev.Policy:
    """The policy an actor of ``variant`` drives: through ECMS (``ecms``, else the variant's) for rl-ecms, else its
    composite actions."""
    if variant not in LEARNED_ECMS:
        return ev.rl_policy(actor)
    return baselines.LearnedECMS(actor, ecms or LEARNED_ECMS[variant])


def load(variant: str, seed: int) -> tuple[ev.Policy, dict]:
    """(policy, metadata with wall_s, env_steps and updates) of one trained run or a baseline."""
    if variant in BASELINES:
        return policies.load(variant).policy, {}
    path = policy_file(variant, seed)
    if variant in SB3:
        from stable_baselines3 import SAC
        meta = json.loads(path.with_suffix(".json").read_text())
        recorded = meta.get("policy_digest", "not recorded" if variant != "sac" else None)  # sac: shipped before
        if (meta["variant"], meta["seed"]) != (variant, seed) or recorded not in (None,
                                                                                 files.digest(path.read_bytes())):
            raise files.CheckpointError(f"{path.with_suffix('.json')}: describes {meta['variant']} seed {meta['seed']} "
                                        f"digest {recorded}, not the file {path.name}")
        actor = sb3_actor(SAC.load(path, device="cpu"))
        ecms = files.settings(meta["ecms"], baselines.ECMSParams) if "ecms" in meta else None
        return policy_of(actor, variant, ecms), meta
    actor, meta = policies.load_policy(path)
    return ev.rl_policy(actor), meta


def policy_digest(variant: str, seed) -> str | None:
    """The digest of the file a variant's run is scored from (None for a baseline)."""
    path = None if variant in BASELINES else policy_file(variant, seed)
    return None if path is None else files.digest(path.read_bytes()) if path.is_file() else "missing"


def evaluate_all(shipped: Path = SHIPPED_TABLE) -> None:
    """Evaluate every trained run (and the baselines), without and with the shield, on the seven cycles; one JSON per
    policy in runs/ablation/eval/ (existing ones are kept, so an interrupted evaluation resumes). A trained run of
    the shipped table ``shipped`` whose policy file is unchanged (the same digest) is taken from it, not evaluated
    again; the baselines, with no file to check, are always evaluated anew."""
    out_dir = RUNS / "eval"
    out_dir.mkdir(parents=True, exist_ok=True)
    path_of = lambda variant, seed: out_dir / f"{variant.replace('+', '-')}_seed{seed}.json"  # noqa: E731
    for r in json.loads(shipped.read_text())["runs"] if shipped.is_file() else ():
        path = path_of(r["variant"], r["seed"])
        if r["variant"] in VARIANTS and not path.is_file() and \
                r.get("policy_digest") == policy_digest(r["variant"], r["seed"]):
            files.atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(r)))
    dps = dp_results.references(CYCLES)[0]  # the shipped DP of each cycle, or solved in memory
    jobs = [(b, None) for b in BASELINES] + [(v, s) for v in VARIANTS for s in SEEDS]
    for variant, seed in jobs:
        path = path_of(variant, seed)
        if path.is_file() or (variant not in BASELINES and not policy_file(variant, seed).is_file()):
            continue
        policy, meta = load(variant, seed)
        rows = road_test.seven_cycles(policy, dps, variant, seed)
        val = ev.validate(policy, MICRO, hm.HEVParams())
        record = {"variant": variant, "seed": seed, "wall_s": meta.get("wall_s"), "env_steps": meta.get("env_steps"),
                  "updates": meta.get("updates"), "validation": {k: val[k] for k in ("score", "cost")},
                  "policy_digest": policy_digest(variant, seed), "rows": rows}
        files.atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(record)))


def gather() -> list[dict]:
    """Every evaluation in runs/ablation/eval/, each checked against the policy file it scored."""
    out = []
    for path in sorted((RUNS / "eval").glob("*.json")):
        r = json.loads(path.read_text())
        digest = policy_digest(r["variant"], r["seed"])  # None for a baseline: nothing to check
        if digest == "missing":
            raise files.CheckpointError(f"{path}: scored {policy_file(r['variant'], r['seed']).name}, which is "
                                        "missing; restore it, or remove the evaluation")
        if r.get("policy_digest") != digest:
            raise files.CheckpointError(f"{path}: scored another {policy_file(r['variant'], r['seed']).name} than "
                                        "the one shipped; remove it and run evaluate again")
        out.append(r)
    return out


def mean_of(runs: list[dict], key: str) -> float | None:
    """The mean of ``key`` over the runs, None where a run lacks it (a baseline, an older evaluation)."""
    values = [r.get(key) for r in runs]
    return None if any(v is None for v in values) else float(np.mean(values))


def summary(results: list[dict]) -> list[dict]:
    """Per (variant, shield): seeds, mean WHVC gap, mean Table 4 gap, violations on the seven cycles, training time."""
    out = []
    for variant in BASELINES + VARIANTS:
        runs = [r for r in results if r["variant"] == variant]
        for use_shield in (False, True):
            if not runs:
                continue
            rows = [[x for x in r["rows"] if x["shield"] == use_shield] for r in runs]
            gap = lambda names: float(np.mean([x["gap"] for rs in rows for x in rs if x["cycle"] in names]))  # noqa
            psi = {k: int(sum(x["violations"][k] for rs in rows for x in rs)) for k in ("tm", "omega", "soc")}
            out.append({"variant": variant, "shield": use_shield, "seeds": [r["seed"] for r in runs],
                        "whvc_gap": gap(("whvc",)), "table4_gap": gap(cycles_mod.PAPER_CYCLES[1:]),
                        "extra_gap": gap(("whvc_full", "hhddt_transient")),
                        "psi_per_seed": sum(psi.values()) / len(runs), "psi": psi,
                        "infeasible": int(sum(x["infeasible"] for rs in rows for x in rs)),
                        "all_valid": all(x["valid"] for rs in rows for x in rs),
                        "train_s": mean_of(runs, "wall_s"),
                        **{k: mean_of(runs, k) for k in ("env_steps", "updates")},
                        **{f"val_{k}": mean_of([r.get("validation") or {} for r in runs], k) for k in ("score", "cost")}})
    return out


@cli.guard
def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train the seeds of a variant whose policy is missing")
    tr.add_argument("--variant", required=True, choices=(*SB3, *TRAINED))
    tr.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), choices=SEEDS)
    sub.add_parser("evaluate", help="evaluate every trained run on the seven cycles")
    tb = sub.add_parser("table", help="print the ablation table")
    tb.add_argument("--json", default="", help="also write the table's rows and every run's per-cycle rows to this "
                    "file (refuses to overwrite one without --force)")
    tb.add_argument("--force", action="store_true", help="replace an existing --json file")
    ns = parser.parse_args(argv)
    if ns.command == "train":
        train(ns.variant, ns.seeds)
    elif ns.command == "evaluate":
        evaluate_all()
    else:
        results = gather()
        rows = summary(results)
        print(report.ablation_table(rows, BASELINES))
        print(report.ablation_cycles(results, [v for v in BASELINES + VARIANTS]))
        if ns.json:
            path = Path(ns.json)
            if path.exists() and not ns.force:
                raise FileExistsError(f"--json: {path} exists; pass --force to replace it")
            text = json.dumps({"summary": rows, "runs": results}) + "\n"
            files.atomic_write(path, lambda tmp: Path(tmp).write_text(text), exclusive=not ns.force)


if __name__ == "__main__":
    main()
