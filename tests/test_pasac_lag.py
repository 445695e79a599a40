"""PASAC / PASAC-Lag: oracles for the pieces of Alg. 1 and real (tiny) training runs."""
import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from pasac_lag_hev import cli
import cycles
import evaluation
from pasac_lag_hev import files
import hev_env as he
import hev_model as hm
import pasac_lag as pl
import tracks
from pasac_lag_hev import policies
from pasac_lag_hev import runner


def tiny_args(tmp_path, **kw):
    base = dict(algo="pasac-lag", cycle="tiny", total_episodes=16, num_envs=8, learning_starts=200,
                batch_size=64, checkpoint_every=1, run_dir=str(tmp_path / "run"), progress=False,
                updates_per_transition=0.125, mix=(), validation=())  # the tiny cycle alone, a short schedule
    base.update(kw)
    return runner.RunArgs(**base)


def filled_buffer(n=512, cost=1.0, seed=0):
    rng = np.random.default_rng(seed)
    buf = pl.Replay(n)
    buf.add(obs=rng.normal(size=(n, 6)) * [10, 1, 1000, 0.1, 2, 0.5] + [10, 0, 0, 0.6, 2, 0.5],
            act=rng.uniform(-1, 1, (n, 7)), rew=-rng.uniform(0, 3, n), cost=np.full(n, cost),
            obs_next=rng.normal(size=(n, 6)) * [10, 1, 1000, 0.1, 2, 0.5] + [10, 0, 0, 0.6, 2, 0.5])
    return buf


def test_squashed_log_prob_matches_torch_tanh_transform():
    torch.manual_seed(0)
    mu = torch.randn(64, 7, dtype=torch.float64)
    log_std = torch.randn(64, 7, dtype=torch.float64).clamp(-2, 1)
    u = (mu + log_std.exp() * torch.randn(64, 7, dtype=torch.float64)).clamp(-3, 3)
    dist = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()])
    expected = dist.log_prob(torch.tanh(u)).sum(-1)
    got = pl.squashed_log_prob(mu, log_std, u)
    torch.testing.assert_close(got, expected, rtol=1e-7, atol=1e-7)


def sample(actor: pl.Actor, obs: torch.Tensor, gen: torch.Generator):
    """a~ = tanh(mu + sigma delta) of an nn.Module actor's own weights (the oracle's sampler), and log pi(a~|s)."""
    mu, log_std = actor(obs)
    return pl.squash(mu, log_std, pl.noise(mu.shape, gen, mu.device))


def test_actor_sample_is_reparameterized_and_bounded():
    actor = pl.Actor(6, 7, 16, pl.Args().obs_offset, pl.Args().obs_scale)
    obs = torch.randn(32, 6)
    a, logp = sample(actor, obs, torch.Generator().manual_seed(1))
    assert a.shape == (32, 7) and logp.shape == (32,)
    assert torch.all(a.abs() < 1)
    a.sum().backward()  # gradient flows through the sample (Eq. 17)
    assert actor.mu.weight.grad is not None and actor.mu.weight.grad.abs().sum() > 0


def test_composite_action_reaches_all_six_discrete_choices():
    p = hm.HEVParams()
    seen = set()
    for k in range(hm.N_DISCRETE):
        action = -np.ones(hm.ACTION_DIM)
        action[k] = 0.9  # the actor's tanh output: the argmax picks k
        gear, clutch, shift, _ = hm.decode_action(p, action, np.array(2), np.array(5.0))
        seen.add((int(shift), int(clutch)))
        assert int(gear) == 2 + int(shift)
    assert seen == {(s, c) for s in (-1, 0, 1) for c in (0, 1)}


def test_critics_members_are_independent_networks():
    torch.manual_seed(0)
    crit = pl.Critics(3, 13, 8)
    x = torch.randn(5, 13)
    out = crit(x)
    for m in range(3):  # member m equals a plain MLP with that member's weights
        h = x
        for k, (w, b) in enumerate(zip(crit.weights, crit.biases)):
            h = h @ w[m] + b[m]
            if k < 2:
                h = torch.relu(h)
        torch.testing.assert_close(out[m], h.squeeze(-1))


def test_lambda_rises_with_cost_and_never_goes_negative():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    agent = pl.Agent(pl.Args(lam_lr=0.01, batch_size=64))
    buf = filled_buffer(cost=1.0)
    for _ in range(30):  # cost critic learns Q_phi > 0 = eps, so lam must rise (Eq. 26)
        agent.gradient_step(*buf.sample(64, gen), gen)
    lam_before = agent.lam
    out = agent.gradient_step(*buf.sample(64, gen), gen)
    assert out["qc_policy"] > 0 and agent.lam > lam_before > 0
    # with a cost limit far above Q_phi, Eq. (26) lowers lam, and the projection stops it at 0
    agent.args.cost_limit = 1e6
    agent.gradient_step(*buf.sample(64, gen), gen)
    assert agent.lam == 0.0


def _q(w, m, x):
    """Member m of the batched critic weights ``w`` written as a plain MLP (the oracle's own forward)."""
    n = sum(k.startswith("weights.") for k in w)
    for k in range(n):
        x = x @ w[f"weights.{k}"][m] + w[f"biases.{k}"][m]
        x = torch.relu(x) if k < n - 1 else x
    return x.squeeze(-1)


def test_actor_gradient_is_lagrangian_rescaled_by_one_plus_lambda():
    torch.manual_seed(0)
    agent = pl.Agent(pl.Args(cost_limit=0.5))
    obs = filled_buffer().sample(32, torch.Generator().manual_seed(2))[0]
    delta = torch.randn(32, 7, generator=torch.Generator().manual_seed(5))
    w, alpha = agent.state["critics"], 0.2
    grad = torch.func.grad(lambda th: pl.actor_loss(agent, th, w, alpha, 3.0, obs, delta)[0])(agent.state["actor"])
    # the Lagrangian of Eq. (23), written out independently on an nn.Module copy of the actor, unscaled
    actor = pl.Actor(6, 7, 64, pl.Args().obs_offset, pl.Args().obs_scale)
    actor.load_state_dict(runner.actor_weights(agent))
    mu, log_std = actor(obs)
    u = mu + log_std.exp() * delta
    logp = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()]).log_prob(torch.tanh(u)).sum(-1)
    x = torch.cat([actor.normalize(obs), torch.tanh(u)], -1)
    lagrangian = (torch.min(_q(w, 0, x), _q(w, 1, x)) - alpha * logp - 3.0 * (_q(w, 2, x) - 0.5)).mean()
    (-lagrangian).backward()
    torch.testing.assert_close(grad["mu.weight"], actor.mu.weight.grad / (1 + 3.0), rtol=1e-4, atol=1e-6)


def test_pasac_has_no_cost_critic_and_no_multiplier():
    agent = pl.Agent(pl.Args(algo="pasac"))
    assert agent.state["critics"]["weights.0"].shape[0] == 2
    gen = torch.Generator().manual_seed(0)
    buf = filled_buffer(cost=1.0)
    agent.gradient_step(*buf.sample(64, gen), gen)
    assert agent.lam == 0.0


def test_soft_target_update():
    torch.manual_seed(0)
    agent = pl.Agent(pl.Args(tau=0.1))
    agent.state["critics_target"] = {k: w + 1.0 for k, w in agent.state["critics"].items()}  # targets differ
    old_target = dict(agent.state["critics_target"])
    gen = torch.Generator().manual_seed(0)
    buf = filled_buffer()
    agent.gradient_step(*buf.sample(64, gen), gen)
    for k, w in agent.state["critics"].items():
        torch.testing.assert_close(agent.state["critics_target"][k], 0.1 * w + 0.9 * old_target[k])  # Alg. 1, l.13


def _rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def test_same_seed_same_results(tmp_path):
    runner.train(tiny_args(tmp_path / "a"))
    runner.train(tiny_args(tmp_path / "b"))
    assert _rows(tmp_path / "a" / "run" / "log.csv") == _rows(tmp_path / "b" / "run" / "log.csv")
    other = tiny_args(tmp_path / "c", seed=1)
    runner.train(other)
    assert _rows(tmp_path / "c" / "run" / "log.csv") != _rows(tmp_path / "a" / "run" / "log.csv")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the error is for machines without it")
def test_device_without_cuda_is_a_clear_error():
    for device in ("cuda", "cuda:0", "tpu"):
        with pytest.raises(ValueError, match=r"^device: expected 'cpu' or a CUDA device"):
            runner.check_args(runner.RunArgs(device=device))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the GPU path runs only where one is")
def test_cuda_run_draws_what_the_cpu_run_draws(tmp_path):
    cpu, gpu = runner.train(tiny_args(tmp_path / "a")), runner.train(tiny_args(tmp_path / "b", device="cuda"))
    assert [r["env_steps"] for r in cpu["log"]] == [r["env_steps"] for r in gpu["log"]]
    assert policies.load_policy(gpu["policy"])[1]["algo"] == "pasac-lag"  # an export loads on a CPU-only machine


def test_resume_continues_exactly_and_never_overwrites(tmp_path):
    full = tiny_args(tmp_path / "full", total_episodes=32)
    runner.train(full)
    part = tiny_args(tmp_path / "part", total_episodes=32)
    assert runner.train(part, max_rounds=1)["policy"] is None  # interrupted after one of two rounds
    with pytest.raises(FileExistsError):
        runner.train(part)  # a run folder with a log is never overwritten
    runner.train(part, resume=True)
    assert _rows(tmp_path / "part" / "run" / "log.csv") == _rows(tmp_path / "full" / "run" / "log.csv")


def test_a_run_on_a_mix_of_traces_resumes_exactly_and_trains_on_them(tmp_path):
    trace = tmp_path / "mine.csv"  # the tiny cycle's length, another speed profile
    trace.write_text("time_s,speed_kmh\n" + "".join(f"{t},{min(t, 41 - t) * 1.5}\n" for t in range(42)))
    full = tiny_args(tmp_path / "full", total_episodes=32, mix=(str(trace),))
    runner.train(full)
    part = tiny_args(tmp_path / "part", total_episodes=32, mix=(str(trace),))
    runner.train(part, max_rounds=1)
    runner.train(part, resume=True)
    assert _rows(tmp_path / "part" / "run" / "log.csv") == _rows(tmp_path / "full" / "run" / "log.csv")
    runner.train(tiny_args(tmp_path / "alone", total_episodes=32))
    assert _rows(tmp_path / "alone" / "run" / "log.csv") != _rows(tmp_path / "full" / "run" / "log.csv")
    for mix, words in (((str(trace), "micro3"), "a validation cycle"), (("tiny",), "the training cycle itself"),
                       (("je05",), "is a reported cycle"), (("micro1000",), "has 900 intervals")):
        with pytest.raises(ValueError, match=words):
            runner.check_args(tiny_args(tmp_path, mix=mix, validation=("tiny", "micro3")))


def test_bad_checkpoint_is_a_clear_error_and_keeps_results(tmp_path):
    args = tiny_args(tmp_path, total_episodes=8)
    runner.train(args)
    run = tmp_path / "run"
    log_before = (run / "log.csv").read_text()
    (run / "state.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(files.CheckpointError, match="state.pt"):
        runner.train(args, resume=True)
    assert (run / "log.csv").read_text() == log_before
    with pytest.raises(files.CheckpointError, match="not found"):
        policies.load_policy(tmp_path / "missing.pt")
    with pytest.raises(files.CheckpointError, match="state.pt"):
        runner.train(tiny_args(tmp_path / "other", total_episodes=8), resume=True)


def test_policy_checkpoint_round_trip(tmp_path):
    result = runner.train(tiny_args(tmp_path, total_episodes=8))
    ckpt = torch.load(result["policy"], weights_only=True)
    assert set(ckpt) >= {"args", "actor", "meta"}
    policy, meta = policies.load_policy(result["policy"])
    assert meta["algo"] == "pasac-lag" and meta["seed"] == 0
    obs = np.tile([5.0, 0.3, 800.0, 0.6, 3.583, 1.0], (4, 1))
    a = policy(obs)
    assert a.shape == (4, 7) and np.all(np.abs(a) <= 1)
    np.testing.assert_array_equal(a, policy(obs))  # deterministic


def test_short_run_on_tiny_cycle_learns(tmp_path):
    """PASAC-Lag on the 40 s synthetic cycle: the greedy policy's cost + fuel must improve clearly."""
    args = tiny_args(tmp_path, total_episodes=192, num_envs=16, updates_per_transition=0.25, learning_starts=640,
                     batch_size=128, checkpoint_every=100)
    rows = runner.train(args)["log"]
    first = rows[0]
    last = rows[-1]
    score = lambda r: float(r["val_cost"]) + 100 * float(r["val_fuel_kg"])  # violations first, then fuel
    assert score(last) < 0.7 * score(first), (first, last)


def test_select_best_ships_the_best_round(tmp_path):
    result = runner.train(tiny_args(tmp_path, total_episodes=32, num_envs=8))
    rows = result["log"][7::8]  # one row per round carries that round's validation score
    scores = [float(r["val_score"]) for r in rows]
    best = torch.load(result["selected"], weights_only=True)
    assert best["meta"]["round"] == int(np.argmin(scores)) + 1
    assert best["meta"]["final_round"] == len(rows)


def test_training_reward_charges_soc_drawn_and_pasac_penalty():
    assert tracks.Args().reward_scale == 1000.0  # grams: the scale below
    params = hm.HEVParams()
    info = {"soc_prev": np.array([0.60, 0.60]), "soc": np.array([0.59, 0.61]),
            "cost_omega": np.array([0.0, 1.0]), "cost_tm": np.array([0.0, 0.0]), "cost_soc": np.array([0.0, 0.0])}
    rew = np.array([-2.0, -3.0])  # Eq. (36) scaled: grams of fuel in 1 s
    paper = he.training_reward(params, rew, info, 1.0, 1000.0, value=0.0)
    np.testing.assert_array_equal(paper, rew)  # soc_value = 0 is Eq. (36) as printed
    shaped = he.training_reward(params, rew, info, 1.0, 1000.0, 0.45, 0.0)
    # 0.01 SOC drawn costs 0.45 kg * 0.01 = 4.5 g; 0.01 SOC gained earns 4.5 g
    np.testing.assert_allclose(shaped, [-2.0 - 4.5, -3.0 + 4.5])
    # with the A-ECMS-like slope the price is 0.45 * (1 - (SOC - 0.6) / 0.2): Phi(0.59) = 0.45 * (-0.01 - 1e-4 / 0.4)
    sloped = he.training_reward(params, rew, info, 1.0, 1000.0, 0.45, 1.0)
    np.testing.assert_allclose(sloped, [-2.0 - 4.6125, -3.0 + 4.3875])
    pasac = he.training_reward(params, rew, info, 1.0, 1000.0, 0.45, 0.0, p_ref=1e-3)
    np.testing.assert_allclose(pasac, [-6.5, 1.5 - 10.0])  # Eq. (41): 10 * p_ref = 0.01 kg/s = 10 g
    # Eq. (42) prices the SOC the step ends at: 0.41 -> 0.39 pays 10 p_ref |0.39 - 0.4| / 0.4 = 0.25 g, 0.39 -> 0.41 none
    info = {**info, "soc_prev": np.array([0.41, 0.39]), "soc": np.array([0.39, 0.41]), "cost_omega": np.zeros(2)}
    out = he.training_reward(params, rew, info, 1.0, 1000.0, 0.0, p_ref=1e-3)
    np.testing.assert_allclose(out, [-2.0 - 0.25, -3.0])


def test_resume_refuses_changed_settings_and_finished_runs(tmp_path):
    args = tiny_args(tmp_path, total_episodes=16)
    runner.train(args, max_rounds=1)
    with pytest.raises(files.CheckpointError, match="gamma"):  # a silent change of settings mid-run
        runner.train(tiny_args(tmp_path, total_episodes=16, gamma=0.9), resume=True)
    with pytest.raises(files.CheckpointError, match="num_envs"):  # shapes never change, even when allowed
        runner.train(tiny_args(tmp_path, total_episodes=16, num_envs=4), resume=True, allow_changes=("num_envs",))
    with pytest.raises(files.CheckpointError, match="--allow-change zzz: not a setting"):
        runner.train(tiny_args(tmp_path, total_episodes=16), resume=True, allow_changes=("zzz",))
    for k, v in (("seed", 4), ("cycle", "whvc")):  # what the run is never changes, even when asked
        with pytest.raises(files.CheckpointError, match=f"{k} is fixed for the life of a run"):
            runner.train(tiny_args(tmp_path, total_episodes=16, **{k: v}), resume=True, allow_changes=(k,))
    other = tiny_args(tmp_path / "other", total_episodes=16, seed=3)
    runner.train(other, max_rounds=1)
    state, mine = tmp_path / "run" / "state.pt", (tmp_path / "run" / "state.pt").read_bytes()
    state.write_bytes((tmp_path / "other" / "run" / "state.pt").read_bytes())  # another seed's state copied in
    with pytest.raises(files.CheckpointError, match="trained with seed 3, the run's manifest.json says 0"):
        runner.train(tiny_args(tmp_path, total_episodes=16), resume=True)
    same = tiny_args(tmp_path / "same", total_episodes=16, gamma=0.9)  # same seed, cycle, algorithm; gamma 0.9
    runner.train(same, max_rounds=1)
    state.write_bytes((tmp_path / "same" / "run" / "state.pt").read_bytes())
    with pytest.raises(files.CheckpointError, match="trained with gamma 0.9, the run's manifest.json says 0.5"):
        runner.train(tiny_args(tmp_path, total_episodes=16), resume=True)
    state.write_bytes(mine)
    manifest = tmp_path / "run" / "manifest.json"
    kept = manifest.read_text()
    manifest.write_text(kept.replace('"lr": 0.0003', '"lr": 0.001'))  # a hand-edited manifest
    with pytest.raises(files.CheckpointError, match="trained with lr 0.0003, the run's manifest.json says 0.001"):
        runner.train(tiny_args(tmp_path, total_episodes=16, lr=1e-3), resume=True)
    manifest.write_text(kept)
    with pytest.raises(files.CheckpointError, match="8 episodes are done"):
        runner.train(tiny_args(tmp_path, total_episodes=8), resume=True, allow_changes=("total_episodes",))
    runner.train(tiny_args(tmp_path, total_episodes=16, gamma=0.9), resume=True, allow_changes=("gamma",))
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["args"]["gamma"] == 0.9 and manifest["changes"] == [{"round": 1, "gamma": [0.5, 0.9]}]


def test_resume_rebuilds_a_cut_log_from_the_checkpoint(tmp_path):
    full = tiny_args(tmp_path / "full", total_episodes=24)
    runner.train(full)
    part = tiny_args(tmp_path / "part", total_episodes=24)
    runner.train(part, max_rounds=2)
    log = tmp_path / "part" / "run" / "log.csv"
    log.write_text("".join(log.read_text().splitlines(keepends=True)[:4]) + "1,2,3")  # cut mid-row
    runner.train(part, resume=True)
    rows = _rows(log)
    assert [int(r["episode"]) for r in rows] == list(range(1, 25))  # none missing, none twice
    assert rows == _rows(tmp_path / "full" / "run" / "log.csv")


def test_one_run_at_a_time_in_a_run_dir(tmp_path):
    args = tiny_args(tmp_path, total_episodes=8)
    with runner.claimed(runner.run_dir_of(args)):
        with pytest.raises(files.CheckpointError, match="another process"):
            runner.train(args)
    runner.train(args)  # the lock is released with the first holder


def test_cli_user_errors_exit_2_with_one_line(tmp_path, capsys):
    run_dir = tmp_path / "run"
    export = tmp_path / "ship.pt"
    export.write_bytes(b"earlier result")
    common = ["train", "--cycle", "tiny", "--total-episodes", "8", "--num-envs", "8", "--run-dir", str(run_dir)]
    for extra, needle in ((["--tau", "3"], "tau: must lie in (0, 1]"),
                          (["--select-best", "maybe"], "--select-best"),
                          (["--learning-starts", "328"], "learning_starts: 328 is not below the run's 328 transitions"),
                          (["--export", str(export)], "exists; pass --force")):
        with pytest.raises(SystemExit) as exit_info:
            runner.main(common + extra)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert export.read_bytes() == b"earlier result" and not (run_dir / "log.csv").exists()
    for inside in (run_dir / "state.pt", run_dir / "sub" / "x.pt"):  # the run's own files are never an export
        with pytest.raises(SystemExit) as exit_info:
            runner.main(common + ["--export", str(inside)])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and "lies inside a run folder" in err, err
    assert not run_dir.exists()


def test_export_written_meanwhile_by_another_run_is_kept(tmp_path, monkeypatch):
    """The existence check at start is not enough: an export that appears while the run trains stays as it is."""
    export = tmp_path / "ship" / "x.pt"
    train = runner.train_many

    def train_while_another_exports(*a, **kw):
        out = train(*a, **kw)
        export.parent.mkdir(parents=True)
        export.write_bytes(b"the other run's export")
        return out

    monkeypatch.setattr(runner, "train_many", train_while_another_exports)
    with pytest.raises(SystemExit) as exit_info:
        runner.main(["train", "--cycle", "tiny", "--total-episodes", "8", "--num-envs", "8", "--batch-size", "32",
                 "--run-dir", str(tmp_path / "run"), "--progress", "false", "--export", str(export)])
    assert exit_info.value.code == 2
    assert export.read_bytes() == b"the other run's export" and not (tmp_path / "ship" / "x_log.csv").exists()


def test_train_help_shows_every_setting_docstring(capsys):
    """--help documents each setting of pasac_lag.Args and of runner.RunArgs, which extends it."""
    with pytest.raises(SystemExit) as exit_info:
        runner.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert exit_info.value.code == 0
    docs = cli.field_docs(runner.RunArgs)
    assert set(docs) == {f.name for f in dataclasses.fields(runner.RunArgs)}
    for name, doc in docs.items():
        assert cli.flag(name) in text and doc[:40] in text, name


@pytest.mark.parametrize("algo,lam_on_policy", [("pasac-lag", False), ("pasac-lag", True), ("pasac", False)])
def test_one_update_is_algorithm_1_lines_9_to_14(algo, lam_on_policy):
    """Agent.gradient_step against Alg. 1, l.9-14 written out line by line with nn.Module copies of the networks,
    autograd and torch.optim.Adam (the oracle of the pure update and its hand-written Adam)."""
    torch.manual_seed(0)
    args = pl.Args(algo=algo, batch_size=32, gamma=0.9, tau=0.1, lam_lr=0.05, cost_limit=0.1,
                   lam_on_policy=lam_on_policy, target_entropy=-3.0)
    agent = pl.Agent(args)
    lag = algo == "pasac-lag"
    agent.state["lam"] = torch.tensor(0.7 if lag else 0.0)
    agent.state["critics_target"] = {k: w + 0.1 * torch.randn_like(w) for k, w in agent.state["critics"].items()}
    before = runner.tree_map(torch.clone, agent.state)
    obs, act, rew, cost, obs_next = filled_buffer(cost=0.5).sample(32, torch.Generator().manual_seed(3))
    agent.gradient_step(obs, act, rew, cost, obs_next, torch.Generator().manual_seed(4))

    gen, lam, members = torch.Generator().manual_seed(4), float(before["lam"]), 3 if lag else 2
    actor = pl.Actor(6, 7, 64 if lag else 128, args.obs_offset, args.obs_scale)
    actor.load_state_dict({**actor.state_dict(), **before["actor"]})
    w = {k: v.clone().requires_grad_() for k, v in before["critics"].items()}
    w_target = before["critics_target"]
    log_alpha = before["log_alpha"]["log_alpha"].clone().requires_grad_()
    alpha = float(log_alpha.detach().exp())
    critic_opt, actor_opt = torch.optim.Adam(w.values(), lr=args.lr), torch.optim.Adam(actor.parameters(), lr=args.lr)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.lr)
    x = lambda s, a: torch.cat([actor.normalize(s), a], -1)
    with torch.no_grad():  # l.9: y = r + gamma (min_j Q_wj-(s', a') - alpha log pi(a'|s')); l.11: c + gamma Q_phi-(s', a')
        a_next, logp_next = sample(actor, obs_next, gen)
        q_next = [_q(w_target, m, x(obs_next, a_next)) for m in range(members)]
        y = rew + 0.9 * (torch.min(q_next[0], q_next[1]) - alpha * logp_next)
        y_c = cost + 0.9 * q_next[2] if lag else None
    q = [_q(w, m, x(obs, act)) for m in range(members)]  # l.10-11: squared errors
    loss = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean() + (((q[2] - y_c) ** 2).mean() if lag else 0.0)
    loss.backward()
    critic_opt.step()
    a_new, logp = sample(actor, obs, gen)  # l.12: ascent on min Q - alpha log pi - lam (Q_phi - eps), / (1 + lam)
    frozen = {k: v.detach() for k, v in w.items()}
    q_new = [_q(frozen, m, x(obs, a_new)) for m in range(members)]
    objective = torch.min(q_new[0], q_new[1]) - alpha * logp - (lam * (q_new[2] - 0.1) if lag else 0.0)
    (-objective.mean() / (1.0 + lam)).backward()
    actor_opt.step()
    alpha_loss = -(log_alpha * (logp.detach() - 3.0)).mean()  # SAC temperature step towards the target entropy
    alpha_loss.backward()
    alpha_opt.step()
    with torch.no_grad():  # l.13: w- <- tau w + (1 - tau) w-
        w_target = {k: 0.1 * w[k] + 0.9 * w_target[k] for k in w}
    if lag:  # l.14: lam <- max(0, lam - eta (eps - mean Q_phi)), Q_phi at the buffer's a_i or (ours) the policy's a~_i
        qc = (q_new[2] if lam_on_policy else _q(frozen, 2, x(obs, act))).detach().mean()  # phi after l.11
        lam = max(0.0, lam - 0.05 * (0.1 - float(qc)))

    close = lambda a, b: torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)  # noqa: E731
    for k in w:
        close(agent.state["critics"][k], w[k].detach())
        close(agent.state["critics_target"][k], w_target[k])
        close(agent.state["m"]["critics"][k], critic_opt.state[w[k]]["exp_avg"])  # Adam's moments too
        close(agent.state["v"]["critics"][k], critic_opt.state[w[k]]["exp_avg_sq"])
    for k, p in actor.named_parameters():
        close(agent.state["actor"][k], p.detach())
        close(agent.state["m"]["actor"][k], actor_opt.state[p]["exp_avg"])
        close(agent.state["v"]["actor"][k], actor_opt.state[p]["exp_avg_sq"])
    close(agent.state["log_alpha"]["log_alpha"], log_alpha.detach())
    close(agent.state["m"]["log_alpha"]["log_alpha"], alpha_opt.state[log_alpha]["exp_avg"])
    assert agent.lam == pytest.approx(lam, rel=1e-5, abs=1e-7)
    assert lam != 0.7 or not lag  # the multiplier moved


def test_validation_episodes_are_not_the_reported_runs():
    params = hm.HEVParams()
    actor = lambda obs: hm.encode_action(params, np.zeros(len(obs), int), np.ones(len(obs), int), np.full(len(obs), 0.3))
    val = evaluation.validate(evaluation.rl_policy(actor), "tiny", params)
    _, info = he.HEVVecEnv(evaluation.N_VALIDATION, he.EnvConfig(cycle="tiny")).reset(seed=evaluation.VALIDATION_SEED)
    assert val["start"] == info["start"].tolist() and val["soc_start"] == info["soc"].tolist()
    assert len(set(val["start"])) > 1 and len(set(val["soc_start"])) > 1  # random starts, never the nominal run
    assert evaluation.validate(evaluation.rl_policy(actor), "tiny", params) == val  # the same episodes every round


def test_validation_over_several_cycles_is_the_mean_over_all_their_episodes():
    params = hm.HEVParams()
    actor = lambda obs: hm.encode_action(params, np.zeros(len(obs), int), np.ones(len(obs), int),  # noqa: E731
                                         np.full(len(obs), 0.3))
    one, two = (evaluation.validate(evaluation.rl_policy(actor), c, params, n=3) for c in ("tiny", "micro0"))
    both = evaluation.validate(evaluation.rl_policy(actor), ("tiny", "micro0"), params, n=3)
    assert evaluation.validate(evaluation.rl_policy(actor), ("tiny",), params, n=3) == one
    assert both["start"] == one["start"] + two["start"] and both["soc_start"] == one["soc_start"] + two["soc_start"]
    for k in ("fuel_kg", "cost", "score"):
        assert both[k] == pytest.approx((one[k] + two[k]) / 2, rel=1e-12)
    assert two["cost"] > one["cost"] >= 0  # 0.3 engine torque in first gear over-speeds at micro0's 90 km/h


def test_validation_cycles_are_the_training_cycle_or_generated_never_a_reported_one(tmp_path):
    runner.check_args(tiny_args(tmp_path, validation=("tiny", "micro0", "micro7")))
    runner.check_args(tiny_args(tmp_path, cycle="whvc", validation=("whvc", "micro1")))
    for name in ("hd_udds", "whvc_full", "HHDDT-transient", "whvc"):
        with pytest.raises(ValueError, match=r"validation: .* is a reported cycle"):
            runner.check_args(tiny_args(tmp_path, validation=(name,)))
    with pytest.raises(ValueError, match="unknown cycle 'nope'"):
        runner.check_args(tiny_args(tmp_path, validation=("nope",)))


def test_a_run_scores_each_round_on_its_validation_cycles(tmp_path):
    args = tiny_args(tmp_path, validation=("tiny", "micro0"), total_episodes=8)
    runner.train(args)
    with open(tmp_path / "run" / "log.csv") as f:
        row = next(csv.DictReader(f))
    act, meta = policies.load_policy(tmp_path / "run" / "policy.pt")  # the last (here: the only) round's actor
    policy = evaluation.rl_policy(act)
    val = evaluation.validate(policy, ("tiny", "micro0"), hm.HEVParams(loss_on_regen=meta["loss_on_regen"]))
    assert float(row["val_score"]) == pytest.approx(val["score"], rel=1e-6)
    assert float(row["val_score"]) != pytest.approx(evaluation.validate(policy, "tiny", hm.HEVParams())["score"])


def test_validation_episodes_are_no_training_runs_episodes():
    """Training run ``seed`` resets its num_envs environments with seeds seed * 1000 + i; validation draws from its
    own seed, so no validation episode (start, SOC) is a first episode of seeds 0-9."""
    idle = evaluation.rl_policy(lambda o: np.zeros((len(o), 7)))
    val = {tuple(x) for x in zip(*(evaluation.validate(idle, "whvc", hm.HEVParams())[k]
                                   for k in ("start", "soc_start")))}
    for seed in range(10):
        _, info = he.HEVVecEnv(20, he.EnvConfig(cycle="whvc")).reset(seed=seed * 1000)
        assert not val & set(zip(info["start"].tolist(), info["soc"].tolist())), seed


def test_time_limit_transitions_store_the_true_last_state(tmp_path):
    runner.train(tiny_args(tmp_path, total_episodes=16, learning_starts=600))  # 656 transitions: few updates
    buf = torch.load(tmp_path / "run" / "state.pt", weights_only=True)["buffer"]
    # SOC moves by well under 0.02 per 1 s step; a reset observation stored as s_{t+1} would jump up to 0.4
    assert float((buf["obs_next"][:, 3] - buf["obs"][:, 3]).abs().max()) < 0.02


def test_shielded_training_stores_only_admissible_actions(tmp_path):
    rows = runner.train(tiny_args(tmp_path, total_episodes=16, shield=True))["log"]
    buf = torch.load(tmp_path / "run" / "state.pt", weights_only=True)["buffer"]
    plain = tiny_args(tmp_path / "plain", total_episodes=16)
    runner.train(plain)
    plain_buf = torch.load(tmp_path / "plain" / "run" / "state.pt", weights_only=True)["buffer"]
    assert float(plain_buf["cost"].sum()) > 0  # the warm-up's random actions violate without the shield
    infeasible = sum(float(r["infeasible"]) for r in rows)  # steps where no admissible action existed
    assert float(buf["cost"].sum()) <= 3 * infeasible < float(plain_buf["cost"].sum())  # <= 3 indicators a step


def test_paper_preset_is_algorithm_1_as_printed():
    paper, project = tracks.args_for("paper", seed=2), tracks.args_for()
    assert (paper.soc_value, paper.lam_on_policy, paper.learning_starts, paper.select_best, paper.loss_on_regen,
            paper.preset, paper.seed) == (0.0, False, 0, False, False, "paper", 2)
    assert paper.total_episodes == 3000 == math.ceil(paper.total_episodes / paper.num_envs) * paper.num_envs
    assert paper.updates_per_transition == 1.0  # Alg. 1, l.8-14: one gradient step per transition
    assert paper.gamma == 0.99 and project.gamma == 0.5  # silent in the paper: the SAC convention; ours
    assert (project.soc_value, project.lam_on_policy, project.select_best, project.loss_on_regen) == (
        hm.K_EQ, True, True, True)
    assert runner.run_dir_of(paper) == Path("runs/paper/pasac-lag_whvc_seed2")
    with pytest.raises(ValueError, match="preset"):
        tracks.args_for("papr")
    # the project track's micro-trip protocol (decisions 22, 23a-23c); the paper trains and validates on WHVC alone
    assert paper.mix == paper.validation == ()
    assert (project.total_episodes, project.updates_per_transition, project.learning_starts) == (1024, 1.0, 0)
    assert project.mix == cycles.MIX and project.validation == cycles.VALIDATION and "whvc" not in cycles.MIX
    assert tracks.args_for(cycle="tiny").mix == tracks.args_for(cycle="tiny").validation == ()  # another cycle: itself alone
    assert tracks.args_for(cycle="tiny", mix=("x",)).mix == ("x",) and tracks.args_for(cycle="WHVC").mix == cycles.MIX


def test_a_name_list_flag_alone_is_the_empty_list():
    parser = cli.Parser()
    cli.add_fields(parser, runner.RunArgs)
    ns = parser.parse_args(["--mix", "--validation", "--seed", "3"])
    args = cli.build(runner.RunArgs, ns)
    assert (args.mix, args.validation, args.seed) == ((), (), 3)
    assert cli.build(runner.RunArgs, parser.parse_args(["--mix", "micro1000"])).mix == ("micro1000",)
    with pytest.raises(SystemExit):
        parser.parse_args(["--obs-scale"])  # a tuple of numbers needs its numbers


def test_resume_of_a_run_saved_before_the_mix_and_validation_keeps_them_empty(tmp_path):
    """A manifest without ``mix`` / ``validation`` (written before they existed) resumes as that run trained: on the
    training cycle alone (``runner.BEFORE_SETTING``), not on today's defaults; asking for today's is a change."""
    args = tiny_args(tmp_path, cycle="whvc", total_episodes=32, num_envs=16, learning_starts=20_000)  # none in round 1
    runner.train(args, max_rounds=1)
    manifest = tmp_path / "run" / "manifest.json"
    saved = json.loads(manifest.read_text())
    for k in ("mix", "validation"):
        del saved["args"][k]
    manifest.write_text(json.dumps(saved))
    resumed = runner._cli_args({"run_dir": str(tmp_path / "run")}, resume=True)
    assert resumed.mix == resumed.validation == ()
    with pytest.raises(files.CheckpointError, match="would change mix"):
        runner.train(dataclasses.replace(args, mix=cycles.MIX), resume=True)


def test_resume_rewrites_the_best_policy_of_the_checkpoint(tmp_path):
    args = tiny_args(tmp_path, total_episodes=24)
    runner.train(args, max_rounds=2)
    best = tmp_path / "run" / "policy_best.pt"
    saved = torch.load(tmp_path / "run" / "state.pt", weights_only=True)["best"]
    best.write_bytes(b"a best policy of rounds after the checkpoint")  # what an abandoned continuation leaves
    runner.train(args, max_rounds=0, resume=True)
    torch.testing.assert_close(torch.load(best, weights_only=True)["actor"], saved["actor"])


def test_validation_score_against_a_plain_loop():
    params = hm.HEVParams()
    actor = lambda obs: hm.encode_action(params, np.zeros(len(obs), int), np.ones(len(obs), int), np.full(len(obs), 0.3))
    env = he.HEVVecEnv(3, he.EnvConfig(cycle="tiny"), params)  # the oracle: the episodes driven by hand
    obs, info = env.reset(seed=7)
    soc_start, fuel, psi = info["soc"], np.zeros(3), np.zeros(3)
    for _ in range(env.cursor.n_steps):
        obs, _, cost, _, _, info = env.step(actor(obs))
        fuel, psi = fuel + info["fuel_rate"] * env.cursor.dt, psi + cost
    val = evaluation.validate(evaluation.rl_policy(actor), "tiny", params, n=3, seed=7)
    assert val["fuel_kg"] == fuel.mean() and val["cost"] == psi.mean()
    assert val["score"] == (psi + fuel + hm.K_EQ * (soc_start - info["soc"])).mean()


def test_resume_refuses_a_cycle_edited_since_the_run_started(tmp_path):
    trace = tmp_path / "mine.csv"
    speeds = lambda k: "".join(f"{t},{min(t, 30 - t) * k}\n" for t in range(31))  # noqa: E731 (0 at both ends)
    trace.write_text("time_s,speed_kmh\n" + speeds(2.0))
    args = tiny_args(tmp_path, cycle=str(trace), total_episodes=16)
    runner.train(args, max_rounds=1)
    assert torch.load(tmp_path / "run" / "state.pt", weights_only=True)["cycle_digest"] == \
        cycles.load(str(trace)).digest
    trace.write_text("time_s,speed_kmh\n" + speeds(2.5))  # edited in place
    log = (tmp_path / "run" / "log.csv").read_text()
    with pytest.raises(files.CheckpointError, match="its file changed since the run started"):
        runner.train(args, resume=True)
    assert (tmp_path / "run" / "log.csv").read_text() == log  # nothing rewritten before the checks


def test_divergence_stops_the_run_with_its_round_and_keeps_the_last_good_state(tmp_path, monkeypatch):
    args = tiny_args(tmp_path, total_episodes=24)
    runner.train(args, max_rounds=1)
    good = (tmp_path / "run" / "state.pt").read_bytes()
    real = pl.update

    def blows_up(agent, state, *batch):
        new, logs = real(agent, state, *batch)
        return {**new, "lam": new["lam"] * float("nan")}, logs

    monkeypatch.setattr(pl, "update", blows_up)
    with pytest.raises(pl.DivergenceError, match=r"diverged in round 2: lam, .* not finite \(lr 0.0003"):
        runner.train(args, resume=True)
    assert (tmp_path / "run" / "state.pt").read_bytes() == good  # the last good checkpoint stays
    monkeypatch.undo()
    assert runner.train(args, resume=True)["policy"] is not None  # and resumes
    ckpt = torch.load(tmp_path / "run" / "policy.pt", weights_only=True)
    ckpt["actor"]["mu.weight"][0, 0] = float("nan")
    torch.save(ckpt, tmp_path / "nan.pt")
    with pytest.raises(files.CheckpointError, match=r"nan.pt: actor weights mu.weight are not finite"):
        policies.load_policy(tmp_path / "nan.pt")


@pytest.mark.parametrize("seeds", [1, 2])
def test_divergence_found_at_a_round_end_names_that_round(tmp_path, monkeypatch, seeds):
    """A state that goes non-finite by the end of round 2 (actions still finite) is named as round 2, alone and in
    a lockstep of two seeds; its state.pt stays round 1's."""
    real = runner.end_round

    def poisoned(run, episodes, qc):
        if run.tr.round == 2:
            run.tr.agent.state["lam"] = torch.tensor(float("nan"))
        real(run, episodes, qc)
    monkeypatch.setattr(runner, "end_round", poisoned)
    runs = [tiny_args(tmp_path / f"s{s}", seed=s, total_episodes=24) for s in range(seeds)]
    with pytest.raises(pl.DivergenceError, match=r"s0/run: diverged in round 2: lam not finite \(lr"):
        runner.train_many(runs)
    assert torch.load(tmp_path / "s0" / "run" / "state.pt", weights_only=True)["round"] == 1


def test_cli_fills_a_seed_template_from_seed_and_refuses_partial_rounds(tmp_path, capsys):
    common = ["train", "--cycle", "tiny", "--num-envs", "8", "--batch-size", "32", "--progress", "false"]
    runner.main(common + ["--total-episodes", "8", "--seed", "3", "--run-dir", str(tmp_path / "r{seed}"),
                      "--export", str(tmp_path / "x_{seed}.pt")])
    assert (tmp_path / "r3" / "log.csv").is_file() and (tmp_path / "x_3.pt").is_file()
    assert not list(tmp_path.glob("*{seed}*"))
    with pytest.raises(SystemExit) as exit_info:  # 4 episodes in rounds of 3 would train 6
        runner.main(["train", "--cycle", "tiny", "--num-envs", "3", "--total-episodes", "4", "--run-dir",
                 str(tmp_path / "odd")])
    assert exit_info.value.code == 2 and "must be a multiple of num_envs" in capsys.readouterr().err


def test_qc_clip_reads_q_phi_at_zero_where_it_is_negative():
    """The departure ``qc_clip``: l.14 reads max(Q_phi, 0); a negative Q_phi (estimation error: c >= 0) then leaves
    lam where it is, where Alg. 1 as printed lowers it."""
    batch = filled_buffer(cost=0.0).sample(64, torch.Generator().manual_seed(3))
    lams = {}
    for clip in (False, True):
        torch.manual_seed(0)
        agent = pl.Agent(pl.Args(batch_size=64, lam_on_policy=False, lam_lr=0.1, qc_clip=clip))
        agent.state["lam"] = torch.tensor(1.0)
        agent.state["critics"]["biases.2"][2] -= 5.0  # Q_phi about -5 everywhere
        lams[clip] = float(agent.step(agent.state, *batch, torch.zeros(64, 7), torch.zeros(64, 7))[0]["lam"])
    assert lams[True] == 1.0 and lams[False] < 0.6


def test_lam_episode_lr_steps_lam_once_a_round_on_the_measured_cost(tmp_path):
    """The departure ``lam_episode_lr``: l.14 off; after each round lam <- max(0, lam + rate (mean episode cost -
    eps x steps)), the round's episodes as logged."""
    args = tiny_args(tmp_path, total_episodes=16, lam_episode_lr=0.01, cost_limit=0.01)
    seen = []
    run = pl.train(args, on_round=lambda tr, episodes, qc: seen.append((float(tr.agent.state["lam"]),
                                                                        float(episodes["cost"].mean()))))
    steps, lam = run.env.cursor.n_steps, 0.0
    for got, cost in seen:
        lam = max(0.0, lam + 0.01 * (cost - 0.01 * steps))
        assert got == pytest.approx(lam, rel=1e-6)
    assert seen[-1][0] > 0


def test_a_resume_keeps_the_fraction_of_a_gradient_step_owed(tmp_path):
    """3 envs at half a step per transition owe 1.5 steps a lockstep step, so a round of tiny's 41 steps ends owing
    half a step; the resumed run must pay it, as the uninterrupted run does (the same updates, the same weights)."""
    kw = dict(num_envs=3, total_episodes=6, updates_per_transition=0.5, learning_starts=0)
    whole = runner.train(tiny_args(tmp_path / "whole", **kw))
    cut = tiny_args(tmp_path / "cut", **kw)
    runner.train(cut, max_rounds=1)
    resumed = runner.train(cut, resume=True)
    assert int(resumed["log"][-1]["updates"]) == int(whole["log"][-1]["updates"]) == 123  # 2 x 41 x 1.5
    mine, theirs = (torch.load(out["policy"], weights_only=True)["actor"] for out in (resumed, whole))
    assert all(torch.equal(mine[k], theirs[k]) for k in theirs)
