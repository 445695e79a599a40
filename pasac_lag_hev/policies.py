"""A policy by name, with the physics it was trained on, and the one-row evaluation command (paper Sec. 5.3).

    python -m pasac_lag_hev.policies --checkpoint checkpoints/project/pasac-lag_seed0.pt --cycle whvc --json
    python -m pasac_lag_hev.policies --baseline ecms --cycle hd_udds
    python -m pasac_lag_hev.policies --checkpoint checkpoints/project/pasac-lag_seed0.pt --cycle je05 --shield

A module of its own because loading "a checkpoint path or 'ecms' / 'rule'" needs both algorithms and the
evaluation: it sits above ``baselines`` and ``pasac_lag``, so ``evaluation`` imports neither.

Two tracks (Sec. 5 as printed, and ours): a checkpoint's ``meta["track"]`` ('paper' or 'project', 'project'
when absent) says which; its args' ``loss_on_regen`` (True when absent) says which physics it was trained on,
and it is evaluated on exactly that physics against a DP solved on the same (``results/dp_<cycle>.npz`` for
Eq. 29 with losses in the direction of power flow, ``results/paper/dp_<cycle>.npz`` for Eq. 29 as printed).

``--shield`` (beyond the paper) puts ``shield.py``'s safety layer between the policy and the truck; the row then
says ``shield: true``, ``infeasible_steps`` (the nominal run's steps where no admissible action existed) and
``shield_changed_steps`` (its steps whose action the shield replaced); without it both are null.
"""
from __future__ import annotations

import importlib
import importlib.util
import json
import os
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from pasac_lag_hev import (baselines, cli, cycles as cycles_mod, dp_results, evaluation as ev, files, hev_gym as hg,
                           hev_model as hm, pasac_lag, shield)

TRACKS = ("project", "paper")


class Loaded(NamedTuple):
    """A policy ready for ``evaluation.evaluate`` and what its file says about it."""

    policy: ev.Policy
    algo: str
    seed: int | None
    track: str  # 'project' or 'paper'
    params: hm.HEVParams  # the physics it was trained on, to evaluate it with
    meta: dict  # the checkpoint's metadata ({} for a baseline)


def load_policy(path: str | Path):
    """Load a policy checkpoint -> (policy, meta); ``policy(obs (N, 6)) -> action (N, 7)`` is deterministic.

    ``meta`` holds ``track`` ('project' or 'paper') and ``loss_on_regen`` (the Eq. 29 reading it was trained on)."""
    ckpt = files.load_checkpoint(path)
    args = files.settings(ckpt["args"], pasac_lag.Args)
    # one torch thread (process-wide): a single-observation forward of these small nets is fastest on one thread,
    # and more threads on a busy 2-core machine inflate the per-step execution time of Table 2
    torch.set_num_threads(1)
    actor = pasac_lag.Actor(hm.OBS_DIM, hm.ACTION_DIM, args.resolved_hidden(), args.obs_offset, args.obs_scale)
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise files.CheckpointError(f"checkpoint {path}: actor weights do not match its args ({exc})") from None
    bad = files.nonfinite(dict(actor.state_dict()))
    if bad:
        raise files.CheckpointError(f"checkpoint {path}: actor weights {', '.join(bad)} are not finite "
                                    "(a diverged run)")
    actor.eval()
    meta = {"algo": args.algo, "seed": args.seed, "cycle": args.cycle, "track": args.preset,
            **ckpt.get("meta", {}), "loss_on_regen": args.loss_on_regen}
    for k in ("algo", "seed", "cycle", "track"):  # the meta a table reports must be what the args trained
        if meta[k] != {"track": args.preset}.get(k, getattr(args, k, None)):
            raise files.CheckpointError(f"checkpoint {path}: its meta says {k} {meta[k]!r}, its settings "
                                        f"{getattr(args, 'preset' if k == 'track' else k)!r}")
    return actor.act, meta


def load(spec: str | Path) -> Loaded:
    """'ecms' / 'rule' (``baselines.make``, default physics) or a checkpoint path (``load_policy``); a file that
    cannot be read or holds no policy of this project is a ``files.CheckpointError``."""
    if str(spec) in baselines.NAMES:
        return Loaded(baselines.make(str(spec)), str(spec), None, "project", hm.HEVParams(), {})
    actor, meta = load_policy(spec)
    track = meta.get("track", "project")
    if track not in TRACKS:
        raise files.CheckpointError(f"checkpoint {spec}: meta track {track!r} is not one of {TRACKS}")
    params = hm.HEVParams(loss_on_regen=bool(meta["loss_on_regen"]))
    return Loaded(ev.rl_policy(actor), str(meta.get("algo", "")), meta.get("seed"), track, params, meta)


def score(policy, cycle: str = "whvc", observations: str = "raw", params: hm.HEVParams | None = None,
          results_dir: str | Path | None = None, algo: str = "", seed=None) -> dict:
    """The Sec. 5.3 row (Table 3/4: SOC correction, gap to DP, violations per constraint, ``valid`` / ``reason``)
    of any ``policy(obs (N, 6)) -> action (N, 7)`` on ``cycle``, against DP solved or loaded for that cycle.
    ``observations``: what the policy reads, 'raw' (Eq. 34 in SI units, float64) or 'scaled'
    (``hev_gym.ScaleObservation``'s float32, as a policy trained behind that wrapper sees them); actions are the
    composite action of Eq. (35) in [-1, 1]^7. The evaluation runs on ``params`` (default physics) against DP on the same."""
    if observations not in ("raw", "scaled"):
        raise ValueError(f"observations: expected 'raw' or 'scaled', got {observations!r}")
    scale = hg.scale_observation if observations == "scaled" else (lambda obs: obs)
    params = params or hm.HEVParams()
    actor = ev.rl_policy(lambda obs: np.asarray(policy(scale(obs)), dtype=np.float64))
    dp_result = dp_results.references((cycle,), results_dir, params=params)[0][cycle]
    return ev.evaluate(actor, cycle, dp_result, algo=algo, seed=seed, params=params)


def evaluate_checkpoints(found: dict, dps: dict, cycle_names=cycles_mod.PAPER_CYCLES, time_cycles=("whvc",),
                         keep_trajectories=("whvc",), track: str | None = None) -> tuple[list[dict], dict, list[str]]:
    """``evaluation.evaluate`` of every policy in ``found`` {(algo, seed): path} on every cycle of ``dps``, on the
    physics its args say (``load``), timed (Table 2) only on ``time_cycles`` -> (rows, {(algo, seed,
    cycle): Trajectory} for ``keep_trajectories``, [problems: a checkpoint unreadable, not matching its file name
    or ``track``, or on other physics than DP])."""
    rows, trajs, problems = [], {}, []
    for (algo, seed), path in sorted(found.items()):
        try:
            loaded = load(path)
        except files.CheckpointError as exc:
            problems.append(str(exc))
            continue
        meta, why = loaded.meta, None
        if meta.get("algo") != algo or int(meta.get("seed", -1)) != seed:
            why = f"holds algo={meta.get('algo')!r} seed={meta.get('seed')!r}, not what its name says"
        elif track is not None and loaded.track != track:
            why = f"belongs to the {loaded.track} track, not the {track} track of its folder"
        if why:
            problems.append(f"checkpoint {files.show_path(path)}: {why}; skipped")
            continue
        for name in (c for c in cycle_names if c in dps):
            try:
                row, traj = ev.evaluate(loaded.policy, name, dps[name], algo=algo, seed=seed, params=loaded.params,
                                        time_policy=name in time_cycles, return_trajectory=True)
            except ValueError as exc:  # DP solved on other physics than the policy's
                problems.append(f"checkpoint {files.show_path(path)} on {name}: {exc}; skipped")
                continue
            row["train_cycle"] = meta.get("cycle")
            row["policy_meta"] = {k: meta[k] for k in ("round", "final_round", "score", "val_score", "wall_s")
                                  if k in meta}
            rows.append(row)
            if name in keep_trajectories:
                trajs[algo, seed, name] = traj
    return rows, trajs, problems


def importable(spec: str):
    """``module:function`` -> the function (the module found on sys.path, the current folder first)."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"--callable: expected module:function, got {spec!r}")
    sys.path.insert(0, os.getcwd())
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"--callable {spec}: {type(exc).__name__}: {exc}") from None
    if not callable(fn):
        raise ValueError(f"--callable {spec}: {type(fn).__name__} is not callable")
    return fn


def sb3_policy(path: str, algo: str):
    """A Stable-Baselines3 model file -> its deterministic policy on the observations it was trained on."""
    if importlib.util.find_spec("stable_baselines3") is None:
        raise ValueError("--sb3: Stable-Baselines3 is not installed: pip install -r requirements-sb3.txt")
    import stable_baselines3

    cls = getattr(stable_baselines3, algo, None)
    if cls is None:
        raise ValueError(f"--sb3-algo: {algo!r} is not a Stable-Baselines3 algorithm")
    model = cls.load(path, device="cpu")
    if model.action_space.shape == (1,):
        raise ValueError(f"--sb3 {path}: its action is ECMS's equivalence factor (baselines.FactorAction), not the "
                         "composite action: score it with python -m studies.ablation evaluate")
    return lambda obs: model.predict(obs, deterministic=True)[0]


@cli.guard
def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description="Sec. 5.3 evaluation of one policy on one cycle: SOC correction, gap to DP.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="policy checkpoint of pasac_lag.py (its track and physics are read "
                                             "from its metadata and args)")
    source.add_argument("--baseline", choices=baselines.NAMES, help="a real-time baseline of baselines.py instead")
    source.add_argument("--callable", metavar="MODULE:FUNCTION", help="your own policy: a function of observations "
                        "(N, 6) -> composite actions (N, 7), importable from the current folder or sys.path")
    source.add_argument("--sb3", metavar="MODEL.zip", help="a Stable-Baselines3 model file (optional dependency)")
    parser.add_argument("--sb3-algo", default="SAC", help="its Stable-Baselines3 class (default: SAC)")
    parser.add_argument("--observations", choices=("raw", "scaled"), default=None, help="what --callable or --sb3 "
                        "reads: raw Eq. 34 observations or hev_gym.ScaleObservation's (default: raw for --callable, "
                        "scaled for --sb3, as examples/sb3_sac.py trains)")
    parser.add_argument("--allow-invalid", action="store_true", help="exit 0 also when the row is invalid "
                        "(default: exit 1 after printing it)")
    parser.add_argument("--cycle", default="whvc", help="a cycle name (the paper's: "
                        f"{', '.join(cycles_mod.PAPER_CYCLES)}; or any shipped) or a time_s,speed_kmh CSV path")
    parser.add_argument("--results-dir", default=None, help="folder holding dp_<cycle>.npz (default: results/ "
                        "for the default physics, results/paper/ for Eq. 29 as printed, where a cycle without one is "
                        "solved in memory; a folder named here must hold it)")
    parser.add_argument("--json", action="store_true", help="print the result dict as JSON (NaN as null)")
    parser.add_argument("--shield", action="store_true", help="apply the safety layer of shield.py to every action "
                        "(the nearest admissible one; the row counts the steps where none existed)")
    args = parser.parse_args(argv)
    try:
        cycles_mod.load(args.cycle)
    except cycles_mod.CycleError as exc:
        parser.error(f"--cycle: {exc}")
    for name in ("checkpoint", "sb3"):
        if getattr(args, name) is not None and not Path(getattr(args, name)).is_file():
            parser.error(f"--{name} {getattr(args, name)}: file not found")
    if args.shield and (args.callable or args.sb3):
        parser.error("--shield: applies to --checkpoint and --baseline; wrap your policy in "
                     "shield.shielded(policy, params) to score it behind the safety layer")
    if args.callable or args.sb3:
        fn = importable(args.callable) if args.callable else sb3_policy(args.sb3, args.sb3_algo)
        row = score(fn, args.cycle, args.observations or ("raw" if args.callable else "scaled"),
                    results_dir=args.results_dir, algo=args.callable or args.sb3_algo)
        row.update(track="project", shield=False)
        return _report(row, args)
    try:
        loaded = load(args.checkpoint or args.baseline)
    except files.CheckpointError as exc:
        parser.error(f"--checkpoint {args.checkpoint}: {exc}")
    # a folder named by --results-dir must hold the cycle's DP (else one line, cli.guard); the default: solved if absent
    dp_result = dp_results.load_dp(args.cycle, args.results_dir) if args.results_dir else \
        dp_results.references((args.cycle,), None, params=loaded.params)[0][args.cycle]
    policy = shield.shielded(loaded.policy, loaded.params) if args.shield else loaded.policy
    row = ev.evaluate(policy, args.cycle, dp_result, algo=loaded.algo, seed=loaded.seed, params=loaded.params)
    # the first env is the 7-run batch (the timing copy repeats its nominal run 0): its run 0's counts
    infeasible, changed = ((int(next(iter(counts.values()))[0]) for counts in (policy.infeasible, policy.changed))
                           if args.shield else (None, None))
    row.update(track=loaded.track, shield=args.shield, infeasible_steps=infeasible, shield_changed_steps=changed)
    _report(row, args, f" shield=true infeasible={infeasible}" if args.shield else "")


def _report(row: dict, args, note: str = "") -> None:
    """Print the row (JSON or one line); an invalid one also gets its warning, and exit 1 unless --allow-invalid."""
    print(json.dumps(ev.jsonable(row), indent=2) if args.json else ev.format_row(row).splitlines()[0] + note)
    if not row["valid"]:
        print(ev.invalid_warning(row), file=sys.stderr)
        if not args.allow_invalid:
            sys.exit(1)


if __name__ == "__main__":
    main()
