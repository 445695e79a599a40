"""Mutation check of the tests that pin Algorithm 1: each mutation changes one line, and some test must fail.

Every mutation is applied to a fresh copy of the tracked tree in a temporary folder (the checkout is never
touched), then the named test files run there; a mutation the tests do not notice is reported as SURVIVED.

    python -m benchmarks.mutations            # the table; exit 1 if any mutation survived
    python -m benchmarks.mutations --json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (what the mutation does, file, the exact source text, its replacement, the tests that must catch it); a tuple
#: of texts and one of replacements make one mutation of several edits
#: the oracle of one gradient step (Alg. 1, l.9-14 written out with torch.optim.Adam)
ONE_STEP = "tests/test_pasac_lag.py::test_one_update_is_algorithm_1_lines_9_to_14"

#: (what the mutation does, file, the exact source text, its replacement, the tests that must catch it: files or
#: test ids, space-separated); a tuple of texts and one of replacements make one mutation of several edits
MUTATIONS = [
    ("l.11: entropy term added to the cost target", "pasac_lag.py",
     "y_c = [cost + cfg.gamma * qc_next[0]]", "y_c = [cost + cfg.gamma * (qc_next[0] - alpha * logp_next)]", ONE_STEP),
    ("Eq. 15: max instead of min over the twin targets", "pasac_lag.py",
     "y = rew + cfg.gamma * (torch.min(q1_next, q2_next)", "y = rew + cfg.gamma * (torch.max(q1_next, q2_next)",
     ONE_STEP),
    ("l.9: no entropy term in the Q target", "pasac_lag.py",
     "(torch.min(q1_next, q2_next) - alpha * logp_next)", "(torch.min(q1_next, q2_next))", ONE_STEP),
    ("l.9/l.11: no target networks (targets = online critics)", "pasac_lag.py",
     "q_values(agent, w_target, obs_next, act_next)", "q_values(agent, w, obs_next, act_next)", ONE_STEP),
    ("l.11: no gamma in the cost target", "pasac_lag.py",
     "[cost + cfg.gamma * qc_next[0]]", "[cost + qc_next[0]]", ONE_STEP),
    ("l.10: Q_w2 regressed on the cost target", "pasac_lag.py",
     "zip((q1, q2, *qc), (y, y, *y_c))", "zip((q1, q2, *qc), (y, *y_c, *y_c))", ONE_STEP),
    ("l.12: the actor step on the critics before l.10-11", "pasac_lag.py",
     "agent, theta, w, alpha, lam, obs, delta)", "agent, theta, state['critics'], alpha, lam, obs, delta)", ONE_STEP),
    ("temperature loss with its sign flipped", "pasac_lag.py",
     'grad_alpha = {"log_alpha": -(logp', 'grad_alpha = {"log_alpha": (logp', ONE_STEP),
    ("target entropy with the wrong sign", "pasac_lag.py",
     "-(logp + cfg.target_entropy).mean()", "-(logp - cfg.target_entropy).mean()", ONE_STEP),
    ("Adam without bias correction", "pasac_lag.py",
     "bc1, bc2 = 1 - b1 ** step, 1 - b2 ** step", "bc1, bc2 = 1.0, 1.0", ONE_STEP),
    ("l.14: multiplier step ignores Q_phi", "pasac_lag.py",
     "(cfg.cost_limit - qc), min=0.0)", "(cfg.cost_limit - 0 * qc), min=0.0)", ONE_STEP),
    ("l.14: buffer actions and policy actions swapped", "pasac_lag.py",
     "qc = qc_pi.mean() if cfg.lam_on_policy else", "qc = qc_pi.mean() if not cfg.lam_on_policy else", ONE_STEP),
    ("l.14: Q_phi of the buffer's actions before the l.11 step", "pasac_lag.py",
     "qc_buffer = q_values(agent, w, obs, act)[2]", "qc_buffer = q_values(agent, state['critics'], obs, act)[2]",
     ONE_STEP),
    ("Eq. 26: multiplier not projected onto lam >= 0", "pasac_lag.py", "qc), min=0.0)", "qc), min=-1e9)", "tests/test_pasac_lag.py::test_lambda_rises_with_cost_and_never_goes_negative"),
    ("Eq. 23: actor objective without the cost term", "pasac_lag.py",
     "objective = objective - lam * (qc[0] - agent.args.cost_limit)", "objective = objective", ONE_STEP),
    ("Eq. 25: actor step not rescaled by 1/(1+lam)", "pasac_lag.py",
     "return -objective.mean() / (1 + lam), (logp, qc[0])", "return -objective.mean(), (logp, qc[0])", "tests/test_pasac_lag.py::test_actor_gradient_is_lagrangian_rescaled_by_one_plus_lambda"),
    ("l.13: soft update with 1 - tau", "pasac_lag.py",
     "w_target[k].lerp(w[k], cfg.tau)", "w_target[k].lerp(w[k], 1.0 - cfg.tau)", ONE_STEP),
    ("Eq. 17: log-probability without the tanh correction", "pasac_lag.py",
     "return (log_normal - log_det).sum(-1)", "return log_normal.sum(-1)", "tests/test_pasac_lag.py::test_squashed_log_prob_matches_torch_tanh_transform"),
    ("Eq. 17: log pi over the torque only (the six scores' entropy dropped)", "pasac_lag.py",
     "return (log_normal - log_det).sum(-1)", "return (log_normal - log_det)[..., 6:].sum(-1)", "tests/test_pasac_lag.py::test_squashed_log_prob_matches_torch_tanh_transform"),
    ("Eq. 17: log pi over the six scores only", "pasac_lag.py",
     "return (log_normal - log_det).sum(-1)", "return (log_normal - log_det)[..., :6].sum(-1)", "tests/test_pasac_lag.py::test_squashed_log_prob_matches_torch_tanh_transform"),
    ("l.6: the reset observation stored as s_{t+1} at the time limit", "pasac_lag.py",
     "cost=cost, obs_next=obs_next)", "cost=cost, obs_next=run.env.reset()[0] if trunc[0] else obs_next)", "tests/test_pasac_lag.py::test_time_limit_transitions_store_the_true_last_state"),
    ("paper preset: gamma 0.5", "tracks.py", '"gamma": 0.99,  # silent', '"gamma": 0.5,  # silent', "tests/test_pasac_lag.py::test_paper_preset_is_algorithm_1_as_printed"),
    ("paper preset: a quarter gradient step per transition", "tracks.py",
     '"updates_per_transition": 1.0,  # Alg. 1', '"updates_per_transition": 0.25,  # Alg. 1', "tests/test_pasac_lag.py::test_paper_preset_is_algorithm_1_as_printed"),
    ("validation episodes are seed 0's training episodes", "evaluation.py",
     "VALIDATION_SEED = 20_240_501", "VALIDATION_SEED = 0", "tests/test_pasac_lag.py::test_validation_episodes_are_no_training_runs_episodes"),
    ("SOC price charged with the wrong sign", "hev_env.py",
     "return reward - drawn / dt * reward_scale", "return reward + drawn / dt * reward_scale", "tests/test_pasac_lag.py::test_training_reward_charges_soc_drawn_and_pasac_penalty"),
    ("paper preset trains on the SOC price", "tracks.py",
     '"soc_value": 0.0,  # Eq. (36)', '"soc_value": 0.45,  # Eq. (36)', "tests/test_pasac_lag.py::test_paper_preset_is_algorithm_1_as_printed"),
    ("shielded training ignores the shield", "pasac_lag.py",
     "    if run.action_filter is None:\n        return act", "    if True:\n        return act", "tests/test_pasac_lag.py::test_shielded_training_stores_only_admissible_actions"),
    ("selection scored on the nominal run instead of validation episodes", "evaluation.py",
     'drawn["soc"], params, time_policy=False, start=drawn["start"])',
     "np.full(n, 0.6), params, time_policy=False, start=np.zeros(n, int))", "tests/test_pasac_lag.py::test_validation_episodes_are_not_the_reported_runs tests/test_pasac_lag.py::test_validation_score_against_a_plain_loop"),
    ("several seeds in one process: the runs act with their actors of before the step", "pasac_lag_hev/runner.py",
     "for i, tr in enumerate(trs if due else ()):", "for i, tr in enumerate(()):",
     "tests/test_ensemble.py::test_train_many_equals_each_run_alone_and_resumes"),
    ("the qc_clip departure does not clip", "pasac_lag.py",
     "qc = qc.clamp(min=0.0) if cfg.qc_clip else qc", "qc = qc",
     "tests/test_pasac_lag.py::test_qc_clip_reads_q_phi_at_zero_where_it_is_negative"),
    ("l.14 still steps lam under the episode-cost departure", "pasac_lag.py",
     "    if lagrangian and not cfg.lam_episode_lr:", "    if lagrangian:",
     "tests/test_pasac_lag.py::test_lam_episode_lr_steps_lam_once_a_round_on_the_measured_cost"),
    ('gradient steps per transition forget the number of envs', 'pasac_lag.py',
     'run.update_credit += run.args.updates_per_transition * run.args.num_envs', 'run.update_credit += run.args.updates_per_transition',
     'tests/test_schedule.py::test_a_run_makes_rate_gradient_steps_per_transition_for_any_number_of_envs'),
    ('the transition that reaches learning_starts is not counted', 'pasac_lag.py',
     '    if run.env_steps < run.args.learning_starts:\n        return 0', '    if run.env_steps <= run.args.learning_starts:\n        return 0',
     'tests/test_schedule.py::test_a_run_makes_rate_gradient_steps_per_transition_for_any_number_of_envs'),
    ("a preset's values override the caller's", 'tracks.py',
     'settings = {**PRESETS[preset], "preset": preset, **overrides}', 'settings = {"preset": preset, **overrides, **PRESETS[preset]}',
     'tests/test_schedule.py::test_every_override_wins_over_its_preset'),
    ('D writes one slot late', 'pasac_lag.py',
     'idx = torch.as_tensor((self.pos + np.arange(n)) % self.capacity', 'idx = torch.as_tensor((self.pos + 1 + np.arange(n)) % self.capacity',
     'tests/test_schedule.py::test_a_full_buffer_holds_the_last_transitions_in_order_and_samples_every_one'),
    ('D never draws its newest slot', 'pasac_lag.py',
     'idx = torch.randint(0, self.size, (batch_size,), generator=gen)', 'idx = torch.randint(0, max(self.size - 1, 1), (batch_size,), generator=gen)',
     'tests/test_schedule.py::test_a_full_buffer_holds_the_last_transitions_in_order_and_samples_every_one'),
    ("D's size passes its capacity", 'pasac_lag.py',
     'self.size = min(self.size + n, self.capacity)', 'self.size = self.size + n',
     'tests/test_schedule.py::test_a_full_buffer_holds_the_last_transitions_in_order_and_samples_every_one'),
    ("the log-std clamp's upper bound", 'pasac_lag.py',
     'LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0', 'LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0',
     'tests/test_schedule.py::test_the_silent_choices_hold_the_values_the_readme_names'),
    ('the default target entropy', 'tracks.py',
     'target_entropy: float = -7.0', 'target_entropy: float = -6.0',
     'tests/test_schedule.py::test_the_silent_choices_hold_the_values_the_readme_names'),
    ('the initial temperature', 'tracks.py',
     'alpha_init: float = 0.1', 'alpha_init: float = 0.2',
     'tests/test_schedule.py::test_the_silent_choices_hold_the_values_the_readme_names'),
    ("D's capacity", 'tracks.py',
     'buffer_size: int = 1_000_000', 'buffer_size: int = 500_000',
     'tests/test_schedule.py::test_the_silent_choices_hold_the_values_the_readme_names'),
    ("the paper track's discount", 'tracks.py',
     '"gamma": 0.99,  # silent: the SAC convention', '"gamma": 0.9,  # silent: the SAC convention',
     'tests/test_schedule.py::test_the_silent_choices_hold_the_values_the_readme_names'),
    ("the paper track's envs per round", 'tracks.py',
     '"num_envs": 20,', '"num_envs": 30,',
     'tests/test_schedule.py::test_the_silent_choices_hold_the_values_the_readme_names'),
    ("the paper track's schedule", 'tracks.py',
     '"updates_per_transition": 1.0,  # Alg. 1, l.8-14', '"updates_per_transition": 0.5,  # Alg. 1, l.8-14',
     'tests/test_schedule.py::test_the_command_line_overrides_the_paper_preset_into_the_runs_settings'),
    ('the random start never reaches the last interval', 'hev_env.py',
     'rng.integers(0, c.n_steps)', 'rng.integers(0, c.n_steps - 1)',
     'tests/test_schedule.py::test_the_random_start_reaches_every_interval_and_the_whole_soc_window'),
    ('a correction run above SOC_max passes', 'evaluation.py',
     'outside = np.flatnonzero((soc_final < p.soc_min) | (soc_final > p.soc_max))', 'outside = np.flatnonzero(soc_final < p.soc_min)',
     'tests/test_schedule.py::test_a_correction_run_ending_outside_the_soc_window_is_flagged'),
    ('a correction run below SOC_min passes', 'evaluation.py',
     'outside = np.flatnonzero((soc_final < p.soc_min) | (soc_final > p.soc_max))', 'outside = np.flatnonzero(soc_final > p.soc_max)',
     'tests/test_schedule.py::test_a_correction_run_ending_outside_the_soc_window_is_flagged'),
    ("DP's candidates ordered by fuel, not P_b, in each gear (agrees on the shipped maps only)", "dp.py",
     "order = np.lexsort((fuel, p_batt, g))", "order = np.lexsort((p_batt, fuel, g))",
     "tests/test_dp.py::test_fast_boundary_path_on_a_map_where_fuel_does_not_fall_with_battery_power"),
    ("DP's SOC grid stops short of SOC_max", "dp.py",
     "return np.linspace(params.soc_min, params.soc_max, n_soc)",
     "return np.linspace(params.soc_min, params.soc_max, n_soc, endpoint=False)", "tests/test_dp.py"),
    ("the correction's outer runs start at SOC_min and SOC_max", "evaluation.py",
     "j = np.arange(1, config.n_side + 1) / (config.n_side + 1)", "j = np.arange(1, config.n_side + 1) / config.n_side",
     "tests/test_evaluation.py"),
    ("the mix never draws its last cycle", "hev_env.py",
     "trace[i] = rng.integers(0, len(self._v))", "trace[i] = rng.integers(0, len(self._v) - 1)",
     "tests/test_hev_model.py tests/test_pasac_lag.py"),
    ("the validation score rewards a drained battery", "evaluation.py",
     "hm.K_EQ * (traj.soc0 - traj.soc_final))", "hm.K_EQ * (traj.soc_final - traj.soc0))", "tests/test_pasac_lag.py"),
    ("a resume drops the fraction of a gradient step owed", "pasac_lag_hev/runner.py",
     'for k in ("round", "env_steps", "updates", "update_credit"):', 'for k in ("round", "env_steps", "updates"):',
     "tests/test_pasac_lag.py::test_a_resume_keeps_the_fraction_of_a_gradient_step_owed"),
    ("PASAC's SOC penalty (Eq. 42) on the SOC before the step", "hev_env.py",
     'penalty = hm.penalty(p, info["soc"], info["cost_omega"]', 'penalty = hm.penalty(p, info["soc_prev"], info["cost_omega"]',
     "tests/test_pasac_lag.py::test_training_reward_charges_soc_drawn_and_pasac_penalty"),
    ("Sec. 5.3: SOC fit on 6 instead of 7 points", "evaluation.py",
     "keep = (np.arange(len(dsoc)) != nominal) | fit_nominal",
     "keep = ((np.arange(len(dsoc)) != nominal) | fit_nominal) & (np.arange(len(dsoc)) > 0)", "tests/test_evaluation.py"),
]


def run_one(src: str, old: str, new: str, tests: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        for rel in files.split():
            if rel.endswith(".py") or rel.startswith(("data/", "results/", "checkpoints/")) or rel == "pytest.ini":
                (Path(tmp) / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / rel, Path(tmp) / rel)
        path = Path(tmp) / src
        text = path.read_text()
        for o, n in zip(*((old, new) if isinstance(old, tuple) else ((old,), (new,)))):  # one or several edits
            if text.count(o) != 1:
                return f"NOT APPLIED ({o!r} found {text.count(o)} times)"
            text = text.replace(o, n)
        path.write_text(text)
        out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests.split()],
                             cwd=tmp, capture_output=True, text=True, env={**os.environ, "HEV_QUICK": "1"})
        failed = [line.split("::")[-1].split(" ")[0] for line in out.stdout.splitlines() if line.startswith("FAILED")]
        return f"caught by {failed[0]}" if out.returncode != 0 and failed else (
            "SURVIVED" if out.returncode == 0 else f"caught (pytest exit {out.returncode})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the table as JSON")
    parser.add_argument("--only", default="", help="run only the mutations whose description contains this text")
    ns = parser.parse_args()
    chosen = [m for m in MUTATIONS if ns.only in m[0]]
    if not chosen:
        print(f"mutations.py: error: --only: no mutation's description contains {ns.only!r}", file=sys.stderr)
        return 2
    rows = [{"mutation": what, "file": src, "result": run_one(src, old, new, tests)} for what, src, old, new, tests in chosen]
    if ns.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            print(f"| {r['mutation']} | {r['file']} | {r['result']} |")
    return int(any(r["result"] == "SURVIVED" or r["result"].startswith("NOT") for r in rows))


if __name__ == "__main__":
    sys.exit(main())
