"""The run machinery around ``pasac_lag.train``: what a reader of the paper never needs, and a user of the tool does.

- a run folder: ``manifest.json`` (the settings and their changes), ``log.csv`` (a row per episode), ``state.pt``
  (resumable every ``checkpoint_every`` rounds), ``policy.pt`` (the last actor), ``policy_best.pt`` (with
  ``select_best``: the actor of the round with the best score on validation episodes, ``evaluation.validate``),
  held by a lock for the whole run;
- an exact resume: a resumed run equals the uninterrupted one, and refuses another run's state or a changed setting;
- speed without a second dialect of Alg. 1 (decision 24b): ``pasac_lag.update``, one pure function of one run's
  state, compiled whole (``compile_step``), and several seeds in one process (``train_many``: their gradient steps
  as one vmapped ``update``, ``train_lockstep``);
- exports of a finished run's policy and log (``export_selected``), never over a finished one without ``force``;
- the CLI: ``python pasac_lag.py train ...`` (``pasac-lag train ...`` installed)."""
from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from pasac_lag_hev import (cli, cycles as cycles_mod, evaluation as ev, files, hev_env as he, hev_model as hm,
                           pasac_lag as pl, tracks, shield)
from pasac_lag_hev.files import CheckpointError


@dataclass
class RunArgs(pl.Args):
    """``pasac_lag.Args`` (what a run learns) and how the run computes and keeps its files (free to change on
    resume)."""

    checkpoint_every: int = 5
    """Rounds of num_envs episodes between resumable checkpoints (state.pt)."""
    run_dir: str = ""
    """Output folder; '' = runs/[paper/]<algo>_<cycle>_seed<seed> (``run_dir_of``)."""
    compile: bool = True
    """Compile the gradient step (``pasac_lag.update``) whole where it pays (``COMPILE_PAYS``; about 3x
    the updates/s of eager here, benchmarks/bench_train.py), eager with a warning where compilation fails. Compiled
    and eager agree to float rounding, not bit for bit (tests/test_ensemble.py)."""
    threads: int = 1
    """torch threads (small nets are fastest on one thread; two runs can share the two cores)."""
    device: str = "cpu"
    """Where networks, optimizers and D live: 'cpu' or a CUDA device ('cuda', 'cuda:1'). The random draws stay on
    the CPU generators, so a seed gives the same minibatches and noise on either; a CUDA run's floats differ from the
    CPU's in the last bits."""
    progress: bool = True
    """Print a progress line per round to stderr (the CLI); notebooks pass False."""


FREE_ON_RESUME = tuple(f.name for f in fields(RunArgs) if f.name not in {g.name for g in fields(pl.Args)})
SHAPE_FIELDS = ("algo", "num_envs", "hidden", "buffer_size")  # they fix the saved tensors' shapes: never change
# they say which run it is: never change, even when asked
IDENTITY_FIELDS = ("seed", "cycle", "preset")
# added later: how runs saved before them trained
BEFORE_SETTING = {"shield": False, "validation": (), "mix": (), "qc_clip": False, "lam_episode_lr": 0.0}
RUN_FILES = ("manifest.json", "state.pt", "log.csv")
REPLAY_FLOATS = 2 * hm.OBS_DIM + hm.ACTION_DIM + 2  # float32 numbers per stored transition (s, a, r, c, s')


def args_for(preset: str = "project", **overrides) -> RunArgs:
    """``tracks.args_for`` with the run's settings too: ``args_for("paper", seed=1, run_dir="runs/s1")``."""
    run = {k: overrides.pop(k) for k in FREE_ON_RESUME if k in overrides}
    return RunArgs(**asdict(tracks.args_for(preset, **overrides)), **run)


def as_run_args(args: pl.Args) -> RunArgs:
    """``args`` as ``RunArgs``: a plain ``pasac_lag.Args`` gets the run's defaults."""
    return args if isinstance(args, RunArgs) else RunArgs(**asdict(args))


def check_args(args: pl.Args) -> None:
    """Raise ValueError naming the first setting outside its range."""
    args = as_run_args(args)
    if args.algo not in tracks.ALGOS:
        raise ValueError(f"algo: expected one of {tracks.ALGOS}, got {args.algo!r}")
    if args.preset not in tracks.PRESETS:
        raise ValueError(f"preset: expected one of {tuple(tracks.PRESETS)}, got {args.preset!r}")
    train = cycles_mod.load(args.cycle).name  # CycleError (a ValueError) naming the valid cycles
    keys = {setting: {cycles_mod.load(n).name: n for n in getattr(args, setting)} for setting in ("validation", "mix")}
    for setting, named in keys.items():
        for key, name in named.items():
            if key in cycles_mod.CYCLES and key != train:  # a reported cycle: never trained or selected on
                raise ValueError(f"{setting}: {name!r} is a reported cycle (Tables 3-4, whvc_full, hhddt_transient); "
                                 f"use the training cycle and generated ones ({cycles_mod.MICRO}<k>)")
    both = sorted(keys["mix"].keys() & (keys["validation"].keys() | {train}))
    if both:
        raise ValueError(f"mix: {both} is a validation cycle or the training cycle itself: the mixed cycles are "
                         "further training traces, none validated on")
    he.EnvConfig(cycle=args.cycle, mix=args.mix)  # every mixed trace of the cycle's length
    if args.device != "cpu" and not (args.device.split(":")[0] == "cuda" and torch.cuda.is_available()):
        raise ValueError(f"device: expected 'cpu' or a CUDA device torch can see, got {args.device!r} "
                         f"(CUDA available: {torch.cuda.is_available()})")
    inf = math.inf
    # name: (low, high, brackets); every number must also be finite. Upper bounds: our choice, far beyond any
    # setting that trains (a larger one diverges to NaN or exhausts memory before it says so)
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")  # [B]
    ranges = {
        "seed": (0, 2**32 - 1, "[]"),  # torch.manual_seed and numpy both take it (the envs draw from seed * 1000 + i)
        "total_episodes": (1, 10**7, "[]"), "num_envs": (1, 4096, "[]"), "batch_size": (1, 65536, "[]"),
        "buffer_size": (args.batch_size, ram // 2 // (4 * REPLAY_FLOATS), "[]"), "checkpoint_every": (1, inf, "[)"),
        "threads": (1, 256, "[]"), "hidden": (0, 4096, "[]"), "learning_starts": (0, inf, "[)"),
        "updates_per_transition": (0, 64, "(]"), "lr": (0, 1, "(]"), "gamma": (0, 1, "()"), "tau": (0, 1, "(]"),
        "alpha_init": (0, 100, "(]"), "target_entropy": (-100, 100, "[]"), "cost_limit": (0, 1e6, "[]"),
        "lam_init": (0, 1e6, "[]"), "lam_lr": (0, 10, "[]"), "lam_episode_lr": (0, 10, "[]"),
        "reward_scale": (0, 1e6, "(]"),
        "soc_value": (0, 100, "[]"), "soc_slope": (0, 1, "[]")}
    for name, (low, high, b) in ranges.items():
        v = getattr(args, name)
        inside = (v >= low if b[0] == "[" else v > low) and (v <= high if b[1] == "]" else v < high)
        if not (math.isfinite(v) and inside):
            raise ValueError(f"{name}: must lie in {b[0]}{low}, {high}{b[1]}, got {v!r}")
    if args.total_episodes % args.num_envs:
        raise ValueError(f"total_episodes: must be a multiple of num_envs (episodes run in rounds of num_envs), "
                         f"got {args.total_episodes} with num_envs {args.num_envs}")
    transitions = args.total_episodes * cycles_mod.load(args.cycle).n_steps  # every mixed trace has its length
    if args.learning_starts >= transitions:
        raise ValueError(f"learning_starts: {args.learning_starts} is not below the run's {transitions} transitions "
                         "(total_episodes x the cycle's steps): the run would make no gradient step")
    for name in ("obs_scale", "obs_offset"):
        v = np.asarray(getattr(args, name), dtype=float)
        if v.shape != (hm.OBS_DIM,) or not np.all(np.isfinite(v)) or (name == "obs_scale" and np.any(v <= 0)):
            raise ValueError(f"{name}: expected {hm.OBS_DIM} finite numbers (scales > 0), got {getattr(args, name)}")


def run_dir_of(args: pl.Args) -> Path:
    """The run folder: ``args.run_dir``, or runs/[paper/]<algo>_<cycle>_seed<seed>."""
    track = "paper/" if args.preset == "paper" else ""
    name = f"{args.algo}_{cycles_mod.load(args.cycle).name}_seed{args.seed}"
    return Path(as_run_args(args).run_dir or f"runs/{track}{name}")


@dataclass
class Run:
    """A training run in its folder: ``pasac_lag``'s run and what the machinery keeps beside it."""

    dir: Path
    tr: pl.Training
    rows: list = field(default_factory=list)
    wall_s: float = 0.0
    t0: float = 0.0  # perf_counter at which wall_s would have been 0
    best_score: float = math.inf
    best: dict | None = None  # the best round's exported policy (select_best), kept so a resume rewrites it
    best_round: int = 0


def save_state(run: Run) -> dict:
    """Everything a resume needs, as ``state.pt`` holds it (loadable with weights_only)."""
    tr, size = run.tr, run.tr.buffer.size
    env = tr.env.snapshot()
    buffer = {"pos": tr.buffer.pos, "size": size, **{k: v[:size].clone() for k, v in tr.buffer.data.items()}}
    return {"args": asdict(tr.args), "cycle_digest": cycles_mod.load(tr.args.cycle).digest,
            "agent": tree_map(torch.clone, tr.agent.state), "buffer": buffer,
            "torch_gen": tr.gen.get_state(), "torch_rng": torch.get_rng_state(),
            "np_rng": json.dumps(tr.rng.bit_generator.state), "env_rngs": json.dumps(env.pop("rngs")),
            "env_state": {k: torch.as_tensor(v) for k, v in env.items()}, "actor": actor_weights(tr.agent),
            "rows": run.rows, **{k: getattr(tr, k) for k in ("round", "env_steps", "updates", "update_credit")},
            **{k: getattr(run, k) for k in ("wall_s", "best_score", "best_round", "best")}}


def restore_state(run: Run, ckpt: dict) -> None:
    """Continue ``run`` exactly from ``save_state``'s dict."""
    tr, agent = run.tr, run.tr.agent
    if tree_map(lambda t: t.shape, ckpt["agent"]) != tree_map(lambda t: t.shape, agent.state):
        raise CheckpointError("agent state: its tensors do not match this run's networks (an older version's "
                              "state.pt, or other settings); start anew")
    agent.state = tree_map(lambda t: t.to(agent.device, copy=True), ckpt["agent"])
    buffer, saved = tr.buffer, ckpt["buffer"]
    buffer.pos, buffer.size = int(saved["pos"]), int(saved["size"])
    for k in buffer.data:
        buffer.data[k][:buffer.size] = saved[k]
    tr.gen.set_state(ckpt["torch_gen"])
    torch.set_rng_state(ckpt["torch_rng"])
    tr.rng.bit_generator.state = json.loads(ckpt["np_rng"])
    env = {**{k: v.numpy() for k, v in ckpt["env_state"].items()}, "rngs": json.loads(ckpt["env_rngs"])}
    tr.obs = tr.env.restore(env).astype(np.float32)  # mid-cycle episodes, as the uninterrupted run saw them
    for k in ("round", "env_steps", "updates", "update_credit"):
        setattr(tr, k, ckpt[k])
    for k in ("wall_s", "best_score", "best_round"):
        setattr(run, k, ckpt[k])
    run.best, run.rows = ckpt.get("best"), list(ckpt["rows"])


def action_filter(args: pl.Args) -> shield.Shield | None:
    """The safety layer (``Args.shield``) that Alg. 1's actions pass through, or None."""
    return shield.Shield(hm.HEVParams(loss_on_regen=args.loss_on_regen), cycles_mod.load(args.cycle).dt) \
        if args.shield else None


def open_run(args: RunArgs, resume: bool, allow_changes: tuple[str, ...]) -> Run:
    """A fresh run (Alg. 1, l.1-2: ``pasac_lag.start``), or the one in ``run_dir`` continued exactly from state.pt."""
    run_dir = run_dir_of(args)
    state_path = run_dir / "state.pt"
    tr = pl.start(args, args.device, action_filter(args))
    run = Run(run_dir, compile_step(tr) if args.compile else tr)
    if not resume:
        if any((run_dir / f).exists() for f in RUN_FILES):
            hint = ("pass --resume (resume=True)" if state_path.exists() else
                    "it stopped in its first round: move it away")
            raise FileExistsError(f"{run_dir} already holds a run; {hint} or use another run_dir")
        files.write_json(run_dir / "manifest.json", {"args": asdict(args), "changes": []})
        return run
    ckpt = files.load_checkpoint(state_path)
    if "rows" not in ckpt:
        raise CheckpointError(f"checkpoint {state_path}: written by an older version (no log rows); start anew")
    manifest = files.read_json(run_dir / "manifest.json")
    if manifest["args"].get("warm_start"):  # the ECMS imitation, removed at 8f19506 (docs/decisions.md 23e)
        raise CheckpointError(f"{run_dir}: warm-started ({manifest['args']['warm_start']!r}), which this version "
                              "no longer does; resume it at commit 8f19506")
    changes = check_resume(asdict(args), manifest["args"], allow_changes, run_dir)
    # every setting state.pt was trained with must be the manifest's (a state.pt of another run, or a hand-edited
    # manifest, is refused by name), or the old value of a change recorded at the checkpoint's round
    saved = {**BEFORE_SETTING, **manifest["args"]}  # a setting the manifest predates: as the run trained
    pending = {k: v[0] for c in manifest["changes"] if c.get("round") == ckpt["round"] for k, v in c.items()
               if k != "round"}
    for k, v in changed_settings(ckpt["args"], saved).items():
        if not (k in pending and changed_settings({k: v[1]}, {k: pending[k]}) == {}):
            raise CheckpointError(f"{state_path}: trained with {k} {v[1]!r}, the run's manifest.json says {v[0]!r} "
                                  "(the state of another run, or an edited manifest); resume the run it belongs to")
    digest = cycles_mod.load(args.cycle).digest
    if ckpt.get("cycle_digest", digest) != digest:
        raise CheckpointError(f"{state_path}: trained on a {args.cycle} trace with digest {ckpt['cycle_digest']}, "
                              f"the cycle now has {digest} (its file changed since the run started)")
    if pl.rounds_of(args) <= ckpt["round"]:
        raise CheckpointError(f"{run_dir}: {ckpt['round'] * args.num_envs} episodes are done; total_episodes="
                              f"{args.total_episodes} must be above that to resume")
    restore_state(run, ckpt)
    if changes:
        manifest["changes"].append({"round": ckpt["round"], **changes})
        manifest["args"] = asdict(args)
        files.write_json(run_dir / "manifest.json", manifest)
    files.write_log(run_dir / "log.csv", run.rows)  # the log is the checkpoint's: no row missing, none twice
    if run.best is not None:  # the best round up to the checkpoint, not one of the abandoned rounds after it
        files.save(run.best, run_dir / "policy_best.pt")
    return run


def changed_settings(new: dict, saved: dict) -> dict:
    """{name: [saved, new]} for every setting both dicts hold that differs (tuples and lists compare equal)."""
    def norm(v):
        return list(v) if isinstance(v, (tuple, list)) else v
    return {k: [saved[k], v] for k, v in new.items() if k in saved and norm(saved[k]) != norm(v)}


def check_resume(new: dict, saved: dict, allow: tuple[str, ...], run_dir: Path) -> dict:
    """The settings a resume changes, {name: [old, new]}; refuses any not in ``allow`` or FREE_ON_RESUME, an
    ``allow`` that names no setting, and a change of what fixes the run's shapes or identity."""
    names = {f.name for f in fields(RunArgs)}
    for k in allow:
        if k not in names:
            raise CheckpointError(f"--allow-change {k}: not a setting (one of {', '.join(sorted(names))})")
        if k in SHAPE_FIELDS + IDENTITY_FIELDS:
            raise CheckpointError(f"--allow-change {k}: {k} is fixed for the life of a run; start a new run instead")
    changed = changed_settings(new, {**BEFORE_SETTING, **saved})  # a setting the run predates: as it trained
    fixed = [k for k in changed if k in SHAPE_FIELDS + IDENTITY_FIELDS]
    asked = [k for k in changed if k not in FREE_ON_RESUME and k not in allow]
    if fixed or asked:
        k = (fixed or asked)[0]
        hint = "it cannot change in a run" if fixed else f"pass --allow-change {k} to change it"
        raise CheckpointError(f"{run_dir}: --resume would change {k} from {changed[k][0]!r} to {changed[k][1]!r} "
                              f"({hint})")
    return {k: v for k, v in changed.items() if k not in FREE_ON_RESUME}


@contextlib.contextmanager
def claimed(run_dir: Path):
    """Hold ``run_dir/lock`` for the whole run: a second process training into the same folder is refused."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CheckpointError(f"{run_dir}: another process is training in this folder") from None
        yield


def check_finite(run: Run, round_: int) -> None:
    """Stop a run whose state went non-finite with a line naming the round, the quantities and the settings most
    likely at fault; its state.pt (written only after this check) is the last good one, resumable with a fix."""
    state = run.tr.agent.state
    first = ("lam", "log_alpha", "critics", "actor")  # the scalars first: where a divergence usually starts
    bad = files.nonfinite({k: state[k] for k in (*first, *(k for k in state if k not in first))})
    if bad:
        a = run.tr.args
        raise pl.DivergenceError(f"{run.dir}: diverged in round {round_}: {', '.join(bad[:3])} not finite "
                                 f"(lr {a.lr}, reward_scale {a.reward_scale}, alpha_init {a.alpha_init}, lam_lr "
                                 f"{a.lam_lr}, soc_value {a.soc_value}); state.pt holds the last good round: resume "
                                 "it with --allow-change and a smaller setting")


def end_round(run: Run, episodes: dict, qc: list[float]) -> None:
    """``pasac_lag.train``'s round hook: validation score (and the best round's actor), log rows, progress line,
    checkpoint. ``qc``: the round's mean Q_phi at the buffer's a_i and at the policy's a~_i (l.14's two readings)."""
    tr, args, agent = run.tr, run.tr.args, run.tr.agent
    run.wall_s = time.perf_counter() - run.t0
    check_finite(run, tr.round)  # before this round's checkpoint: state.pt stays the last good one
    actor = agent.act if tr.action_filter is None else lambda obs: tr.action_filter(obs, agent.act(obs))[0]
    val = ev.validate(ev.rl_policy(actor), args.validation or args.cycle, tr.params)
    if args.select_best and val["score"] < run.best_score:  # our choice: the best round on validation episodes
        run.best_score, run.best_round = val["score"], tr.round
        run.best = export_policy(tr, run.dir / "policy_best.pt", {"round": tr.round, "val_score": val["score"]})
    for i in range(args.num_envs):
        run.rows.append({
            "episode": (tr.round - 1) * args.num_envs + i + 1, "env_steps": tr.env_steps, "updates": tr.updates,
            "wall_s": round(run.wall_s, 2), **{k: round(float(v[i]), 5) for k, v in episodes.items()},
            "lam": round(float(agent.lam), 6), "alpha": round(agent.alpha, 6), "qc_buffer": round(qc[0], 5),
            "qc_policy": round(qc[1], 5), "val_fuel_kg": round(val["fuel_kg"], 5), "val_cost": val["cost"],
            "val_score": round(val["score"], 6)})
    files.write_log(run.dir / "log.csv", run.rows)
    rounds = pl.rounds_of(args)
    if args.progress:
        left = run.wall_s / tr.round * (rounds - tr.round)  # [s] at the run's mean time per round
        print(f"[{args.preset} {args.algo} s{args.seed}] round {tr.round}/{rounds} ({left / 60:.0f} min left) "
              f"ep {tr.round * args.num_envs} steps {tr.env_steps} upd {tr.updates} {run.wall_s:.0f}s | return "
              f"{episodes['return'].mean():.1f} cost {episodes['cost'].mean():.1f} lam {agent.lam:.3f} alpha "
              f"{agent.alpha:.4f} | validation fuel {val['fuel_kg']:.4f} psi {val['cost']:.2f} score "
              f"{val['score']:.4f}", file=sys.stderr, flush=True)
    if tr.round % args.checkpoint_every == 0 or tr.round in (1, rounds):  # round 1: resumable from the start
        files.save(save_state(run), run.dir / "state.pt")


def finish(run: Run, compiled: bool) -> dict:
    """Export the last actor (and stamp the selected one with the run's statistics) once all rounds are done."""
    tr, rounds = run.tr, pl.rounds_of(run.tr.args)
    state_path, policy_path, best_path = run.dir / "state.pt", run.dir / "policy.pt", run.dir / "policy_best.pt"
    if tr.round < rounds:  # interrupted on purpose (max_rounds): resumable
        files.save(save_state(run), state_path)
        return {"log": run.rows, "checkpoint": str(state_path), "policy": None}
    meta = {"wall_s": round(run.wall_s, 1), "env_steps": tr.env_steps, "updates": tr.updates, "round": rounds,
            "compiled": compiled}
    export_policy(tr, policy_path, meta)
    if tr.args.select_best:
        best = files.load_checkpoint(best_path)
        best["meta"].update({k: v for k, v in meta.items() if k != "round"}, final_round=rounds)
        files.save(best, best_path)
    return {"log": run.rows, "checkpoint": str(state_path), "policy": str(policy_path),
            "selected": str(best_path if tr.args.select_best else policy_path)}


def train(args: pl.Args, resume: bool = False, max_rounds: int | None = None,
          allow_changes: tuple[str, ...] = ()) -> dict:
    """``pasac_lag.train`` in a run folder; returns {"log": rows, "checkpoint", "policy", "selected": paths}.

    A folder holding a run is never overwritten; ``resume=True`` continues it exactly and refuses a change of
    settings not in ``allow_changes``. ``max_rounds`` stops this call after that many rounds (checkpointed,
    resumable) as an interruption would."""
    return train_many([args], resume, max_rounds, allow_changes)[0]


def train_many(runs_args: list[pl.Args], resume: bool = False, max_rounds: int | None = None,
               allow_changes: tuple[str, ...] = ()) -> list[dict]:
    """``train`` for K runs of one setting that differ only in ``seed`` and ``run_dir``, in one process: their
    environments step in lockstep and their gradient steps run as one vmapped ``pasac_lag.update``
    (``train_lockstep``). Each run keeps its own state, buffer, generators, folder, log, checkpoint and
    exported policies, and ends as trained alone (to float rounding: vmap's batched kernels; bit for bit where they
    round as one run's do, tests/test_ensemble.py).
    Returns ``train``'s result per run."""
    runs_args = [as_run_args(args) for args in runs_args]
    for args in runs_args:
        check_args(args)
    dirs = check_ensemble(runs_args, resume)
    torch.set_num_threads(runs_args[0].threads)
    with contextlib.ExitStack() as held:
        for run_dir in dirs:
            held.enter_context(claimed(run_dir))
        runs, torch_rngs = [], []
        for run_args in runs_args:
            runs.append(open_run(run_args, resume, allow_changes))
            torch_rngs.append(torch.get_rng_state())  # each run's own, as its state.pt holds it alone
        if len({(run.tr.round, run.tr.env_steps) for run in runs}) > 1:
            raise CheckpointError("--resume: the runs stand at different rounds "
                                  f"{[run.tr.round for run in runs]}; resume them one by one")
        until = None if max_rounds is None else runs[0].tr.round + max_rounds
        for run in runs:
            run.t0 = time.perf_counter() - run.wall_s
        try:
            if len(runs) == 1:
                pl.train(runs[0].tr.args, runs[0].tr, lambda tr, episodes, qc: end_round(runs[0], episodes, qc),
                         until)
                step = runs[0].tr.agent.step
            else:
                def on_round(k, tr, episodes, qc):
                    torch.set_rng_state(torch_rngs[k])
                    end_round(runs[k], episodes, qc)
                step = train_lockstep([run.tr for run in runs], on_round, until, runs[0].tr.args.compile)
        except pl.NonFiniteActions:  # mid-round: name the state entries at fault (the last good state.pt stays)
            for run in runs:
                check_finite(run, run.tr.round + 1)
            raise
        compiled = is_compiled(step)
        results = []
        for run, rng in zip(runs, torch_rngs):
            torch.set_rng_state(rng)  # the run's own global generator state goes into its state.pt
            results.append(finish(run, compiled))
        return results


def check_ensemble(runs_args: list[pl.Args], resume: bool) -> list[Path]:
    """The runs' folders; refuses runs that differ beyond seed and run_dir, share a folder, or (a fresh ensemble)
    find a run already in a folder, before any run writes its manifest."""
    for other in runs_args[1:]:
        differ = [k for k in changed_settings(asdict(other), asdict(runs_args[0])) if k not in ("seed", "run_dir")]
        if differ:
            k = differ[0]
            raise ValueError(f"{k}: the runs of one ensemble differ only in seed and run_dir, got "
                             f"{getattr(runs_args[0], k)!r} and {getattr(other, k)!r}")
    if len(runs_args) > 1 and runs_args[0].lam_episode_lr:
        raise ValueError("lam_episode_lr: train such a run alone (the lockstep steps lam per gradient step only)")
    dirs = [run_dir_of(args) for args in runs_args]
    if len({d.resolve() for d in dirs}) < len(dirs):
        raise ValueError(f"run_dir: the runs of one ensemble need a folder each, got {[str(d) for d in dirs]}")
    held = [d for d in dirs if not resume and any((d / f).exists() for f in RUN_FILES)]
    if held and len(dirs) > 1:
        raise FileExistsError(f"{held[0]} already holds a run; pass --resume (resume=True) or use another run_dir")
    return dirs


def actor_weights(agent: pl.Agent) -> dict:
    """The actor's state dict (weights theta and observation scale) as ``pasac_lag.Actor.load_state_dict`` takes it."""
    return {**agent.actor.state_dict(), **agent.state["actor"]}


def export_policy(tr: pl.Training, path: Path, meta: dict) -> dict:
    """Write the small shipped checkpoint (actor weights, args and metadata, loadable with weights_only); returns it."""
    args, agent = tr.args, tr.agent
    ckpt = {"args": asdict(args), "actor": {k: v.to("cpu", copy=True) for k, v in actor_weights(agent).items()},
            "lam": float(agent.lam), "alpha": agent.alpha,
            "meta": {"algo": args.algo, "seed": args.seed, "cycle": args.cycle, "track": args.preset,
                     "cycle_digest": cycles_mod.load(args.cycle).digest,
                     "selected_on": "validation" if args.select_best else "last round", **meta}}
    files.save(ckpt, Path(path))
    return ckpt


def export_selected(ckpt: dict, log_text: str, export: Path, command: str, force: bool = False) -> None:
    """Ship a policy checkpoint: ``export`` (stamped with the ``command`` that trains it and the digest of its log),
    then its training log ``<export stem>_log.csv`` beside it, each written atomically. Without ``force`` the
    checkpoint is created only if none exists when it is written (FileExistsError: a finished export is never
    replaced, and nothing is written); the log then replaces any orphan of an export interrupted before."""
    ckpt["meta"].update(command=command, log_digest=files.digest(log_text.encode()))  # the log says whose it is
    export.parent.mkdir(parents=True, exist_ok=True)
    files.save(ckpt, export, exclusive=not force)
    files.atomic_write(export.with_name(export.stem + "_log.csv"), lambda tmp: Path(tmp).write_text(log_text))


# --- Speed: the one update compiled whole, and vmapped over K runs ------------------------------------------

COMPILE_PAYS = 20_000  # gradient steps: compiling costs 15-30 s here, the time of about 5 000 eager steps


def step_function(agent: pl.Agent, runs: int = 0, compiled: bool = True):
    """``update`` bound to ``agent``'s templates and settings; ``runs`` > 0: vmapped over that many stacked states
    (``stack``); ``compiled``: one torch.compile graph, or eager where compilation fails (a one-line warning)."""
    fn = functools.partial(pl.update, agent)
    fn = torch.func.vmap(fn) if runs else fn
    return _CompiledOrEager(fn) if compiled else fn


class _CompiledOrEager:
    """``torch.compile(fn, fullgraph=True)``, or ``fn`` eager once a first compiled call fails (no C compiler)."""

    def __init__(self, fn):
        self.eager, self.fn, self.compiled = fn, torch.compile(fn, fullgraph=True), None

    def __call__(self, *inputs):
        if self.compiled is None:
            try:
                out, self.compiled = self.fn(*inputs), True
                return out
            except Exception as exc:  # torch raises many types: a missing compiler, an unsupported operation, ...
                print(f"torch.compile unavailable ({type(exc).__name__}: {str(exc).splitlines()[0][:120]}); "
                      "the gradient step runs eager", file=sys.stderr)
                self.fn, self.compiled = self.eager, False
        return self.fn(*inputs)


def pays(tr: pl.Training) -> bool:
    """Whether the run plans at least ``COMPILE_PAYS`` gradient steps."""
    args = tr.args
    return args.total_episodes * tr.env.cursor.n_steps * args.updates_per_transition >= COMPILE_PAYS


def compile_step(tr: pl.Training) -> pl.Training:
    """The run's ``agent.step`` compiled whole where it pays; returns the run."""
    if pays(tr):
        tr.agent.step = step_function(tr.agent, compiled=True)
    return tr


def is_compiled(step) -> bool:
    """Whether ``step`` ran compiled (False: eager, or compilation fell back to eager)."""
    return bool(getattr(step, "compiled", False))


def tree_map(fn, tree):
    """``fn`` on every tensor of nested dicts (an agent's state), the same nesting back."""
    return {k: tree_map(fn, v) for k, v in tree.items()} if isinstance(tree, dict) else fn(tree)


def stack(states: list[dict]) -> dict:
    """K runs' states as one, each tensor with a leading run axis (``step_function(agent, runs=K)`` steps it)."""
    return {k: stack([s[k] for s in states]) for k in states[0]} if isinstance(states[0], dict) else \
        torch.stack(states)


def unstack(state: dict, i: int) -> dict:
    """Run ``i``'s state out of a stacked one (views)."""
    return tree_map(lambda t: t[i], state)


def train_lockstep(trs: list[pl.Training], on_round, until: int | None = None, compiled: bool = True):
    """``pasac_lag.train``'s rounds for K runs of one setting at once: each run collects its transitions (l.4-7),
    then one vmapped step updates all K (l.8-14). ``on_round(k, run, episodes, qc)``: called for each run ``k``
    after every round, as ``pasac_lag.train``'s hook. ``compiled``: compile the step where it pays. Returns the
    vmapped step (``is_compiled`` says how it ran)."""
    stacked = stack([tr.agent.state for tr in trs])
    step = step_function(trs[0].agent, len(trs), compiled and pays(trs[0]))
    p_ref, args = hm.reference_penalty(trs[0].params), trs[0].args
    while trs[0].round < (pl.rounds_of(args) if until is None else min(until, pl.rounds_of(args))):
        episodes = [{k: np.zeros(args.num_envs) for k in pl.EPISODE_SUMS} for _ in trs]
        qc_sum, updates = torch.zeros(len(trs), 2, device=trs[0].agent.device), trs[0].updates
        for _ in range(trs[0].env.cursor.n_steps):
            for tr, episode in zip(trs, episodes):
                pl.collect(tr, episode, p_ref)
            due = [pl.updates_due(tr) for tr in trs][0]  # the same in every run: one setting, in lockstep
            for _ in range(due):
                stacked, logs = step(stacked, *map(torch.stack, zip(*map(pl.minibatch, trs))))
                qc_sum += torch.stack([logs["qc_buffer"], logs["qc_policy"]], -1)
            for i, tr in enumerate(trs if due else ()):  # the runs act with their updated actors
                tr.agent.state = unstack(stacked, i)
        n = trs[0].updates - updates
        for k, (tr, episode, qc) in enumerate(zip(trs, episodes, qc_sum / max(n, 1))):
            tr.round += 1
            on_round(k, tr, episode, qc.tolist() if n else [math.nan] * 2)
    return step


# --- CLI ----------------------------------------------------------------------------------------------------

@cli.guard
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = cli.Parser(description="Train PASAC-Lag (Alg. 1) or PASAC on an HEV driving cycle.")
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train one run (or, with --seeds, several in one process)",
                        description="Train one run. Flags typed here override the preset's values; with --resume the "
                        "settings come from the run's manifest.json.")
    cli.add_fields(tr, RunArgs, choices={"preset": tuple(tracks.PRESETS), "algo": tracks.ALGOS},
                   groups={"the algorithm and its track (pasac_lag.Args; --preset picks the track's defaults)":
                           tuple(f.name for f in fields(pl.Args)),
                           "the run (runner.RunArgs: how it computes and keeps its files, free to change on --resume)":
                           FREE_ON_RESUME})
    tr.add_argument("--resume", action="store_true", help="continue the run in --run-dir exactly from its state.pt")
    tr.add_argument("--allow-change", nargs="+", default=(), metavar="NAME",
                    help="with --resume: settings that may differ from the run's manifest (e.g. total_episodes)")
    tr.add_argument("--export", default="", help="copy the selected policy and its log to this path "
                    "(e.g. checkpoints/X.pt; X_log.csv beside it)")
    tr.add_argument("--force", action="store_true", help="let --export overwrite an existing file")
    tr.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                    help="train these seeds in one process, their gradient steps batched (each run as trained "
                    "alone); --run-dir and --export may hold {seed}, and must with more than one seed")
    ns = parser.parse_args(argv)
    if ns.allow_change and not ns.resume:
        raise ValueError("--allow-change: only with --resume")
    given = cli.explicit(argv, RunArgs)
    if ns.seeds is not None and "seed" in given:
        raise ValueError("--seeds: give --seed or --seeds, not both")
    seeds = ns.seeds or [None]
    for name in ("run_dir", "export"):
        template = getattr(ns, name)
        if len(seeds) > 1 and template and "{seed}" not in template:
            raise ValueError(f"{cli.flag(name)}: with several --seeds it must hold {{seed}}, got {template!r}")
    if len(set(seeds)) < len(seeds):
        raise ValueError(f"--seeds: each seed once, got {seeds}")
    chosen = {k: v for k, v in vars(cli.build(RunArgs, ns)).items() if k in given}
    runs = []
    for seed in seeds:
        s = str(chosen.get("seed", pl.Args.seed) if seed is None else seed)  # a {seed} template takes --seed too
        mine = {**chosen, **({"seed": seed} if seed is not None else {}),
                **({"run_dir": chosen["run_dir"].replace("{seed}", s)} if "run_dir" in chosen else {})}
        runs.append((_cli_args(mine, ns.resume), Path(ns.export.replace("{seed}", s)) if ns.export else None))
    for _, export in runs:  # checked before any training
        for path in (export, export.with_name(export.stem + "_log.csv")) if export is not None else ():
            if path.exists() and not ns.force:
                raise FileExistsError(f"--export: {path} exists; pass --force to overwrite it")
            if path.is_dir():
                raise IsADirectoryError(f"--export: {path} is a folder")
            run_dirs = [run_dir_of(a).resolve() for a, _ in runs]
            if any(d == path.resolve().parent or d in path.resolve().parents for d in run_dirs):
                raise ValueError(f"--export: {path} lies inside a run folder ({run_dirs[0]}...), whose files the run "
                                 "owns; export elsewhere (e.g. checkpoints/)")
    results = train_many([args for args, _ in runs], resume=ns.resume, allow_changes=tuple(ns.allow_change))
    for (args, export), result in zip(runs, results):
        if export is not None:
            export_selected(files.load_checkpoint(result["selected"]),
                            (run_dir_of(args) / "log.csv").read_text(), export,
                            "python pasac_lag.py " + " ".join(argv), ns.force)
        print(json.dumps({"policy": result["policy"], "selected": result["selected"], "episodes": len(result["log"])}))


def _cli_args(chosen: dict, resume: bool) -> RunArgs:
    """A run's settings from the flags typed (``chosen``): the preset's, or with ``resume`` the run's manifest's."""
    if resume:  # the run's own settings, changed only where a flag says so (checked by train)
        run_dir = Path(chosen.get("run_dir") or run_dir_of(args_for(**chosen)))
        if not (run_dir / "manifest.json").is_file():
            raise CheckpointError(f"--resume: {run_dir} holds no run to resume (no manifest.json)")
        saved = files.read_json(run_dir / "manifest.json").get("args")
        if not isinstance(saved, dict):
            raise CheckpointError(f"{run_dir / 'manifest.json'}: holds no settings ('args')")
        args = files.settings({**BEFORE_SETTING, **saved, **chosen}, RunArgs)  # a setting added later: as before it
    else:
        args = args_for(**chosen)
    check_args(args)
    return args


if __name__ == "__main__":
    main()
