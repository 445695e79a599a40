"""Speed for Alg. 1 without a second dialect of it (docs/decisions.md 24b): ``pasac_lag.update``, one pure function
of one run's state, compiled whole (``torch.compile(fullgraph=True)``) and vmapped over K runs' stacked states.

- ``compile_step(training)``: a run's gradient step compiled, where it pays (``COMPILE_PAYS``);
- ``step_function(agent, runs=K)``: ``update`` bound to an agent, vmapped over K stacked states, compiled or eager;
- ``stack`` / ``unstack``: K runs' states as one, and one back out;
- ``train_lockstep(trainings, on_round)``: ``pasac_lag.train``'s rounds for K runs of one setting at once, each
  run ending as trained alone (to float rounding: vmap's batched kernels).
``runner.train_many`` keeps the runs' folders, logs and checkpoints around it."""
from __future__ import annotations

import functools
import math
import sys

import numpy as np
import torch

import hev_model as hm
import pasac_lag as pl

COMPILE_PAYS = 20_000  # gradient steps: compiling costs 15-30 s here, the time of about 5 000 eager steps


def step_function(agent: pl.Agent, runs: int = 0, compiled: bool = True):
    """``update`` bound to ``agent``'s templates and settings; ``runs`` > 0: vmapped over that many stacked states
    (``stack``); ``compiled``: one torch.compile graph, or eager where compilation fails (a one-line warning)."""
    fn = functools.partial(pl.update, agent)
    fn = torch.func.vmap(fn) if runs else fn
    return _CompiledOrEager(fn) if compiled else fn


class _CompiledOrEager:
    """``torch.compile(fn, fullgraph=True)``, or ``fn`` eager once a first compiled call fails (no C compiler)."""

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


def pays(tr: pl.Training) -> bool:
    """Whether the run plans at least ``COMPILE_PAYS`` gradient steps."""
    args = tr.args
    return args.total_episodes * tr.env.cursor.n_steps * args.updates_per_transition >= COMPILE_PAYS


def compile_step(tr: pl.Training) -> pl.Training:
    """The run's ``agent.step`` compiled whole where it pays; returns the run."""
    if pays(tr):
        tr.agent.step = step_function(tr.agent, compiled=True)
    return tr


def is_compiled(step) -> bool:
    """Whether ``step`` ran compiled (False: eager, or compilation fell back to eager)."""
    return bool(getattr(step, "compiled", False))


def tree_map(fn, tree):
    """``fn`` on every tensor of nested dicts (an agent's state), the same nesting back."""
    return {k: tree_map(fn, v) for k, v in tree.items()} if isinstance(tree, dict) else fn(tree)


def stack(states: list[dict]) -> dict:
    """K runs' states as one, each tensor with a leading run axis (``step_function(agent, runs=K)`` steps it)."""
    return {k: stack([s[k] for s in states]) for k in states[0]} if isinstance(states[0], dict) else \
        torch.stack(states)


def unstack(state: dict, i: int) -> dict:
    """Run ``i``'s state out of a stacked one (views)."""
    return tree_map(lambda t: t[i], state)


def train_lockstep(trs: list[pl.Training], on_round, until: int | None = None, compiled: bool = True):
    """``pasac_lag.train``'s rounds for K runs of one setting at once: each run collects its transitions (l.4-7),
    then one vmapped step updates all K (l.8-14). ``on_round(k, run, episodes, qc)``: called for each run ``k``
    after every round, as ``pasac_lag.train``'s hook. ``compiled``: compile the step where it pays. Returns the
    vmapped step (``is_compiled`` says how it ran)."""
    stacked = stack([tr.agent.state for tr in trs])
    step = step_function(trs[0].agent, len(trs), compiled and pays(trs[0]))
    p_ref, args = hm.reference_penalty(trs[0].params), trs[0].args
    while trs[0].round < (pl.rounds_of(args) if until is None else min(until, pl.rounds_of(args))):
        episodes = [{k: np.zeros(args.num_envs) for k in pl.EPISODE_SUMS} for _ in trs]
        qc_sum, updates = torch.zeros(len(trs), 2, device=trs[0].agent.device), trs[0].updates
        for _ in range(trs[0].env.cursor.n_steps):
            for tr, episode in zip(trs, episodes):
                pl.collect(tr, episode, p_ref)
            due = [pl.updates_due(tr) for tr in trs][0]  # the same in every run: one setting, in lockstep
            for _ in range(due):
                stacked, logs = step(stacked, *map(torch.stack, zip(*map(pl.minibatch, trs))))
                qc_sum += torch.stack([logs["qc_buffer"], logs["qc_policy"]], -1)
            for i, tr in enumerate(trs if due else ()):  # the runs act with their updated actors
                tr.agent.state = unstack(stacked, i)
        n = trs[0].updates - updates
        for k, (tr, episode, qc) in enumerate(zip(trs, episodes, qc_sum / max(n, 1))):
            tr.round += 1
            on_round(k, tr, episode, qc.tolist() if n else [math.nan] * 2)
    return step
