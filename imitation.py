"""Beyond the paper: the actor's warm start by imitation of a teacher (behaviour cloning), ``Args.warm_start``.

Before Alg. 1's first step, ``clone`` fits the actor's mean to a teacher's choices (``demonstrations``: ECMS on
episodes of the training cycles, never a validation or reported cycle): the joint (shift, clutch) choice by
cross-entropy on the six scores, class-balanced, and the T_e command by squared error of tanh(mu). Balanced because
a shift is a few % of the steps: an unbalanced fit scores "no shift" everywhere and over-speeds in second gear.
The log-std head keeps its initial weights (the shared layers are refit). With '+critics' the mean is bounded and,
after the fit, the critics learn the clone's values on its own episodes before the actor moves (``warm_up_critics``).
Everything after the warm start is Alg. 1 unchanged. ``runner`` warm-starts a fresh run; ``pasac_lag.train`` alone
ignores the setting."""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch

import baselines
import hev_env as he
import hev_model as hm
import pasac_lag as pl

TEACHERS = {"ecms": baselines.ECMS}  # Args.warm_start: the teacher's name, and '+critics' for ``warm_up_critics``
WARM_STARTS = (*TEACHERS, *(f"{t}+critics" for t in TEACHERS))
#: Our choice: log sigma of the actor that ``warm_up_critics`` starts from: the median over the action's dims of the
#: project track's PASAC-Lag seeds 0-3 (selected actors) on ECMS's WHVC-urban training episodes, -1.1 to -1.8
CLONE_LOG_STD = -1.3
#: Our choice: ``clone``'s mu_bound with '+critics': seeds 0-2's |mu| there (max over the dims: median 1.4-1.7)
CLONE_MU_BOUND = 1.5
SEED_OFFSET = 10**6  # demonstration env seeds: SEED_OFFSET + 1000 seed + ..., never the same run's own (1000 seed + i)


def demonstrations(teacher, cycles: tuple[str, ...], params: hm.HEVParams, n_envs: int, seed: int,
                   steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(obs (M, 6), action (M, 7)): ``teacher(obs, env)`` driving ``n_envs`` episodes of each cycle from the reset
    distribution of Sec. 5.1 (random start and SOC), for ``steps`` steps each (None: one episode)."""
    obs_all, act_all = [], []
    for k, name in enumerate(cycles):
        env = he.HEVVecEnv(n_envs, he.EnvConfig(cycle=name), params)
        obs, _ = env.reset(seed=SEED_OFFSET + 1000 * seed + n_envs * k)
        for _ in range(env.cursor.n_steps if steps is None else steps):  # one episode: the cycle's intervals
            action = teacher(obs, env)
            obs_all.append(obs.copy())
            act_all.append(action)
            obs = env.step(action)[0]
    return np.concatenate(obs_all), np.concatenate(act_all)


def clone(agent: pl.Agent, obs: np.ndarray, action: np.ndarray, epochs: int, seed: int,
          batch_size: int = 1024, lr: float = 1e-3, mu_bound: float | None = None) -> dict:
    """Fit ``agent``'s actor weights (``agent.state["actor"]``, in place) to the teacher's ``action`` at ``obs``;
    returns the fit's agreement on these samples: the discrete choice's, the shifts' alone (None without a shift),
    and the mean T_e error. ``mu_bound``: a squared penalty on |mu| beyond it, for a mean that tanh leaves
    unsaturated (an unbounded fit's scores reach |mu| ~ 6, and log pi ~ 30 where Alg. 1 aims alpha at 7)."""
    actor = copy.deepcopy(agent.actor)
    actor.load_state_dict(agent.state["actor"], strict=False)  # the buffers (observation scaling) are the template's
    x = torch.as_tensor(obs, dtype=torch.float32, device=agent.device)
    y = torch.as_tensor(action, dtype=torch.float32, device=agent.device)
    choice, t_e = y[:, :hm.N_DISCRETE].argmax(1), y[:, hm.N_DISCRETE]
    weight = torch.bincount(choice, minlength=hm.N_DISCRETE).clamp(min=1).float().rsqrt()  # our choice: 1/sqrt(n)
    gen = torch.Generator().manual_seed(seed)  # its own draws: the run's generators are untouched
    opt = torch.optim.Adam(actor.parameters(), lr)
    for _ in range(epochs):
        for batch in torch.randperm(len(x), generator=gen).split(batch_size):
            mu, _ = actor(x[batch])
            loss = (torch.nn.functional.cross_entropy(mu[:, :hm.N_DISCRETE], choice[batch], weight=weight)
                    + ((torch.tanh(mu[:, hm.N_DISCRETE]) - t_e[batch]) ** 2).mean()
                    + (((mu.abs() - mu_bound).clamp(min=0) ** 2).mean() if mu_bound is not None else 0.0))
            opt.zero_grad()
            loss.backward()
            opt.step()
    agent.state["actor"] = pl._weights(actor)
    with torch.no_grad():
        mu, _ = actor(x)
        hit = mu[:, :hm.N_DISCRETE].argmax(1) == choice
        shifts = torch.as_tensor(hm.SHIFTS[choice.cpu().numpy()] != 0, device=hit.device)
    return {"samples": len(x), "choice": float(hit.float().mean()),
            "shift": float(hit[shifts].float().mean()) if shifts.any() else None,  # None: no shift shown (JSON null)
            "t_e_error": float((torch.tanh(mu[:, hm.N_DISCRETE]) - t_e).abs().mean())}


def held(new: dict, old: dict, groups: tuple[str, ...]) -> dict:
    """The agent state ``new`` with the entries ``groups`` (and their Adam moments, where they have them) of ``old``."""
    return {**new, **{g: old[g] for g in groups},
            **{m: {**new[m], **{g: old[m][g] for g in groups if g in new[m]}} for m in ("m", "v")}}


def warm_up_critics(tr: pl.Training, n_envs: int = 8, log_std: float = CLONE_LOG_STD) -> dict:
    """Our choice: the cloned actor, its sigma first set to ``log_std``'s everywhere, drives ``n_envs``
    episodes of each training cycle (a~ ~ pi_theta, Alg. 1, l.4-7, into the run's D), and after each of its steps the
    critics alone take one gradient step per transition (l.8-11, 13): the actor, alpha and lam are put back after
    every step, and the step count restarts at 0 after the last, so Alg. 1 begins as a fresh run would, with critics
    that know the clone's values. Its own draws and resets, as ``demonstrations``'. Returns the transitions
    (= gradient steps) it took."""
    tr.agent.state["actor"]["log_std.weight"].zero_()
    tr.agent.state["actor"]["log_std.bias"].fill_(log_std)
    gen = torch.Generator().manual_seed(SEED_OFFSET + tr.args.seed)
    p_ref, steps, agent = hm.reference_penalty(tr.params), 0, tr.agent
    for k, name in enumerate((tr.args.cycle, *tr.args.mix)):
        env = he.HEVVecEnv(n_envs, he.EnvConfig(cycle=name, reward_scale=tr.args.reward_scale), tr.params)
        obs = env.reset(seed=2 * SEED_OFFSET + 1000 * tr.args.seed + n_envs * k)[0].astype(np.float32)
        w = dataclasses.replace(tr, args=dataclasses.replace(tr.args, num_envs=n_envs), env=env, obs=obs, gen=gen)
        episodes = {key: np.zeros(n_envs) for key in pl.EPISODE_SUMS}
        for _ in range(env.cursor.n_steps):
            pl.collect(w, episodes, p_ref)
            for _ in range(n_envs):
                new, _ = agent.step(agent.state, *pl.minibatch(w))
                agent.state = held(new, agent.state, ("actor", "log_alpha", "lam"))
            steps += n_envs
    agent.state["step"] = torch.zeros_like(agent.state["step"])
    return {"critic_steps": steps}


def warm_start(tr: pl.Training, epochs: int = 100, n_envs: int = 8, log_std: float = CLONE_LOG_STD) -> dict:
    """``clone`` the run's actor from ``Args.warm_start``'s teacher on the run's training cycles (cycle and mix);
    with '+critics', then ``warm_up_critics`` at ``log_std``. Returns the fit (and the critics' steps)."""
    teacher, critics = tr.args.warm_start.split("+")[0], tr.args.warm_start.endswith("+critics")
    obs, action = demonstrations(TEACHERS[teacher](), (tr.args.cycle, *tr.args.mix), tr.params, n_envs, tr.args.seed)
    fit = clone(tr.agent, obs, action, epochs, tr.args.seed, mu_bound=CLONE_MU_BOUND if critics else None)
    return {**fit, **(warm_up_critics(tr, n_envs, log_std) if critics else {})}
