"""DP's result files, the two tracks' folders, the DP of a cycle (loaded and checked, or solved), ``replay`` and the
command line of ``dp.py`` (``python dp.py --cycle whvc``, ``pasac-lag-dp``).

Tracks (``params_for``, ``results_dir``): ``project`` solves ``HEVParams()`` (losses in the direction of power
flow) into results/; ``paper`` solves Eq. (29) as printed (``loss_on_regen=False``) into results/paper/."""
from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

import pasac_lag_hev
from pasac_lag_hev import cli, dp, files
from pasac_lag_hev import cycles as cycles_mod, hev_env as he, hev_model as hm

#: Where each track's DP results live: this project's physics, and Eq. (29) as printed.
RESULTS = {"project": pasac_lag_hev.ROOT / "results",
           "paper": pasac_lag_hev.ROOT / "results" / "paper"}

def results_dir(track: str) -> Path:
    """Folder of a track's DP results (dp_<cycle>.npz, dp_summary.json): results/ or results/paper/."""
    if track not in RESULTS:
        raise ValueError(f"track must be one of {sorted(RESULTS)}, got {track!r}")
    return RESULTS[track]


def params_for(track: str) -> hm.HEVParams:
    """The physics of a track: 'project' = ``HEVParams()``, 'paper' = Eq. (29) as printed (loss_on_regen=False)."""
    results_dir(track)  # checks the name
    return hm.HEVParams(loss_on_regen=track == "project")

_ARRAYS = ("soc", "gear", "clutch", "shift", "t_e", "t_m", "t_b", "fuel_rate", "omega_e", "v")
_META = ("fuel_kg", "soc_final", "value_kg", "solve_s", "n_soc", "te_step", "cycle", "args", "loss_on_regen", "holes",
         "cycle_digest")


def save(result: dp.DPResult, path: str | Path, exclusive: bool = False) -> None:
    """Write a .npz of plain arrays plus a small JSON meta (atomic: a failed write leaves no file; ``exclusive``:
    never over a file that exists when the write ends)."""
    meta = np.array(json.dumps({k: getattr(result, k) for k in _META}, allow_nan=False))
    files.atomic_write(Path(path), lambda tmp: np.savez_compressed(tmp, meta=meta, **{k: getattr(result, k)
                                                                               for k in _ARRAYS}), exclusive)

def load(path: str | Path) -> dp.DPResult:
    """Read ``save``'s file; FileNotFoundError if missing, ValueError naming the file if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such DP result file")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _ARRAYS + ("meta",) if k not in z.files]
            if missing:
                raise ValueError(f"missing arrays {missing}")
            meta = json.loads(str(z["meta"]))
            return dp.DPResult(**{k: z[k] for k in _ARRAYS}, **{k: meta[k] for k in _META if k != "cycle_digest"},
                       cycle_digest=meta.get("cycle_digest", ""))
    except Exception as exc:  # a truncated zip, bad JSON, a missing key: all "not a DP result"
        raise ValueError(f"{path}: not a DP result ({type(exc).__name__}: {exc})") from None

def dp_path(cycle_name: str, results_dir: str | Path = RESULTS["project"]) -> Path:
    """Where DP's result for a cycle lives: ``results/dp_<cycle>.npz`` (the cycle's canonical name: any case)."""
    return Path(results_dir) / f"dp_{cycles_mod.load(cycle_name).name}.npz"


def load_dp(cycle_name: str, results_dir: str | Path = RESULTS["project"]):
    """Load DP's result for ``cycle_name``. A missing file is a FileNotFoundError, an unreadable one a
    ValueError; both say how to make it."""
    path = dp_path(cycle_name, results_dir)
    solve = f"python dp.py --cycle {cycle_name}{' --preset paper' * (path.parent.name == 'paper')} --save {path}"
    if not path.is_file():
        raise FileNotFoundError(f"DP result {path} not found: solve it first with `{solve}` (the gap to DP needs "
                                "DP's fuel and final SOC)")
    try:
        res = load(path)
    except (ValueError, TypeError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:  # corrupt or old
        raise ValueError(f"DP result {path} cannot be read ({type(exc).__name__}: {exc}); re-solve it with "
                         f"`{solve}`") from None
    check_dp(res, cycle_name, f"DP result {path}", solve)
    return res


def check_dp(res, cycle_name: str, what: str, solve: str = "") -> None:
    """Refuse a DP reference that is not of ``cycle_name`` (another cycle's result under its name, or a trace edited
    since the solve: the recorded ``cycle_digest``) or whose fuel and final SOC are no optimum's (not finite, fuel
    not positive), in one line naming both sides."""
    cycle, hint = cycles_mod.load(cycle_name), f"; re-solve it with `{solve}`" if solve else ""
    if str(res.cycle) != cycle.name:
        raise ValueError(f"{what}: solved on cycle {res.cycle!r}, not {cycle.name!r}{hint}")
    if getattr(res, "cycle_digest", "") and res.cycle_digest != cycle.digest:
        raise ValueError(f"{what}: solved on a {cycle.name} trace with digest {res.cycle_digest}, the cycle now has "
                         f"{cycle.digest} (its file changed since){hint}")
    if not (math.isfinite(res.fuel_kg) and res.fuel_kg > 0 and math.isfinite(res.soc_final) and
            0 <= res.soc_final <= 1):
        raise ValueError(f"{what}: fuel {res.fuel_kg!r} kg and final SOC {res.soc_final!r} are no DP optimum{hint}")
    # the reference of Sec. 5.3: the whole cycle from SOC_0 0.6 under the paper's final-SOC bound, its total fuel
    # its own trajectory's (a coarser grid is allowed and named by ``references``)
    want = dp.DPArgs(cycle=cycle.name)
    for key in ("soc0", "soc_final_min", "charge_sustaining"):
        value = dict(res.args).get(key, getattr(want, key))
        if value != getattr(want, key):
            raise ValueError(f"{what}: solved with {key}={value!r}, the reference needs {getattr(want, key)!r}{hint}")
    if len(res.gear) != cycle.n_steps:
        raise ValueError(f"{what}: solved on {len(res.gear)} of the cycle's {cycle.n_steps} steps (a prefix){hint}")
    if not math.isclose(float(np.sum(res.fuel_rate)) * cycle.dt, res.fuel_kg, rel_tol=1e-9):
        raise ValueError(f"{what}: fuel_kg {res.fuel_kg!r} differs from its trajectory's "
                         f"{float(np.sum(res.fuel_rate)) * cycle.dt!r} kg (edited){hint}")

def references(cycle_names, results: str | Path | None = None, solve_missing: bool = True,
               params: hm.HEVParams | None = None) -> tuple[dict, dict]:
    """DP's result per cycle on the physics ``params`` -> ({cycle: dp.DPResult}, {cycle: where it came from}). A
    missing or unreadable dp_<cycle>.npz, or one on other physics, is solved in memory (not written) when
    ``solve_missing``, else left out with its reason. ``results``: default the physics' track folder (``results_dir``).
    The one way to get the DP of a cycle: tables, figures, scores and studies all take it from here."""
    params = params or hm.HEVParams()
    results = results or results_dir("project" if params.loss_on_regen else "paper")
    out, source = {}, {}
    for name in cycle_names:
        path = dp_path(name, results)
        try:
            out[name] = load_dp(name, results)
            grid = (out[name].n_soc, out[name].te_step)
            default = (dp.DPArgs().n_soc, dp.DPArgs().te_step)
            source[name] = files.show_path(path) + ("" if grid == default else
                                                   f" (grid n_soc {grid[0]}, te_step {grid[1]:g}; default {default[0]}, "
                                                   f"{default[1]:g})")
            if out[name].loss_on_regen != params.loss_on_regen:
                raise ValueError(f"{files.show_path(path)} solved with loss_on_regen={out.pop(name).loss_on_regen}")
        except (FileNotFoundError, ValueError) as exc:
            if not solve_missing:
                source[name] = f"missing ({exc})"
                continue
            out[name] = dp.solve(dp.DPArgs(cycle=name), params)
            why = "missing" if isinstance(exc, FileNotFoundError) else f"unreadable ({exc})"
            source[name] = f"solved now, {files.show_path(path)} {why}"
    return out, source


def replay(result: dp.DPResult, params: hm.HEVParams | None = None) -> dict:
    """Drive ``result``'s actions through ``hev_env.HEVEnv`` from (soc0, start 0).
    Returns {"fuel_kg", "soc_final", "violations" (steps with cost > 0), "violations_omega", "violations_tm",
    "violations_soc", "max_soc_error" (|env SOC - DP SOC|)}."""
    p = params or hm.HEVParams()
    if p.loss_on_regen != result.loss_on_regen:
        raise ValueError(f"replay: params.loss_on_regen={p.loss_on_regen} but the result was solved with "
                         f"{result.loss_on_regen}")
    env = he.HEVEnv(he.EnvConfig(cycle=result.args.get("cycle", result.cycle), random_reset=False), p)
    _, info = env.reset(options={"soc0": result.args["soc0"], "start": 0})
    env_gear0 = int(hm.initial_gear(p, np.asarray(cycles_mod.Cursor(env.cycle).v[0])))  # what HEVEnv.reset puts
    if env_gear0 != result.args["gear0"]:
        raise ValueError(f"replay: the env starts in gear index {env_gear0}, the DP solved from gear index "
                         f"{result.args['gear0']}")
    fuel, soc, counts = 0.0, [info["soc"]], dict.fromkeys(("violations", "omega", "tm", "soc"), 0)
    for k in range(len(result.gear)):
        omega_e = hm.engine_speed(p, result.v[k], result.gear[k] - 1, result.clutch[k])
        t_e_frac = result.t_e[k] / hm.max_driving_torque(p, omega_e)
        _, _, cost, _, _, info = env.step(hm.encode_action(p, result.shift[k], result.clutch[k], t_e_frac))
        fuel += info["fuel_rate"] * env.cycle.dt
        counts["violations"] += int(cost > 0)
        for name in ("omega", "tm", "soc"):
            counts[name] += int(info[f"cost_{name}"] > 0)
        soc.append(info["soc"])
    return {"fuel_kg": float(fuel), "soc_final": float(soc[-1]), "violations": counts.pop("violations"),
            **{f"violations_{k}": v for k, v in counts.items()},
            "max_soc_error": float(np.max(np.abs(np.array(soc) - result.soc)))}


def summary(result: dp.DPResult) -> dict:
    """The CLI's JSON line for one result."""
    return {"cycle": result.cycle, "fuel_kg": round(result.fuel_kg, 6), "soc_initial": result.args["soc0"],
            "soc_final": round(result.soc_final, 6), "solve_s": round(result.solve_s, 3), "n_soc": result.n_soc,
            "te_step_nm": result.te_step, "loss_on_regen": result.loss_on_regen}


def solve_paper_cycles(out_dir: str | Path, args: dp.DPArgs | None = None, track: str = "project",
                       names=cycles_mod.PAPER_CYCLES) -> dict:
    """Solve the paper cycles ``names`` with both Eq. (29) readings; write dp_<cycle>.npz of ``track``'s physics
    (``params_for``) and dp_summary.json (both readings) into out_dir, only after every solve succeeded, each
    file atomically. Returns the summary dict."""
    out_dir, base, results, rows = Path(out_dir), args or dp.DPArgs(), {}, {}
    for name in names:
        paper = dp.PAPER_FUEL_KG.get(name)
        rows[name] = {"paper_fuel_kg": paper}
        for key, reading in (("loss_on_regen", "project"), ("paper_eq29", "paper")):
            res = dp.solve(dp.DPArgs(**{**asdict(base), "cycle": name}), params_for(reading))
            check = replay(res, params_for(reading))
            rows[name][key] = {**summary(res), "value_kg": round(res.value_kg, 6), "holes": res.holes,
                               "diff_vs_paper_pct": paper and round(100.0 * (res.fuel_kg / paper - 1.0), 2),
                               "replay_fuel_kg": round(check["fuel_kg"], 6), "replay_violations": check["violations"]}
            results.update({res.cycle: res} if reading == track else {})
    out = {"track": track, "args": {k: v for k, v in asdict(base).items() if k != "cycle"}, "cycles": rows,
           "note": "loss_on_regen: hev_model default (losses in the direction of power flow); paper_eq29: "
                   f"HEVParams(loss_on_regen=False), Eq. (29) as printed. npz files hold the {track} track."}
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, res in results.items():
        save(res, out_dir / f"dp_{name}.npz")
    files.atomic_write(out_dir / "dp_summary.json", lambda tmp: Path(tmp).write_text(json.dumps(out, indent=2) + "\n"))
    return out


# --- Command line -------------------------------------------------------------------------------------------

def _writable(path: Path, force: bool, what: str) -> None:
    """Refuse a target that is a folder, whose folder is missing or read-only, or that exists without --force."""
    for bad, why in ((path.is_dir(), " is a folder, not a file"), (not path.parent.is_dir(), ": no folder "
                     f"{path.parent}"), (not os.access(path.parent, os.W_OK), f": folder {path.parent} is not "
                     "writable"), (path.exists() and not force, " exists; pass --force to overwrite it")):
        if bad:
            raise ValueError(f"{what} {path}{why}")


def parser() -> cli.Parser:
    p = cli.Parser(prog="dp.py", description="Dynamic-programming optimum of the HEV energy management problem "
                                             "(paper Sec. 5.1). User errors exit 2 with one line.")
    cli.add_fields(p, dp.DPArgs)
    p.add_argument("--preset", choices=sorted(RESULTS), default="project",
                   help="the track: 'project' = HEVParams() (losses in the direction of power flow), 'paper' = Eq. "
                        "(29) as printed (HEVParams(loss_on_regen=False)) on the paper's grid, the defaults above; "
                        "results in results/ or results/paper/ (default: project)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--save", type=Path, default=None, metavar="PATH.npz",
                   help="write the trajectory to this .npz (checked before the solve)")
    p.add_argument("--paper-cycles", type=Path, nargs="?", const=True, default=None, metavar="DIR",
                   help="solve the five paper cycles (both Eq. 29 readings) and write dp_<cycle>.npz of the "
                        "preset's physics and dp_summary.json into DIR (default: the preset's results folder)")
    p.add_argument("--force", action="store_true", help="overwrite existing --save / --paper-cycles files")
    return p


@cli.guard
def main(argv: list[str] | None = None) -> None:
    ns = parser().parse_args(argv)
    args = cli.build(dp.DPArgs, ns)
    track = ns.preset
    params = params_for(track)
    dp.check_args(args, params)
    if ns.paper_cycles is not None:
        out_dir = results_dir(track) if ns.paper_cycles is True else ns.paper_cycles
        if out_dir.exists() and not out_dir.is_dir():
            raise ValueError(f"--paper-cycles {out_dir} is a file, not a folder")
        for name in [f"dp_{c}.npz" for c in cycles_mod.PAPER_CYCLES] + ["dp_summary.json"] if out_dir.is_dir() else ():
            _writable(out_dir / name, ns.force, "--paper-cycles")
        print(json.dumps(solve_paper_cycles(out_dir, args, track), indent=2))
        return
    cycles_mod.load(args.cycle)  # an unknown cycle or a bad file fails here, before any work
    if ns.save is not None and (_writable(ns.save, ns.force, "--save") or ns.save.suffix != ".npz"):
        raise ValueError(f"--save {ns.save}: the file name must end in .npz")
    res = dp.solve(args, params)
    if ns.save is not None:
        save(res, ns.save, exclusive=not ns.force)  # a file another process saved during the solve is kept
    print(json.dumps(summary(res)) if ns.json else "\n".join(f"{k:>14}: {v}" for k, v in summary(res).items()))


if __name__ == "__main__":
    main()
