"""Tests of evaluation.py: rollouts against the scalar environment, the SOC correction against closed-form least
squares and the paper's Table 3 numbers, Table 2 timing, the Table 3/4 row and the CLI's error messages."""
import json
from types import SimpleNamespace

import numpy as np
import pytest

from pasac_lag_hev import baselines
import cycles
import dp
from pasac_lag_hev import dp_results
import evaluation as ev
import hev_env as he
import hev_model as hm

P = hm.HEVParams()


def downshift_policy(obs, env):
    """Always 'downshift, clutch open': first gear at every speed, so omega exceeds omega_max at speed."""
    return hm.encode_action(P, np.full(len(obs), -1), np.zeros(len(obs), int), np.zeros(len(obs)))


def linear_policy(obs, env):
    """A fixed smooth map obs -> action (stands in for an RL actor; ignores env)."""
    w = np.linspace(-1.0, 1.0, hm.OBS_DIM * hm.ACTION_DIM).reshape(hm.OBS_DIM, hm.ACTION_DIM)
    scaled = obs / np.array([10.0, 1.0, 5000.0, 1.0, 3.0, 1.0])
    return np.tanh(scaled @ w)


# ---------------------------------------------------------------------------------------------------------
# rollout
# ---------------------------------------------------------------------------------------------------------

def test_rollout_matches_scalar_env_and_counts_violations():
    traj = ev.rollout(downshift_policy, "tiny", 0.6)
    env = he.HEVEnv(he.EnvConfig(cycle="tiny", random_reset=False), P)
    obs, _ = env.reset(options={"soc0": 0.6, "start": 0})
    fuel, psi, socs = 0.0, np.zeros(3, int), [0.6]
    for _ in range(env.n_steps):
        obs, _, _, _, _, info = env.step(downshift_policy(obs[None], None)[0])
        fuel += info["fuel_rate"] * env.cycle.dt
        psi += [int(info["cost_tm"]), int(info["cost_omega"]), int(info["cost_soc"])]
        socs.append(info["soc"])
    assert traj.fuel_kg[0] == pytest.approx(fuel, rel=1e-12)
    assert [traj.psi_tm[0], traj.psi_omega[0], traj.psi_soc[0]] == psi.tolist()
    assert traj.psi_omega[0] > 0  # the oracle case does violate: first gear at 10 m/s is 449 rad/s
    assert traj.psi[0] == psi.sum()
    np.testing.assert_allclose(traj.soc[0], socs, rtol=0, atol=1e-15)
    assert traj.soc.shape == (1, env.n_steps + 1) and traj.steps["t_e"].shape == (1, env.n_steps)
    for key in ("t_w", "t_e", "t_m", "t_b", "omega", "omega_e", "gear", "clutch", "fuel_rate", "soc",
                "cost_omega", "cost_tm", "cost_soc"):
        assert key in traj.steps


@pytest.mark.parametrize("make", [lambda: linear_policy, baselines.RuleBased, baselines.ECMS])
def test_rollout_batch_equals_separate_rollouts(make):
    soc0s = [0.45, 0.6, 0.75]
    batch = ev.rollout(make(), "tiny", soc0s, time_policy=False)
    for i, s in enumerate(soc0s):
        one = ev.rollout(make(), "tiny", s, time_policy=False)
        for key in ("gear", "clutch", "shift"):
            np.testing.assert_array_equal(batch.steps[key][i], one.steps[key][0])
        for key in ("t_e", "t_m", "fuel_rate", "soc"):
            np.testing.assert_allclose(batch.steps[key][i], one.steps[key][0], rtol=1e-12, atol=1e-12)
        assert batch.fuel_kg[i] == pytest.approx(one.fuel_kg[0], rel=1e-12)
        assert batch.psi[i] == one.psi[0]


def test_rollout_times_single_observations():
    sizes = []

    def recording(obs, env):
        sizes.append(len(obs))
        return linear_policy(obs, env)

    traj = ev.rollout(recording, "tiny", [0.5, 0.6, 0.7])
    n_steps = traj.steps["t_e"].shape[1]
    assert sizes.count(3) == n_steps and sizes.count(1) == n_steps  # the batch and its one-env timing copy
    assert traj.step_ms.shape == (n_steps,) and np.all(traj.step_ms > 0)
    assert traj.exec_ms_per_step == pytest.approx(float(np.median(traj.step_ms)))
    untimed = ev.rollout(linear_policy, "tiny", 0.6, time_policy=False)
    assert np.isnan(untimed.exec_ms_per_step)


def test_rollout_rejects_bad_input():
    with pytest.raises(ValueError, match="soc0"):
        ev.rollout(linear_policy, "tiny", [0.5, 1.5])
    with pytest.raises(ValueError, match="unknown cycle"):
        ev.rollout(linear_policy, "no_such_cycle", 0.6)


# ---------------------------------------------------------------------------------------------------------
# SOC correction
# ---------------------------------------------------------------------------------------------------------

def test_correction_soc0s_are_strictly_inside_each_side():
    s = ev.correction_soc0s(P)
    np.testing.assert_allclose(s, [0.6, 0.65, 0.70, 0.75, 0.55, 0.50, 0.45], atol=1e-12)
    assert np.all((s[1:4] > 0.6) & (s[1:4] < P.soc_max)) and np.all((s[4:] > P.soc_min) & (s[4:] < 0.6))


def test_soc_correction_recovers_a_known_line():
    rng = np.random.default_rng(0)
    soc_initial = ev.correction_soc0s(P)
    soc_final = 0.62 + rng.normal(0.0, 0.01, 7)
    k_true, b_true = 0.45, 0.71  # [kg per unit SOC], [kg]
    fuel = k_true * (soc_final - soc_initial) + b_true
    corr = ev.soc_correction(soc_initial, soc_final, fuel, soc_ref=0.5858)
    assert corr.k_eq == pytest.approx(k_true, rel=1e-9) and corr.intercept == pytest.approx(b_true, rel=1e-9)
    assert corr.r2 == pytest.approx(1.0, abs=1e-12)
    assert corr.fuel_e == pytest.approx(fuel[0] + k_true * (0.5858 - soc_final[0]), rel=1e-12)
    # with scatter the slope is the closed-form least-squares slope cov(x, y) / var(x)
    noisy = fuel + rng.normal(0.0, 0.002, 7)
    corr = ev.soc_correction(soc_initial, soc_final, noisy, soc_ref=0.5858)
    x = soc_final - soc_initial
    slope = np.sum((x - x.mean()) * (noisy - noisy.mean())) / np.sum((x - x.mean()) ** 2)
    assert corr.k_eq == pytest.approx(slope, rel=1e-9)
    np.testing.assert_allclose(corr.line(x), slope * x + (noisy.mean() - slope * x.mean()), rtol=1e-9)


def test_soc_correction_without_the_nominal_run_fits_the_other_six():
    soc_initial = ev.correction_soc0s(P)
    soc_final = np.linspace(0.55, 0.65, 7)
    fuel = 0.45 * (soc_final - soc_initial) + 0.71
    fuel[0] += 0.05  # the nominal run off the line: only a fit without it recovers the line
    corr = ev.soc_correction(soc_initial, soc_final, fuel, soc_ref=0.5858, fit_nominal=False)
    assert len(corr.dsoc) == 6 and corr.k_eq == pytest.approx(0.45, rel=1e-9)
    assert corr.fuel_o == fuel[0] and corr.fuel_e == pytest.approx(fuel[0] + 0.45 * (0.5858 - 0.55), rel=1e-12)
    assert ev.soc_correction(soc_initial, soc_final, fuel, soc_ref=0.5858).k_eq != pytest.approx(0.45, rel=1e-3)


def test_soc_correction_reproduces_paper_table3_pasac_lag_seed0():
    # Table 3: SOC_o 0.6394, Fuel_o 0.7526 kg -> Fuel_e 0.7292 kg at DP's SOC 0.5858
    k_eq = (0.7526 - 0.7292) / (0.6394 - 0.5858)  # 0.437 kg per unit SOC
    soc_initial = ev.correction_soc0s(P)
    soc_final = np.array([0.6394, 0.66, 0.68, 0.70, 0.62, 0.61, 0.60])
    fuel = 0.7526 + k_eq * ((soc_final - soc_initial) - (0.6394 - 0.6))
    corr = ev.soc_correction(soc_initial, soc_final, fuel, soc_ref=0.5858)
    assert corr.k_eq == pytest.approx(0.4366, abs=1e-3)
    assert corr.fuel_e == pytest.approx(0.7292, abs=1e-4)
    assert corr.soc_o == 0.6394 and corr.fuel_o == 0.7526 and corr.soc_e == 0.5858


def test_soc_correction_rejects_bad_input():
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        ev.soc_correction([0.6, 0.7], [0.6], [0.7, 0.8], 0.58)
    with pytest.raises(ValueError, match="different dSOC"):
        ev.soc_correction([0.6, 0.7], [0.61, 0.71], [0.7, 0.8], 0.58)


# ---------------------------------------------------------------------------------------------------------
# evaluate and CLI
# ---------------------------------------------------------------------------------------------------------

def test_evaluate_row_is_consistent():
    dp_result = SimpleNamespace(fuel_kg=0.025, soc_final=0.59)
    row, traj = ev.evaluate(baselines.RuleBased(), "tiny", dp_result, algo="rule", seed=None,
                            return_trajectory=True)
    assert {"cycle", "algo", "seed", "soc_o", "fuel_o_kg", "soc_e", "fuel_e_kg", "gap", "violations",
            "exec_ms_per_step", "k_eq_kg_per_soc"} <= set(row)
    assert set(row["violations"]) == {"tm", "omega", "soc"}
    assert row["soc_o"] == traj.soc_final[0] and row["fuel_o_kg"] == traj.fuel_kg[0]
    assert row["soc_e"] == 0.59
    assert row["fuel_e_kg"] == pytest.approx(row["fuel_o_kg"] + row["k_eq_kg_per_soc"] * (0.59 - row["soc_o"]))
    assert row["gap"] == pytest.approx(row["fuel_e_kg"] / 0.025 - 1.0)
    np.testing.assert_allclose(row["fit_soc0"], ev.correction_soc0s(P))
    assert row["exec_ms_per_step"] > 0
    json.dumps(row)  # the CLI prints it: plain types only


def test_validity_marks_each_kind_of_broken_correction():
    soc_initial = ev.correction_soc0s(P)
    soc_final = np.array([0.61, 0.64, 0.66, 0.68, 0.59, 0.57, 0.55])
    fuel = 0.45 * (soc_final - soc_initial) + 0.7

    def check(soc_f, fuel_kg):
        corr = ev.soc_correction(soc_initial, soc_f, fuel_kg, soc_ref=0.59)
        return ev.correction_validity(corr, soc_initial, soc_f, P)

    assert check(soc_final, fuel) == (True, None)
    valid, reason = check(soc_final, np.full(7, 0.7) - 0.1 * (soc_final - soc_initial))  # slope < 0
    assert not valid and "k_eq" in reason
    valid, reason = check(soc_final, np.full(7, 0.7))  # slope 0: every run at one fuel (an idling policy)
    assert not valid and "k_eq 0.00 <= 0" in reason
    scatter = fuel + np.array([0.02, -0.03, 0.03, -0.02, 0.03, -0.03, 0.0])
    valid, reason = check(soc_final, scatter)
    assert not valid and "R^2" in reason
    low = soc_final.copy()
    low[6] = 0.35  # one correction run ends below SOC_min
    valid, reason = check(low, 0.45 * (low - soc_initial) + 0.7)
    assert not valid and "ended at 0.350, outside the window" in reason
    low[0] = 0.3  # the nominal run itself
    valid, reason = check(low, 0.45 * (low - soc_initial) + 0.7)
    assert not valid and reason.startswith("SOC_o 0.300 outside the window")


def test_evaluate_marks_an_invalid_row_and_stays_strict_json():
    """A policy that holds every run at one fuel (engine idle, battery untouched) gets valid False and a reason."""
    dp_result = SimpleNamespace(fuel_kg=0.025, soc_final=0.59)
    row = ev.evaluate(downshift_policy, "tiny", dp_result, time_policy=False)
    assert row["valid"] is False and row["reason"]
    assert "warning: invalid SOC correction" in ev.format_row(row)
    text = json.dumps(ev.jsonable(row), allow_nan=False)  # raises on NaN: exec_ms_per_step is NaN untimed
    assert json.loads(text)["exec_ms_per_step"] is None
    good = ev.evaluate(baselines.RuleBased(), "tiny", dp_result, time_policy=False)
    assert good["valid"] is True and good["reason"] is None


def test_a_gap_below_the_dp_optimum_beyond_its_grid_is_invalid():
    """The same row against a DP fuel 0.4 % and 0.6 % above the policy's corrected fuel: the first is within the DP
    grid's tolerance (0.5 %, ``EvalConfig.below_dp``) and stays valid, the second is refused with its reason."""
    good = ev.evaluate(baselines.RuleBased(), "tiny", SimpleNamespace(fuel_kg=0.025, soc_final=0.59), time_policy=False)
    assert good["valid"]
    for excess, valid in ((1.004, True), (1.006, False)):
        row = ev.evaluate(baselines.RuleBased(), "tiny", SimpleNamespace(fuel_kg=good["fuel_e_kg"] * excess,
                                                                          soc_final=0.59), time_policy=False)
        assert row["valid"] is valid and row["gap"] == pytest.approx(1 / excess - 1)
        assert valid or "below DP's optimum" in row["reason"]


def test_evaluate_refuses_a_dp_reference_on_other_physics():
    dp_result = SimpleNamespace(fuel_kg=0.025, soc_final=0.59, loss_on_regen=False)
    with pytest.raises(ValueError, match="loss_on_regen"):
        ev.evaluate(baselines.RuleBased(), "tiny", dp_result, time_policy=False)
    row = ev.evaluate(baselines.RuleBased(), "tiny", dp_result, time_policy=False,
                      params=hm.HEVParams(loss_on_regen=False))
    assert row["fuel_e_kg"] > 0


def test_load_dp_names_a_truncated_file(tmp_path):
    dp_results.save(dp.solve(dp.DPArgs(cycle="tiny")), tmp_path / "dp_tiny.npz")
    data = (tmp_path / "dp_tiny.npz").read_bytes()
    (tmp_path / "dp_tiny.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="dp_tiny.npz cannot be read"):
        dp_results.load_dp("tiny", tmp_path)


def test_load_dp_hint_solves_the_folders_track(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"python dp.py --cycle tiny --save"):
        dp_results.load_dp("tiny", tmp_path)
    with pytest.raises(FileNotFoundError, match=r"python dp.py --cycle tiny --preset paper --save"):
        dp_results.load_dp("tiny", tmp_path / "paper")


def test_load_dp_checks_what_the_file_says_it_is(tmp_path):
    """A DP reference is trusted by what it records, not by its file name: the cycle, the trace's digest, an optimum."""
    res = dp.solve(dp.DPArgs(cycle="tiny"))
    assert res.cycle_digest == cycles.load("tiny").digest
    dp_results.save(res, tmp_path / "dp_whvc.npz")  # the tiny cycle's result under WHVC's name
    with pytest.raises(ValueError, match="solved on cycle 'tiny', not 'whvc'"):
        dp_results.load_dp("whvc", tmp_path)
    trace = tmp_path / "mine.csv"
    speeds = lambda k: "".join(f"{t},{min(t, 20 - t) * k}\n" for t in range(21))  # noqa: E731 (0 at both ends)
    trace.write_text("time_s,speed_kmh\n" + speeds(3.0))
    edited = dp.solve(dp.DPArgs(cycle=str(trace)))
    trace.write_text("time_s,speed_kmh\n" + speeds(3.1))  # edited in place after the solve
    dp_results.save(edited, tmp_path / f"dp_{edited.cycle}.npz")
    with pytest.raises(ValueError, match=r"digest .*, the cycle now has .* \(its file changed since\)"):
        dp_results.load_dp(str(trace), tmp_path)
    for fuel in (-0.7, 0.0):
        res.fuel_kg = fuel
        dp_results.save(res, tmp_path / "dp_tiny.npz")
        with pytest.raises(ValueError, match="are no DP optimum"):
            dp_results.load_dp("tiny", tmp_path)
    with pytest.raises(ValueError, match="are no DP optimum"):  # a NaN cannot be saved (strict JSON meta)
        dp_results.check_dp(SimpleNamespace(cycle="tiny", cycle_digest="", fuel_kg=float("nan"), soc_final=0.6), "tiny", "x")
