"""Figures 6-9 of the paper (Sec. 5.2-5.3) from the training logs, the evaluated trajectories and DP.

Paper map
---------
Sec. 5.2, Fig. 6    reward and cost over episodes, mean +- std of 3 seeds  -> ``plot_fig6`` (from the logs)
Sec. 3.3, Eq. (26)  lambda beside the cost critic's mean, per round       -> ``multiplier_trace``, ``plot_multiplier``
Sec. 5.3, Fig. 7    SOC trajectories, DP vs PASAC vs PASAC-Lag, WHVC        -> ``plot_fig7``
Sec. 5.3, Fig. 8    least-squares line of fuel against Delta SOC           -> ``plot_fig8``
Sec. 5.3, Fig. 9    engine torque, motor torque, gear, clutch, RL vs DP     -> ``plot_fig9``

Symbols (paper -> code, unit): lambda -> log column ``lam`` [-]; SOC -> soc [-]; T_e,d -> t_e [Nm];
T_m -> t_m [Nm]; Delta SOC -> dsoc [-]; Fuel_o, Fuel_e -> fuel_o, fuel_e [kg].
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import cli
import cycles as cycles_mod
import evaluation as ev
import hev_model as hm
from tables import ALGOS, LABELS, seeds_text, show_path

COLORS = {"dp": "black", "pasac-lag": "tab:blue", "pasac": "tab:orange"}


def multiplier_trace(log: dict, lam_lr: float, cost_limit: float = 0.0) -> dict[str, np.ndarray]:
    """Per round of a PASAC-Lag log: its last episode, lambda, and the round's mean Q_phi at the buffer's actions a_i
    and at the policy's actions a~_i (Alg. 1, l.14's two readings; NaN where not logged). A log written before Q_phi
    was logged still gives the reading its multiplier stepped on: Eq. (26) summed over the round's n steps, lambda
    positive throughout, is mean Q_phi = eps + (lam_end - lam_start) / (eta n) (NaN where lambda touched 0)."""
    last = np.flatnonzero(np.diff(log["env_steps"], append=np.inf) != 0)  # each round's last row
    lam, n = log["lam"][last], np.diff(log["updates"][last], prepend=0.0)
    lam_start = np.concatenate([[np.nan], lam[:-1]])  # the first round starts from lam_init: not in the log
    stepped = cost_limit + (lam - lam_start) / (lam_lr * np.where(n > 0, n, np.nan))
    stepped[(lam <= 0) | (lam_start <= 0)] = np.nan
    return {"episode": log["episode"][last], "lam": lam, "qc_buffer": log["qc_buffer"][last],
            "qc_policy": log["qc_policy"][last], "qc_stepped": stepped}


def plot_multiplier(traces: dict, buffer_rounds: float | None = None):
    """lambda and the cost critic's mean Q_phi per round, one line per run; ``traces``: {label: multiplier_trace}.
    Q_phi is drawn at the buffer's actions as logged, else as read from the multiplier's step (dashed), and at the
    policy's actions (dotted) where logged. ``buffer_rounds``: the episode where D is full and starts forgetting."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.6))
    for (label, t), color in zip(traces.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4):
        axes[0].plot(t["episode"], t["lam"], color=color, lw=1.2, label=label)
        logged = np.isfinite(t["qc_buffer"]).any()
        axes[1].plot(t["episode"], t["qc_buffer"] if logged else t["qc_stepped"], color=color, lw=1.0,
                     ls="-" if logged else "--", label=f"{label}: a_i" + ("" if logged else " (from lambda's step)"))
        if np.isfinite(t["qc_policy"]).any():
            axes[1].plot(t["episode"], t["qc_policy"], color=color, lw=0.8, ls=":", label=f"{label}: a~_i")
    axes[0].set(xlabel="episode", ylabel="lambda", title="multiplier (Eq. 26)")
    axes[1].axhline(0.0, color="grey", lw=0.6)
    axes[1].set(xlabel="episode", ylabel="mean Q_phi", title="cost critic on the minibatch, mean per round")
    for ax in axes:
        if buffer_rounds is not None:
            ax.axvline(buffer_rounds, color="grey", lw=0.6, ls="--")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of x[max(0, i - window + 1) : i + 1] for every i (the first points average what exists)."""
    if window < 1:
        raise ValueError(f"window: must be >= 1, got {window}")
    c, i = np.concatenate([[0.0], np.cumsum(np.asarray(x, dtype=float))]), np.arange(1, len(x) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def seed_band(logs: dict, algo: str, column: str, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Fig. 6 curve of one algorithm: (episode, mean, std) over seeds of the smoothed log column, on the
    episodes every seed has, and the seeds used. std is the population std (0 for one seed)."""
    seeds = sorted(s for (a, s) in logs if a == algo)
    if not seeds:
        return np.zeros(0), np.zeros(0), np.zeros(0), []
    n = min(len(logs[algo, s][column]) for s in seeds)
    curves = np.stack([trailing_mean(logs[algo, s][column][:n], window) for s in seeds])
    return logs[algo, seeds[0]]["episode"][:n], curves.mean(axis=0), curves.std(axis=0), seeds


def selected_episodes(logs: dict, rows: list[dict]) -> dict:
    """{(algo, seed): last episode of the round whose actor was shipped} (``pasac_lag.Args.select_best``)."""
    out = {}
    for r in rows:
        key, rnd = (r["algo"], r["seed"]), r.get("policy_meta", {}).get("round")
        if key in logs and rnd is not None:
            per_round = int(np.sum(logs[key]["env_steps"] == logs[key]["env_steps"][0]))  # episodes per round
            out[key] = int(rnd) * per_round
    return out


def plot_fig6(logs: dict, window: int = 50, selected: dict | None = None):
    """Fig. 6: reward (PASAC's without its penalty: the log's ``return``) and cost over episodes, mean +- std
    over seeds, plus the Lagrange multiplier lambda of PASAC-Lag. ``selected`` {(algo, seed): episode} marks
    where the shipped actor was taken (triangles on the reward panel). Returns the matplotlib Figure."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for column, ax, title in (("return", axes[0], "reward per episode (penalty excluded)"),
                              ("cost", axes[1], "cost per episode (Eq. 37 sum)")):
        for algo in ALGOS:
            ep, mean, std, seeds = seed_band(logs, algo, column, window)
            if not seeds:
                continue
            ax.plot(ep, mean, color=COLORS[algo], lw=1.2, label=f"{LABELS[algo]} (seeds {seeds_text(seeds)})")
            low = np.maximum(mean - std, 0.0) if column == "cost" else mean - std  # a cost is never negative
            ax.fill_between(ep, low, mean + std, color=COLORS[algo], alpha=0.25, lw=0)
        ax.set(xlabel="episode", title=title)
        ax.legend(fontsize=8)
    for (algo, seed), episode in sorted((selected or {}).items()):
        axes[0].plot([episode], [0.0], "^", color=COLORS[algo], ms=7, clip_on=False,
                     transform=axes[0].get_xaxis_transform())  # at the bottom edge of the axes
    axes[1].set_yscale("symlog", linthresh=10.0)
    axes[1].set_ylim(bottom=0.0)
    for (algo, seed), log in sorted(logs.items()):
        if algo == "pasac-lag":
            axes[2].plot(log["episode"], log["lam"], lw=1.2, label=f"seed {seed}")
    axes[2].set(xlabel="episode", ylabel="lambda", title="PASAC-Lag multiplier (Eq. 26)")
    if axes[2].lines:
        axes[2].legend(fontsize=8)
    fig.suptitle(f"Fig. 6: training on WHVC, {window}-episode moving average, mean +- std over seeds"
                 + ("; triangles: round of the shipped actor" if selected else ""), fontsize=10)
    fig.tight_layout()
    return fig


def figure_seeds(trajs: dict, seed: int = 0, cycle: str = "whvc") -> dict:
    """The seed shown per algorithm: ``seed`` if its trajectory exists, else the lowest available one."""
    have = {algo: sorted(s for (a, s, c) in trajs if a == algo and c == cycle) for algo in ALGOS}
    return {algo: seed if seed in seeds else seeds[0] for algo, seeds in have.items() if seeds}


def plot_fig7(trajs: dict, dp_result, seeds: dict, cycle: str = "whvc"):
    """Fig. 7: SOC over time of DP and the nominal runs (SOC_0 = 0.6) of PASAC and PASAC-Lag."""
    p = hm.HEVParams()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    t = np.arange(len(dp_result.soc)) * cycles_mod.load(cycle).dt  # [s]
    ax.plot(t, dp_result.soc, color=COLORS["dp"], lw=1.5, label="DP")
    for algo, seed in seeds.items():
        traj = trajs[algo, seed, cycle]
        ax.plot(np.arange(traj.soc.shape[1]) * traj.dt, traj.soc[0], color=COLORS[algo], lw=1.2,
                label=f"{LABELS[algo]} seed {seed}")
    for bound in (p.soc_min, p.soc_max):
        ax.axhline(bound, color="grey", ls=":", lw=1)
    ax.set(xlabel="time [s]", ylabel="SOC [-]", title=f"Fig. 7: SOC trajectories on {cycle.upper()} (SOC_0 = 0.6)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_fig8(rows: list[dict], seeds: dict, cycle: str = "whvc"):
    """Fig. 8: the seven (Delta SOC, fuel) points of each algorithm, their least-squares line, and the move of
    the nominal run along the slope to DP's final SOC (SOC_o -> SOC_e)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for algo, seed in seeds.items():
        r = next(r for r in rows if r["cycle"] == cycle and r["algo"] == algo and r["seed"] == seed)
        soc0, dsoc = np.asarray(r["fit_soc0"]), np.asarray(r["fit_dsoc"])
        corr = ev.soc_correction(soc0, soc0 + dsoc, r["fit_fuel_kg"], r["soc_e"], nominal=0)
        x = np.linspace(dsoc.min() - 0.02, dsoc.max() + 0.02, 2)
        c = COLORS[algo]
        ax.plot(dsoc, r["fit_fuel_kg"], "o", color=c, ms=5)
        ax.plot(x, corr.line(x), "-", color=c, lw=1,
                label=f"{LABELS[algo]} seed {seed}: k_eq = {corr.k_eq:.3f} kg/SOC, R^2 = {corr.r2:.3f}")
        x_e = corr.soc_e - soc0[0]  # Delta SOC of a run from SOC_0 that ends at SOC_e
        ax.annotate("", xy=(x_e, corr.fuel_e), xytext=(dsoc[0], corr.fuel_o),
                    arrowprops=dict(arrowstyle="->", color=c))
        ax.plot([x_e], [corr.fuel_e], "*", color=c, ms=11)
    ax.set(xlabel="Delta SOC = SOC_final - SOC_initial [-]", ylabel="fuel [kg]",
           title="Fig. 8: least-squares line of fuel vs Delta SOC (star: Fuel_e at DP's final SOC)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_fig9(traj, dp_result, label: str):
    """Fig. 9: (a) engine torque T_e,d, (b) motor torque T_m, (c) gear, (d) clutch; RL nominal run vs DP."""
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    t = np.arange(len(dp_result.gear)) * traj.dt  # [s]
    panels = (("t_e", "(a) engine torque T_e,d [Nm]", False), ("t_m", "(b) motor torque T_m [Nm]", False),
              ("gear", "(c) gear [-]", True), ("clutch", "(d) clutch (0 open, 1 engaged)", True))
    for ax, (key, title, step) in zip(axes, panels):
        draw = ax.step if step else ax.plot
        kw = {"where": "post"} if step else {}
        draw(t, getattr(dp_result, key), color=COLORS["dp"], lw=1.0, label="DP", **kw)
        rl = traj.steps[key][0]  # the nominal run
        draw(np.arange(len(rl)) * traj.dt, rl, color="tab:red", lw=0.9, alpha=0.8, label=label, **kw)
        ax.set_ylabel(title, fontsize=8)
    axes[2].set_yticks(range(1, 7))
    axes[3].set_yticks([0, 1])
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Fig. 9: power split and hybrid action, DP vs {label} on WHVC", fontsize=10)
    fig.tight_layout()
    return fig


def write_figures(out_dir: Path, logs: dict, rows: list[dict], trajs: dict, dps: dict, seed: int = 0,
                  window: int = 50, dpi: int = 100, suffix: str = "") -> tuple[dict, dict, list[str]]:
    """Write Figs. 6-9 as PNG into out_dir (file names end in ``suffix``: '_paper' for the paper track)
    -> ({figure: path}, {algo: seed shown}, [figures skipped, why])."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written, skipped = {}, []
    seeds = figure_seeds(trajs, seed)

    def save(name, fig):
        path = out_dir / f"{name}{suffix}.png"
        cli.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
        plt.close(fig)
        written[name.split("_")[0]] = show_path(path)

    if logs:
        save("fig6_training", plot_fig6(logs, window, selected_episodes(logs, rows)))
    else:
        skipped.append("fig6: no training log in the checkpoints folder")
    if "whvc" in dps:
        save("fig7_soc_whvc", plot_fig7(trajs, dps["whvc"], seeds))
    else:
        skipped.append("fig7: no DP result for whvc")
    if seeds:
        save("fig8_soc_correction", plot_fig8(rows, seeds))
        algo = "pasac-lag" if "pasac-lag" in seeds else "pasac"
        if "whvc" in dps:
            save("fig9_actions_whvc", plot_fig9(trajs[algo, seeds[algo], "whvc"], dps["whvc"],
                                                f"{LABELS[algo]} seed {seeds[algo]}"))
    else:
        skipped.append("fig8, fig9: no policy evaluated on whvc")
    return written, seeds, skipped


if __name__ == "__main__":  # a library module: no command of its own
    print(__doc__.split("\n\n")[0] + "\nA library module, no command: docs/commands.md lists the commands.")
