"""Reproduce the paper's Tables 2-4 and Figures 6-9 for both tracks from the shipped results, or retrain them.

    python reproduce.py                                # evaluate both tracks, print Tables 2-4, write figures/
                                                       # (Figs. 6-9 of each track, headline.png of both)
    python reproduce.py --json                         # the same as JSON, both tracks
    python reproduce.py --retrain [--preset paper]     # retrain the 3 seeds x {PASAC, PASAC-Lag} of a track
    python reproduce.py --retrain-missing              # train only the runs whose checkpoint is missing

Two tracks: the project track (``checkpoints/project/<algo>_seed<k>.pt`` against ``results/dp_<cycle>.npz``, default
physics, the README's training choices) and the paper track (``checkpoints/paper/``, ``results/paper/``,
Eq. 29 and Algorithm 1 as printed). Every checkpoint is evaluated on the physics its own args say
(``policies.load``); every table names its track. Retraining is a sweep (``pasac_lag_hev/sweep.py``, training only, resumable:
rerun after an interruption); overwriting a (tracked) checkpoint needs ``--force``. DP is never re-solved here
(``python dp.py [--preset paper] --paper-cycles --force`` does; a missing DP result is solved in memory).

This module is the command line and the orchestration: ``pasac_lag_hev/report.py`` builds Tables 2-4 and draws
Figs. 6-9.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import dp
import evaluation as ev
from pasac_lag_hev import cli, dp_results, policies, sweep, report as tb
from pasac_lag_hev.report import (ALGOS, CHECKPOINT_ROOT, CHECKPOINTS, LABELS, RESULTS, ROOT, SEEDS, TABLE_CYCLES, find_logs, show_path,
                                  write_figures)

FIGURES = ROOT / "figures"
TRACK_NOTES = {
    "project": "Project track: checkpoints/project/<algo>_seed<k>.pt against results/dp_<cycle>.npz, default physics "
               "(Eq. 29 with losses in the direction of power flow), the README's training choices",
    "paper": "Paper track: checkpoints/paper/<algo>_seed<k>.pt against results/paper/dp_<cycle>.npz, Eq. 29 as "
             "printed (HEVParams(loss_on_regen=False)), Algorithm 1 as printed (pasac_lag.py train --preset paper)"}


@dataclass
class ReproduceConfig:
    """Settings of the table and figure reproduction of one track."""

    checkpoints: Path = CHECKPOINTS
    """Folder of the track's policies <algo>_seed<k>.pt and their training logs <algo>_seed<k>_log.csv."""
    results: Path = RESULTS
    """Folder of the track's DP results dp_<cycle>.npz (and, project track, the baselines' baselines_<cycle>.json)."""
    figures: Path | None = FIGURES
    """Where Figs. 6-9 are written; None = no figures."""
    cycles: tuple = TABLE_CYCLES
    """Cycles evaluated: WHVC (Tables 2-3) and the four of Table 4."""
    seeds: tuple = SEEDS
    """Seeds looked for (Sec. 5.2: three)."""
    figure_seed: int = 0
    """Seed shown in Figs. 7-9 (our choice: seed 0; the lowest available seed if it is missing)."""
    smooth_episodes: int = 50
    """Our choice: Fig. 6 curves are a trailing moving average over this many episodes before mean +- std."""
    solve_missing_dp: bool = True
    """Solve DP in memory where results/dp_<cycle>.npz is missing or unreadable (reported, not written)."""
    baselines: bool = True
    """Add the stored ECMS / rule-based rows (not in the paper) to Tables 3 and 4."""
    dpi: int = 100
    """Resolution of the written figures [dots per inch]."""
    force: bool = False
    """Replace a figure file that the new figure would change (else it is kept and listed as skipped)."""
    threads: int = 1
    """torch threads for the policy forward passes (one: the small actor is fastest single-threaded)."""
    track: str = "project"
    """'project' or 'paper': the DP physics, the figure names (``_paper``) and what a checkpoint's meta must say."""


# --- Retraining ---------------------------------------------------------------------------------------------

def retrain_plan(track: str = "project", missing_only: bool = False, force: bool = False,
                 checkpoints: Path = CHECKPOINT_ROOT, runs: Path = sweep.RUNS, parallel: int = 2) -> list[sweep.Job]:
    """The runs of ``--retrain`` (every run of the track) or ``--retrain-missing`` (runs without a checkpoint);
    overwriting an existing (tracked) checkpoint needs ``force``, without it a ValueError names the files."""
    config = retrain_config(track, force, checkpoints, runs, parallel)
    todo, _ = sweep.plan(dataclasses.replace(config, force=not missing_only))  # missing only: the sweep skips the rest
    existing = [j for j in todo if j.export.exists()]
    if existing and not (force or missing_only):
        names = ", ".join(show_path(j.export) for j in existing)
        raise ValueError(f"--retrain would overwrite {len(existing)} tracked checkpoint(s) and their logs ({names}): "
                         "add --force to retrain them, or use --retrain-missing")
    return todo


def retrain_config(track: str, force: bool, checkpoints: Path = CHECKPOINT_ROOT, runs: Path = sweep.RUNS,
                   parallel: int = 2) -> sweep.SweepConfig:
    """The sweep of a track's 3 seeds x 2 algorithms, training only: on Ray (``parallel`` runs at a time) when it
    is installed, else one after another in this process."""
    if parallel < 1:
        raise ValueError(f"--parallel: must be >= 1, got {parallel}")
    return sweep.SweepConfig(preset=track, seeds=SEEDS, algos=ALGOS, checkpoints=checkpoints, runs=runs,
                             num_cpus=parallel, local=importlib.util.find_spec("ray") is None, force=force,
                             evaluate=False)


def train_all(parallel: int = 2, track: str = "project", missing_only: bool = True, force: bool = False,
              checkpoints: Path = CHECKPOINT_ROOT, runs: Path = sweep.RUNS) -> dict:
    """Train ``retrain_plan`` with ``sweep.train_all``: resumable, each export written as its run ends.
    -> {run name: status}; a failed run is a SystemExit naming it once the others are done."""
    config = retrain_config(track, force, checkpoints, runs, parallel)
    jobs = retrain_plan(track, missing_only, force, checkpoints, runs, parallel)
    if not jobs:
        print("nothing to train: every checkpoint of the track exists (--retrain --force retrains them)")
        return {}
    if config.local:
        print(f"Ray is not installed: training {len(jobs)} run(s) one after another here "
              "(pip install -r requirements-ray.txt for --parallel runs at a time)", flush=True)
    status = sweep.train_all(jobs, config, say=lambda line: print(line, flush=True))
    failed = [f"{name} ({s})" for name, s in status.items() if s.startswith("failed")]
    if failed:
        raise SystemExit(f"training failed: {'; '.join(failed)}; the finished runs are kept; rerun to retry")
    return status


# --- The whole reproduction of one track and its printout ---------------------------------------------------

def reproduce(config: ReproduceConfig | None = None, keep_trajectories=("whvc",)) -> dict:
    """Evaluate one track's shipped policies; build Tables 2-4, the means, the Sec. 5.3 check and Figs. 6-9 -> the
    report (``format_report``, ``to_json``), with the 7-run trajectories {(algo, seed, cycle): Trajectory} of
    ``keep_trajectories`` under "trajectories". A paper track without checkpoints: a "note" saying how to train."""
    import torch

    config = config or ReproduceConfig()
    t0 = time.perf_counter()
    torch.set_num_threads(config.threads)
    found, missing = tb.find_checkpoints(config.checkpoints, config.seeds)
    if config.track == "paper" and not found:
        return {"track": "paper", "note": f"{TRACK_NOTES['paper']}: no checkpoints in "
                f"{show_path(config.checkpoints)} yet; train them with `python reproduce.py --retrain --preset paper`"}
    logs, missing_logs = find_logs(config.checkpoints, config.seeds)
    dps, dp_source = dp_results.references(config.cycles, config.results, config.solve_missing_dp, dp_results.params_for(config.track))
    keep = tuple(set(keep_trajectories) | {"whvc"})
    rows, trajs, problems = policies.evaluate_checkpoints(found, dps, config.cycles, keep_trajectories=keep,
                                                    track=config.track)
    extra, missing_baselines = tb.baseline_rows(dps, config.results, config.cycles) if config.baselines else ([], [])
    accepted = {(r["algo"], r["seed"]) for r in rows} if dps else set(logs)  # a refused checkpoint's log is left out
    missing_logs += [f"{show_path(tb.log_path(*key, config.checkpoints))}: its checkpoint was refused; left out"
                     for key in sorted(set(logs) - accepted)]
    logs = {key: log for key, log in logs.items() if key in accepted}
    report = {
        "track": config.track,
        "checkpoints": {"found": [show_path(p) for p in found.values()], "missing": missing, "problems": problems,
                        "policy_meta": {f"{r['algo']}_seed{r['seed']}": r["policy_meta"] for r in rows
                                        if r["cycle"] == config.cycles[0]}},
        "logs": {"found": [show_path(tb.log_path(a, s, config.checkpoints)) for a, s in logs], "missing": missing_logs},
        "dp": {name: {"fuel_kg": float(d.fuel_kg), "soc_final": float(d.soc_final), "solve_s": float(d.solve_s),
                      "source": dp_source[name], "paper_fuel_kg": dp.PAPER_FUEL_KG.get(name)}
               for name, d in dps.items()},
        "dp_missing": {name: s for name, s in dp_source.items() if name not in dps},
        "baselines_missing": missing_baselines,
        "table2": tb.table2(logs, rows, dps.get("whvc"), dp_source.get("whvc", "")),
        **tb.tables34(rows + extra, dps),
        "sec53_check": tb.sec53_check(),
        "rows": rows + extra,
    }
    if config.figures is not None:
        report["figures"], report["figure_seed"], report["figures_skipped"] = write_figures(
            config.figures, logs, rows, trajs, dps, config.figure_seed, config.smooth_episodes, config.dpi,
            suffix="_paper" if config.track == "paper" else "", force=config.force)
    report["wall_s"] = time.perf_counter() - t0
    report["trajectories"] = trajs
    return report


def format_report(report: dict) -> str:
    """One track's tables in the paper's layout, every cell 'ours (paper)', plus the notes of what is missing."""
    track = report.get("track", "project")
    if "note" in report:
        return report["note"]
    ck, lg = report["checkpoints"], report["logs"]
    L = [TRACK_NOTES[track], f"Checkpoints: {len(ck['found'])} of {len(ck['found']) + len(ck['missing'])} found"
         + _missing(ck["missing"])] + [f"  problem: {p}" for p in ck["problems"]]
    for name, meta in ck.get("policy_meta", {}).items():
        if "round" in meta and "final_round" in meta:
            on = (f"best validation score {meta['val_score']:.4f}" if "val_score" in meta else
                  f"best score {meta['score']:.4f} on the nominal WHVC run, i.e. selected in-sample")
            L.append(f"  {name}: the shipped actor is round {meta['round']} of {meta['final_round']} ({on})")
    L.append(f"Training logs: {len(lg['found'])} found{_missing(lg['missing'])}")
    L.append("DP references (every gap is against OUR DP; the paper's numbers stand in parentheses): "
             + "; ".join(f"{n} {d['source']}" for n, d in report["dp"].items()))
    L += [f"  DP missing for {n}: {s}" for n, s in report["dp_missing"].items()]
    L += [f"  baseline missing: {m}" for m in report["baselines_missing"]]
    L += ["", tb.format_table2(report["table2"], track), *tb.format_tables34(report, track), "",
          tb.format_sec53(report["sec53_check"], report["means"]["table3"])]
    if any(r["algo"] in tb.BASELINES for r in report["rows"]):
        L += ["", "* extra rows, not in the paper: stored runs of results/baselines_<cycle>.json, re-corrected to "
                  "our DP."]
    if "figures" in report:
        seeds = ", ".join(f"{LABELS[a]} seed {s}" for a, s in report["figure_seed"].items())
        L.append(f"Figures: {', '.join(report['figures'].values())} (Figs. 7-9 show {seeds or 'no policy'})")
        L += [f"  skipped {s}" for s in report["figures_skipped"]]
    L.append(f"Reproduced in {report['wall_s']:.1f} s")
    return "\n".join(L)


def _missing(paths: list[str]) -> str:
    return f"; MISSING: {', '.join(paths)}" if paths else ""


def to_json(report: dict) -> str:
    """A report (or {track: report}) without trajectories as strict JSON (NaN -> null)."""
    def strip(r):
        return {k: v for k, v in r.items() if k != "trajectories"}

    both = set(report) <= {*policies.TRACKS, "headline"}
    return json.dumps(ev.jsonable({k: strip(v) for k, v in report.items()} if both else strip(report)), indent=1)


def track_folder(checkpoints: Path, track: str, preset: str | None) -> Path:
    """A track's policies: checkpoints/<track>; where that is missing and ``preset`` names the track, the folder
    itself (``--preset project --checkpoints checkpoints/history/whvc_only``)."""
    folder = checkpoints / track
    return checkpoints if preset == track and not folder.is_dir() else folder


@cli.guard
def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--retrain", action="store_true",
                        help="retrain every run (3 seeds x 2 algorithms) of the --preset track; overwriting a "
                             "shipped checkpoint needs --force")
    parser.add_argument("--retrain-missing", action="store_true",
                        help="train only the runs whose checkpoint is missing")
    parser.add_argument("--preset", choices=policies.TRACKS, default=None,
                        help="the track: 'paper' (Eq. 29 and Algorithm 1 as printed) or 'project'; --retrain "
                             "defaults to project, the tables to both")
    parser.add_argument("--force", action="store_true", help="let --retrain overwrite the shipped checkpoints, and the "
                        "tables replace a figure in --figures that they would change")
    parser.add_argument("--parallel", type=int, default=2, help="with --retrain: runs at a time on a local Ray (>= 1; "
                        "without Ray the runs train one after another)")
    parser.add_argument("--json", action="store_true", help="print the tables of both tracks as JSON")
    parser.add_argument("--figures", type=Path, default=FIGURES, metavar="DIR", help="where Figs. 6-9 go")
    parser.add_argument("--no-figures", action="store_true", help="do not write figures")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINT_ROOT, metavar="DIR",
                        help="folder of the tracks' folders DIR/project and DIR/paper, each of <algo>_seed<k>.pt and "
                             "<algo>_seed<k>_log.csv; with --preset, DIR itself when it has no such folder")
    parser.add_argument("--results", type=Path, default=RESULTS, metavar="DIR",
                        help="folder of dp_<cycle>.npz and baselines_<cycle>.json (the paper track's: DIR/paper)")
    parser.add_argument("--figure-seed", type=int, default=0, help="seed shown in Figs. 7-9")
    parser.add_argument("--cycles", nargs="+", default=list(TABLE_CYCLES), choices=TABLE_CYCLES,
                        help="cycles to evaluate (whvc is needed for Tables 2-3 and Figs. 7-9)")
    ns = parser.parse_args(argv)
    if ns.parallel < 1:
        parser.error(f"--parallel: must be >= 1, got {ns.parallel}")
    if ns.retrain or ns.retrain_missing:
        if ns.retrain and ns.retrain_missing:
            parser.error("--retrain and --retrain-missing: choose one")
        train_all(ns.parallel, track=ns.preset or "project", missing_only=ns.retrain_missing, force=ns.force,
                  checkpoints=ns.checkpoints, runs=sweep.RUNS)
        return
    for flag, path in (("--checkpoints", ns.checkpoints), ("--results", ns.results)):
        if path.exists() and not path.is_dir():
            parser.error(f"{flag} {path}: not a folder")
    if not ns.checkpoints.is_dir():
        parser.error(f"--checkpoints {ns.checkpoints}: no such folder")
    if ns.no_figures and "--figures" in (argv if argv is not None else sys.argv[1:]):
        parser.error("--no-figures and --figures: choose one")
    if ns.figure_seed < 0:
        parser.error(f"--figure-seed: must be >= 0, got {ns.figure_seed}")
    figures = None if ns.no_figures else ns.figures
    if figures is not None and figures.exists() and not figures.is_dir():  # checked before any evaluation
        parser.error(f"--figures {figures}: exists and is not a folder")
    import matplotlib

    matplotlib.use("Agg")
    reports = {}
    for track in (ns.preset,) if ns.preset else policies.TRACKS:
        sub = "paper" if track == "paper" else ""
        reports[track] = reproduce(ReproduceConfig(
            checkpoints=track_folder(ns.checkpoints, track, ns.preset), results=ns.results / sub, figures=figures,
            figure_seed=ns.figure_seed, cycles=tuple(ns.cycles), baselines=track == "project", track=track,
            force=ns.force))
    text = [format_report(r) for r in reports.values()]
    h = tb.headline(reports) if set(reports) == set(policies.TRACKS) else {}
    if h:  # the README's headline: both tracks beside the paper, its two tables and its figure
        skipped = []
        path = figures and tb.save_figure(tb.plot_headline(h), figures / "headline.png", 100, ns.force, skipped)
        reports["headline"] = {"tables": h, "figure": path, "figures_skipped": skipped}
        text.append("\n".join(["Both tracks beside the paper (the README's tables; cells: gap to DP (psi), '!' not "
                               "a valid SOC correction; * not in the paper)", tb.format_headline(h)]
                              + [f"Figure: {path}"] * bool(path) + [f"Figure skipped: {s}" for s in skipped]))
    print(to_json(reports) if ns.json else "\n\n".join(text))


if __name__ == "__main__":
    main()
