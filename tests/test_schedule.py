"""What every result rests on, pinned from the paper and the docs: the update schedule, a preset against the caller,
the replay buffer's edges, the silent choices' constants, the random start, the correction's SOC window."""
import json
import math

import numpy as np
import pytest
import torch

import cycles
import evaluation as ev
import hev_env as he
import hev_model as hm
import pasac_lag as pl
import tracks
from pasac_lag_hev import runner

TINY_STEPS = cycles.load("tiny").n_steps  # 41 intervals an episode


@pytest.mark.parametrize("num_envs, rate, learning_starts", [(1, 1.0, 0), (3, 1.0, 0), (8, 1.0, 0), (3, 0.5, 0),
                                                             (8, 0.125, 0), (3, 1.0, 48), (8, 0.125, 100)])
def test_a_run_makes_rate_gradient_steps_per_transition_for_any_number_of_envs(num_envs, rate, learning_starts):
    """Alg. 1, l.8-14: one gradient step per transition (``updates_per_transition`` of them), counted from the step at
    which D holds ``learning_starts`` transitions, the same for 1, 3 or 8 environments in lockstep."""
    args = tracks.Args(algo="pasac-lag", cycle="tiny", num_envs=num_envs, total_episodes=2 * num_envs, batch_size=8,
                       hidden=8, buffer_size=10_000, learning_starts=learning_starts, updates_per_transition=rate,
                       mix=(), validation=())
    run = pl.train(args)
    steps = 2 * TINY_STEPS  # lockstep steps of the run: every env drives 2 episodes
    counted = sum(1 for t in range(1, steps + 1) if t * num_envs >= learning_starts)  # steps whose transitions count
    expected = math.floor(rate * num_envs * counted)
    assert run.env_steps == num_envs * steps
    assert run.updates == expected and int(run.agent.state["step"]) == expected  # Adam's count: steps really made


@pytest.mark.parametrize("preset", tuple(tracks.PRESETS))
def test_every_override_wins_over_its_preset(preset):
    """``args_for(preset, **overrides)``: the caller's value, never the preset's, for every setting a preset fixes."""
    others = {bool: lambda v: not v, int: lambda v: v + 1, float: lambda v: v / 2 + 0.125, tuple: lambda v: ("whvc",),
              str: lambda v: v}
    fixed = {**tracks.PRESETS["paper"], **tracks.PRESETS[preset]}
    for name, value in fixed.items():
        mine = others[type(value)](value)
        assert getattr(tracks.args_for(preset, **{name: mine}), name) == mine, name
    assert tracks.args_for(preset, gamma=0.95).gamma == 0.95


def test_the_command_line_overrides_the_paper_preset_into_the_runs_settings(tmp_path):
    """``python pasac_lag.py train --preset paper --gamma 0.95 ...``: the run learns with 0.95, and the preset's other
    values stand (the saved settings say so)."""
    run_dir = tmp_path / "run"
    runner.main(["train", "--preset", "paper", "--gamma", "0.95", "--lam-lr", "0.002", "--cycle", "tiny",
                 "--num-envs", "2", "--total-episodes", "2", "--batch-size", "8", "--hidden", "8",
                 "--progress", "false", "--run-dir", str(run_dir)])
    saved = json.loads((run_dir / "manifest.json").read_text())["args"]
    assert saved["gamma"] == 0.95 and saved["lam_lr"] == 0.002 and saved["preset"] == "paper"
    assert saved["soc_value"] == 0.0 and saved["lam_on_policy"] is False and saved["updates_per_transition"] == 1.0


def test_a_full_buffer_holds_the_last_transitions_in_order_and_samples_every_one():
    """D of capacity 5 filled with 13 transitions (in batches of 3, 4 and 6): the last 5, transition i at slot i mod 5;
    sampling reaches every slot and nothing else; before it fills, only what was stored."""
    buf = pl.Replay(5)
    ids, gen = iter(range(13)), torch.Generator().manual_seed(0)
    for n in (3, 4, 6):
        k = np.array([next(ids) for _ in range(n)], dtype=float)
        buf.add(obs=np.repeat(k[:, None], 6, 1), act=np.repeat(k[:, None], 7, 1), rew=k, cost=k,
                obs_next=np.repeat(k[:, None], 6, 1))
        if n == 3:  # not full yet: only the 3 stored are drawn
            assert set(buf.sample(200, gen)[2].tolist()) == {0.0, 1.0, 2.0}
    assert (buf.size, buf.pos) == (5, 13 % 5)
    assert buf.data["rew"].tolist() == [10.0, 11.0, 12.0, 8.0, 9.0]
    drawn = buf.sample(500, gen)
    assert set(drawn[2].tolist()) == {8.0, 9.0, 10.0, 11.0, 12.0}
    assert torch.equal(drawn[0][:, 0], drawn[2]) and torch.equal(drawn[3], drawn[2])  # one transition per index


def test_the_silent_choices_hold_the_values_the_readme_names():
    """docs/paper_track.md, "The two tracks": where the paper is silent, both tracks take gamma 0.99 (the paper track), the log-std
    clamp [-5, 2], a FIFO D of 10^6 transitions, alpha tuned towards -dim(A) = -7 from 0.1 at the critics' rate;
    Sec. 5.1 gives lr 3e-4, batch 256, tau 0.005 and 3000 episodes."""
    assert (pl.LOG_STD_MIN, pl.LOG_STD_MAX) == (-5.0, 2.0)
    a, paper = tracks.Args(), tracks.args_for("paper")
    assert a.target_entropy == -hm.ACTION_DIM == -7.0 and a.alpha_init == 0.1 and a.autotune_alpha
    assert a.buffer_size == 10**6 and paper.gamma == 0.99 and paper.total_episodes == 3000
    assert (a.lr, a.batch_size, a.tau) == (3e-4, 256, 0.005)
    assert a.lam_lr == 1e-4 and a.lam_init == 0.0 and a.cost_limit == 0.0  # eta, lam_0, eps = 0 (Eq. 39)
    assert paper.num_envs == 20 and paper.total_episodes % paper.num_envs == 0  # 150 rounds
    assert (a.qc_clip, a.lam_episode_lr) == (False, 0.0)  # the paper study's departures: off


def test_the_random_start_reaches_every_interval_and_the_whole_soc_window():
    """Sec. 5.1: each training episode starts at a random point of the cycle with a random SOC: every interval of the
    cycle is a possible start, and the SOC spans [SOC_min, SOC_max]."""
    env = he.HEVVecEnv(4000, he.EnvConfig(cycle="tiny"))
    _, info = env.reset(seed=0)
    assert set(info["start"].tolist()) == set(range(TINY_STEPS))
    p = env.params
    assert p.soc_min <= info["soc"].min() < p.soc_min + 0.01 and p.soc_max - 0.01 < info["soc"].max() <= p.soc_max


@pytest.mark.parametrize("end", [0.85, 0.35])
def test_a_correction_run_ending_outside_the_soc_window_is_flagged(end):
    """Sec. 5.3: the SOC correction's line is fitted to runs that keep the SOC constraint: one run ending above
    SOC_max, or below SOC_min, makes the row invalid, naming that run."""
    soc0 = np.array([0.6, 0.45, 0.5, 0.55, 0.65, 0.7, 0.75])  # the nominal run first, from SOC_0
    inside = soc0 + np.linspace(-0.05, 0.03, 7)  # every run ends inside [SOC_min, SOC_max]
    soc_final = inside.copy()
    soc_final[3] = end
    fuel = 0.7 + 0.45 * (soc_final - soc0)  # charging costs fuel: k_eq = 0.45 kg per unit SOC
    corr = ev.soc_correction(soc0, soc_final, fuel, 0.5858)
    valid, reason = ev.correction_validity(corr, soc0, soc_final)
    assert not valid and f"ended at {end:.3f}, outside the window" in reason
    assert ev.correction_validity(ev.soc_correction(soc0, inside, 0.7 + 0.45 * (inside - soc0), 0.5858), soc0,
                                  inside)[0]
