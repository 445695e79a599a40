"""Several runs in one process (train_many: one vmapped ``update``): each run ends exactly as trained alone."""
import csv
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import pasac_lag as pl
from test_pasac_lag import filled_buffer, tiny_args

ROOT = Path(__file__).resolve().parents[1]


def same(a, b) -> bool:
    """Nested dicts/lists of tensors and numbers equal bit for bit (wall clock and folder names aside)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a if k not in ("wall_s", "run_dir"))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and torch.equal(a, b)
    return a == b


def rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


@pytest.mark.parametrize("kw", [{}, {"algo": "pasac"}, {"lam_on_policy": False, "autotune_alpha": False}])
def test_vmapped_steps_equal_single_agents_bit_for_bit(kw):
    """N vmapped gradient steps of K stacked runs, each on its own data and noise, = N steps of each Agent alone:
    the same ``update``, eager, bit for bit (weights, targets, Adam moments, alpha, lam, step count)."""
    args = pl.Args(batch_size=32, lam_lr=0.05, cost_limit=0.1, **kw)
    agents = []
    for seed in range(3):
        torch.manual_seed(seed)
        agents.append(pl.Agent(args))
        agents[-1].state["lam"] = torch.tensor(0.3 * seed if agents[-1].lagrangian else 0.0)
    buffers = [filled_buffer(256, cost=0.5, seed=s) for s in range(3)]
    gens, gens_alone = ([torch.Generator().manual_seed(10 + s) for s in range(3)] for _ in range(2))
    stacked, step = pl.stack([a.state for a in agents]), pl.step_function(agents[0], runs=3, compiled=False)
    for _ in range(20):
        draws = []
        for buffer, gen in zip(buffers, gens):  # what pasac_lag._minibatch draws, in Agent.update's order
            draws.append((*buffer.sample(32, gen), *(torch.randn(32, 7, generator=gen) for _ in range(2))))
        stacked, _ = step(stacked, *map(torch.stack, zip(*draws)))
        for agent, buffer, gen in zip(agents, buffers, gens_alone):
            agent.update(*buffer.sample(32, gen), gen)
    for i, agent in enumerate(agents):
        assert same(pl.unstack(stacked, i), agent.state)
    assert not same(agents[0].state["actor"], agents[1].state["actor"])  # the runs stay apart


def test_train_many_equals_each_run_alone_and_resumes(tmp_path):
    """Two seeds in one ensemble, interrupted after a round and resumed: each folder equals the run trained alone
    (log, state.pt with buffer, optimizers and generators, last and selected policy)."""
    runs = [tiny_args(tmp_path / f"ens{s}", seed=s, total_episodes=24) for s in (0, 1)]
    pl.train_many(runs, max_rounds=1)
    pl.train_many(runs, resume=True)
    for s, args in zip((0, 1), runs):
        alone = tiny_args(tmp_path / f"alone{s}", seed=s, total_episodes=24)
        pl.train(alone)
        a, b = Path(args.run_dir), Path(alone.run_dir)
        assert rows(a / "log.csv") == rows(b / "log.csv")
        for name in ("state.pt", "policy.pt", "policy_best.pt"):
            assert same(torch.load(a / name, weights_only=True), torch.load(b / name, weights_only=True)), name


def test_train_many_refuses_what_it_cannot_batch(tmp_path):
    with pytest.raises(ValueError, match="lr: the runs of one ensemble differ only in seed"):
        pl.train_many([tiny_args(tmp_path / "a"), tiny_args(tmp_path / "b", seed=1, lr=1e-3)])
    with pytest.raises(ValueError, match="run_dir: the runs of one ensemble need a folder each"):
        pl.train_many([tiny_args(tmp_path, seed=0), tiny_args(tmp_path, seed=1)])
    pl.train(tiny_args(tmp_path / "b", seed=1, total_episodes=8))
    with pytest.raises(FileExistsError, match="already holds a run"):
        pl.train_many([tiny_args(tmp_path / "a"), tiny_args(tmp_path / "b", seed=1)])
    assert not (tmp_path / "a" / "run" / "manifest.json").exists()  # refused before any run wrote a thing


def test_cli_seeds_one_folder_each(tmp_path):
    cmd = [sys.executable, "pasac_lag.py", "train", "--cycle", "tiny", "--total-episodes", "8", "--num-envs", "8",
           "--learning-starts", "100", "--batch-size", "32", "--progress", "false"]
    out = subprocess.run(cmd + ["--seeds", "3", "4", "--run-dir", str(tmp_path / "s{seed}")], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert [len(rows(tmp_path / f"s{s}" / "log.csv")) for s in (3, 4)] == [8, 8]
    bad = subprocess.run(cmd + ["--seeds", "3", "4", "--run-dir", str(tmp_path / "one")], cwd=ROOT,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "must hold {seed}" in bad.stderr
