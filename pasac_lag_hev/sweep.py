"""Sweeps: (algorithm, seed) training runs of one track and their per-cycle evaluations as Ray tasks, gathered into
Tables 3-4 with the mean over seeds, its bootstrap 95 % interval and the interquartile mean (Sec. 5.2-5.4).

    pip install -r requirements-ray.txt                          # Ray is optional
    python -m pasac_lag_hev.sweep --seeds 0 1 2 3 4 5 6 7 8 9                  # 10 seeds x both algorithms, local Ray, every core
    python -m pasac_lag_hev.sweep --seeds 0 1 --num-cpus 2 --cycles whvc       # two runs at a time; evaluated on WHVC only
    python -m pasac_lag_hev.sweep --seeds 3 4 5 6 7 8 9 --ensemble 4           # up to 4 runs of an algorithm per task, batched
    python -m pasac_lag_hev.sweep --address auto --seeds ...                   # on a running Ray cluster (`ray start --head`)
    python -m pasac_lag_hev.sweep --local --seeds ...                          # no Ray: the same tasks one after another, here
    python -m pasac_lag_hev.sweep --preset paper --checkpoints sweeps/ckpt --total-episodes 64 ...   # any runner.RunArgs flag

One task per run (``train_run``; per ``--ensemble`` runs, trained as one batched ensemble), then one per (policy,
cycle) (``evaluate_run``). A task returns bytes and never writes a shared file: the driver alone writes each export
(``<checkpoints>/<track>/<algo>_seed<k>.pt`` and its ``_log.csv``, atomically, the log first) as its run ends. Resumable:
rerun the same command and a run whose export exists is skipped (its settings checked), a finished run folder is
exported without training, a ``state.pt`` is resumed, and a folder killed before its first checkpoint is set aside
(``<run_dir>.unfinished-<k>``), never deleted. A failed run is reported and the others go on; an export is
overwritten only with ``--force``. No Table 2: a policy timed beside busy workers does not measure its execution
time. On a cluster the code travels as Ray's ``working_dir`` and ``--runs`` must be writable by the nodes; DP is
loaded (or solved) on the driver.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import io
import itertools
import json
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

from pasac_lag_hev import (cli, dp, dp_results, evaluation as ev, files, pasac_lag, tracks, runner, policies,
                           report as rp)

RUNS = rp.ROOT / "runs"
PER_RUN = ("preset", "algo", "seed", "run_dir", "progress")  # set by the sweep for each run, not by a flag
PROGRESS_EVERY = 60.0  # seconds between the driver's progress lines while Ray tasks train
RAY_HINT = "Ray is not installed: pip install -r requirements-ray.txt, or pass --local to run the tasks here in turn"
CLUSTER_EXCLUDES = ["runs/", "checkpoints/", "figures/", "notebooks/", ".git/"]  # not shipped to a cluster's nodes


@dataclass
class SweepConfig:
    """What a sweep trains and evaluates, and where; every other training setting is a ``runner.RunArgs`` flag."""

    preset: str = "project"
    """The track: 'project' (our defaults) or 'paper' (Alg. 1 and Eq. 29 as printed), ``tracks.PRESETS``."""
    algos: tuple = rp.ALGOS
    """Algorithms trained."""
    seeds: tuple = rp.SEEDS
    """Seeds trained per algorithm (Sec. 5.2: three; ten give the bootstrap interval something to resample)."""
    checkpoints: Path = rp.CHECKPOINT_ROOT
    """Exports <algo>_seed<k>.pt and <algo>_seed<k>_log.csv go to DIR/<track> (DIR/project, DIR/paper)."""
    runs: Path = RUNS
    """Run folders (log, state.pt): <algo>_<cycle>_seed<k> (the paper track's: DIR/paper/<algo>_seed<k>)."""
    results: Path = rp.RESULTS
    """Folder of the DP results dp_<cycle>.npz (the paper track's: DIR/paper); a missing one is solved in memory."""
    cycles: tuple = rp.TABLE_CYCLES
    """Cycles every policy is evaluated on: whvc (Table 3), the other four (Table 4)."""
    ensemble: int = 1
    """Runs of one algorithm per task, trained as one vmapped step (``runner.train_many``: each as trained
    alone, more updates/s per CPU: benchmarks/bench_train.py); an error in one fails its task's runs."""
    num_cpus: int = 0
    """CPUs of the local Ray instance = runs at a time, one torch thread each; 0 = every core."""
    address: str = ""
    """Ray cluster to join ('auto' or host:port); '' = start a local Ray instance."""
    local: bool = False
    """No Ray: run the same tasks one after another in this process."""
    force: bool = False
    """Retrain a run whose export exists and overwrite the export (a tracked one: `git checkout` restores it)."""
    evaluate: bool = True
    """Evaluate the exports on ``cycles`` and build the tables; False = train only."""


class Job(NamedTuple):
    """One training run: its settings (run folder included), its export and the command that trains it alone."""

    args: runner.RunArgs
    export: Path
    command: str

    @property
    def name(self) -> str:
        return f"{self.args.algo}_seed{self.args.seed}"

    @property
    def log(self) -> Path:
        return rp.log_path(self.args.algo, self.args.seed, self.export.parent)


# --- The plan: which runs to train, which are done ----------------------------------------------------------

def track_dirs(config: SweepConfig) -> tuple[Path, Path, Path]:
    """(checkpoints, runs, results) of the config's track, absolute: checkpoints in a folder named after the track,
    runs and results of the paper track in a ``paper`` subfolder."""
    sub = "paper" if config.preset == "paper" else ""
    runs, results = (Path(d).resolve() / sub for d in (config.runs, config.results))
    return Path(config.checkpoints).resolve() / config.preset, runs, results


def plan(config: SweepConfig, overrides: dict | None = None) -> tuple[list[Job], list[Job]]:
    """(jobs to train, jobs skipped because their export exists with the sweep's settings), seed-major;
    ``overrides``: ``runner.RunArgs`` fields on top of the preset (one torch thread unless they say otherwise).
    Checked before any training: a bad setting, an export that is a folder, or one trained with other settings
    (without ``force``) is a ValueError / OSError naming it."""
    overrides = overrides or {}
    if config.preset not in tracks.PRESETS:
        raise ValueError(f"--preset: expected one of {tuple(tracks.PRESETS)}, got {config.preset!r}")
    bad = [a for a in config.algos if a not in tracks.ALGOS]
    if bad:
        raise ValueError(f"--algos: expected some of {tracks.ALGOS}, got {bad[0]!r}")
    if set(overrides) & set(PER_RUN):
        raise ValueError(f"settings: {sorted(set(overrides) & set(PER_RUN))} are set per run by the sweep")
    checkpoints, runs, _ = track_dirs(config)
    flags = [f"{cli.flag(k)} {' '.join(map(str, v)) if isinstance(v, tuple) else v}".rstrip()
             for k, v in sorted(overrides.items())]
    todo, skipped = [], []
    # seed-major; a seed or algorithm named twice is one run
    for seed, algo in itertools.product(dict.fromkeys(config.seeds), dict.fromkeys(config.algos)):
        args = runner.args_for(config.preset, **{"threads": 1, **overrides}, algo=algo, seed=seed,
                               progress=config.local)  # a run prints its rounds here; on Ray, ``progress_line``
        folder = f"{algo}_seed{seed}" if config.preset == "paper" else f"{algo}_{args.cycle}_seed{seed}"
        args = dataclasses.replace(args, run_dir=str(runs / folder))
        runner.check_args(args)
        job = Job(args, rp.checkpoint_path(algo, seed, checkpoints), " ".join(
            ["python pasac_lag.py train --preset", config.preset, "--algo", algo, "--seed", str(seed),
             "--run-dir", rp.show_path(args.run_dir), *flags]))
        for path in (job.export, job.log):
            if path.is_dir():
                raise IsADirectoryError(f"--checkpoints: {rp.show_path(path)} is a folder")
        if job.export.exists() and not config.force:
            differs = settings_differ(args, files.load_checkpoint(job.export)["args"])
            if differs:
                raise ValueError(f"{rp.show_path(job.export)} exists, trained with other settings ({differs}): "
                                 "pass another --checkpoints, or --force to retrain it")
            skipped.append(job)
        else:
            todo.append(job)
    return todo, skipped


def settings_differ(args: pasac_lag.Args, saved: dict) -> str | None:
    """The first setting (besides ``runner.FREE_ON_RESUME``) where a saved run's args differ from ``args``, as
    'name saved != ours'; a setting the saved run lacks differs too (a run of an older version is never reused),
    unless ``runner.BEFORE_SETTING`` says how runs trained before it existed."""
    ours, saved = dataclasses.asdict(args), {**runner.BEFORE_SETTING, **saved}
    absent = [k for k in ours if k not in saved and k not in runner.FREE_ON_RESUME]
    if absent:  # saved by an older version, e.g. selected on another rule: never mixed into a sweep
        return f"{absent[0]} absent from the saved run's settings"
    changed = runner.changed_settings(ours, saved)
    return next((f"{k} {old!r} != {new!r}" for k, (old, new) in changed.items() if k not in runner.FREE_ON_RESUME),
                None)


# --- The tasks (run on a Ray worker, or here with --local) --------------------------------------------------

def train_run(*jobs: Job) -> list[dict]:
    """Runs of one setting to their end, in one task: each read back if its folder holds a finished run with these
    settings, else resumed from its state.pt, else trained anew; those that start at the same round train as one
    batched ensemble (``runner.train_many``, each as trained alone). -> per job {"status", "policy": the
    selected policy's bytes, "log": its CSV text}."""
    status, start = {}, {}
    for job in jobs:
        run_dir = Path(job.args.run_dir)
        last = run_dir / "policy.pt"  # written once, when the run's last round is done
        if last.is_file() and not settings_differ(job.args, files.load_checkpoint(last)["args"]):
            status[job.name] = "exported from its run folder"
        elif (run_dir / "state.pt").is_file():
            start[job.name] = files.load_checkpoint(run_dir / "state.pt")["round"]
        else:
            if (run_dir / "manifest.json").exists():  # killed before its first checkpoint: set aside
                with runner.claimed(run_dir):
                    k = next(k for k in itertools.count(1) if not Path(f"{run_dir}.unfinished-{k}").exists())
                    run_dir.rename(f"{run_dir}.unfinished-{k}")
            start[job.name] = 0
    for round_ in dict.fromkeys(start.values()):
        group = [job for job in jobs if start.get(job.name) == round_]
        runner.train_many([job.args for job in group], resume=round_ > 0)
        status.update(dict.fromkeys([job.name for job in group], "resumed" if round_ else "trained"))

    def result(job: Job) -> dict:
        run_dir = Path(job.args.run_dir)
        selected = run_dir / ("policy_best.pt" if job.args.select_best else "policy.pt")
        return {"status": status[job.name], "policy": selected.read_bytes(), "log": (run_dir / "log.csv").read_text()}
    return [result(job) for job in jobs]


def evaluate_run(name: str, policy: bytes, algo: str, seed: int, cycle: str, dp_result, track: str
                 ) -> tuple[list[dict], list[str]]:
    """``policies.evaluate_checkpoints`` of one exported policy (its bytes) on one cycle -> (rows, problems)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = rp.checkpoint_path(algo, seed, tmp)
        path.write_bytes(policy)
        rows, _, problems = policies.evaluate_checkpoints({(algo, seed): path}, {cycle: dp_result}, (cycle,),
                                                        time_cycles=(), keep_trajectories=(), track=track)
    return rows, [p.replace(str(path), name) for p in problems]


def run_tasks(fn: Callable, calls: list[tuple], config: SweepConfig, done: Callable[[int, object], None],
              tick: Callable[[], None] | None = None) -> None:
    """``fn(*call)`` for every call, as Ray tasks of one CPU each (``config.local``: here, in turn); ``done(i,
    result)`` as each ends, in the driver, with the exception in place of the result of one that raised; ``tick()``
    every ``PROGRESS_EVERY`` seconds while Ray tasks run."""
    if config.local:
        for i, call in enumerate(calls):
            try:
                result = fn(*call)
            except (ValueError, OSError) as exc:  # a user error (settings, files); anything else is a bug
                result = exc
            done(i, result)
        return
    ray = _ray(config)
    task = ray.remote(num_cpus=1)(fn)
    pending = {task.remote(*call): i for i, call in enumerate(calls)}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_EVERY)
        if not ready:
            if tick is not None:
                tick()
            continue
        try:
            result = ray.get(ready[0])
        except ray.exceptions.RayError as exc:  # the task raised (its cause), or its worker died
            result = getattr(exc, "cause", None) or exc
        done(pending.pop(ready[0]), result)


def _ray(config: SweepConfig):
    """Ray, connected: to ``config.address``, or a local instance of ``config.num_cpus`` CPUs started once."""
    if importlib.util.find_spec("ray") is None:
        raise ModuleNotFoundError(RAY_HINT)
    import ray

    if not ray.is_initialized():
        code = {"working_dir": str(rp.ROOT), "excludes": CLUSTER_EXCLUDES} if config.address else \
            {"env_vars": {"PYTHONPATH": str(rp.ROOT)}}  # local workers import the modules from here
        ray.init(address=config.address or "local", num_cpus=None if config.address else config.num_cpus or None,
                 include_dashboard=False, runtime_env=code, log_to_driver=False)
    return ray


# --- The driver: train, export, evaluate, tabulate ----------------------------------------------------------

def write_export(job: Job, result: dict, force: bool) -> None:
    """The run's log, then its policy (stamped with the command that trains it alone), each written atomically;
    an export that appeared while the run trained is kept unless ``force``."""
    import torch

    if job.export.exists() and not force:
        raise FileExistsError(f"{rp.show_path(job.export)}: appeared while the run trained; not overwritten")
    ckpt = torch.load(io.BytesIO(result["policy"]), map_location="cpu", weights_only=True)
    runner.export_selected(ckpt, result["log"], job.export, job.command, force)


def train_all(jobs: list[Job], config: SweepConfig, say: Callable[[str], None] = print) -> dict:
    """Train ``jobs`` (``run_tasks``: ``config.ensemble`` runs of one algorithm per task) and export each as its task
    ends -> {run name: status or 'failed: why'}."""
    status = {}
    algos = {algo: [job for job in jobs if job.args.algo == algo] for algo in dict.fromkeys(j.args.algo for j in jobs)}
    size = config.ensemble
    groups = [tuple(same[i:i + size]) for same in algos.values() for i in range(0, len(same), size)]

    def done(i: int, results) -> None:
        for k, job in enumerate(groups[i]):
            try:
                if isinstance(results, BaseException):  # the task's error (a dead Ray worker's included)
                    raise results
                write_export(job, results[k], config.force)
                status[job.name] = results[k]["status"]
            except Exception as exc:  # reported; the other runs go on, and a rerun retries this one
                status[job.name] = f"failed: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            say(f"{job.name}: {status[job.name]} ({len(status)} of {len(jobs)})")

    for job in jobs:
        if job.export.exists():
            say(f"overwriting (tracked; `git checkout` restores it): {rp.show_path(job.export)}")
    run_tasks(train_run, groups, config, done, lambda: say(progress_line(jobs, status)))
    return status


def progress_line(jobs: list[Job], status: dict) -> str:
    """The sweep's progress from its run folders: runs done, each running run's rounds (its log.csv) and the time
    left of the slowest, at its own pace so far."""
    wall = files.LOG_FIELDS.index("wall_s")
    running, left = [], 0.0
    for job in jobs:
        if job.name in status:
            continue
        log = Path(job.args.run_dir) / "log.csv"
        rows = log.read_text().splitlines()[1:] if log.is_file() else []
        rounds, total = len(rows) // job.args.num_envs, pasac_lag.rounds_of(job.args)
        if rounds:
            left = max(left, float(rows[-1].split(",")[wall]) / rounds * (total - rounds))
        running.append(f"{job.name} {rounds}/{total}")
    return (f"sweep: {len(status)} of {len(jobs)} runs done; rounds: {', '.join(running) or '-'}; "
            f"about {left / 60:.0f} min left")


def evaluate_all(jobs: list[Job], config: SweepConfig) -> dict:
    """Every export of ``jobs`` on every cycle as tasks, gathered into Tables 3-4 and the means (the report)."""
    _, _, results = track_dirs(config)
    dps, dp_source = dp_results.references(config.cycles, results, True, dp_results.params_for(config.preset))
    calls = [(rp.show_path(j.export), j.export.read_bytes(), j.args.algo, j.args.seed, cycle, dps[cycle],
              config.preset) for j in jobs if j.export.is_file() for cycle in config.cycles if cycle in dps]
    rows, problems = [], []

    def done(i: int, result) -> None:
        if isinstance(result, BaseException):
            problems.append(f"{calls[i][0]} on {calls[i][4]}: {result}")
        else:
            rows.extend(result[0])
            problems.extend(result[1])

    run_tasks(evaluate_run, calls, config, done)
    extra, _ = rp.baseline_rows(dps, results, config.cycles) if config.preset == "project" else ([], [])
    return {"dp": dp_source, "problems": problems, **rp.tables34(rows + extra, dps), "rows": rows}


def sweep(config: SweepConfig, overrides: dict | None = None, say: Callable[[str], None] = print) -> dict:
    """Plan, train (or skip, resume, read back), export and, with ``config.evaluate``, tabulate -> the report:
    {"runs": {name: status}, "wall_s", and the tables of ``evaluate_all``}."""
    t0 = time.perf_counter()
    todo, skipped = plan(config, overrides)
    runs = {job.name: "skipped: export exists" for job in skipped}
    runs.update(train_all(todo, config, say) if todo else {})
    report = {"track": config.preset, "runs": runs}
    if config.evaluate:
        report.update(evaluate_all(skipped + todo, config))
    report["wall_s"] = time.perf_counter() - t0
    return report


def format_report(report: dict) -> str:
    """The runs' statuses, then Tables 3-4 and the means with their intervals (``tables`` layout)."""
    counts = Counter(status.split(":")[0] for status in report["runs"].values())
    L = [f"Sweep ({report['track']} track): {len(report['runs'])} runs ("
         + ", ".join(f"{n} {s}" for s, n in counts.items()) + f") in {report['wall_s']:.1f} s"]
    L += [f"  {name}: {s}" for name, s in report["runs"].items() if s.startswith("failed")]
    L += [f"  problem: {p}" for p in rp.get("problems", [])]
    return "\n".join(L + rp.format_tables34(report, report["track"]))


@cli.guard
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = cli.Parser(description="Train (algorithm, seed) runs and evaluate them as Ray tasks; Tables 3-4 over "
                                    "seeds.")
    cli.add_fields(parser, SweepConfig, skip=("local", "force", "evaluate"))
    for name in ("local", "force"):
        parser.add_argument(cli.flag(name), action="store_true", help=cli.field_docs(SweepConfig)[name])
    parser.add_argument("--train-only", action="store_true", help="train and export; no evaluation, no tables")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    settings = parser.add_argument_group("training settings (runner.RunArgs, on top of the preset)")
    cli.add_fields(settings, runner.RunArgs, skip=PER_RUN)
    ns = parser.parse_args(argv)
    config = cli.build(SweepConfig, ns, evaluate=not ns.train_only)
    if not config.local and importlib.util.find_spec("ray") is None:
        cli.fail(RAY_HINT)
    if config.ensemble < 1:
        parser.error(f"--ensemble: must be >= 1, got {config.ensemble}")
    if config.num_cpus < 0:
        parser.error(f"--num-cpus: must be >= 0, got {config.num_cpus}")
    bad = [c for c in config.cycles if c not in rp.TABLE_CYCLES]
    if bad:
        parser.error(f"--cycles: {bad[0]!r} is not one of {rp.TABLE_CYCLES}")
    given = cli.explicit(argv, runner.RunArgs) - set(PER_RUN)
    overrides = {k: v for k, v in vars(cli.build(runner.RunArgs, ns)).items() if k in given}
    report = sweep(config, overrides, say=lambda line: print(line, file=sys.stderr, flush=True))
    print(json.dumps(ev.jsonable(report), indent=1) if ns.json else format_report(report))
    failed = [name for name, s in report["runs"].items() if s.startswith("failed")]
    if failed:
        cli.fail(f"{len(failed)} run(s) failed: {', '.join(failed)} (see above); rerun to retry them")


if __name__ == "__main__":
    main()
