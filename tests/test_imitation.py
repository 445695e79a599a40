"""The warm start by imitation of ECMS (``imitation.py``, ``Args.warm_start``)."""
import json

import numpy as np
import pytest
import torch

import baselines
import hev_model as hm
import imitation
import pasac_lag as pl
import runner
from test_pasac_lag import tiny_args


@pytest.fixture(scope="module")
def demos():
    return imitation.demonstrations(baselines.ECMS(), ("whvc",), hm.HEVParams(), 4, 0, steps=300)


def test_demonstrations_are_the_teachers_choices_on_its_own_episodes(demos):
    obs, action = demos
    assert obs.shape == (1200, hm.OBS_DIM) and action.shape == (1200, hm.ACTION_DIM)
    assert len(np.unique(obs[:4, 3])) == 4  # four episodes from the reset distribution: four initial SOCs
    shift = hm.SHIFTS[action[:, :hm.N_DISCRETE].argmax(1)]
    assert 0 < np.mean(shift != 0) < 0.2  # shifts are rare: what the class balance is for


def test_clone_makes_the_greedy_actor_choose_as_the_teacher(demos):
    obs, action = demos
    tr = pl.start(runner.args_for("project", mix=()))
    before = {k: v.clone() for k, v in tr.agent.state["actor"].items()}
    gen, rng = tr.gen.get_state(), torch.get_rng_state()
    fit = imitation.clone(tr.agent, obs, action, 100, 0, batch_size=256)
    assert torch.equal(tr.gen.get_state(), gen) and torch.equal(torch.get_rng_state(), rng)  # the run's draws
    assert not torch.equal(tr.agent.state["actor"]["mu.weight"], before["mu.weight"])
    greedy = tr.agent.act(obs)  # through the agent's state: the fit is where Alg. 1 starts from
    choice = greedy[:, :hm.N_DISCRETE].argmax(1) == action[:, :hm.N_DISCRETE].argmax(1)
    shifts = hm.SHIFTS[action[:, :hm.N_DISCRETE].argmax(1)] != 0
    assert choice.mean() > 0.8 and choice[shifts].mean() > 0.4, fit
    assert np.abs(greedy[:, hm.N_DISCRETE] - action[:, hm.N_DISCRETE]).mean() < 0.15
    assert fit["choice"] == pytest.approx(choice.mean(), abs=1e-6) and fit["shift"] == pytest.approx(
        choice[shifts].mean(), abs=1e-6)
    again = pl.start(runner.args_for("project", mix=()))
    assert imitation.clone(again.agent, obs, action, 100, 0, batch_size=256) == fit  # same seed, same fit
    other = pl.start(runner.args_for("project", mix=()))
    assert imitation.clone(other.agent, obs, action, 100, 1, batch_size=256) != fit  # the seed orders the batches
    still = ~shifts  # the steps without a shift alone
    assert imitation.clone(other.agent, obs[still], action[still], 1, 0)["shift"] is None  # JSON null, never NaN


def test_a_bounded_clone_keeps_its_mean_where_tanh_is_unsaturated_and_still_chooses_as_the_teacher(demos):
    obs, action = demos
    fits = {}
    for bound in (None, 1.5):
        tr = pl.start(runner.args_for("project", mix=()))
        fits[bound] = imitation.clone(tr.agent, obs, action, 100, 0, batch_size=256, mu_bound=bound)
        x = torch.as_tensor(obs, dtype=torch.float32)
        mu, _ = torch.func.functional_call(tr.agent.actor, tr.agent.state["actor"], (x,))
        fits[bound]["mu"] = float(mu.detach().abs().max(1).values.median())
    assert fits[None]["mu"] > 3.0 and fits[1.5]["mu"] < 2.0, fits
    assert fits[1.5]["choice"] > 0.8, fits


def test_unbalanced_cloning_never_learns_to_shift(demos, monkeypatch):
    """The reason for the class weights: without them the fit scores "no shift" nearly everywhere."""
    obs, action = demos
    monkeypatch.setattr(imitation.torch, "bincount", lambda c, minlength: torch.ones(minlength))
    fit = imitation.clone(pl.start(runner.args_for("project", mix=())).agent, obs, action, 100, 0, batch_size=256)
    assert fit["shift"] < 0.25


def test_a_warm_started_run_records_its_fit_and_refuses_an_unknown_teacher(tmp_path):
    args = tiny_args(tmp_path, warm_start="ecms", total_episodes=8)
    runner.train(args)
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["args"]["warm_start"] == "ecms" and manifest["warm_start"]["samples"] == 8 * 41
    assert manifest["warm_start"]["choice"] > 0.5
    with pytest.raises(ValueError, match="warm_start: expected '' or one of"):
        runner.check_args(tiny_args(tmp_path, warm_start="dp"))
    cold = tiny_args(tmp_path, run_dir=str(tmp_path / "cold"), total_episodes=8)
    runner.train(cold)
    assert "warm_start" not in json.loads((tmp_path / "cold" / "manifest.json").read_text())


def test_the_warm_start_is_the_seeds_and_leaves_the_runs_draws_alone(tmp_path):
    args = tiny_args(tmp_path, warm_start="ecms")
    runs = [pl.start(args) for _ in range(2)] + [pl.start(tiny_args(tmp_path, warm_start="ecms", seed=1))]
    cold = pl.start(tiny_args(tmp_path))
    fits = [imitation.warm_start(tr) for tr in runs]
    assert fits[0] == fits[1] and fits[0] != fits[2]  # same seed, same demonstrations and fit; another seed, others
    assert all(torch.equal(runs[0].agent.state["actor"][k], runs[1].agent.state["actor"][k])
               for k in runs[0].agent.state["actor"])
    snapshot = cold.env.snapshot()
    for k, v in runs[0].env.snapshot().items():  # the training envs: where the run's first episodes start
        assert v == snapshot[k] if k == "rngs" else np.array_equal(v, snapshot[k]), k
    assert runs[0].rng.bit_generator.state == cold.rng.bit_generator.state
    assert torch.equal(runs[0].gen.get_state(), cold.gen.get_state())
    obs, _ = imitation.demonstrations(baselines.ECMS(), ("tiny", "tiny"), runs[0].params, 8, 0, steps=1)
    soc0 = obs[:, 3]  # each block of episodes from its own seeds, none the training run's own first episodes
    assert len(np.unique(soc0)) == 16 and not np.isin(soc0, cold.env.soc).any()


def test_a_run_older_than_the_setting_resumes_and_the_setting_never_changes_on_resume(tmp_path):
    args = tiny_args(tmp_path, total_episodes=24)
    runner.train(args, max_rounds=1)
    path = tmp_path / "run" / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["args"]["warm_start"]  # as a run saved before the setting existed
    path.write_text(json.dumps(manifest))
    runner.train(args, resume=True, max_rounds=1)  # its state.pt now records warm_start ''
    with pytest.raises(runner.CheckpointError, match="warm_start is fixed for the life of a run"):
        runner.train(tiny_args(tmp_path, total_episodes=24, warm_start="ecms"), resume=True,
                     allow_changes=("warm_start",))
    runner.train(args, resume=True)


def test_the_critics_warm_up_moves_the_critics_alone_and_alg1_then_starts_afresh(tmp_path):
    args = tiny_args(tmp_path, warm_start="ecms+critics")
    tr = pl.start(args)
    imitation.clone(tr.agent, *imitation.demonstrations(baselines.ECMS(), ("tiny",), tr.params, 8, 0), 5, 0)
    before = {g: {k: v.clone() for k, v in tr.agent.state[g].items()} for g in ("actor", "critics", "log_alpha")}
    moments = {m: {g: {k: v.clone() for k, v in tr.agent.state[m][g].items()} for g in ("actor", "log_alpha")}
               for m in ("m", "v")}
    lam, gen = tr.agent.state["lam"].clone(), tr.gen.get_state()
    fit = imitation.warm_up_critics(tr, n_envs=4)  # fewer episodes than the run has environments
    state = tr.agent.state
    assert fit == {"critic_steps": 4 * 41} and tr.buffer.size == 4 * 41  # the clone's own episodes, in D
    narrowed = {k: v for k, v in before["actor"].items() if not k.startswith("log_std")}
    assert all(torch.equal(state["actor"][k], v) for k, v in narrowed.items())  # the clone's mean, held
    assert torch.equal(state["log_alpha"]["log_alpha"], before["log_alpha"]["log_alpha"])
    _, log_std = torch.func.functional_call(tr.agent.actor, state["actor"], (torch.as_tensor(tr.obs),))
    assert torch.allclose(log_std, torch.full_like(log_std, imitation.CLONE_LOG_STD))  # sigma as a trained actor's
    assert all(torch.equal(state[m][g][k], v) for m in moments for g in moments[m] for k, v in moments[m][g].items())
    assert torch.equal(state["lam"], lam) and float(state["step"]) == 0  # Alg. 1's first step is a fresh Adam's
    assert not torch.equal(state["critics"]["weights.0"], before["critics"]["weights.0"])
    assert not torch.equal(state["critics_target"]["weights.0"], before["critics"]["weights.0"])  # l.13 too
    assert torch.equal(tr.gen.get_state(), gen) and tr.env_steps == 0 and tr.round == 0  # the run's own: untouched
    again = pl.start(args)
    imitation.clone(again.agent, *imitation.demonstrations(baselines.ECMS(), ("tiny",), again.params, 8, 0), 5, 0)
    imitation.warm_up_critics(again, n_envs=4)
    assert all(torch.equal(again.agent.state["critics"][k], v) for k, v in state["critics"].items())  # same seed


def test_a_run_warm_started_with_its_critics_records_their_steps(tmp_path):
    runner.train(tiny_args(tmp_path, warm_start="ecms+critics", total_episodes=8))
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["warm_start"]["critic_steps"] == 8 * 41 and manifest["warm_start"]["samples"] == 8 * 41
