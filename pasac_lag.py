"""PASAC and PASAC-Lag: (safe) parameterized soft actor-critic for the hybrid HEV action (paper Sec. 3, Alg. 1).

Paper map
---------
Sec. 3.2.1, Eqs. (13)-(15)  twin soft Q critics, min-target             -> ``update`` (l.9), ``critic_loss``
Sec. 3.2.2, Eqs. (16)-(17)  entropy-regularized actor, reparameterized  -> ``actor_loss``, ``squash``
Sec. 3.2.3, Eqs. (18)-(20)  composite action: 6 joint scores + torque   -> ``Actor``, ``hev_model.decode_action``
Sec. 3.3,  Eqs. (21)-(26)   Lagrangian: cost critic, rescaled actor
                            step, multiplier step                       -> ``update`` (l.11, l.14), ``actor_loss``
Sec. 5.1,  Eqs. (40)-(43)   PASAC baseline: penalty reward              -> ``hev_model.penalty``

Algorithm 1 (PASAC-Lag), as implemented in ``train_many`` (l.1-8) / ``update`` (l.9-14)
--------------------------------------------------------------------------------------
 1  initialize Q_w1, Q_w2, actor pi_theta, cost critic Q_phi
 2  initialize targets w1- <- w1, w2- <- w2, phi- <- phi
 3  for t = 1..T:
 4      observe s_t, select a_t ~ pi_theta(.|s_t)
 5      execute a_t, observe r_t, c_t, s_{t+1}
 6      store (s_t, a_t, r_t, c_t, s_{t+1}) in D
 7      if s_{t+1} is terminal, reset the environment
 8      sample a minibatch of B transitions from D
 9      y_i = r_i + gamma * (min_j Q_wj-(s_{i+1}, a_{i+1}) - alpha * log pi(a_{i+1}|s_{i+1}))   Eq. (15)
10      w_j <- w_j - lr * grad mean (Q_wj(s_i, a_i) - y_i)^2                                    Eq. (13)
11      phi <- phi - lr * grad mean (Q_phi(s_i, a_i) - (c_i + gamma * Q_phi-(s_{i+1}, a_{i+1})))^2
12      theta <- theta + lr/(1+lam) * grad mean (min_j Q_wj(s_i, a~_i) - alpha log pi(a~_i|s_i)
                                                  - lam (Q_phi(s_i, a~_i) - eps))          Eqs. (23), (25)
13      w_j- <- tau w_j + (1 - tau) w_j-;  phi- <- tau phi + (1 - tau) phi-
14      lam <- max(0, lam - eta * mean(eps - Q_phi(s_i, a_i)))                              Eq. (26)
PASAC is the same loop without lines 11 and 14 (no cost critic, lam = 0) on the penalty reward of Eq. (40).

Two tracks (``PRESETS``, ``args_for``, ``--preset``)
--------------------------------------------------
paper:   Alg. 1 as printed: r_i = Eq. (36) (PASAC: Eq. 40), l.14 on the buffer's a_i, a_t ~ pi_theta from the
         first step, one gradient step per transition, 3000 episodes, the last policy, Eq. (29) as printed
         (``loss_on_regen=False``).
project: our defaults, each departure named in its field's docstring and the README's decisions: a SOC price in
         r_i (``soc_value``), l.14 on the current policy's a~_i (``lam_on_policy``), gamma 0.5, 2048 episodes,
         the round with the best score on validation episodes (``validate``, ``select_best``), 1/8 gradient
         step per transition (``updates_per_transition``, chosen for compute before the step was compiled).
Where the paper is silent, both: gamma (paper 0.99, the SAC convention), the projection max(0, .) of lam, the
log-std clamp [-5, 2], a FIFO D of 10^6 transitions (the SAC convention; a paper run stores 2.7 M), alpha tuned
towards a target entropy of -7 with the critics' learning rate.

Symbols (paper -> code)
-----------------------
pi_theta -> ``Actor`` with weights theta = ``state["actor"]``; Q_w1, Q_w2, Q_phi -> ``q1, q2, qc``: members 0, 1, 2
of ``Critics`` (one batched network) with weights w = ``state["critics"]``, targets ``state["critics_target"]``;
alpha -> ``alpha`` (entropy temperature, tuned: our choice); lam -> ``lam``; eps -> ``cost_limit``;
eta -> ``lam_lr``; beta = zeta = lr -> ``lr``; tau -> ``tau``; gamma -> ``gamma``; B -> ``batch_size``.

Implementation choices for speed (this runs on a 2-core CPU): experience from ``num_envs`` environments in
lockstep (``hev_model.HEVVectorEnv``), the two or three critics evaluated as one batched (ensemble) network, one
Adam over all critics (Adam is elementwise, so this equals separate optimizers), a preallocated replay buffer,
and one torch thread per process. ``update`` is one pure function of one run's state, compiled as one graph
(``Args.compile``, about 3x eager here); several seeds train in one process (``train_many``, ``--seeds``) by
``torch.func.vmap`` of the same function over their stacked states, each run as trained alone.

CLI: ``python pasac_lag.py train [--preset paper] --algo pasac-lag --seed 0 [--run-dir runs/X] [--resume]``;
``--seeds 0 1 2 --run-dir 'runs/X_seed{seed}'`` for several in one process."""
from __future__ import annotations

import contextlib
import csv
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
import torch.nn as nn
import torch.nn.functional as F

import cli
import cycles as cycles_mod
import evaluation as ev
import hev_model as hm
import shield as shield_mod

ALGOS = ("pasac", "pasac-lag")
#: The paper track: Alg. 1, Eq. 36 / Eq. 40 and Eq. 29 as printed. Where the paper is silent the value is the SAC
#: convention, one line each (README, "The two tracks").
PRESETS = {
    "project": {},
    "paper": {
        "soc_value": 0.0,  # Eq. (36) (PASAC: Eq. 40 with README decision 16's indicators): no SOC price
        "lam_on_policy": False,  # Alg. 1, l.14: Q_phi at the buffer's actions a_i
        "learning_starts": 0,  # Alg. 1, l.4: a_t ~ pi_theta from the first step, no uniform warm-up
        "total_episodes": 3000,  # Sec. 5.1: 3000 episodes
        "num_envs": 20,  # our choice: 20 divides 3000 (150 rounds)
        "select_best": False,  # the last policy, no selection
        "loss_on_regen": False,  # Eq. (29) as printed
        "gamma": 0.99,  # silent: the SAC convention
        "updates_per_transition": 1.0,  # Alg. 1, l.8-14: one gradient step per transition
    },
}
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # clamp of the Gaussian log std (common SAC practice)
REPLAY_FLOATS = 2 * hm.OBS_DIM + hm.ACTION_DIM + 2  # float32 numbers per stored transition (s, a, r, c, s')
COMPILE_PAYS = 20_000  # gradient steps: compiling costs 15-30 s here, the time of about 5 000 eager steps


@dataclass
class Args:
    """Settings of one training run (defaults: Sec. 5.1 where the paper gives them, else our choice)."""

    preset: str = "project"
    """Which track: 'project' (our defaults, every departure named) or 'paper' (Alg. 1 as printed, ``PRESETS``)."""
    algo: str = "pasac-lag"
    """'pasac-lag' (Alg. 1) or 'pasac' (penalty baseline, Eqs. 40-43)."""
    cycle: str = "whvc"
    """Training cycle (Sec. 5.1: WHVC urban)."""
    seed: int = 0
    """Seed of torch, the replay sampler and the environments (Sec. 5.2: seeds 0, 1, 2)."""
    total_episodes: int = 2048
    """Training episodes of one cycle length each (Sec. 5.1: 3000; our choice 2048, chosen on validation episodes
    among 512, 1024 and 2048 and short of 3000 for compute, README decision 22)."""
    num_envs: int = 16
    """Parallel environments in lockstep (our choice, by measurement: benchmarks/bench_train.py)."""
    updates_per_transition: float = 0.125
    """Gradient steps per environment transition (Alg. 1: 1; our choice 1/8 for compute, README decision 21)."""
    batch_size: int = 256
    """Minibatch size B (our choice: SAC default)."""
    hidden: int = 0
    """Hidden units of both layers; 0 = the paper's size (Sec. 5.1: 64 for PASAC-Lag, 128 for PASAC)."""
    lr: float = 3e-4
    """Adam learning rate of actor and critics (Sec. 5.1)."""
    loss_on_regen: bool = True
    """Driveline losses in the direction of power flow (README decision 3); False = Eq. (29) as printed."""
    select_best: bool = True
    """Our choice: the exported policy is the actor of the round with the best score on validation episodes
    (``validate``: violations first, then SOC-corrected fuel); False = the last round's actor."""
    gamma: float = 0.5
    """Discount factor (the paper gives none; our choice, README decision 17): with the SOC price in the reward the
    step reward already carries the battery's future value, and what remains (gear, clutch) spans a few steps."""
    tau: float = 0.005
    """Soft target update rate (our choice: SAC default)."""
    alpha_init: float = 0.1
    """Initial entropy temperature (our choice)."""
    autotune_alpha: bool = True
    """Tune alpha to a target entropy (our choice; the paper leaves the temperature open)."""
    target_entropy: float = -7.0
    """Target entropy of the 7-dim composite action (our choice: -dim(A), the SAC convention)."""
    cost_limit: float = 0.0
    """Cost limit eps (Eq. 39: zero). With eps = 0 and costs >= 0 (so a learned Q_phi >= 0), Eq. (26) can only
    raise lam; only approximation error (Q_phi < 0) lowers it."""
    lam_init: float = 0.0
    """Initial Lagrange multiplier (Alg. 1 input; our choice: 0)."""
    lam_lr: float = 1e-4
    """Multiplier step size eta of Eq. (26) (our choice)."""
    lam_on_policy: bool = True
    """Our choice: the multiplier step (Alg. 1, l.14) evaluates Q_phi at the current policy's actions; False =
    at the replay buffer's actions a_i, as Alg. 1 prints it."""
    reward_scale: float = 1000.0
    """Reward = -(fuel rate [kg/s]) * reward_scale, i.e. grams per 1 s step (our choice)."""
    soc_value: float = hm.K_EQ
    """Our choice, a departure from Eq. (36) (README decision 15): the training reward also charges the SOC drawn at
    a price in kg fuel per unit SOC, -(m_f dot + (Phi(SOC_t) - Phi(SOC_{t+1})) / dt) * reward_scale with
    Phi' = soc_value * (1 - soc_slope * (SOC - 0.6) / 0.2) (``soc_potential``); 0 = Eq. (36) as printed."""
    soc_slope: float = 1.0
    """How the SOC price grows as SOC falls (A-ECMS-like feedback): the price is soc_value * (1 + soc_slope) at
    SOC_min = 0.4 and soc_value * (1 - soc_slope) at SOC_max = 0.8 (our choice)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions (our choice)."""
    learning_starts: int = 0
    """Transitions of uniformly random actions before learning; 0 = a_t ~ pi_theta from the first step (Alg. 1, l.4;
    chosen on validation episodes against 10 000 and 40 000, README decision 22)."""
    obs_scale: tuple = hm.OBS_SCALE
    """Observation scale for the networks: v [m/s], a [m/s^2], T_w [Nm], SOC, i_g, clutch (our choice)."""
    obs_offset: tuple = hm.OBS_OFFSET
    """Observation offset, subtracted before scaling (our choice)."""
    shield: bool = False
    """Beyond the paper (our variant): every action, in training and validation, passes the one-step model-based
    safety layer of ``shield.py`` before the truck; D stores the action the truck executed."""
    checkpoint_every: int = 5
    """Save a resumable checkpoint every this many rounds of num_envs episodes."""
    run_dir: str = ""
    """Output folder (log CSV, checkpoints); '' = runs/<algo>_<cycle>_seed<seed>."""
    compile: bool = True
    """Compile the whole gradient step (``update``) as one graph with torch.compile where it pays: runs of at least
    ``COMPILE_PAYS`` gradient steps (our choice, for speed: about 3x the updates/s of eager on this CPU,
    benchmarks/bench_train.py); eager with a warning where compilation fails. Compiled and eager agree to float
    rounding, not bit for bit (tests/test_pasac_lag.py)."""
    threads: int = 1
    """torch threads (small nets are fastest on one thread; two runs can share the two cores)."""
    device: str = "cpu"
    """Where networks, optimizers and the replay buffer live: 'cpu' or a CUDA device ('cuda', 'cuda:1'). The random
    draws stay on the CPU generators, so a seed gives the same minibatches and noise on either; the float results
    of a CUDA run differ from the CPU's in the last bits."""
    progress: bool = True
    """Print a progress line per round to stderr (the CLI); notebooks pass False."""

    def resolved_hidden(self) -> int:
        return self.hidden or (64 if self.algo == "pasac-lag" else 128)

    def resolved_run_dir(self) -> Path:
        track = "paper/" if self.preset == "paper" else ""
        return Path(self.run_dir or f"runs/{track}{self.algo}_{cycles_mod.load(self.cycle).name}_seed{self.seed}")

    def validate(self) -> None:
        """Raise ValueError naming the first setting outside its range."""
        if self.algo not in ALGOS:
            raise ValueError(f"algo: expected one of {ALGOS}, got {self.algo!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {tuple(PRESETS)}, got {self.preset!r}")
        cycles_mod.load(self.cycle)  # CycleError (a ValueError) naming the valid cycles
        if self.device != "cpu" and not (self.device.split(":")[0] == "cuda" and torch.cuda.is_available()):
            raise ValueError(f"device: expected 'cpu' or a CUDA device torch can see, got {self.device!r} "
                             f"(CUDA available: {torch.cuda.is_available()})")
        inf = math.inf
        # name: (low, high, brackets); every number must also be finite. Upper bounds: our choice, far beyond any
        # setting that trains (a larger one diverges to NaN or exhausts memory before it says so)
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")  # [B]
        ranges = {
            "total_episodes": (1, 10**7, "[]"), "num_envs": (1, 4096, "[]"), "batch_size": (1, 65536, "[]"),
            "buffer_size": (self.batch_size, ram // 2 // (4 * REPLAY_FLOATS), "[]"), "checkpoint_every": (1, inf, "[)"),
            "threads": (1, 256, "[]"), "hidden": (0, 4096, "[]"), "learning_starts": (0, inf, "[)"),
            "updates_per_transition": (0, 64, "(]"), "lr": (0, 1, "(]"), "gamma": (0, 1, "()"), "tau": (0, 1, "(]"),
            "alpha_init": (0, 100, "(]"), "target_entropy": (-100, 100, "[]"), "cost_limit": (0, 1e6, "[]"),
            "lam_init": (0, 1e6, "[]"), "lam_lr": (0, 10, "[]"), "reward_scale": (0, 1e6, "(]"),
            "soc_value": (0, 100, "[]"), "soc_slope": (0, 1, "[]")}
        for name, (low, high, b) in ranges.items():
            v = getattr(self, name)
            inside = (v >= low if b[0] == "[" else v > low) and (v <= high if b[1] == "]" else v < high)
            if not (math.isfinite(v) and inside):
                raise ValueError(f"{name}: must lie in {b[0]}{low}, {high}{b[1]}, got {v!r}")
        if self.total_episodes % self.num_envs:
            raise ValueError(f"total_episodes: must be a multiple of num_envs (episodes run in rounds of num_envs), "
                             f"got {self.total_episodes} with num_envs {self.num_envs}")
        for name in ("obs_scale", "obs_offset"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (hm.OBS_DIM,) or not np.all(np.isfinite(v)) or (name == "obs_scale" and np.any(v <= 0)):
                raise ValueError(f"{name}: expected {hm.OBS_DIM} finite numbers (scales > 0), got {getattr(self, name)}")


# --- Networks -----------------------------------------------------------------------------------------------

class Actor(nn.Module):
    """pi_theta(.|s): a tanh-squashed Gaussian over the 7-dim composite action of Eq. (20)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, obs_offset, obs_scale):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                 nn.ReLU())
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.register_buffer("obs_offset", torch.tensor(obs_offset, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.tensor(obs_scale, dtype=torch.float32))

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_offset) / self.obs_scale

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std of the pre-squash Gaussian, each (B, 7)."""
        h = self.net(self.normalize(obs))
        return self.mu(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """a~ = tanh(mu + sigma * delta), delta ~ N(0, 1) (Eq. 17), and log pi(a~|s) (B,)."""
        mu, log_std = self(obs)
        return squash(mu, log_std, noise(mu.shape, generator, mu.device))

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action tanh(mu(s)) for evaluation; obs (N, 6) -> action (N, 7)."""
        mu, _ = self(torch.as_tensor(obs, dtype=torch.float32, device=self.obs_scale.device))
        return torch.tanh(mu).cpu().numpy().astype(np.float64)


def noise(shape, gen: torch.Generator | None, device: torch.device | str) -> torch.Tensor:
    """delta ~ N(0, 1) drawn on the CPU generator ``gen`` (the same draws on every device), placed on ``device``."""
    return torch.randn(shape, generator=gen).to(device)


def squash(mu: torch.Tensor, log_std: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """a~ = tanh(mu + sigma * delta) for pre-drawn noise delta (Eq. 17), and log pi(a~|s); any leading axes."""
    u = mu + log_std.exp() * delta
    return torch.tanh(u), squashed_log_prob(mu, log_std, u)


def squashed_log_prob(mu: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log pi(tanh(u)) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2), summed over action dims -> (B,).

    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) is the numerically stable form."""
    log_normal = -0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (log_normal - log_det).sum(-1)


class Critics(nn.Module):
    """E independent Q networks Q(s, a) evaluated as one batched forward: members (Q_w1, Q_w2[, Q_phi])."""

    def __init__(self, n_members: int, in_dim: int, hidden: int):
        super().__init__()
        sizes = [(in_dim, hidden), (hidden, hidden), (hidden, 1)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in sizes:  # the default nn.Linear init, member by member
            bound = 1.0 / math.sqrt(n_in)
            self.weights.append(nn.Parameter(torch.empty(n_members, n_in, n_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n_members, 1, n_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in), shared by all members. Returns (E, B)."""
        x = x.expand(self.weights[0].shape[0], *x.shape)
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if k < len(self.weights) - 1:
                x = F.relu(x)
        return x.squeeze(-1)


# --- One run's state, and one gradient step of it (Alg. 1, l.8-14) -------------------------------------------

class Agent:
    """One run: the networks as templates (``actor``, ``critics``: their own weights unused) and ``state``, a
    plain dict of tensors (weights theta, w, targets w-, Adam moments, log alpha, lam, the step count) that the
    pure function ``update`` maps to the next. ``step`` is ``update`` bound to this agent, eager or (``compiled``)
    compiled whole."""

    def __init__(self, args: Args, compiled: bool = False):
        self.args = args
        self.lagrangian = args.algo == "pasac-lag"
        self.device = torch.device(args.device)
        hidden = args.resolved_hidden()
        # Alg. 1, l.1: actor, twin Q critics and (PASAC-Lag) the cost critic Q_phi as member 2
        self.actor = Actor(hm.OBS_DIM, hm.ACTION_DIM, hidden, args.obs_offset, args.obs_scale).to(self.device)
        self.critics = Critics(3 if self.lagrangian else 2, hm.OBS_DIM + hm.ACTION_DIM, hidden).to(self.device)
        trained = {"actor": _weights(self.actor), "critics": _weights(self.critics),
                   "log_alpha": {"log_alpha": torch.tensor(math.log(args.alpha_init), device=self.device)}}
        zeros = {group: {k: torch.zeros_like(v) for k, v in p.items()} for group, p in trained.items()}
        self.state = {**trained, "critics_target": {k: v.clone() for k, v in trained["critics"].items()},  # l.2
                      "lam": torch.tensor(float(args.lam_init), device=self.device),
                      "step": torch.zeros((), device=self.device), "m": zeros,
                      "v": {g: {k: v.clone() for k, v in p.items()} for g, p in zeros.items()}}
        self.step = step_function(self, compiled=compiled)

    @property
    def alpha(self) -> float:
        return float(self.state["log_alpha"]["log_alpha"].exp())

    @property
    def lam(self) -> float:
        return float(self.state["lam"])

    def sample(self, obs: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """a~ ~ pi_theta(.|s) with the noise drawn from ``gen`` (Alg. 1, l.4), and log pi(a~|s)."""
        return policy(self, self.state["actor"], obs, noise((obs.shape[0], hm.ACTION_DIM), gen, self.device))

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action tanh(mu(s)) for evaluation; obs (N, 6) -> action (N, 7)."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        mu, _ = torch.func.functional_call(self.actor, self.state["actor"], (obs,))
        return torch.tanh(mu).cpu().numpy().astype(np.float64)

    def actor_weights(self) -> dict:
        """The actor's state dict (weights theta and observation scale) as ``Actor.load_state_dict`` takes it."""
        return {**self.actor.state_dict(), **self.state["actor"]}

    def update(self, obs, act, rew, cost, obs_next, gen: torch.Generator) -> dict:
        """One gradient step (Alg. 1, l.9-14) on a minibatch (s_i, a_i, r_i, c_i, s_{i+1}), the noise of a_{i+1} and
        a~_i drawn from ``gen`` in that order; returns the log scalars."""
        delta_next, delta = (noise((len(rew), hm.ACTION_DIM), gen, self.device) for _ in range(2))
        self.state, logs = self.step(self.state, obs, act, rew, cost, obs_next, delta_next, delta)
        return {k: float(v) for k, v in logs.items()}

    def state_dict(self) -> dict:
        return _tree(torch.clone, self.state)

    def load_state_dict(self, sd: dict) -> None:
        if _tree(lambda t: t.shape, sd) != _tree(lambda t: t.shape, self.state):
            raise CheckpointError("agent state: its tensors do not match this run's networks (an older version's "
                                  "state.pt, or other settings); start anew")
        self.state = _tree(lambda t: t.to(self.device, copy=True), sd)


def _weights(net: nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in net.named_parameters()}


def _tree(fn, tree):
    """``fn`` on every tensor of nested dicts, the same nesting back."""
    return {k: _tree(fn, v) for k, v in tree.items()} if isinstance(tree, dict) else fn(tree)


def policy(agent: Agent, theta: dict, obs: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """a~ = tanh(mu_theta(s) + sigma_theta(s) delta) for pre-drawn noise delta, and log pi(a~|s) (Eq. 17)."""
    return squash(*torch.func.functional_call(agent.actor, theta, (obs,)), delta)


def q_values(agent: Agent, w: dict, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """(Q_w1, Q_w2[, Q_phi])(s, a) of the critic weights ``w``: (E, B)."""
    return torch.func.functional_call(agent.critics, w, (torch.cat([agent.actor.normalize(obs), act], -1),))


def adam(p: dict, g: dict, m: dict, v: dict, step: torch.Tensor, lr: float, b1: float = 0.9, b2: float = 0.999,
         eps: float = 1e-8) -> tuple[dict, dict, dict]:
    """One Adam step (Kingma and Ba 2015; torch.optim.Adam's defaults and order of operations, equal to rounding) of
    the tensors ``p`` with gradients ``g`` and moments ``m``, ``v``; ``step`` (a float32 tensor, exact up to 2^24
    steps, so one graph serves every step) numbers this step from 1."""
    m = {k: m[k].lerp(g[k], 1 - b1) for k in p}
    v = {k: v[k] * b2 + (1 - b2) * g[k] * g[k] for k in p}
    bc1, bc2 = 1 - b1 ** step, 1 - b2 ** step
    return {k: p[k] - lr / bc1 * m[k] / (v[k].sqrt() / bc2.sqrt() + eps) for k in p}, m, v


def critic_loss(agent: Agent, w: dict, obs, act, y, y_c) -> torch.Tensor:
    """Alg. 1, l.10-11: the squared TD errors of Eq. (13) of Q_w1, Q_w2 against y (and of Q_phi against the cost
    target y_c), summed over the members."""
    q1, q2, *qc = q_values(agent, w, obs, act)
    return sum(((q - target) ** 2).mean() for q, target in zip((q1, q2, *qc), (y, y, *y_c)))


def actor_loss(agent: Agent, theta: dict, w: dict, alpha, lam, obs, delta) -> tuple[torch.Tensor, tuple]:
    """Alg. 1, l.12: -(1/(1+lam)) mean(min_j Q_wj(s, a~) - alpha log pi(a~|s) - lam (Q_phi(s, a~) - eps)), Eqs. (23)
    and (25), with a~ = a~_theta(s, delta) and the critics ``w`` held fixed; PASAC: lam = 0, no cost term. Returns
    (loss, (log pi(a~|s), Q_phi(s, a~))). Adam divides by the gradient's running RMS, so the factor 1/(1+lam) mostly
    cancels in the step; what it keeps is the objective as a convex mix of the soft Q and the cost terms (weights
    1/(1+lam), lam/(1+lam))."""
    act_new, logp = policy(agent, theta, obs, delta)
    q1, q2, *qc = q_values(agent, w, obs, act_new)
    objective = torch.min(q1, q2) - alpha * logp  # Eq. (17)
    if not agent.lagrangian:
        return -objective.mean(), (logp, torch.zeros_like(logp))
    objective = objective - lam * (qc[0] - agent.args.cost_limit)  # Eq. (23)
    return -objective.mean() / (1 + lam), (logp, qc[0])  # Eq. (25)


def update(agent: Agent, state: dict, obs, act, rew, cost, obs_next, delta_next, delta) -> tuple[dict, dict]:
    """One gradient step of Alg. 1, l.9-14 for one run: (the next state, log scalars) from the state, a minibatch
    (s_i, a_i, r_i, c_i, s_{i+1}) and the pre-drawn noise of a_{i+1} and a~_i. Pure: ``agent`` gives only the
    network templates and settings, so torch.compile takes the step whole and torch.func.vmap over stacked states
    steps several runs at once."""
    cfg, lagrangian = agent.args, agent.lagrangian
    theta, w, w_target, lam = state["actor"], state["critics"], state["critics_target"], state["lam"]
    log_alpha, m, v = state["log_alpha"], state["m"], state["v"]
    alpha, step = log_alpha["log_alpha"].exp(), state["step"] + 1

    # Alg. 1, l.9: a_{i+1} ~ pi_theta(.|s_{i+1}); y_i = r_i + gamma (min_j Q_wj-(s', a') - alpha log pi(a'|s'))
    act_next, logp_next = policy(agent, theta, obs_next, delta_next)
    q1_next, q2_next, *qc_next = q_values(agent, w_target, obs_next, act_next)
    y = rew + cfg.gamma * (torch.min(q1_next, q2_next) - alpha * logp_next)  # Eq. (15)
    y_c = [cost + cfg.gamma * qc_next[0]] if lagrangian else []  # l.11's target: no entropy term on cost

    # Alg. 1, l.10-11: one descent step on w1, w2 (and phi)
    grad_w, loss_q = torch.func.grad_and_value(critic_loss, argnums=1)(agent, w, obs, act, y, y_c)
    w, m_w, v_w = adam(w, grad_w, m["critics"], v["critics"], step, cfg.lr)

    # Alg. 1, l.12: one ascent step on the actor's rescaled Lagrangian, the critics as just updated
    grad_theta, (_, (logp, qc_pi)) = torch.func.grad_and_value(actor_loss, argnums=1, has_aux=True)(
        agent, theta, w, alpha, lam, obs, delta)
    theta, m_theta, v_theta = adam(theta, grad_theta, m["actor"], v["actor"], step, cfg.lr)

    # our choice: the temperature descends -log alpha (log pi + H_target) towards the target entropy (SAC)
    m_alpha, v_alpha = m["log_alpha"], v["log_alpha"]
    if cfg.autotune_alpha:
        grad_alpha = {"log_alpha": -(logp + cfg.target_entropy).mean()}
        log_alpha, m_alpha, v_alpha = adam(log_alpha, grad_alpha, m_alpha, v_alpha, step, cfg.lr)

    # Alg. 1, l.13: w- <- tau w + (1 - tau) w- (the critics after l.10-11)
    w_target = {k: w_target[k].lerp(w[k], cfg.tau) for k in w}

    # Alg. 1, l.14 / Eq. (26): lam <- max(0, lam - eta mean(eps - Q_phi)), the projection max(0, .) ours. Q_phi at
    # the buffer's a_i as printed (lam_on_policy=False), or (our choice) at the current policy's a~_i: the buffer's
    # actions measure old behaviour, and with eps = 0 they keep lam rising while the buffer remembers violations.
    qc_buffer = q_values(agent, w, obs, act)[2].mean() if lagrangian else torch.zeros_like(lam)  # phi after l.11
    if lagrangian:
        qc = qc_pi.mean() if cfg.lam_on_policy else qc_buffer
        lam = torch.clamp(lam - cfg.lam_lr * (cfg.cost_limit - qc), min=0.0)

    new = {"actor": theta, "critics": w, "critics_target": w_target, "log_alpha": log_alpha, "lam": lam,
           "step": step, "m": {"actor": m_theta, "critics": m_w, "log_alpha": m_alpha},
           "v": {"actor": v_theta, "critics": v_w, "log_alpha": v_alpha}}
    return new, {"critic_loss": loss_q, "qc_buffer": qc_buffer, "qc_policy": qc_pi.mean()}


def step_function(agent: Agent, runs: int = 0, compiled: bool = True):
    """``update`` bound to ``agent``'s templates and settings; ``runs`` > 0: vmapped over that many stacked states
    (``stack``); ``compiled``: one torch.compile graph, or eager where compilation fails (a one-line warning)."""
    fn = functools.partial(update, agent)
    fn = torch.func.vmap(fn) if runs else fn
    return _CompiledOrEager(fn) if compiled else fn


class _CompiledOrEager:
    """``torch.compile(fn, fullgraph=True)``; if its first call fails (no C compiler, say), ``fn`` eager from then on."""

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


def stack(states: list[dict]) -> dict:
    """K runs' states as one, each tensor with a leading run axis (``step_function(agent, runs=K)`` steps it)."""
    return {k: stack([s[k] for s in states]) for k in states[0]} if isinstance(states[0], dict) else \
        torch.stack(states)


def unstack(state: dict, i: int) -> dict:
    """Run ``i``'s state out of a stacked one (views)."""
    return _tree(lambda t: t[i], state)


class Replay:
    """Preallocated FIFO replay buffer D of (s, a, r, c, s') as float32 tensors."""

    def __init__(self, capacity: int, device: torch.device | str = "cpu"):
        self.capacity, self.device = capacity, torch.device(device)
        zeros = lambda *shape: torch.zeros(capacity, *shape, device=self.device)  # noqa: E731
        self.data = {"obs": zeros(hm.OBS_DIM), "act": zeros(hm.ACTION_DIM), "rew": zeros(), "cost": zeros(),
                     "obs_next": zeros(hm.OBS_DIM)}
        self.pos = 0
        self.size = 0

    def add(self, **batch: np.ndarray) -> None:
        n = len(batch["rew"])
        idx = torch.as_tensor((self.pos + np.arange(n)) % self.capacity, device=self.device)
        for k, v in batch.items():
            self.data[k][idx] = torch.as_tensor(v, dtype=torch.float32).to(self.device)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), generator=gen).to(self.device)
        d = self.data
        return d["obs"][idx], d["act"][idx], d["rew"][idx], d["cost"][idx], d["obs_next"][idx]

    def state_dict(self) -> dict:
        return {"pos": self.pos, "size": self.size, **{k: v[:self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, sd: dict) -> None:
        self.pos, self.size = int(sd["pos"]), int(sd["size"])
        for k in self.data:
            self.data[k][:self.size] = sd[k]


# --- Training loop (Alg. 1, l.3-15) and its book-keeping ----------------------------------------------------

LOG_FIELDS = ("episode", "env_steps", "updates", "wall_s", "return", "cost", "fuel_kg", "soc_final",
              "psi_tm", "psi_omega", "psi_soc", "lam", "alpha", "val_fuel_kg", "val_cost", "val_score", "infeasible",
              "qc_buffer", "qc_policy")
#: columns a shipped log may lack: steps without an admissible action (shielded runs); the round's mean Q_phi
#: (logs written before it was logged)
LOG_DEFAULTS = {"infeasible": 0.0, "qc_buffer": math.nan, "qc_policy": math.nan}
FREE_ON_RESUME = ("threads", "progress", "checkpoint_every", "run_dir", "device", "compile")  # how, not what: free on resume
SHAPE_FIELDS = ("algo", "num_envs", "hidden", "buffer_size")  # they fix the saved tensors' shapes: never change
IDENTITY_FIELDS = ("seed", "cycle", "preset")  # they say which run it is: never change, even when asked
BEFORE_SETTING = {"shield": False}  # settings added later, as a run saved before they existed trained: no shield


class CheckpointError(ValueError):
    """A checkpoint or run folder is missing, unreadable, busy or does not match the run's settings."""


class DivergenceError(ValueError):
    """Training produced a non-finite weight, moment, temperature or multiplier."""


def _finite(tree: dict, prefix: str = "") -> dict[str, bool]:
    """{path: all entries finite} for every tensor of nested dicts."""
    out = {}
    for k, v in tree.items():
        out.update(_finite(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": bool(v.isfinite().all())})
    return out


def _save_atomic(obj: dict, path: Path) -> None:
    cli.atomic_write(path, lambda tmp: torch.save(obj, tmp))


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict (weights_only), with a clear error for a missing or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt file
        raise CheckpointError(f"checkpoint {path}: not a readable torch checkpoint ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or "args" not in ckpt or "actor" not in ckpt:
        raise CheckpointError(f"checkpoint {path}: not a checkpoint of this project (no 'args'/'actor')")
    return ckpt


def _args_from_dict(d: dict) -> Args:
    known = {f.name for f in fields(Args)}
    return Args(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known})


VALIDATION_SEED = 20_240_501  # our choice: a seed no training run draws (training envs use seed * 1000 + i)
N_VALIDATION = 8  # our choice: greedy validation episodes per score


def validate(actor, cycle: str, params: hm.HEVParams, n: int = N_VALIDATION, seed: int = VALIDATION_SEED) -> dict:
    """Greedy ``actor`` on ``n`` validation episodes: random start times and SOCs (the reset distribution of
    Sec. 5.1) drawn from ``seed``, never Table 3's nominal run (cycle start, SOC 0.6), its correction runs or a
    Table 4 cycle. Means over the episodes: fuel [kg], violation steps, and the selection score [kg] = 1 kg per
    violation step + fuel + K_EQ x (SOC_start - SOC_end)."""
    _, drawn = hm.HEVVecEnv(n, hm.EnvConfig(cycle=cycle), params).reset(seed=seed)
    traj = ev.rollout(ev.rl_policy(actor), cycle, drawn["soc"], params, time_policy=False, start=drawn["start"])
    fuel = np.cumsum(traj.steps["fuel_rate"] * traj.dt, axis=1)[:, -1]  # [kg] summed in step order
    score = traj.psi + fuel + hm.K_EQ * (traj.soc0 - traj.soc_final)
    return {"fuel_kg": float(fuel.mean()), "cost": float(traj.psi.mean()), "score": float(score.mean()),
            "start": drawn["start"].tolist(), "soc_start": traj.soc0.tolist()}


def training_reward(args: Args, rew: np.ndarray, info: dict, params: hm.HEVParams, p_ref: float,
                    dt: float) -> np.ndarray:
    """The reward stored in D: Eq. (36) (the env's ``rew``), less the fuel value of the SOC drawn (``soc_value``;
    it telescopes: an episode's sum is Phi(SOC_start) - Phi(SOC_end)), less (PASAC) the penalty of Eqs. (40)-(43)."""
    train_rew = hm.soc_price_reward(params, rew, info["soc_prev"], info["soc"], dt, args.reward_scale,
                                    args.soc_value, args.soc_slope)
    if args.algo == "pasac":  # Eq. (40): the penalty enters PASAC's reward
        penalty = hm.penalty(params, info["soc"], info["cost_omega"], info["cost_tm"], p_ref)  # [kg/s]
        train_rew = train_rew - penalty * args.reward_scale
    return train_rew


@dataclass
class Run:
    """Everything a training run carries from one round to the next, and into ``state.pt``."""

    args: Args
    dir: Path
    params: hm.HEVParams
    env: hm.HEVVectorEnv  # a gymnasium VectorEnv, SAME_STEP autoreset
    agent: Agent
    buffer: Replay
    gen: torch.Generator  # replay sampling and the actor's noise
    rng: np.random.Generator  # uniform warm-up actions
    shield: shield_mod.Shield | None = None  # the safety layer (Args.shield)
    obs: np.ndarray = None
    round: int = 0
    env_steps: int = 0
    updates: int = 0
    update_credit: float = 0.0
    wall_s: float = 0.0
    rows: list = field(default_factory=list)
    best_score: float = math.inf
    best: dict | None = None  # the best round's exported policy (select_best), kept so a resume rewrites it
    best_round: int = 0

    def state_dict(self) -> dict:
        return {"args": asdict(self.args), "cycle_digest": cycles_mod.load(self.args.cycle).digest,
                "agent": self.agent.state_dict(), "buffer": self.buffer.state_dict(),
                "torch_gen": self.gen.get_state(), "torch_rng": torch.get_rng_state(),
                "np_rng": json.dumps(self.rng.bit_generator.state),
                "env_rngs": json.dumps([r.bit_generator.state for r in self.env.env._rngs]),
                "env_state": {k: torch.as_tensor(v) for k, v in self.env.env.snapshot().items()},
                "actor": self.agent.actor_weights(), "rows": self.rows,
                **{k: getattr(self, k) for k in ("round", "env_steps", "updates", "update_credit", "wall_s",
                                                  "best_score", "best_round", "best")}}

    def load_state_dict(self, ckpt: dict) -> None:
        self.agent.load_state_dict(ckpt["agent"])
        self.buffer.load_state_dict(ckpt["buffer"])
        self.gen.set_state(ckpt["torch_gen"])
        torch.set_rng_state(ckpt["torch_rng"])
        self.rng.bit_generator.state = json.loads(ckpt["np_rng"])
        for r, s in zip(self.env.env._rngs, json.loads(ckpt["env_rngs"])):
            r.bit_generator.state = s
        obs = self.env.env.restore({k: v.numpy() for k, v in ckpt["env_state"].items()})  # mid-cycle episodes
        self.obs = obs.astype(np.float32)  # as HEVVectorEnv gives it, so a resumed run equals an uninterrupted one
        for k in ("round", "env_steps", "updates", "update_credit", "wall_s", "best_score", "best_round"):
            setattr(self, k, ckpt[k])
        self.best = ckpt.get("best")
        self.rows = list(ckpt["rows"])


def _open_run(args: Args, resume: bool, allow_changes: tuple[str, ...]) -> Run:
    """A fresh run (Alg. 1, l.1-2 in ``Agent``), or the one in ``run_dir`` continued exactly from ``state.pt``."""
    run_dir = args.resolved_run_dir()
    state_path = run_dir / "state.pt"
    torch.manual_seed(args.seed)
    params = hm.HEVParams(loss_on_regen=args.loss_on_regen)
    env = hm.HEVVectorEnv(args.num_envs, config=hm.EnvConfig(cycle=args.cycle, reward_scale=args.reward_scale),
                          params=params, autoreset_mode="same_step")
    steps = args.total_episodes * env.env.cursor.n_steps * args.updates_per_transition  # gradient steps planned
    run = Run(args, run_dir, params, env, Agent(args, args.compile and steps >= COMPILE_PAYS),
              Replay(args.buffer_size, args.device),
              torch.Generator().manual_seed(args.seed), np.random.default_rng(args.seed),
              shield_mod.Shield(params, env.dt) if args.shield else None)
    if not resume:
        if any((run_dir / f).exists() for f in ("manifest.json", "state.pt", "log.csv")):
            hint = "pass --resume (resume=True)" if state_path.exists() else "it stopped in its first round: move it away"
            raise FileExistsError(f"{run_dir} already holds a run; {hint} or use another run_dir")
        _write_json(run_dir / "manifest.json", {"args": asdict(args), "changes": []})
        run.obs, _ = env.reset(seed=args.seed * 1000)
        return run
    ckpt = load_checkpoint(state_path)
    if "rows" not in ckpt:
        raise CheckpointError(f"checkpoint {state_path}: written by an older version (no log rows); start anew")
    manifest = _read_json(run_dir / "manifest.json")
    changes = _check_resume(asdict(args), manifest["args"], allow_changes, run_dir)
    for k in IDENTITY_FIELDS + SHAPE_FIELDS:  # a state.pt copied in from another run is not this run's
        if k in ckpt["args"] and ckpt["args"][k] != manifest["args"].get(k):
            raise CheckpointError(f"{state_path}: the state of another run ({k} {ckpt['args'][k]!r}; the run's "
                                  f"manifest.json says {manifest['args'].get(k)!r})")
    digest = cycles_mod.load(args.cycle).digest
    if ckpt.get("cycle_digest", digest) != digest:
        raise CheckpointError(f"{state_path}: trained on a {args.cycle} trace with digest {ckpt['cycle_digest']}, "
                              f"the cycle now has {digest} (its file changed since the run started)")
    done, rounds = ckpt["round"], math.ceil(args.total_episodes / args.num_envs)
    if rounds <= done:
        raise CheckpointError(f"{run_dir}: {done * args.num_envs} episodes are done; total_episodes="
                              f"{args.total_episodes} must be above that to resume")
    run.load_state_dict(ckpt)
    if changes:
        manifest["changes"].append({"round": done, **changes})
        manifest["args"] = asdict(args)
        _write_json(run_dir / "manifest.json", manifest)
    _write_log(run_dir / "log.csv", run.rows)  # the log is the checkpoint's: no row missing, none twice
    if run.best is not None:  # the best round up to the checkpoint, not one of the abandoned rounds after it
        _save_atomic(run.best, run_dir / "policy_best.pt")
    return run


def changed_settings(new: dict, saved: dict) -> dict:
    """{name: [saved, new]} for every setting both dicts hold that differs (tuples and lists compare equal)."""
    norm = lambda v: list(v) if isinstance(v, (tuple, list)) else v  # noqa: E731
    return {k: [saved[k], v] for k, v in new.items() if k in saved and norm(saved[k]) != norm(v)}


def _check_resume(new: dict, saved: dict, allow: tuple[str, ...], run_dir: Path) -> dict:
    """The settings a resume changes, {name: [old, new]}; refuses any not in ``allow`` or FREE_ON_RESUME, an
    ``allow`` that names no setting, and a change of what fixes the run's shapes or identity."""
    names = {f.name for f in fields(Args)}
    for k in allow:
        if k not in names:
            raise CheckpointError(f"--allow-change {k}: not a setting (one of {', '.join(sorted(names))})")
        if k in SHAPE_FIELDS + IDENTITY_FIELDS:
            raise CheckpointError(f"--allow-change {k}: {k} is fixed for the life of a run; start a new run instead")
    changed = changed_settings(new, saved)
    fixed = [k for k in changed if k in SHAPE_FIELDS + IDENTITY_FIELDS]
    asked = [k for k in changed if k not in FREE_ON_RESUME and k not in allow]
    if fixed or asked:
        k = (fixed or asked)[0]
        hint = "it cannot change in a run" if fixed else f"pass --allow-change {k} to change it"
        raise CheckpointError(f"{run_dir}: --resume would change {k} from {changed[k][0]!r} to {changed[k][1]!r} "
                              f"({hint})")
    return {k: v for k, v in changed.items() if k not in FREE_ON_RESUME}


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from None


def _write_json(path: Path, obj: dict) -> None:
    cli.atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1) + "\n"))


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


def _select_action(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 1, l.4: a_t ~ pi_theta(.|s_t); uniform random during the first ``learning_starts`` transitions. With the
    shield, the nearest admissible action; also returns where none existed (N,)."""
    if run.env_steps < run.args.learning_starts:
        act = run.rng.uniform(-1.0, 1.0, (run.args.num_envs, hm.ACTION_DIM))
    else:
        with torch.no_grad():
            act = run.agent.sample(torch.as_tensor(run.obs, dtype=torch.float32, device=run.agent.device),
                                   run.gen)[0]
        act = act.cpu().numpy().astype(np.float64)
        if not np.isfinite(act).all():
            _check_finite(run, run.round + 1)
    if run.shield is None:
        return act, np.zeros(run.args.num_envs)
    act, info = run.shield(run.obs, act)
    return act, info["infeasible"]


def _check_finite(run: Run, round_: int) -> None:
    """Stop a run whose state went non-finite with a line naming the round, the quantities and the settings most
    likely at fault; its state.pt (written only after this check) is the last good one, resumable with a fix."""
    state = run.agent.state
    first = ("lam", "log_alpha", "critics", "actor")  # the scalars first: where a divergence usually starts
    bad = [k for k, ok in _finite({k: state[k] for k in (*first, *(k for k in state if k not in first))}).items()
           if not ok]
    if bad:
        a = run.args
        raise DivergenceError(f"{run.dir}: diverged in round {round_}: {', '.join(bad[:3])} not finite (lr {a.lr}, "
                              f"reward_scale {a.reward_scale}, alpha_init {a.alpha_init}, lam_lr {a.lam_lr}, "
                              f"soc_value {a.soc_value}); state.pt holds the last good round: resume it with "
                              "--allow-change and a smaller setting")


def _minibatch(run: Run) -> tuple[torch.Tensor, ...]:
    """Alg. 1, l.8: B transitions (s_i, a_i, r_i, c_i, s_{i+1}) from D, then the noise of a_{i+1} and a~_i, all drawn
    from the run's generator (``Agent.update``'s order)."""
    batch = run.buffer.sample(run.args.batch_size, run.gen)
    return (*batch, *(noise((run.args.batch_size, hm.ACTION_DIM), run.gen, run.agent.device) for _ in range(2)))


def _updates_due(run: Run) -> int:
    """Count the transitions just stored; the gradient steps now due (``updates_per_transition`` on average)."""
    run.env_steps += run.args.num_envs
    if run.env_steps < run.args.learning_starts:
        return 0
    run.update_credit += run.args.updates_per_transition * run.args.num_envs
    n = int(run.update_credit)
    run.update_credit -= n
    run.updates += n
    return n


def train(args: Args, resume: bool = False, max_rounds: int | None = None,
          allow_changes: tuple[str, ...] = ()) -> dict:
    """Train PASAC-Lag (Alg. 1) or PASAC; returns {"log": rows, "checkpoint", "policy", "selected": paths}.

    Writes into ``run_dir``: ``manifest.json`` (the settings), ``log.csv`` (a row per episode), ``state.pt``
    (resumable, every ``checkpoint_every`` rounds), ``policy.pt`` (the last actor) and, with ``select_best``,
    ``policy_best.pt`` (the actor of the round with the best validation score). A folder holding a run is never
    overwritten; ``resume=True`` continues it exactly and refuses a change of settings not in ``allow_changes``.
    ``max_rounds`` stops this call after that many rounds (checkpointed, resumable) as an interruption would."""
    return train_many([args], resume, max_rounds, allow_changes)[0]


def train_many(runs_args: list[Args], resume: bool = False, max_rounds: int | None = None,
               allow_changes: tuple[str, ...] = ()) -> list[dict]:
    """``train`` for K runs of one setting that differ only in ``seed`` and ``run_dir``, in one process: their
    environments step in lockstep and their gradient steps run as one vmapped ``update``. Each run keeps its own
    state, buffer, generators, folder, log, checkpoint and exported policies, and ends as trained alone (eager: bit
    for bit, tests/test_ensemble.py; compiled: to float rounding). Returns ``train``'s result per run."""
    for args in runs_args:
        args.validate()
    dirs = _check_ensemble(runs_args, resume)
    args = runs_args[0]
    torch.set_num_threads(args.threads)
    with contextlib.ExitStack() as held:
        for run_dir in dirs:
            held.enter_context(claimed(run_dir))
        runs, torch_rngs = [], []
        for run_args in runs_args:
            runs.append(_open_run(run_args, resume, allow_changes))
            torch_rngs.append(torch.get_rng_state())  # each run's own, as its state.pt holds it alone
        if len({(run.round, run.env_steps) for run in runs}) > 1:
            raise CheckpointError("--resume: the runs stand at different rounds "
                                  f"{[run.round for run in runs]}; resume them one by one")
        # several runs: their states stacked, one vmapped step of the same ``update``; else the run's own step
        ensemble = stack([run.agent.state for run in runs]) if len(runs) > 1 else None
        step_all = (step_function(runs[0].agent, len(runs), isinstance(runs[0].agent.step, _CompiledOrEager))
                    if ensemble is not None else None)
        p_ref = hm.reference_penalty(runs[0].params)
        rounds = math.ceil(args.total_episodes / args.num_envs)
        end_round = rounds if max_rounds is None else min(rounds, runs[0].round + max_rounds)
        t0 = [time.perf_counter() - run.wall_s for run in runs]
        while runs[0].round < end_round:  # Alg. 1, l.3: t = 1..T, a round of num_envs episodes at a time
            episodes = [{k: np.zeros(args.num_envs) for k in ("return", "cost", "fuel_kg", "psi_tm", "psi_omega",
                                                              "psi_soc", "infeasible")} for _ in runs]
            soc_final = [None] * len(runs)
            qc_sum, updates = torch.zeros(len(runs), 2), runs[0].updates  # the round's mean Q_phi, logged by lam
            for _ in range(runs[0].env.env.cursor.n_steps):
                for k, (run, episode) in enumerate(zip(runs, episodes)):
                    act, infeasible = _select_action(run)  # Alg. 1, l.4
                    obs_next, rew, _, trunc, info = run.env.step(act)  # l.5: execute a_t, observe r_t, c_t, s_{t+1}
                    step = info.get("final_info", info)  # at the time limit: this step's info, not the reset's
                    # l.6: store; at the time limit s_{t+1} is the true last state (bootstrapped, not terminal)
                    run.buffer.add(obs=run.obs, act=act, rew=training_reward(run.args, rew, step, run.params, p_ref,
                                                                             run.env.dt),
                                   cost=step["cost"], obs_next=np.stack(info["final_obs"]) if trunc[0] else obs_next)
                    run.obs = obs_next  # l.7: the env (SAME_STEP autoreset) has already reset at the end of the cycle
                    _accumulate(episode, rew, step, run.env.dt)
                    episode["infeasible"] += infeasible
                    soc_final[k] = step["soc"]
                due = [_updates_due(run) for run in runs][0]  # the same in every run: one setting, in lockstep
                for _ in range(due):  # l.8-14: sample B transitions, one gradient step
                    if ensemble is None:
                        agent = runs[0].agent
                        agent.state, logs = agent.step(agent.state, *_minibatch(runs[0]))
                    else:
                        ensemble, logs = step_all(ensemble, *map(torch.stack, zip(*map(_minibatch, runs))))
                    qc_sum += torch.stack([logs["qc_buffer"], logs["qc_policy"]], -1)
                if ensemble is not None and due:  # the runs act with their updated actors
                    for i, run in enumerate(runs):
                        run.agent.state = unstack(ensemble, i)
            updates = runs[0].updates - updates
            for run, episode, soc, start, rng, qc in zip(runs, episodes, soc_final, t0, torch_rngs,
                                                          qc_sum / max(updates, 1)):
                run.wall_s = time.perf_counter() - start
                torch.set_rng_state(rng)
                _end_round(run, episode, soc, qc.tolist() if updates else [math.nan] * 2)
        compiled = bool(getattr(step_all or runs[0].agent.step, "compiled", False))  # False: eager, or fell back
        results = []
        for run, rng in zip(runs, torch_rngs):
            torch.set_rng_state(rng)  # the run's own global generator state goes into its state.pt
            results.append(_finish(run, rounds, compiled))
        return results


def _check_ensemble(runs_args: list[Args], resume: bool) -> list[Path]:
    """The runs' folders; refuses runs that differ beyond seed and run_dir, share a folder, or (a fresh ensemble)
    find a run already in a folder, before any run writes its manifest."""
    for other in runs_args[1:]:
        differ = [k for k in changed_settings(asdict(other), asdict(runs_args[0])) if k not in ("seed", "run_dir")]
        if differ:
            k = differ[0]
            raise ValueError(f"{k}: the runs of one ensemble differ only in seed and run_dir, got "
                             f"{getattr(runs_args[0], k)!r} and {getattr(other, k)!r}")
    dirs = [args.resolved_run_dir() for args in runs_args]
    if len({d.resolve() for d in dirs}) < len(dirs):
        raise ValueError(f"run_dir: the runs of one ensemble need a folder each, got {[str(d) for d in dirs]}")
    held = [d for d in dirs if not resume and any((d / f).exists() for f in ("manifest.json", "state.pt", "log.csv"))]
    if held and len(dirs) > 1:
        raise FileExistsError(f"{held[0]} already holds a run; pass --resume (resume=True) or use another run_dir")
    return dirs


def _accumulate(episode: dict, rew, info: dict, dt: float) -> None:
    episode["return"] += rew
    episode["cost"] += info["cost"]
    episode["fuel_kg"] += info["fuel_rate"] * dt
    for k in ("tm", "omega", "soc"):
        episode[f"psi_{k}"] += info[f"cost_{k}"]


def _end_round(run: Run, episode: dict, soc_final: np.ndarray, qc: list[float]) -> None:
    """After each round: validation score (and the best round's actor), log rows, progress line, checkpoint.
    ``qc``: the round's mean Q_phi at the buffer's a_i and at the policy's a~_i (Alg. 1, l.14's two readings)."""
    args, agent = run.args, run.agent
    run.round += 1
    _check_finite(run, run.round)  # before this round's checkpoint: state.pt stays the last good one
    actor = agent.act if run.shield is None else lambda obs: run.shield(obs, agent.act(obs))[0]
    val = validate(actor, args.cycle, run.params)
    if args.select_best and val["score"] < run.best_score:  # our choice: the best round on validation episodes
        run.best_score, run.best_round = val["score"], run.round
        run.best = export_policy(agent, args, run.dir / "policy_best.pt", {"round": run.round,
                                                                           "val_score": val["score"]})
    for i in range(args.num_envs):
        run.rows.append({
            "episode": (run.round - 1) * args.num_envs + i + 1, "env_steps": run.env_steps, "updates": run.updates,
            "wall_s": round(run.wall_s, 2), "soc_final": round(float(soc_final[i]), 5),
            **{k: round(float(v[i]), 5) for k, v in episode.items()},
            "lam": round(float(agent.lam), 6), "alpha": round(agent.alpha, 6),
            "qc_buffer": round(qc[0], 5), "qc_policy": round(qc[1], 5), "val_fuel_kg": round(val["fuel_kg"], 5), "val_cost": val["cost"], "val_score": round(val["score"], 6)})
    _write_log(run.dir / "log.csv", run.rows)
    rounds = math.ceil(args.total_episodes / args.num_envs)
    if args.progress:
        left = run.wall_s / run.round * (rounds - run.round)  # [s] at the run's mean time per round
        print(f"[{args.preset} {args.algo} s{args.seed}] round {run.round}/{rounds} ({left / 60:.0f} min left) "
              f"ep {run.round * args.num_envs} "
              f"steps {run.env_steps} upd {run.updates} {run.wall_s:.0f}s | return {episode['return'].mean():.1f} "
              f"cost {episode['cost'].mean():.1f} lam {float(agent.lam):.3f} alpha {agent.alpha:.4f} | validation "
              f"fuel {val['fuel_kg']:.4f} psi {val['cost']:.2f} score {val['score']:.4f}", file=sys.stderr, flush=True)
    if run.round % args.checkpoint_every == 0 or run.round in (1, rounds):  # round 1: resumable from the start
        _save_atomic(run.state_dict(), run.dir / "state.pt")


def _finish(run: Run, rounds: int, compiled: bool) -> dict:
    """Export the last actor (and stamp the selected one with the run's statistics) once all rounds are done."""
    state_path, policy_path, best_path = run.dir / "state.pt", run.dir / "policy.pt", run.dir / "policy_best.pt"
    if run.round < rounds:  # interrupted on purpose (max_rounds): resumable
        _save_atomic(run.state_dict(), state_path)
        return {"log": run.rows, "checkpoint": str(state_path), "policy": None}
    meta = {"wall_s": round(run.wall_s, 1), "env_steps": run.env_steps, "updates": run.updates, "round": rounds,
            "compiled": compiled}
    export_policy(run.agent, run.args, policy_path, meta)
    if run.args.select_best:
        best = load_checkpoint(best_path)
        best["meta"].update({k: v for k, v in meta.items() if k != "round"}, final_round=rounds)
        _save_atomic(best, best_path)
    return {"log": run.rows, "checkpoint": str(state_path), "policy": str(policy_path),
            "selected": str(best_path if run.args.select_best else policy_path)}


def _write_log(path: Path, rows: list[dict]) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            w.writerows(rows)
    cli.atomic_write(path, write)


def export_policy(agent: Agent, args: Args, path: Path, meta: dict) -> dict:
    """Write the small shipped checkpoint (actor weights, args and metadata, loadable with weights_only); returns it."""
    ckpt = {"args": asdict(args), "actor": {k: v.to("cpu", copy=True) for k, v in agent.actor_weights().items()},
            "lam": float(agent.lam), "alpha": agent.alpha,
            "meta": {"algo": args.algo, "seed": args.seed, "cycle": args.cycle, "track": args.preset,
                     "cycle_digest": cycles_mod.load(args.cycle).digest,
                     "selected_on": "validation" if args.select_best else "last round", **meta}}
    _save_atomic(ckpt, Path(path))
    return ckpt


def export_selected(ckpt: dict, log_text: str, export: Path, command: str, force: bool = False) -> None:
    """Ship a policy checkpoint: ``export`` (stamped with the ``command`` that trains it), then its training log
    ``<export stem>_log.csv`` beside it, each written atomically. Without ``force`` the checkpoint is created only if
    none exists when it is written (FileExistsError: a finished export is never replaced, and nothing is written);
    the log then replaces any orphan of an export interrupted before."""
    ckpt["meta"]["command"] = command
    export.parent.mkdir(parents=True, exist_ok=True)
    cli.atomic_write(export, lambda tmp: torch.save(ckpt, tmp), exclusive=not force)
    cli.atomic_write(export.with_name(export.stem + "_log.csv"), lambda tmp: Path(tmp).write_text(log_text))


def load_policy(path: str | Path):
    """Load a policy checkpoint -> (policy, meta); ``policy(obs (N, 6)) -> action (N, 7)`` is deterministic.

    ``meta`` holds ``track`` ('project' or 'paper') and ``loss_on_regen`` (the Eq. 29 reading it was trained on)."""
    ckpt = load_checkpoint(path)
    args = _args_from_dict(ckpt["args"])
    # one torch thread (process-wide): a single-observation forward of these small nets is fastest on one thread,
    # and more threads on a busy 2-core machine inflate the per-step execution time of Table 2
    torch.set_num_threads(args.threads)
    actor = Actor(hm.OBS_DIM, hm.ACTION_DIM, args.resolved_hidden(), args.obs_offset, args.obs_scale)
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path}: actor weights do not match its args ({exc})") from None
    bad = [k for k, ok in _finite(dict(actor.state_dict())).items() if not ok]
    if bad:
        raise CheckpointError(f"checkpoint {path}: actor weights {', '.join(bad)} are not finite (a diverged run)")
    actor.eval()
    meta = {"algo": args.algo, "seed": args.seed, "cycle": args.cycle, "track": args.preset,
            **ckpt.get("meta", {}), "loss_on_regen": args.loss_on_regen}
    for k in ("algo", "seed", "cycle", "track"):  # the meta a table reports must be what the args trained
        if meta[k] != {"track": args.preset}.get(k, getattr(args, k, None)):
            raise CheckpointError(f"checkpoint {path}: its meta says {k} {meta[k]!r}, its settings "
                                  f"{getattr(args, 'preset' if k == 'track' else k)!r}")
    return actor.act, meta


# --- CLI ----------------------------------------------------------------------------------------------------

def args_for(preset: str = "project", **overrides) -> Args:
    """The settings of a track (``PRESETS``), with ``overrides`` on top: ``args_for("paper", seed=1)``."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {tuple(PRESETS)}, got {preset!r}")
    return Args(**{**PRESETS[preset], "preset": preset, **overrides})


@cli.guard
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = cli.Parser(description="Train PASAC-Lag (Alg. 1) or PASAC on an HEV driving cycle.")
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train one run (or, with --seeds, several in one process)",
                        description="Train one run. Flags typed here override the preset's values; with --resume the "
                        "settings come from the run's manifest.json.")
    cli.add_fields(tr, Args)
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
    given = cli.explicit(argv, Args)
    if ns.seeds is not None and "seed" in given:
        raise ValueError("--seeds: give --seed or --seeds, not both")
    seeds = ns.seeds or [None]
    for name in ("run_dir", "export"):
        template = getattr(ns, name)
        if len(seeds) > 1 and template and "{seed}" not in template:
            raise ValueError(f"{cli.flag(name)}: with several --seeds it must hold {{seed}}, got {template!r}")
    if len(set(seeds)) < len(seeds):
        raise ValueError(f"--seeds: each seed once, got {seeds}")
    chosen = {k: v for k, v in vars(cli.build(Args, ns)).items() if k in given}
    runs = []
    for seed in seeds:
        s = str(chosen.get("seed", Args.seed) if seed is None else seed)  # a {seed} template takes --seed too
        mine = {**chosen, **({"seed": seed} if seed is not None else {}),
                **({"run_dir": chosen["run_dir"].replace("{seed}", s)} if "run_dir" in chosen else {})}
        runs.append((_cli_args(mine, ns.resume), Path(ns.export.replace("{seed}", s)) if ns.export else None))
    for _, export in runs:  # checked before any training
        for path in (export, export.with_name(export.stem + "_log.csv")) if export is not None else ():
            if path.exists() and not ns.force:
                raise FileExistsError(f"--export: {path} exists; pass --force to overwrite it")
            if path.is_dir():
                raise IsADirectoryError(f"--export: {path} is a folder")
            run_dirs = [a.resolved_run_dir().resolve() for a, _ in runs]
            if any(d == path.resolve().parent or d in path.resolve().parents for d in run_dirs):
                raise ValueError(f"--export: {path} lies inside a run folder ({run_dirs[0]}...), whose files the run "
                                 "owns; export elsewhere (e.g. checkpoints/)")
    results = train_many([args for args, _ in runs], resume=ns.resume, allow_changes=tuple(ns.allow_change))
    for (args, export), result in zip(runs, results):
        if export is not None:
            export_selected(load_checkpoint(result["selected"]), (args.resolved_run_dir() / "log.csv").read_text(),
                            export, "python pasac_lag.py " + " ".join(argv), ns.force)
        print(json.dumps({"policy": result["policy"], "selected": result["selected"], "episodes": len(result["log"])}))


def _cli_args(chosen: dict, resume: bool) -> Args:
    """A run's settings from the flags typed (``chosen``): the preset's, or with ``resume`` the run's manifest's."""
    if resume:  # the run's own settings, changed only where a flag says so (checked by train)
        run_dir = Path(chosen.get("run_dir") or args_for(**chosen).resolved_run_dir())
        if not (run_dir / "manifest.json").is_file():
            raise CheckpointError(f"--resume: {run_dir} holds no run to resume (no manifest.json)")
        saved = _read_json(run_dir / "manifest.json").get("args")
        if not isinstance(saved, dict):
            raise CheckpointError(f"{run_dir / 'manifest.json'}: holds no settings ('args')")
        args = _args_from_dict({**saved, **chosen})
    else:
        args = args_for(**chosen)
    args.validate()
    return args


if __name__ == "__main__":
    main()
