"""runner.py's speed: the gradient step compiled (as eager, to float rounding) and vmapped over several runs; train_many
(one vmapped ``update``): each run ends exactly as trained alone."""
import csv
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import pasac_lag as pl
from pasac_lag_hev import runner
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


def looped(monkeypatch):
    """Replace vmap in ``step_function(agent, runs=K)`` by K single steps in turn (stacked in, stacked out): the run
    machinery of several seeds then must give each run exactly as trained alone, on any CPU. vmap's own numerics are
    checked step by step below (its batched matmuls may round otherwise than one run's, as on AMD EPYC here)."""
    one = runner.step_function

    def step_function(agent, runs=0, compiled=True):
        single = one(agent, compiled=False)
        if not runs:
            return single

        def step(state, *batch):
            out = [single(runner.unstack(state, i), *(b[i] for b in batch)) for i in range(runs)]
            return runner.stack([s for s, _ in out]), {k: torch.stack([logs[k] for _, logs in out]) for k in out[0][1]}
        return step
    monkeypatch.setattr(runner, "step_function", step_function)


@pytest.mark.parametrize("kw", [{}, {"algo": "pasac"}, {"lam_on_policy": False, "autotune_alpha": False}])
def test_vmapped_steps_equal_single_agents(kw):
    """N vmapped gradient steps of K stacked runs, each on its own data and noise, = N steps of each Agent alone:
    the same ``update``, eager. Where the batched kernels round as one run's do, bit for bit; on this machine's CPU
    they do not, so the weights and targets must lie within 1e-4 of the distance they travelled (measured here:
    4e-6), the multiplier, the temperature and the step count equal to float32 rounding."""
    torch.set_num_threads(1)  # as training runs it (runner.RunArgs.threads)
    args = pl.Args(batch_size=32, lam_lr=0.05, cost_limit=0.1, **kw)
    agents = []
    for seed in range(3):
        torch.manual_seed(seed)
        agents.append(pl.Agent(args))
        agents[-1].state["lam"] = torch.tensor(0.3 * seed if agents[-1].lagrangian else 0.0)
    before = [runner.tree_map(torch.clone, a.state) for a in agents]
    buffers = [filled_buffer(256, cost=0.5, seed=s) for s in range(3)]
    gens, gens_alone = ([torch.Generator().manual_seed(10 + s) for s in range(3)] for _ in range(2))
    stacked, step = runner.stack([a.state for a in agents]), runner.step_function(agents[0], runs=3, compiled=False)
    for _ in range(20):
        draws = []
        for buffer, gen in zip(buffers, gens):  # what pasac_lag.minibatch draws, in Agent.gradient_step's order
            draws.append((*buffer.sample(32, gen), *(torch.randn(32, 7, generator=gen) for _ in range(2))))
        stacked, _ = step(stacked, *map(torch.stack, zip(*draws)))
        for agent, buffer, gen in zip(agents, buffers, gens_alone):
            agent.gradient_step(*buffer.sample(32, gen), gen)
    for i, agent in enumerate(agents):
        vmapped = runner.unstack(stacked, i)
        for group in ("actor", "critics", "critics_target"):
            for k, v in agent.state[group].items():
                travelled = (v - before[i][group][k]).norm()
                assert (vmapped[group][k] - v).norm() <= 1e-4 * travelled, (i, group, k)
        for k in ("lam", "step"):
            torch.testing.assert_close(vmapped[k], agent.state[k], rtol=1e-6, atol=0)
        torch.testing.assert_close(vmapped["log_alpha"], agent.state["log_alpha"], rtol=1e-6, atol=0)
    assert not same(agents[0].state["actor"], agents[1].state["actor"])  # the runs stay apart


def test_train_many_equals_each_run_alone_and_resumes(tmp_path, monkeypatch):
    """Two seeds in one ensemble, interrupted after a round and resumed: each folder equals the run trained alone
    (log, state.pt with buffer, optimizers and generators, last and selected policy), bit for bit with the runs'
    steps taken in turn (``looped``; vmap's rounding: the test above)."""
    looped(monkeypatch)
    runs = [tiny_args(tmp_path / f"ens{s}", seed=s, total_episodes=24) for s in (0, 1)]
    runner.train_many(runs, max_rounds=1)
    runner.train_many(runs, resume=True)
    for s, args in zip((0, 1), runs):
        alone = tiny_args(tmp_path / f"alone{s}", seed=s, total_episodes=24)
        runner.train(alone)
        a, b = Path(args.run_dir), Path(alone.run_dir)
        assert rows(a / "log.csv") == rows(b / "log.csv")
        for name in ("state.pt", "policy.pt", "policy_best.pt"):
            assert same(torch.load(a / name, weights_only=True), torch.load(b / name, weights_only=True)), name


def test_train_many_refuses_what_it_cannot_batch(tmp_path):
    with pytest.raises(ValueError, match="lr: the runs of one ensemble differ only in seed"):
        runner.train_many([tiny_args(tmp_path / "a"), tiny_args(tmp_path / "b", seed=1, lr=1e-3)])
    with pytest.raises(ValueError, match="run_dir: the runs of one ensemble need a folder each"):
        runner.train_many([tiny_args(tmp_path, seed=0), tiny_args(tmp_path, seed=1)])
    runner.train(tiny_args(tmp_path / "b", seed=1, total_episodes=8))
    with pytest.raises(FileExistsError, match="already holds a run"):
        runner.train_many([tiny_args(tmp_path / "a"), tiny_args(tmp_path / "b", seed=1)])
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


def compiled_agent(args: pl.Args) -> pl.Agent:
    agent = pl.Agent(args)
    agent.step = runner.step_function(agent, compiled=True)
    return agent


def test_compiled_step_agrees_with_eager_over_300_steps():
    """The whole step compiled (one graph) against eager, on the same minibatches and noise: float rounding only."""
    args = pl.Args(batch_size=64, lam_lr=0.01, lam_init=0.5)
    torch.manual_seed(0)
    eager = pl.Agent(args)
    compiled = compiled_agent(args)
    compiled.state = runner.tree_map(torch.clone, eager.state)
    before = runner.tree_map(torch.clone, eager.state)
    buf = filled_buffer(1024, cost=0.5)
    gens = [torch.Generator().manual_seed(3) for _ in range(2)]
    for _ in range(300):
        for agent, gen in zip((eager, compiled), gens):
            agent.gradient_step(*buf.sample(64, gen), gen)
    assert compiled.step.compiled  # not the eager fallback
    # Adam steps near-zero gradient entries by about lr whatever their size, so rounding differences grow into single
    # entries; what must hold is that both took the same path: apart by under 1 % of the distance each travelled
    for group in ("actor", "critics", "critics_target"):
        for k, v in eager.state[group].items():
            travelled = (v - before[group][k]).norm()
            assert (compiled.state[group][k] - v).norm() < 0.01 * travelled, (group, k)
    assert compiled.lam == pytest.approx(eager.lam, rel=1e-4) and eager.lam != 0.5
    assert compiled.alpha == pytest.approx(eager.alpha, rel=1e-4)
    # the compiled vmapped step of train_many: two runs stacked, the first of them the run above
    other = pl.Agent(args)
    stacked = runner.stack([pl.Agent(args).state if i else runner.tree_map(lambda t: t.clone(), before) for i in range(2)])
    step, gens = runner.step_function(other, runs=2, compiled=True), [torch.Generator().manual_seed(s) for s in (3, 9)]
    for _ in range(300):
        draws = [(*buf.sample(64, gen), *(torch.randn(64, 7, generator=gen) for _ in range(2))) for gen in gens]
        stacked, _ = step(stacked, *map(torch.stack, zip(*draws)))
    assert step.compiled
    for k, v in eager.state["actor"].items():
        assert (stacked["actor"][k][0] - v).norm() < 0.01 * (v - before["actor"][k]).norm(), k


def test_compile_failure_falls_back_to_eager_with_one_warning(monkeypatch, capsys):
    """Where torch.compile cannot build the step (a machine without a C compiler), the run goes on eager."""
    def no_compiler(fn, **kw):
        def fails(*a):
            raise RuntimeError("no C compiler found\n(details)")
        return fails

    monkeypatch.setattr(torch, "compile", no_compiler)
    torch.manual_seed(0)
    agent, eager = compiled_agent(pl.Args(batch_size=32)), pl.Agent(pl.Args(batch_size=32))
    eager.state = runner.tree_map(torch.clone, agent.state)
    buf, gens = filled_buffer(256), [torch.Generator().manual_seed(1) for _ in range(2)]
    for _ in range(3):
        for a, gen in zip((agent, eager), gens):
            a.gradient_step(*buf.sample(32, gen), gen)
    assert agent.step.compiled is False
    assert capsys.readouterr().err.count("torch.compile unavailable (RuntimeError: no C compiler found)") == 1
    assert all(torch.equal(agent.state["actor"][k], v) for k, v in eager.state["actor"].items())
