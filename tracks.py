"""What a PASAC / PASAC-Lag run learns, and the two tracks (docs/paper_track.md, "The two tracks").

``Args`` holds every setting of Algorithm 1 (``pasac_lag.py``): the paper's value where Sec. 5.1 gives one, else our
choice, each named in its docstring and in docs/decisions.md. ``PRESETS`` makes the two tracks: "paper" is Alg. 1,
Eq. 36 / Eq. 40 and Eq. 29 as printed, "project" our defaults; ``args_for`` builds a track's settings."""
from __future__ import annotations

from dataclasses import dataclass

import cycles
import hev_model as hm

ALGOS = ("pasac", "pasac-lag")
#: The paper track: Alg. 1, Eq. 36 / Eq. 40 and Eq. 29 as printed; where the paper is silent, the SAC convention.
PRESETS = {
    "project": {},
    "paper": {
        "soc_value": 0.0,  # Eq. (36) (PASAC: Eq. 40 with decision 16's indicators): no SOC price
        "lam_on_policy": False,  # Alg. 1, l.14: Q_phi at the buffer's actions a_i
        "learning_starts": 0,  # Alg. 1, l.4: a_t ~ pi_theta from the first step
        "total_episodes": 3000,  # Sec. 5.1
        "num_envs": 20,  # our choice: 20 divides 3000 (150 rounds)
        "select_best": False,  # the last policy, no selection
        "loss_on_regen": False,  # Eq. (29) as printed
        "gamma": 0.99,  # silent: the SAC convention
        "updates_per_transition": 1.0,  # Alg. 1, l.8-14: one gradient step per transition
        "mix": (),  # Sec. 5.1: the training cycle only
        "validation": (),  # logged only (select_best False): the training cycle's episodes
    },
}


#: Our choice: the networks' fixed physical observation scaling (obs - OBS_OFFSET) / OBS_SCALE of Eq. (34)'s
#: [v m/s, a m/s^2, T_w Nm, SOC, i_g, clutch]: each entry's usual range maps to about [-1, 1].
OBS_OFFSET = (0.0, 0.0, 0.0, 0.6, 2.0, 0.5)
OBS_SCALE = (15.0, 1.0, 2000.0, 0.2, 3.0, 1.0)


@dataclass
class Args:
    """What a run learns: Sec. 5.1 where the paper gives it, else our choice (decision k: the k-th of
    docs/decisions.md). How a run computes and keeps its files is ``runner.RunArgs``, which extends this."""

    preset: str = "project"
    """Which track: 'project' (our defaults) or 'paper' (Alg. 1 as printed, ``PRESETS``)."""
    algo: str = "pasac-lag"
    """'pasac-lag' (Alg. 1) or 'pasac' (the penalty baseline, Eqs. 40-43)."""
    cycle: str = "whvc"
    """Training cycle (Sec. 5.1: WHVC urban)."""
    seed: int = 0
    """Seed of torch, the replay sampler and the environments (Sec. 5.2: seeds 0, 1, 2)."""
    total_episodes: int = 1024
    """Training episodes of one cycle each (Sec. 5.1: 3000; ours 1024, decision 22)."""
    num_envs: int = 16
    """Environments in lockstep (our choice, by measurement: benchmarks/bench_train.py)."""
    updates_per_transition: float = 1.0
    """Gradient steps per transition (Alg. 1: 1, and ours: decision 23c; runs trained before it took 1/8)."""
    batch_size: int = 256
    """Minibatch size B (SAC's), drawn uniformly with replacement from D, also while D holds fewer than B."""
    hidden: int = 0
    """Hidden units of both layers; 0 = the paper's size (Sec. 5.1: 64 for PASAC-Lag, 128 for PASAC)."""
    lr: float = 3e-4
    """Adam learning rate of actor and critics (Sec. 5.1)."""
    loss_on_regen: bool = True
    """Driveline losses in the direction of power flow (decision 3); False = Eq. (29) as printed."""
    select_best: bool = True
    """Export the actor of the round with the best validation score (ours, decision 23); False = the last round's."""
    gamma: float = 0.5
    """Discount factor (the paper gives none; ours, decision 17: the SOC price already carries the future)."""
    tau: float = 0.005
    """Soft target update rate (SAC's)."""
    alpha_init: float = 0.1
    """Initial entropy temperature (decision 18)."""
    autotune_alpha: bool = True
    """Tune alpha towards ``target_entropy`` (decision 18; the paper leaves the temperature open)."""
    target_entropy: float = -7.0
    """Target entropy of the 7-dim composite action (-dim(A), the SAC convention)."""
    cost_limit: float = 0.0
    """Cost limit eps (Eq. 39: zero; then Eq. 26 lowers lam only where Q_phi < 0, decision 19)."""
    lam_init: float = 0.0
    """Initial Lagrange multiplier (decision 19)."""
    lam_lr: float = 1e-4
    """Multiplier step size eta of Eq. (26) (decision 19)."""
    lam_on_policy: bool = True
    """Ours (decision 19): l.14 evaluates Q_phi at the policy's a~_i; False = at the buffer's a_i, as printed."""
    qc_clip: bool = False
    """A departure (studies/paper_study.py): l.14 reads max(Q_phi, 0), since c >= 0 makes Q_phi >= 0; False = l.14."""
    lam_episode_lr: float = 0.0
    """A departure (studies/paper_study.py, OmniSafe's Lagrangian): > 0 steps lam <- max(0, lam + lam_episode_lr
    (mean episode cost - eps x steps)) once a round on the measured cost, in place of l.14; 0 = l.14."""
    reward_scale: float = 1000.0
    """Reward = -(fuel rate [kg/s]) * reward_scale: grams per 1 s step (decision 15)."""
    soc_value: float = hm.K_EQ
    """Ours, a departure from Eq. (36) (decision 15): the price of SOC drawn [kg/unit] in the reward
    (``training_reward``); 0 = Eq. (36) as printed."""
    soc_slope: float = 1.0
    """The SOC price is soc_value * (1 + soc_slope) at SOC 0.4 and * (1 - soc_slope) at 0.8 (A-ECMS-like, ours)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions, a FIFO (SAC's)."""
    learning_starts: int = 0
    """Uniformly random transitions before a_t ~ pi_theta (Alg. 1, l.4: 0; decision 22)."""
    obs_scale: tuple = OBS_SCALE
    """Observation scale of v [m/s], a [m/s^2], T_w [Nm], SOC, i_g, clutch for the networks (ours)."""
    obs_offset: tuple = OBS_OFFSET
    """Observation offset, subtracted before scaling (ours)."""
    mix: tuple[str, ...] = cycles.MIX
    """Beyond the paper: further training traces of the cycle's length, one drawn per episode with ``cycle``
    (``hev_env.EnvConfig.mix``; ours micro1000 .. micro1014, decision 23b); () = the training cycle only (what
    ``args_for`` gives another cycle than WHVC)."""
    validation: tuple[str, ...] = cycles.VALIDATION
    """Cycles of the validation episodes (``evaluation.validate``; ours WHVC urban and micro0 .. micro7, decision
    23a); () = the training cycle's (decision 23; what ``args_for`` gives another cycle than WHVC)."""
    shield: bool = False
    """Beyond the paper: every action passes the safety layer of ``shield.py``; D stores the executed action."""
    def resolved_hidden(self) -> int:
        return self.hidden or (64 if self.algo == "pasac-lag" else 128)


def args_for(preset: str = "project", **overrides) -> Args:
    """The settings of a track (``PRESETS``), with ``overrides`` on top: ``args_for("paper", seed=1)``. Another
    training cycle than WHVC trains and validates on itself alone unless ``mix`` / ``validation`` are given."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {tuple(PRESETS)}, got {preset!r}")
    settings = {**PRESETS[preset], "preset": preset, **overrides}
    if str(settings.get("cycle", Args.cycle)).lower() != Args.cycle:  # ours: the mix and validation cycles are WHVC's
        settings = {"mix": (), "validation": (), **settings}  # another cycle trains and validates on itself alone
    return Args(**settings)
