"""PASAC and PASAC-Lag: (safe) parameterized soft actor-critic for the hybrid HEV action (paper Sec. 3, Alg. 1).

Paper map
---------
Sec. 3.2.1, Eqs. (13)-(15)  twin soft Q critics, min-target             -> ``update`` (l.9-10), ``critic_loss``
Sec. 3.2.2, Eqs. (16)-(17)  entropy-regularized actor, reparameterized  -> ``actor_loss``, ``squash``
Sec. 3.2.3, Eqs. (18)-(20)  composite action: 6 joint scores + torque   -> ``Actor``, ``hev_model.decode_action``
Sec. 3.3,  Eqs. (21)-(26)   Lagrangian: cost critic, rescaled actor
                            step, multiplier step                       -> ``update`` (l.11, l.14), ``actor_loss``
Sec. 5.1,  Eqs. (40)-(43)   PASAC baseline: penalty reward              -> ``hev_env.training_reward``, ``hev_model.penalty``

Algorithm 1 (PASAC-Lag), as implemented in ``train`` (l.1-8) / ``update`` (l.9-14)
---------------------------------------------------------------------------------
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

Two tracks (``tracks.py``: ``Args``, ``PRESETS``, ``args_for``): paper = Alg. 1 as printed; project = our
defaults, each departure named in its field's docstring and in docs/decisions.md. Where the paper is silent, both:
gamma (paper 0.99), the projection max(0, .) of lam, the log-std clamp [-5, 2], a FIFO D of 10^6 transitions (a
paper run stores 2.7 M), alpha tuned towards a target entropy of -7 at the critics' learning rate
(docs/paper_track.md, "The two tracks").

Symbols (paper -> code)
-----------------------
pi_theta -> ``Actor`` with weights theta = ``state["actor"]``; Q_w1, Q_w2, Q_phi -> ``q1, q2, qc``: members 0, 1, 2
of ``Critics`` (one batched network) with weights w = ``state["critics"]``, targets ``state["critics_target"]``;
alpha -> ``alpha``; lam -> ``lam``; eps -> ``cost_limit``; eta -> ``lam_lr``; beta = zeta = lr -> ``lr``;
tau -> ``tau``; gamma -> ``gamma``; B -> ``batch_size``; D -> ``Replay``.

For speed: ``num_envs`` environments in lockstep, the critics as one batched network under one Adam, one torch
thread, and ``update`` as one pure function of one run's state, which the run machinery
(``pasac_lag_hev/runner.py``: run folders, exact resume, validation, logs, exports, the CLI ``python pasac_lag.py
train ...``) compiles whole and vmaps over several runs."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import hev_env as he
import hev_model as hm
from tracks import Args

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # clamp of the Gaussian log std (common SAC practice)


# --- Networks -----------------------------------------------------------------------------------------------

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

    @torch.no_grad()
    def act(self, obs: np.ndarray, theta: dict | None = None) -> np.ndarray:
        """Deterministic action tanh(mu(s)) for evaluation, of the weights ``theta`` (default: the module's own);
        obs (N, 6) -> action (N, 7)."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.obs_scale.device)
        mu, _ = self(obs) if theta is None else torch.func.functional_call(self, theta, (obs,))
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
    pure function ``update`` maps to the next. ``step`` is ``update`` bound to this agent (eager;
    ``runner.compile_step`` compiles it whole)."""

    def __init__(self, args: Args, device: str = "cpu"):
        self.args = args
        self.lagrangian = args.algo == "pasac-lag"
        self.device = torch.device(device)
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
        self.step = functools.partial(update, self)

    @property
    def alpha(self) -> float:
        return float(self.state["log_alpha"]["log_alpha"].exp())

    @property
    def lam(self) -> float:
        return float(self.state["lam"])

    def sample(self, obs: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """a~ ~ pi_theta(.|s) with the noise drawn from ``gen`` (Alg. 1, l.4), and log pi(a~|s)."""
        return policy(self, self.state["actor"], obs, noise((obs.shape[0], hm.ACTION_DIM), gen, self.device))

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action tanh(mu(s)) of the run's actor weights theta; obs (N, 6) -> action (N, 7)."""
        return self.actor.act(obs, self.state["actor"])

    def gradient_step(self, obs, act, rew, cost, obs_next, gen: torch.Generator) -> dict:
        """One gradient step (Alg. 1, l.9-14) on a minibatch (s_i, a_i, r_i, c_i, s_{i+1}), the noise of a_{i+1} and
        a~_i drawn from ``gen`` in that order; returns the log scalars."""
        delta_next, delta = (noise((len(rew), hm.ACTION_DIM), gen, self.device) for _ in range(2))
        self.state, logs = self.step(self.state, obs, act, rew, cost, obs_next, delta_next, delta)
        return {k: float(v) for k, v in logs.items()}


def _weights(net: nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in net.named_parameters()}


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
    if lagrangian and not cfg.lam_episode_lr:  # a departure steps lam on episodes instead (``train``)
        qc = qc_pi.mean() if cfg.lam_on_policy else qc_buffer
        qc = qc.clamp(min=0.0) if cfg.qc_clip else qc  # a departure: c >= 0, so Q_phi >= 0
        lam = torch.clamp(lam - cfg.lam_lr * (cfg.cost_limit - qc), min=0.0)

    new = {"actor": theta, "critics": w, "critics_target": w_target, "log_alpha": log_alpha, "lam": lam,
           "step": step, "m": {"actor": m_theta, "critics": m_w, "log_alpha": m_alpha},
           "v": {"actor": v_theta, "critics": v_w, "log_alpha": v_alpha}}
    return new, {"critic_loss": loss_q, "qc_buffer": qc_buffer, "qc_policy": qc_pi.mean()}


class Replay:
    """Preallocated FIFO replay buffer D of (s, a, r, c, s') as float32 tensors."""

    def __init__(self, capacity: int, device: torch.device | str = "cpu"):
        self.capacity, self.device = capacity, torch.device(device)
        shapes = {"obs": (hm.OBS_DIM,), "act": (hm.ACTION_DIM,), "rew": (), "cost": (), "obs_next": (hm.OBS_DIM,)}
        self.data = {k: torch.zeros(capacity, *shape, device=self.device) for k, shape in shapes.items()}
        self.pos, self.size = 0, 0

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


# --- Training loop (Alg. 1, l.1-8) ----------------------------------------------------------------------------

class DivergenceError(ValueError):
    """Training produced a non-finite weight, moment, temperature, multiplier or action."""


class NonFiniteActions(DivergenceError):
    """The policy's actions went non-finite mid-round (``runner`` names the state entries at fault)."""


@dataclass
class Training:
    """What Alg. 1 carries from one step to the next: the agent, D, the environments, the generators, the counts."""

    args: Args
    params: hm.HEVParams
    env: he.HEVVecEnv
    agent: Agent
    buffer: Replay
    gen: torch.Generator  # replay sampling and the actor's noise
    rng: np.random.Generator  # uniform warm-up actions
    action_filter: Callable | None  # (obs, act) -> (act, info with 'infeasible'): the caller's safety layer
    obs: np.ndarray  # s_t of every environment, float32 as the networks see it
    round: int = 0  # rounds of num_envs episodes done
    env_steps: int = 0
    updates: int = 0
    update_credit: float = 0.0  # the fraction of a gradient step owed (updates_per_transition < 1)


def start(args: Args, device: str = "cpu", action_filter: Callable | None = None) -> Training:
    """Alg. 1, l.1-2 (in ``Agent``): the networks and targets, an empty D, the environments reset from ``args.seed``.
    ``action_filter``: what a_t passes through before the environment (``Args.shield``: the runner hands the shield)."""
    if args.shield and action_filter is None:
        raise ValueError("shield: Args.shield needs the shield as action_filter (pasac_lag_hev.runner passes it)")
    torch.manual_seed(args.seed)
    params = hm.HEVParams(loss_on_regen=args.loss_on_regen)
    env = he.HEVVecEnv(args.num_envs, he.EnvConfig(cycle=args.cycle, reward_scale=args.reward_scale, mix=args.mix),
                       params)
    agent = Agent(args, device=device)
    buffer = Replay(args.buffer_size, device)
    gen, rng = torch.Generator().manual_seed(args.seed), np.random.default_rng(args.seed)
    obs = env.reset(seed=args.seed * 1000)[0].astype(np.float32)
    return Training(args, params, env, agent, buffer, gen, rng, action_filter, obs)


def rounds_of(args: Args) -> int:
    """Rounds of ``num_envs`` episodes in a run."""
    return math.ceil(args.total_episodes / args.num_envs)


def train(args: Args, run: Training | None = None, on_round=None, until: int | None = None) -> Training:
    """Train PASAC-Lag (Alg. 1) or PASAC (``args.algo``) in rounds of ``num_envs`` episodes; returns the run.

    ``run``: a run to continue (``runner`` restores one) instead of ``start(args)``. ``on_round(run, episodes, qc)``:
    called after every round with its per-episode sums (``collect``) and mean Q_phi at the buffer's and the policy's
    actions (``runner`` logs, validates and checkpoints there). ``until``: stop after that round."""
    run = run or start(args)  # Alg. 1, l.1-2
    p_ref, end = hm.reference_penalty(run.params), rounds_of(args) if until is None else min(until, rounds_of(args))
    while run.round < end:  # l.3: t = 1..T, num_envs episodes a round
        episodes = {k: np.zeros(args.num_envs) for k in EPISODE_SUMS}
        qc_sum, updates = torch.zeros(2, device=run.agent.device), run.updates
        for _ in range(run.env.cursor.n_steps):
            collect(run, episodes, p_ref)  # l.4-7
            for _ in range(updates_due(run)):  # l.8-14: sample B transitions, one gradient step
                run.agent.state, logs = run.agent.step(run.agent.state, *minibatch(run))
                qc_sum += torch.stack([logs["qc_buffer"], logs["qc_policy"]])
        run.round += 1
        if args.lam_episode_lr and run.agent.lagrangian:  # a departure (OmniSafe): lam on the measured episode cost
            excess = float(episodes["cost"].mean()) - args.cost_limit * run.env.cursor.n_steps
            run.agent.state["lam"] = torch.clamp(run.agent.state["lam"] + args.lam_episode_lr * excess, min=0.0)
        if on_round is not None:
            on_round(run, episodes, (qc_sum / (run.updates - updates)).tolist() if run.updates > updates
                     else [math.nan] * 2)
    return run


EPISODE_SUMS = ("return", "cost", "fuel_kg", "psi_tm", "psi_omega", "psi_soc", "infeasible", "soc_final")


def collect(run: Training, episodes: dict, p_ref: float) -> None:
    """Alg. 1, l.4-7 for every environment, and the episodes' sums (``EPISODE_SUMS``; ``soc_final``: the last SOC)."""
    act, infeasible = select_action(run)  # l.4
    obs_next, rew, cost, _, trunc, info = run.env.step(act)  # l.5: execute a_t, observe r_t, c_t, s_{t+1}
    # l.6: store; at the end of the cycle s_{t+1} is the true last state (bootstrapped: a time limit, not terminal)
    args = run.args  # the reward D stores (hev_env.training_reward): PASAC's with the penalty of Eq. (40)
    train_rew = he.training_reward(run.params, rew, info, run.env.cycle.dt, args.reward_scale, args.soc_value,
                                   args.soc_slope, p_ref if args.algo == "pasac" else None)
    run.buffer.add(obs=run.obs, act=act, rew=train_rew, cost=cost, obs_next=obs_next)
    run.obs = (run.env.reset()[0] if trunc[0] else obs_next).astype(np.float32)  # l.7: all episodes end together
    for k, v in (("return", rew), ("cost", cost), ("fuel_kg", info["fuel_rate"] * run.env.cycle.dt),
                 ("psi_tm", info["cost_tm"]), ("psi_omega", info["cost_omega"]), ("psi_soc", info["cost_soc"]),
                 ("infeasible", infeasible)):
        episodes[k] += v
    episodes["soc_final"] = info["soc"]


def select_action(run: Training) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 1, l.4: a_t ~ pi_theta(.|s_t); uniform random during the first ``learning_starts`` transitions. With the
    action filter (the shield), the nearest admissible action; also returns where none existed (N,)."""
    if run.env_steps < run.args.learning_starts:
        act = run.rng.uniform(-1.0, 1.0, (run.args.num_envs, hm.ACTION_DIM))
    else:
        with torch.no_grad():
            act = run.agent.sample(torch.as_tensor(run.obs, dtype=torch.float32, device=run.agent.device),
                                   run.gen)[0]
        act = act.cpu().numpy().astype(np.float64)
        if not np.isfinite(act).all():
            raise NonFiniteActions(f"diverged in round {run.round + 1}: the policy's actions are not finite")
    if run.action_filter is None:
        return act, np.zeros(run.args.num_envs)
    act, info = run.action_filter(run.obs, act)
    return act, info["infeasible"]


def minibatch(run: Training) -> tuple[torch.Tensor, ...]:
    """Alg. 1, l.8: B transitions (s_i, a_i, r_i, c_i, s_{i+1}) from D, then the noise of a_{i+1} and a~_i, all drawn
    from the run's generator (``Agent.gradient_step``'s order)."""
    batch = run.buffer.sample(run.args.batch_size, run.gen)
    return (*batch, *(noise((run.args.batch_size, hm.ACTION_DIM), run.gen, run.agent.device) for _ in range(2)))


def updates_due(run: Training) -> int:
    """Count the transitions just stored; the gradient steps now due (``updates_per_transition`` on average)."""
    run.env_steps += run.args.num_envs
    if run.env_steps < run.args.learning_starts:
        return 0
    run.update_credit += run.args.updates_per_transition * run.args.num_envs
    n = int(run.update_credit)
    run.update_credit -= n
    run.updates += n
    return n


if __name__ == "__main__":  # the training CLI lives with the run machinery: python pasac_lag.py train ...
    from pasac_lag_hev.runner import main

    main()
