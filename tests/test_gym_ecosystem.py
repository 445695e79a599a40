"""The environment as a Gymnasium citizen: registration, checkers, pickling, wrappers, the vector env.

Oracles: Gymnasium's own env checker and its ``SyncVectorEnv`` (the reference semantics of autoreset and
batched infos), the SOC price worked by hand, and sums over an episode recomputed from the step infos.
Stable-Baselines3 is optional (requirements-sb3.txt): its tests skip with the reason when it is absent.
"""
import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import hev_env as he
from pasac_lag_hev import hev_gym as hg
import hev_model as hm
import tracks

REPO = Path(__file__).resolve().parents[1]
P = hm.HEVParams()


def random_actions(n, shape=(), seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, *shape, hm.ACTION_DIM)).astype(np.float32)


def test_make_registered_env_float32_and_pickle():
    env = gym.make("HEVTruck-v0", cycle="tiny")
    assert env.spec.id == "HEVTruck-v0" and isinstance(env.unwrapped, hg.GymHEVEnv)
    assert env.observation_space.dtype == np.float32 and env.action_space.dtype == np.float32
    obs, _ = env.reset(seed=3)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    actions = random_actions(40)  # tiny: 41 steps per episode
    for a in actions[:20]:
        env.step(a)
    twin = pickle.loads(pickle.dumps(env))  # the copy continues exactly as the original
    for a in actions[20:]:
        out, out_twin = env.step(a), twin.step(a)
        np.testing.assert_array_equal(out[0], out_twin[0])
        assert out[1:4] == out_twin[1:4] and out[4]["cost"] == out_twin[4]["cost"]


@pytest.mark.parametrize("reward", ["eq36", "soc_price"])
def test_gymnasium_checker_passes_without_warnings(reward):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("HEVTruck-v0", reward=reward).unwrapped)


def test_make_kwargs_cycle_path_and_bad_values(tmp_path):
    path = tmp_path / "mine.csv"
    path.write_text("time_s,speed_kmh\n" + "".join(f"{t},{v}\n" for t, v in enumerate([0, 3.6, 7.2, 3.6, 0])))
    env = gym.make("HEVTruck-v0", cycle=str(path))
    assert env.unwrapped.env.n_steps == 4
    with pytest.raises(ValueError, match="reward must be one of eq36, soc_price"):
        gym.make("HEVTruck-v0", reward="fuel")
    with pytest.raises(ValueError, match="unknown cycle 'nope'"):
        gym.make("HEVTruck-v0", cycle="nope")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['soc_0'\]; valid keys: soc0, start"):
        env.reset(options={"soc_0": 0.5})


def test_safety_gymnasium_style_id_steps_six_tuple():
    """HEVTruckSafe-v0 steps Safety-Gymnasium's 6-tuple, the cost in info as its cost_sum; the same from wrapped
    HEVTruck-v0 envs with SafeStep outermost (Gymnasium's wrappers inside see 5-tuples)."""
    env = gym.make("HEVTruckSafe-v0", cycle="tiny")
    wrapped = hg.SafeStep(gym.wrappers.RecordEpisodeStatistics(hg.EpisodeCost(gym.make("HEVTruck-v0", cycle="tiny"))))
    env.reset(seed=0)
    wrapped.reset(seed=0)
    for a in random_actions(41, seed=2):
        obs, reward, cost, terminated, truncated, info = env.step(a)
        assert "cost" not in info and cost == info["cost_sum"]  # Safety-Gymnasium's names
        assert cost == info["cost_omega"] + info["cost_tm"] + info["cost_soc"]
        w_obs, w_reward, w_cost, *_, w_info = wrapped.step(a)
        np.testing.assert_array_equal(w_obs, obs)
        assert (w_reward, w_cost, w_info["cost_sum"]) == (reward, cost, cost) and "cost" not in w_info
    assert truncated and w_info["episode_cost"] > 0 and "episode" in w_info  # both wrappers' episode statistics


def phi_by_hand(soc):
    """Phi(SOC) = 0.45 * (x - x^2 / 0.4), x = SOC - 0.6: price 0.9 kg at SOC 0.4, 0 at 0.8 (decision 15,
    docs/decisions.md)."""
    x = soc - 0.6
    return 0.45 * (x - x * x / 0.4)


def test_soc_price_by_hand_equals_the_kwarg():
    np.testing.assert_allclose(he.soc_potential(P, np.array([0.4, 0.6, 0.8])), [-0.135, 0.0, 0.045], atol=1e-15)
    h = 1e-6  # the price is the derivative: 0.9 kg at SOC_min, 0.45 at the centre, 0 at SOC_max
    price = (he.soc_potential(P, np.array([0.4, 0.6, 0.8]) + h) - he.soc_potential(P, np.array([0.4, 0.6, 0.8]))) / h
    np.testing.assert_allclose(price, [0.9, 0.45, 0.0], atol=1e-5)
    plain = gym.make("HEVTruck-v0", cycle="tiny")
    priced = gym.make("HEVTruck-v0", cycle="tiny", reward="soc_price")
    for e in (plain, priced):
        e.reset(seed=5)
    total_plain = total_priced = 0.0
    for a in random_actions(41, seed=2):
        _, r, *_, info = plain.step(a)
        _, r_priced, *_, _ = priced.step(a)
        by_hand = r - (phi_by_hand(info["soc_prev"]) - phi_by_hand(info["soc"])) * 1000.0
        np.testing.assert_allclose(r_priced, by_hand, rtol=1e-12)
        total_plain, total_priced = total_plain + r, total_priced + r_priced
        soc_start = info["soc_prev"] if total_plain == r else soc_start
    # telescoping: the episode adds Phi(SOC_end) - Phi(SOC_start)
    np.testing.assert_allclose(total_priced - total_plain, (phi_by_hand(info["soc"]) - phi_by_hand(soc_start)) * 1e3)


def test_scale_observation_constants_and_space():
    assert tracks.OBS_OFFSET == (0.0, 0.0, 0.0, 0.6, 2.0, 0.5) and tracks.OBS_SCALE == (15.0, 1.0, 2000.0, 0.2, 3.0, 1.0)
    env = hg.ScaleObservation(gym.make("HEVTruck-v0"))
    raw, _ = env.unwrapped.reset(seed=1, options={"start": 100, "soc0": 0.7})
    scaled, _ = env.reset(seed=1, options={"start": 100, "soc0": 0.7})
    v, a, t_w, soc, i_g, clutch = raw.astype(float)
    np.testing.assert_allclose(scaled, [v / 15, a, t_w / 2000, (soc - 0.6) / 0.2, (i_g - 2) / 3, clutch - 0.5],
                               rtol=1e-6)
    assert env.observation_space.contains(scaled) and scaled.dtype == np.float32


def test_episode_cost_totals_at_the_end_only():
    env = hg.EpisodeCost(gym.make("HEVTruck-v0", cycle="tiny"))
    for episode in range(2):
        env.reset(seed=episode)
        infos, done = [], False
        for a in random_actions(41, seed=episode):
            *_, terminated, truncated, info = env.step(a)
            infos.append(info)
            done = terminated or truncated
        assert done and all("episode_cost" not in i for i in infos[:-1])
        last = infos[-1]
        assert last["episode_cost"] == sum(i["cost"] for i in infos) > 0  # random actions do violate
        for name in ("omega", "tm", "soc"):
            assert last[f"episode_psi_{name}"] == sum(i[f"cost_{name}"] for i in infos)
        np.testing.assert_allclose(last["episode_fuel_kg"], sum(i["fuel_rate"] for i in infos) * 1.0)


@pytest.mark.parametrize("random_reset", [False, True])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_matches_sync_vector_env(mode, random_reset):
    """Against Gymnasium's SyncVectorEnv of GymHEVEnv, seeded alike (env i from seed + i, Gymnasium's convention),
    on fixed and on random resets (the autoresets' episodes included): same obs, rewards, flags, costs, finals, and
    the same info keys with their ``_key`` masks."""
    cfg = he.EnvConfig(cycle="tiny", random_reset=random_reset)
    n = 3
    ours = gym.make_vec("HEVTruck-v0", num_envs=n, config=cfg, reward="soc_price", autoreset_mode=mode)
    ref = gym.vector.SyncVectorEnv([lambda: hg.GymHEVEnv(config=cfg, reward="soc_price")] * n, autoreset_mode=mode)
    assert isinstance(ours, hg.HEVVectorEnv) and ours.metadata["autoreset_mode"] == mode
    assert ours.observation_space == ref.observation_space and ours.action_space == ref.action_space
    np.testing.assert_array_equal(ours.reset(seed=0)[0], ref.reset(seed=0)[0])
    ends = 0
    for a in random_actions(2 * 41 + 5, (n,), seed=7):
        o, r, term, trunc, info = ours.step(a)
        o_ref, r_ref, term_ref, trunc_ref, info_ref = ref.step(a)
        np.testing.assert_array_equal(o, o_ref)
        np.testing.assert_allclose(r, r_ref, rtol=1e-12)
        np.testing.assert_array_equal(term, term_ref)
        np.testing.assert_array_equal(trunc, trunc_ref)
        assert set(info) == set(info_ref)
        if "cost" in info_ref:
            np.testing.assert_array_equal(info["cost"], info_ref["cost"])
            np.testing.assert_array_equal(info["_cost"], info_ref["_cost"])
        if "final_obs" in info_ref:
            ends += 1
            np.testing.assert_array_equal(info["_final_obs"], info_ref["_final_obs"])
            np.testing.assert_array_equal(np.stack(info["final_obs"]), np.stack(info_ref["final_obs"]))
            np.testing.assert_array_equal(info["final_info"]["cost"], info_ref["final_info"]["cost"])
        ends += int(mode == AutoresetMode.NEXT_STEP and trunc.all())
    assert ends == 2


def test_vector_env_same_step_exposes_true_last_observation():
    core = he.HEVVecEnv(2, he.EnvConfig(cycle="tiny"))
    ours = hg.HEVVectorEnv(2, cycle="tiny", autoreset_mode="same_step")
    ours.reset(seed=4)
    # the episode seeds GymHEVEnv draws from np_random seeded 4 and 5
    core.reset(seed=[int(gym.utils.seeding.np_random(s)[0].integers(2**31)) for s in (4, 5)])
    for a in random_actions(41, (2,), seed=1):
        o_core, _, cost, _, trunc, _ = core.step(a)
        o, _, _, trunc_ours, info = ours.step(a)
    assert trunc.all() and trunc_ours.all()
    np.testing.assert_array_equal(np.stack(info["final_obs"]), o_core.astype(np.float32))
    np.testing.assert_array_equal(info["final_info"]["cost"], cost)
    assert not np.array_equal(o, o_core.astype(np.float32))  # the returned obs is the next episode's first
    with pytest.raises(ValueError, match="autoreset_mode"):
        hg.HEVVectorEnv(2, autoreset_mode="disabled")


# ---------------------------------------------------------------------------------------------------------
# Stable-Baselines3 (optional: pip install -r requirements-sb3.txt)
# ---------------------------------------------------------------------------------------------------------

def _sb3():
    return pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 not installed "
                               "(optional: pip install -r requirements-sb3.txt)")


def test_sb3_checker_passes_without_warnings():
    _sb3()
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(hg.ScaleObservation(hg.EpisodeCost(gym.make("HEVTruck-v0", reward="soc_price"))))


def test_sb3_sac_example_runs_and_is_evaluated():
    _sb3()
    from examples import sb3_sac

    args = sb3_sac.Args(cycle="tiny", total_timesteps=300, learning_starts=200)
    row = sb3_sac.run(args)
    assert row["cycle"] == "tiny" and row["algo"] == "sb3-sac"
    assert set(row["violations"]) == {"tm", "omega", "soc"} and len(row["fit_fuel_kg"]) == 7
    assert np.isfinite(row["gap"]) and row["fuel_dp_kg"] > 0  # DP solved in memory: tiny has no result file
    out = subprocess.run([sys.executable, "-m", "examples.sb3_sac", "--total-timesteps", "0"], cwd=REPO,
                         capture_output=True, text=True)
    assert out.returncode == 2 and "total_timesteps must be >= 1, got 0" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_an_sb3_model_file_is_scored_through_the_cli(tmp_path):
    """A SAC trained behind the example's wrappers, saved, and scored by ``policies.py --sb3`` (scaled observations
    by default): the row equals ``policies.score`` of the same model in this process."""
    _sb3()
    from stable_baselines3 import SAC

    from examples import sb3_sac

    model = SAC("MlpPolicy", sb3_sac.make_env("tiny"), learning_starts=100, seed=0, verbose=0)
    model.learn(total_timesteps=200)
    model.save(tmp_path / "sac.zip")
    out = subprocess.run([sys.executable, "-m", "pasac_lag_hev.policies", "--sb3", str(tmp_path / "sac.zip"), "--cycle",
                          "tiny", "--results-dir", str(tmp_path), "--json", "--allow-invalid"], capture_output=True,
                         text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    row = json.loads(out.stdout)
    from pasac_lag_hev import policies

    here = policies.score(policies.sb3_policy(str(tmp_path / "sac.zip"), "SAC"), "tiny", "scaled",
                          results_dir=tmp_path)
    assert row["algo"] == "SAC" and row["fit_fuel_kg"] == pytest.approx(here["fit_fuel_kg"], rel=1e-9)


def test_render_mode_none_is_accepted_and_any_other_refused():
    env = gym.make("HEVTruck-v0", cycle="tiny", render_mode=None)
    assert env.reset(seed=0)[0].shape == (6,)
    assert gym.make_vec("HEVTruck-v0", num_envs=2, cycle="tiny", render_mode=None).num_envs == 2
    with pytest.raises(ValueError, match="render_mode: these environments do not render"):
        hg.GymHEVEnv(cycle="tiny", render_mode="human")


def test_wrapped_envs_pass_the_env_checker_and_remake_from_their_spec():
    """The wrappers record their constructor arguments: Gymnasium's checker passes on each wrapped env, and
    ``gymnasium.make(env.spec)`` rebuilds the same stack, which then steps the same episode."""
    stacks = [hg.ScaleObservation(gym.make("HEVTruck-v0", cycle="tiny")),
              hg.EpisodeCost(gym.make("HEVTruck-v0", cycle="tiny", reward="soc_price")),
              hg.ScaleObservation(hg.EpisodeCost(gym.make("HEVTruck-v0", cycle="tiny")))]
    for env in stacks:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # any warning fails, but the note that the env is wrapped (it is)
            warnings.filterwarnings("ignore", message=".*is different from the unwrapped version")
            check_env(env, skip_render_check=True)
        again = gym.make(env.spec)
        assert [type(w) for w in _layers(again)] == [type(w) for w in _layers(env)]
        a, b = env.reset(seed=3)[0], again.reset(seed=3)[0]
        np.testing.assert_array_equal(a, b)
        for action in random_actions(5, seed=4):
            np.testing.assert_array_equal(env.step(action)[0], again.step(action)[0])
    assert gym.make(stacks[1].spec).unwrapped.reward == "soc_price"


def _layers(env):
    out = [env]
    while hasattr(out[-1], "env"):
        out.append(out[-1].env)
    return out
