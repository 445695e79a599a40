"""PASAC and PASAC-Lag: (safe) parameterized soft actor-critic for the hybrid HEV action (paper Sec. 3, Alg. 1).

Paper map
---------
Sec. 3.2.1, Eqs. (13)-(15)  twin soft Q critics, min-target             -> ``update`` (critic block)
Sec. 3.2.2, Eqs. (16)-(17)  entropy-regularized actor, reparameterized  -> ``update`` (actor block)
Sec. 3.2.3, Eqs. (18)-(20)  composite action: 6 joint scores + torque   -> ``Actor``, ``hev_model.decode_action``
Sec. 3.3,  Eqs. (21)-(26)   Lagrangian: cost critic, rescaled actor
                            step, multiplier step                       -> ``update`` (cost/actor/lambda blocks)
Sec. 5.1,  Eqs. (40)-(43)   PASAC baseline: penalty reward              -> ``hev_model.penalty``

Algorithm 1 (PASAC-Lag), as implemented in ``train`` / ``update``
-----------------------------------------------------------------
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
14      lam <- max(0, lam - eta * mean(eps - Q_phi(s_i, a~_i)))                             Eq. (26)
        (Alg. 1 prints the buffer's a_i; we use the current policy's a~_i: Args.lam_on_policy)
PASAC is the same loop without lines 11 and 14 (no cost critic, lam = 0) on the penalty reward of Eq. (40).
r_i in D (both algorithms) is Eq. (36) less the fuel value of the SOC drawn (``training_reward``, ``Args.soc_value``):
our departure from the paper, README decision 15; ``--soc-value 0`` trains on Eq. (36) as printed.

Symbols (paper -> code)
-----------------------
pi_theta -> ``Actor``; Q_w1, Q_w2, Q_phi -> members 0, 1, 2 of ``Critics`` (one batched network);
alpha -> ``alpha`` (entropy temperature, tuned: our choice); lam -> ``lam``; eps -> ``cost_limit``;
eta -> ``lam_lr``; beta = zeta = lr -> ``lr``; tau -> ``tau``; gamma -> ``gamma``; B -> ``batch_size``.

Implementation choices for speed (this runs on a 2-core CPU): experience from ``num_envs`` environments in
lockstep (``hev_model.HEVVecEnv``), ``updates_per_step`` gradient steps per vectorized step, the two or three
critics evaluated as one batched (ensemble) network, one Adam over all critics (Adam is elementwise, so this
equals separate optimizers), a preallocated replay buffer, and one torch thread per process.

CLI: ``python pasac_lag.py train --algo pasac-lag --cycle whvc --seed 0 [--run-dir runs/X] [--resume]``.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import cli
import evaluation
import hev_model as hm

ALGOS = ("pasac", "pasac-lag")
#: The paper track: Alg. 1, Eq. 36 / Eq. 40 and Eq. 29 as printed. Where the paper is silent the value is the SAC
#: convention or forced by compute, one line each (README, "The two tracks").
PRESETS = {
    "project": {},
    "paper": {
        "soc_value": 0.0,  # Eq. (36) (PASAC: Eq. 40) as printed: no SOC price
        "lam_on_policy": False,  # Alg. 1, l.14: Q_phi at the buffer's actions a_i
        "learning_starts": 0,  # Alg. 1, l.4: a_t ~ pi_theta from the first step, no uniform warm-up
        "total_episodes": 3000, "num_envs": 20,  # Sec. 5.1: 3000 episodes (150 rounds of 20)
        "select_best": False,  # the last policy, no selection
        "loss_on_regen": False,  # Eq. (29) as printed
        "gamma": 0.99,  # silent: the SAC convention
    },
}
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # clamp of the Gaussian log std (common SAC practice)


#: Our choice: the fuel value of one unit of SOC [kg] for the training reward's SOC price (``Args.soc_value``) and
#: the selection score (``greedy_score``). The paper's Table 3 implies ~0.44 (PASAC-Lag seed 0: Fuel_o - Fuel_e over
#: SOC_o - SOC_e); the same energy priced like the ECMS baseline's s0 = 1.9 is 0.45.
K_EQ = 0.45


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
    total_episodes: int = 1024
    """Training episodes of one cycle length each (paper: 3000; our choice: 1024 = 64 rounds of 16, 115k
    gradient steps, so that the six runs of Tables 3-4 train within one session on this 2-core CPU)."""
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
    lr_final_frac: float = 1.0
    """Actor and critic learning rates decay linearly to lr * lr_final_frac over the run (1.0 = constant;
    our choice: constant, a trial with decay to 0.1 ended worse than its mid-run policies)."""
    loss_on_regen: bool = True
    """Driveline losses in the direction of power flow (README decision 3); False = Eq. (29) as printed."""
    select_best: bool = True
    """Our choice: the exported policy is the round's greedy policy with the best training-cycle score
    (``greedy_score``: violations first, then SOC-corrected fuel); False = the last round's policy."""
    gamma: float = 0.5
    """Discount factor (our choice, by a sweep on WHVC, README decision 17): with the SOC price of ``soc_value`` in
    the reward, the step reward already carries the battery's future value, and what remains (gear, clutch) is
    short-horizon; a short horizon keeps the critics' targets low-variance (the paper gives no gamma)."""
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
    soc_value: float = K_EQ
    """Our choice, a departure from Eq. (36): the training reward also charges the SOC drawn at a price in kg fuel
    per unit SOC, -(m_f dot + (Phi(SOC_t) - Phi(SOC_{t+1})) / dt) * reward_scale with Phi' = price(SOC)
    = soc_value * (1 - soc_slope * (SOC - 0.6) / 0.2) (``soc_potential``). 0 = Eq. (36) as printed, under which
    discounting leaves the stored charge all but worthless until SOC_min is near (README decision 15)."""
    soc_slope: float = 1.0
    """How the SOC price grows as SOC falls (A-ECMS-like feedback): the price is soc_value * (1 + soc_slope) at
    SOC_min = 0.4 and soc_value * (1 - soc_slope) at SOC_max = 0.8 (our choice)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions (our choice)."""
    learning_starts: int = 10_000
    """Transitions of uniformly random actions before learning (our choice)."""
    obs_scale: tuple = (15.0, 1.0, 2000.0, 0.2, 3.0, 1.0)
    """Observation scale for the networks: v [m/s], a [m/s^2], T_w [Nm], SOC, i_g, clutch (our choice)."""
    obs_offset: tuple = (0.0, 0.0, 0.0, 0.6, 2.0, 0.5)
    """Observation offset, subtracted before scaling (our choice)."""
    checkpoint_every: int = 5
    """Save a resumable checkpoint every this many rounds of num_envs episodes."""
    run_dir: str = ""
    """Output folder (log CSV, checkpoints); '' = runs/<algo>_<cycle>_seed<seed>."""
    threads: int = 1
    """torch threads (small nets are fastest on one thread; two runs can share the two cores)."""
    progress: bool = True
    """Print a progress line per round to stderr (the CLI); notebooks pass False."""

    def resolved_hidden(self) -> int:
        return self.hidden or (64 if self.algo == "pasac-lag" else 128)

    def resolved_run_dir(self) -> Path:
        return Path(self.run_dir or f"runs/{self.algo}_{self.cycle}_seed{self.seed}")

    def validate(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo: expected one of {ALGOS}, got {self.algo!r}")
        for name in ("total_episodes", "num_envs", "batch_size", "buffer_size", "checkpoint_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.lr_final_frac <= 1.0:
            raise ValueError(f"lr_final_frac: must lie in (0, 1], got {self.lr_final_frac}")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma: must lie in (0, 1), got {self.gamma}")
        if self.updates_per_transition <= 0:
            raise ValueError(f"updates_per_transition: must be > 0, got {self.updates_per_transition}")
        if self.soc_value < 0 or not 0 <= self.soc_slope <= 1:
            raise ValueError(f"soc_value must be >= 0 and soc_slope in [0, 1], got {self.soc_value}, {self.soc_slope}")
        if self.cost_limit < 0 or self.lam_init < 0 or self.lam_lr < 0:
            raise ValueError("cost_limit, lam_init and lam_lr must be >= 0")


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------

class Actor(nn.Module):
    """pi_theta(.|s): a tanh-squashed Gaussian over the 7-dim composite action of Eq. (20)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, obs_offset, obs_scale):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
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
        delta = torch.randn(mu.shape, generator=generator)
        u = mu + log_std.exp() * delta
        return torch.tanh(u), squashed_log_prob(mu, log_std, u)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action tanh(mu(s)) for evaluation; obs (N, 6) -> action (N, 7)."""
        mu, _ = self(torch.as_tensor(obs, dtype=torch.float32))
        return torch.tanh(mu).numpy().astype(np.float64)


def squashed_log_prob(mu: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log pi(tanh(u)) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2), summed over action dims -> (B,).

    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) is the numerically stable form.
    """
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

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """x: (B, in) shared by all members, or (E, B, in). Returns (E, B). ``detach``: no grad to weights."""
        n = len(self.weights)
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if detach:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x.expand(w.shape[0], *x.shape[-2:]), w) if x.dim() == 2 else torch.baddbmm(b, x, w)
            if k < n - 1:
                x = F.relu(x)
        return x.squeeze(-1)


# ----------------------------------------------------------------------------------------------------------
# Agent state and one gradient step (Alg. 1, l.8-14)
# ----------------------------------------------------------------------------------------------------------

class Agent:
    """Networks, targets, optimizers, alpha and lam of one run."""

    def __init__(self, args: Args):
        self.args = args
        self.lagrangian = args.algo == "pasac-lag"
        hidden = args.resolved_hidden()
        obs_dim, act_dim = hm.OBS_DIM, hm.ACTION_DIM
        # Alg. 1, l.1: actor, twin Q critics and (PASAC-Lag) the cost critic Q_phi as member 2
        self.actor = Actor(obs_dim, act_dim, hidden, args.obs_offset, args.obs_scale)
        self.critics = Critics(3 if self.lagrangian else 2, obs_dim + act_dim, hidden)
        # Alg. 1, l.2: targets start as copies
        self.critics_target = Critics(3 if self.lagrangian else 2, obs_dim + act_dim, hidden)
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.critics_target.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=args.lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=args.lr)
        self.log_alpha = torch.tensor(math.log(args.alpha_init), requires_grad=args.autotune_alpha)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=args.lr) if args.autotune_alpha else None
        self.lam = torch.tensor(float(args.lam_init))
        self._online = list(self.critics.parameters())
        self._target = list(self.critics_target.parameters())

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def critic_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.actor.normalize(obs), act], dim=-1)

    def actor_loss(self, obs: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """-(1/(1+lam)) * mean(min_j Q_wj(s, a~) - alpha log pi(a~|s) - lam (Q_phi(s, a~) - eps)), Eqs. (23), (25).

        The critics are evaluated with detached weights: this loss moves the actor only. Note: Adam divides by
        the gradient's running RMS, so the constant factor 1/(1+lam) mostly cancels in the step; what it keeps
        is the objective as a convex mix of the soft Q and the cost terms (weights 1/(1+lam), lam/(1+lam)).
        """
        act_new, logp = self.actor.sample(obs, gen)
        q_pi = self.critics(self.critic_input(obs, act_new), detach=True)
        objective = torch.min(q_pi[0], q_pi[1]) - self.log_alpha.detach().exp() * logp  # Eq. (17)
        qc_pi = torch.zeros(())
        if self.lagrangian:
            objective = objective - self.lam * (q_pi[2] - self.args.cost_limit)  # Eq. (23)
            qc_pi = q_pi[2].detach().mean()
        self._qc_pi = qc_pi  # the current policy's cost estimate, for the multiplier step
        return -objective.mean() / (1.0 + self.lam), logp  # Eq. (25)

    def update(self, obs, act, rew, cost, obs_next, gen: torch.Generator) -> dict:
        """One gradient step of Alg. 1 (l.9-14) on a minibatch; returns scalars for the log."""
        a = self.args
        alpha = self.log_alpha.detach().exp()
        # Alg. 1, l.9 (and the cost target of l.11): a_{i+1} ~ pi(.|s_{i+1}) from the current policy
        with torch.no_grad():
            act_next, logp_next = self.actor.sample(obs_next, gen)
            q_next = self.critics_target(self.critic_input(obs_next, act_next))  # (E, B)
            y = rew + a.gamma * (torch.min(q_next[0], q_next[1]) - alpha * logp_next)  # Eq. (15)
            targets = [y, y]
            if self.lagrangian:
                targets.append(cost + a.gamma * q_next[2])  # Alg. 1, l.11 target (no entropy term on cost)
            targets = torch.stack(targets)
        # Alg. 1, l.10-11: one step on the twin Q critics and the cost critic (one batched forward)
        q = self.critics(self.critic_input(obs, act))
        critic_loss = ((q - targets) ** 2).mean(dim=1).sum()  # Eq. (13), summed over members
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # Alg. 1, l.12: actor step on the Lagrangian (Eq. 23), rescaled by 1/(1+lam) (Eq. 25)
        lam = self.lam
        actor_loss, logp = self.actor_loss(obs, gen)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        if self.alpha_opt is not None:  # our choice: tune alpha towards the target entropy
            alpha_loss = -(self.log_alpha * (logp.detach() + a.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()

        # Alg. 1, l.13: soft target update of w1-, w2- (and phi-)
        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, a.tau)
        # Alg. 1, l.14: lam <- max(0, lam - eta * mean(eps - Q_phi(s_i, a_i))), projected to lam >= 0 (Eq. 26).
        # Our choice (lam_on_policy=True): Q_phi at the current policy's actions a~_i, i.e. the cost of the
        # policy being trained; the buffer's a_i (Alg. 1 as printed) measure old behaviour, and with eps = 0
        # they keep lam rising for as long as the buffer remembers early violations.
        qc_mean = 0.0
        if self.lagrangian:
            qc_mean = float(self._qc_pi) if a.lam_on_policy else float(q[2].detach().mean())
            self.lam = torch.clamp(lam - a.lam_lr * (a.cost_limit - qc_mean), min=0.0)
        return {"critic_loss": float(critic_loss.detach()), "qc": qc_mean}

    # --- checkpoints (plain dicts of tensors and numbers) ------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "critics_target": self.critics_target.state_dict(), "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
            "alpha_opt": self.alpha_opt.state_dict() if self.alpha_opt else None, "lam": self.lam.clone(),
        }

    def load_state_dict(self, sd: dict) -> None:
        self.actor.load_state_dict(sd["actor"])
        self.critics.load_state_dict(sd["critics"])
        self.critics_target.load_state_dict(sd["critics_target"])
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        with torch.no_grad():
            self.log_alpha.copy_(sd["log_alpha"])
        if self.alpha_opt is not None:
            self.alpha_opt.load_state_dict(sd["alpha_opt"])
        self.lam = sd["lam"].clone()


class Replay:
    """Preallocated FIFO replay buffer D of (s, a, r, c, s') as float32 tensors."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.data = {"obs": torch.zeros(capacity, hm.OBS_DIM), "act": torch.zeros(capacity, hm.ACTION_DIM),
                     "rew": torch.zeros(capacity), "cost": torch.zeros(capacity),
                     "obs_next": torch.zeros(capacity, hm.OBS_DIM)}
        self.pos = 0
        self.size = 0

    def add(self, **batch: np.ndarray) -> None:
        n = len(batch["rew"])
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in batch.items():
            self.data[k][idx] = torch.as_tensor(v, dtype=torch.float32)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), generator=gen)
        d = self.data
        return d["obs"][idx], d["act"][idx], d["rew"][idx], d["cost"][idx], d["obs_next"][idx]

    def state_dict(self) -> dict:
        return {"pos": self.pos, "size": self.size, **{k: v[:self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, sd: dict) -> None:
        self.pos, self.size = int(sd["pos"]), int(sd["size"])
        for k in self.data:
            self.data[k][:self.size] = sd[k]


# ----------------------------------------------------------------------------------------------------------
# Training loop
# ----------------------------------------------------------------------------------------------------------

LOG_FIELDS = ("episode", "env_steps", "updates", "wall_s", "return", "cost", "fuel_kg", "soc_final",
              "psi_tm", "psi_omega", "psi_soc", "lam", "alpha", "eval_fuel_kg", "eval_soc_final", "eval_cost", "val_score")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not match the run's settings."""


def _save_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict (weights_only), with a clear error for a missing or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt file
        raise CheckpointError(f"checkpoint {path}: cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or "args" not in ckpt or "actor" not in ckpt:
        raise CheckpointError(f"checkpoint {path}: not a checkpoint of this project (no 'args'/'actor')")
    return ckpt


def _args_from_dict(d: dict) -> Args:
    known = {f.name for f in fields(Args)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known}
    return Args(**kw)


def greedy_score(ev: dict, soc0: float = 0.6) -> float:
    """Model-selection score of a greedy run [kg]: 1 kg per violation step, plus fuel moved to SOC_final = SOC0."""
    return ev["psi_tm"] + ev["psi_omega"] + ev["psi_soc"] + ev["fuel_kg"] + K_EQ * (soc0 - ev["soc_final"])


def evaluate_greedy(actor: Actor, cycle: str, params: hm.HEVParams, soc0: float = 0.6) -> dict:
    """Deterministic rollout from SOC0 at the cycle start: fuel [kg], final SOC, violations per constraint."""
    traj = evaluation.rollout(evaluation.rl_policy(actor.act), cycle, soc0, params, time_policy=False)
    return {"fuel_kg": float(traj.fuel_kg[0]), "soc_final": float(traj.soc[0, -1]), "psi_tm": int(traj.psi_tm[0]),
            "psi_omega": int(traj.psi_omega[0]), "psi_soc": int(traj.psi_soc[0])}


VALIDATION_SEED = 20_240_501  # our choice: a seed no training run uses (training envs draw from seed * 1000 + i)
N_VALIDATION = 8  # our choice: greedy validation episodes per score


def validation_score(actor, cycle: str, params: hm.HEVParams, n: int = N_VALIDATION,
                     seed: int = VALIDATION_SEED) -> float:
    """Model-selection score [kg]: mean over ``n`` greedy episodes from random start times and SOCs (the reset
    distribution of Sec. 5.1, drawn from ``seed``) of 1 kg per violation step + fuel + K_EQ x (SOC_0 - SOC_end).
    Never Table 3's nominal run (cycle start, SOC 0.6) nor its correction runs nor a Table 4 cycle."""
    env = hm.HEVVecEnv(n, hm.EnvConfig(cycle=cycle), params)
    obs, info = env.reset(seed=seed)
    soc_start, fuel, psi = info["soc"], np.zeros(n), np.zeros(n)
    for _ in range(env.cursor.n_steps):
        obs, _, cost, _, _, info = env.step(actor(obs))
        fuel += info["fuel_rate"] * env.cursor.dt
        psi += cost
    return float(np.mean(psi + fuel + K_EQ * (soc_start - info["soc"])))


def soc_potential(args: Args, params: hm.HEVParams, soc: np.ndarray) -> np.ndarray:
    """Phi(SOC) [kg]: the fuel-equivalent value of the stored charge, the integral of price(SOC) (Args.soc_value);
    the price is centred on the SOC window [soc_min, soc_max] (0.6 for [0.4, 0.8]) and slopes over its half-width."""
    mid, half = 0.5 * (params.soc_min + params.soc_max), 0.5 * (params.soc_max - params.soc_min)
    x = np.asarray(soc) - mid
    return args.soc_value * (x - args.soc_slope * x * x / (2.0 * half))


def training_reward(args: Args, rew: np.ndarray, info: dict, params: hm.HEVParams, p_ref: float,
                    dt: float) -> np.ndarray:
    """The reward stored in D: Eq. (36) (the env's ``rew``), less the fuel value of the SOC drawn (``soc_value``;
    it telescopes: an episode's sum is Phi(SOC_start) - Phi(SOC_end)), less (PASAC) the penalty of Eqs. (40)-(43)."""
    drawn = soc_potential(args, params, info["soc_prev"]) - soc_potential(args, params, info["soc"])  # [kg]
    train_rew = rew - drawn / dt * args.reward_scale
    if args.algo == "pasac":  # Eq. (40): the penalty enters PASAC's reward
        res = hm.StepResult(None, info["soc"], None, info["cost_omega"], info["cost_tm"], info["cost_soc"])
        train_rew = train_rew - hm.penalty(params, res, p_ref) * args.reward_scale
    return train_rew


def train(args: Args, resume: bool = False, max_rounds: int | None = None) -> dict:
    """Train PASAC-Lag (Alg. 1) or PASAC and return {"log": rows, "checkpoint": path, "policy": path}.

    Writes ``<run_dir>/log.csv`` (one row per episode), ``<run_dir>/state.pt`` (resumable, every
    ``checkpoint_every`` rounds) and ``<run_dir>/policy.pt`` (the final actor for ``load_policy``).
    A run folder that already holds a log is never overwritten: pass ``resume=True`` or a new ``run_dir``.
    ``max_rounds`` stops this call after that many rounds (checkpointed, resumable) as an interruption would.
    """
    args.validate()
    torch.set_num_threads(args.threads)
    run_dir = args.resolved_run_dir()
    state_path, log_path, policy_path = run_dir / "state.pt", run_dir / "log.csv", run_dir / "policy.pt"
    if not resume and (log_path.exists() or state_path.exists()):
        raise FileExistsError(f"{run_dir} already holds a run; pass resume=True (--resume) or another run_dir")
    if resume and not state_path.exists():
        raise CheckpointError(f"checkpoint {state_path}: file not found, nothing to resume")

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    params = hm.HEVParams(loss_on_regen=args.loss_on_regen)
    env = hm.HEVVecEnv(args.num_envs, hm.EnvConfig(cycle=args.cycle, reward_scale=args.reward_scale), params,
                       autoreset=True)
    agent = Agent(args)
    buffer = Replay(args.buffer_size)
    p_ref = hm.reference_penalty(params)
    rng = np.random.default_rng(args.seed)  # random warm-up actions
    n_steps = env.cursor.n_steps
    rounds = math.ceil(args.total_episodes / args.num_envs)
    start_round, env_steps, updates, rows, wall0 = 0, 0, 0, [], 0.0
    best_path, best_score, best_round = run_dir / "policy_best.pt", math.inf, 0
    update_credit = 0.0

    if resume:
        ckpt = load_checkpoint(state_path)
        saved = _args_from_dict(ckpt["args"])
        for name in ("algo", "cycle", "seed", "num_envs", "hidden", "batch_size"):
            if getattr(saved, name) != getattr(args, name):
                raise CheckpointError(f"checkpoint {state_path}: {name}={getattr(saved, name)!r} differs from "
                                      f"the requested {getattr(args, name)!r}")
        agent.load_state_dict(ckpt["agent"])
        buffer.load_state_dict(ckpt["buffer"])
        gen.set_state(ckpt["torch_gen"])
        torch.set_rng_state(ckpt["torch_rng"])
        rng.bit_generator.state = json.loads(ckpt["np_rng"])
        for r, s in zip(env._rngs, json.loads(ckpt["env_rngs"])):
            r.bit_generator.state = s
        env_state = ckpt["env_state"]
        start_round, env_steps, updates = ckpt["round"], ckpt["env_steps"], ckpt["updates"]
        update_credit, wall0 = ckpt["update_credit"], ckpt["wall_s"]
        best_score, best_round = ckpt["best_score"], ckpt["best_round"]
        with log_path.open() as f:
            rows = [r for r in csv.DictReader(f)][: start_round * args.num_envs]
    run_dir.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter() - wall0
    if resume:  # continue the episodes that the interrupted run had just started (saved at a round boundary)
        obs = env.restore({k: v.numpy() for k, v in env_state.items()})
    else:
        obs, _ = env.reset(seed=args.seed * 1000)
    end_round = rounds if max_rounds is None else min(rounds, start_round + max_rounds)
    for rnd in range(start_round, end_round):
        lr = args.lr * (1.0 - (1.0 - args.lr_final_frac) * rnd / max(rounds - 1, 1))
        for opt in (agent.actor_opt, agent.critic_opt):
            for group in opt.param_groups:
                group["lr"] = lr
        ep_ret = np.zeros(args.num_envs)
        ep_cost = np.zeros(args.num_envs)
        ep_fuel = np.zeros(args.num_envs)
        ep_psi = np.zeros((3, args.num_envs))
        for _ in range(n_steps):
            # Alg. 1, l.4: a_t ~ pi_theta(.|s_t) (uniform random during warm-up)
            if env_steps < args.learning_starts:
                act = rng.uniform(-1.0, 1.0, (args.num_envs, hm.ACTION_DIM))
            else:
                with torch.no_grad():
                    act_t, _ = agent.actor.sample(torch.as_tensor(obs, dtype=torch.float32), gen)
                act = act_t.numpy().astype(np.float64)
            # Alg. 1, l.5: execute a_t, observe r_t, c_t, s_{t+1}
            obs_next, rew, cost, _, trunc, info = env.step(act)
            fuel = info["fuel_rate"]
            train_rew = training_reward(args, rew, info, params, p_ref, env.cursor.dt)
            # Alg. 1, l.6: store; at the time limit s_{t+1} is the true last state (bootstrapped, not terminal)
            real_next = info["final_obs"] if trunc[0] else obs_next
            buffer.add(obs=obs, act=act, rew=train_rew, cost=cost, obs_next=real_next)
            ep_ret += rew
            ep_cost += cost
            ep_fuel += fuel * env.cursor.dt
            ep_psi += np.stack([info["cost_tm"], info["cost_omega"], info["cost_soc"]])
            env_steps += args.num_envs
            # Alg. 1, l.7: HEVVecEnv(autoreset=True) has already reset at the end of the cycle
            obs = obs_next
            # Alg. 1, l.8-14: updates_per_step gradient steps per vectorized step
            if env_steps >= args.learning_starts:
                update_credit += args.updates_per_transition * args.num_envs
                while update_credit >= 1.0:
                    agent.update(*buffer.sample(args.batch_size, gen), gen)
                    updates += 1
                    update_credit -= 1.0
        soc_final = info["soc"]
        ev = evaluate_greedy(agent.actor, args.cycle, params)
        score = validation_score(agent.actor.act, args.cycle, params)
        if score < best_score:  # keep the best round's actor (Args.select_best), scored on validation episodes
            best_score, best_round = score, rnd + 1
            export_policy(agent, args, best_path, {"round": best_round, "score": round(best_score, 5)})
        wall = time.perf_counter() - t0
        for i in range(args.num_envs):
            rows.append({
                "episode": rnd * args.num_envs + i + 1, "env_steps": env_steps, "updates": updates,
                "wall_s": round(wall, 2), "return": round(ep_ret[i], 4), "cost": ep_cost[i],
                "fuel_kg": round(ep_fuel[i], 5), "soc_final": round(float(soc_final[i]), 5),
                "psi_tm": int(ep_psi[0, i]), "psi_omega": int(ep_psi[1, i]), "psi_soc": int(ep_psi[2, i]),
                "lam": round(float(agent.lam), 6), "alpha": round(agent.alpha, 6),
                "eval_fuel_kg": round(ev["fuel_kg"], 5), "eval_soc_final": round(ev["soc_final"], 5),
                "eval_cost": ev["psi_tm"] + ev["psi_omega"] + ev["psi_soc"], "val_score": round(score, 6),
            })
        _write_log(log_path, rows)
        if args.progress:
            print(f"[{args.algo} s{args.seed}] round {rnd + 1}/{rounds} ep {(rnd + 1) * args.num_envs} "
                  f"steps {env_steps} upd {updates} {wall:.0f}s | return {ep_ret.mean():.1f} "
                  f"cost {ep_cost.mean():.1f} lam {float(agent.lam):.3f} alpha {agent.alpha:.4f}"
                  f" | greedy fuel {ev['fuel_kg']:.4f} soc {ev['soc_final']:.3f} "
                  f"psi {ev['psi_tm']}/{ev['psi_omega']}/{ev['psi_soc']}", file=sys.stderr, flush=True)
        if (rnd + 1) % args.checkpoint_every == 0 or rnd + 1 == end_round:
            _save_atomic({
                "args": asdict(args), "agent": agent.state_dict(), "buffer": buffer.state_dict(),
                "torch_gen": gen.get_state(), "torch_rng": torch.get_rng_state(),
                "np_rng": json.dumps(rng.bit_generator.state),
                "env_rngs": json.dumps([r.bit_generator.state for r in env._rngs]),
                "env_state": {k: torch.as_tensor(v) for k, v in env.snapshot().items()},
                "round": rnd + 1, "env_steps": env_steps, "updates": updates,
                "update_credit": update_credit, "wall_s": wall, "actor": agent.actor.state_dict(),
                "best_score": best_score, "best_round": best_round,
            }, state_path)
    if end_round < rounds:
        return {"log": rows, "checkpoint": str(state_path), "policy": None}
    meta = {"wall_s": round(time.perf_counter() - t0, 1), "env_steps": env_steps, "updates": updates,
            "round": rounds}
    export_policy(agent, args, policy_path, meta)
    if args.select_best:  # the shipped policy: the best round's actor, with the whole run's statistics
        best = load_checkpoint(best_path)
        best["meta"].update({k: v for k, v in meta.items() if k != "round"}, final_round=rounds)
        _save_atomic(best, best_path)
    return {"log": rows, "checkpoint": str(state_path), "policy": str(policy_path),
            "selected": str(best_path if args.select_best else policy_path)}


def _write_log(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def export_policy(agent: Agent, args: Args, path: Path, meta: dict) -> None:
    """Write the small shipped checkpoint: actor weights, args and metadata, loadable with weights_only."""
    _save_atomic({"args": asdict(args), "actor": agent.actor.state_dict(), "lam": float(agent.lam),
                  "alpha": agent.alpha, "meta": {"algo": args.algo, "seed": args.seed,
                                                                  "cycle": args.cycle, **meta}}, Path(path))


def load_policy(path: str | Path):
    """Load a policy checkpoint -> (policy, meta); ``policy(obs (N, 6)) -> action (N, 7)`` is deterministic."""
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
    actor.eval()
    meta = dict(ckpt.get("meta", {}))
    meta.setdefault("algo", args.algo)
    meta.setdefault("seed", args.seed)
    meta.setdefault("cycle", args.cycle)
    return actor.act, meta


# ----------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------

def args_for(preset: str = "project", **overrides) -> Args:
    """The settings of a track (``PRESETS``), with ``overrides`` on top: ``args_for("paper", seed=1)``."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {tuple(PRESETS)}, got {preset!r}")
    return Args(**{**PRESETS[preset], "preset": preset, **overrides})


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = cli.Parser(description="Train PASAC-Lag (Alg. 1) or PASAC on an HEV driving cycle.")
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train one run")
    cli.add_fields(tr, Args)
    tr.add_argument("--resume", action="store_true", help="continue the run in --run-dir from state.pt")
    tr.add_argument("--export", default="", help="also copy the final policy to this path (e.g. checkpoints/X.pt)")
    ns = parser.parse_args(argv)
    given = cli.explicit(argv, Args)  # flags typed by the user override the preset's values
    args = args_for(ns.preset, **{k: v for k, v in vars(cli.build(Args, ns)).items() if k in given - {"preset"}})
    result = train(args, resume=ns.resume)
    if ns.export:
        ckpt = load_checkpoint(result["selected"])
        ckpt["meta"]["command"] = "python pasac_lag.py " + " ".join(argv if argv is not None else sys.argv[1:])
        export = Path(ns.export)
        export.parent.mkdir(parents=True, exist_ok=True)
        _save_atomic(ckpt, export)
        # the training log travels with the shipped policy: <name>_log.csv beside <name>.pt
        log_copy = export.with_name(export.stem + "_log.csv")
        log_copy.write_text((args.resolved_run_dir() / "log.csv").read_text())
    print(json.dumps({"policy": result["policy"], "episodes": len(result["log"]),
                      "final": result["log"][-1] if result["log"] else None}))


if __name__ == "__main__":
    main()
