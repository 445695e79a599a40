"""Tests of baselines.py: ECMS against a brute-force scan of its Hamiltonian with hev_model.step_physics, the
least-violating fallback, the rule-based policy's constraint record on WHVC, and the calibration's selection."""
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from pasac_lag_hev import baselines, calibrate
import dp
import evaluation as ev
import hev_env as he
import hev_model as hm

P = hm.HEVParams()
LHV = 42.5e6  # [J/kg]
TE_GRID = np.arange(0.0, 575.0 + 1e-9, 5.0)  # [Nm] 0..T_e,max - T_e,i of the map, 5 Nm (Sec. 5.1)


def brute_force(env, i: int, s: float):
    """Independent scan of all (shift, clutch, t_e) for env i: argmin of m_f dt + s E I_b dt / Q_lhv among the
    candidates without any Eq. (37) violation. Returns (new gear, clutch, t_e, H)."""
    c, k = env.cursor, env.idx[i]
    best = None
    for shift in (-1, 0, 1):
        gear = int(np.clip(env.gear[i] + shift, 0, hm.N_GEARS - 1))
        for clutch, t_e in [(0, 0.0)] + [(1, t) for t in TE_GRID]:
            res = hm.step_physics(P, c.v[k], c.a[k], np.array(gear), np.array(clutch), np.array(t_e),
                                  np.array(env.soc[i]), c.dt)
            if res.cost > 0 or res.drive.viol_te:
                continue
            ocv, _ = hm.battery_ocv_r(P, env.soc[i])
            h = float(res.drive.fuel_rate * c.dt + s * ocv * res.i_b * c.dt / LHV)
            if best is None or h < best[3] - 1e-15:
                best = (gear, clutch, float(t_e), h)
    return best


def test_ecms_without_feedback_matches_brute_force_hamiltonian():
    s = 2.1
    ecms = baselines.ECMS(baselines.ECMSParams(s0=s, k_p=0.0))
    env = he.HEVVecEnv(3, he.EnvConfig(cycle="whvc", random_reset=False), P)
    # three diverse states: different SOCs, and starts that put the truck at speed in different gears
    obs, _ = env.reset(options={"soc0": np.array([0.45, 0.6, 0.78]), "start": np.array([60, 215, 480])})
    rule = baselines.RuleBased()
    checked = engine_on = 0
    for step in range(24):
        if step % 3 == 0:
            gear, shift, clutch, t_e = ecms.choose(obs, env)
            h, admissible, _ = ecms.hamiltonian(obs, env)
            for i in range(env.num_envs):
                g_ref, c_ref, te_ref, h_ref = brute_force(env, i, s)
                assert (gear[i], clutch[i]) == (g_ref, c_ref), f"step {step}, env {i}"
                assert t_e[i] == pytest.approx(te_ref, abs=1e-9)
                assert np.min(np.where(admissible[i], h[i], np.inf)) == pytest.approx(h_ref, rel=1e-9)
                # the encoded action decodes to the same decision in the environment
                g_dec, c_dec, _, te_dec = hm.decode_action(P, ecms(obs, env)[i], env.gear[i], env.interval()[0][i])
                assert (g_dec, c_dec) == (g_ref, c_ref) and te_dec == pytest.approx(te_ref, abs=1e-9)
                checked += 1
                engine_on += int(c_ref == 1 and te_ref > 0)
        obs, *_ = env.step(rule(obs, env))  # move on with another policy to reach varied states
    assert checked == 24 and engine_on >= 3  # the comparison covers non-trivial engine torques


def test_ecms_falls_back_to_the_least_violating_candidate():
    """At SOC_max during braking every candidate charges past SOC_max: take the smallest overshoot."""
    env = he.HEVVecEnv(1, he.EnvConfig(cycle="whvc", random_reset=False), P)
    c = env.cursor
    k = int(np.argmin(hm.wheel_torque(P, c.v, c.a)))  # hardest braking of the cycle
    obs, _ = env.reset(options={"soc0": P.soc_max, "start": k})
    ecms = baselines.ECMS()
    _, admissible, _ = ecms.hamiltonian(obs, env)
    assert not admissible.any()
    gear, _, clutch, t_e = ecms.choose(obs, env)
    res = hm.step_physics(P, c.v[k], c.a[k], gear, clutch, t_e, env.soc, c.dt)
    gears = np.clip(env.gear[0] + np.array([-1, 0, 1]), 0, 5)[:, None]
    clutches = np.r_[0, np.ones(len(TE_GRID), int)][None, :]
    all_res = hm.step_physics(P, c.v[k], c.a[k], gears, clutches, np.r_[0.0, TE_GRID][None, :], env.soc, c.dt)
    cost = np.where(all_res.drive.viol_te, np.inf, all_res.cost)
    assert res.cost[0] == cost.min()
    overshoot = np.where(cost == cost.min(), all_res.soc_next - P.soc_max, np.inf)
    assert res.soc_next[0] - P.soc_max == pytest.approx(overshoot.min(), abs=1e-15)


def test_a_learned_factor_is_ecms_at_that_factor_for_each_env():
    """``s`` replaces the A-ECMS feedback env by env: the decision of ECMS without feedback at each env's factor."""
    env = he.HEVVecEnv(4, he.EnvConfig(cycle="whvc", random_reset=False), P)  # 4 envs: not the 3 shifts' axis
    obs, _ = env.reset(options={"soc0": np.array([0.45, 0.6, 0.78, 0.5]), "start": np.array([60, 215, 480, 700])})
    rule, differ = baselines.RuleBased(), 0
    a = np.array([[-0.85], [0.2], [0.9], [-0.05]])  # -> s = 0.3, 2.4, 3.8, 1.9
    s = baselines.factor_of(a)
    assert s == pytest.approx([0.3, 2.4, 3.8, 1.9]) and baselines.factor_of(np.array([-3.0, 3.0])).tolist() == [0, 4]
    assert baselines.factor_of(a, (1.0, 2.0)) == pytest.approx([1.075, 1.6, 1.95, 1.475])
    learned = baselines.LearnedECMS(lambda o: a)
    for _ in range(40):
        got, acted = baselines.ECMS().choose(obs, env, s), learned(obs, env)
        for i in range(4):
            alone = baselines.ECMS(baselines.ECMSParams(s0=s[i], k_p=0.0))
            assert [x[i] for x in got] == [x[i] for x in alone.choose(obs, env)]
            assert np.array_equal(acted[i], alone(obs, env)[i])
        narrow = baselines.LearnedECMS(lambda o: a, baselines.ECMSParams(s_range=(1.0, 2.0)))(obs, env)
        assert np.array_equal(narrow, baselines.ECMS()(obs, env, baselines.factor_of(a, (1.0, 2.0))))
        low, high = (baselines.ECMS().choose(obs, env, np.full(4, f)) for f in (0.3, 3.8))
        differ += int(np.any(low[3] != high[3]))  # the factor matters: cheap battery energy, less engine torque
        obs, *_ = env.step(rule(obs, env))
    assert differ >= 5


def test_a_residual_factor_corrects_the_a_ecms_feedback():
    """``s_residual``: a = 0 is the ECMS baseline; a shifts s(SOC) by a * s_residual, clipped at |a| = 1."""
    env = he.HEVVecEnv(3, he.EnvConfig(cycle="whvc", random_reset=False), P)
    obs, _ = env.reset(options={"soc0": np.array([0.45, 0.6, 0.7]), "start": np.array([60, 215, 480])})
    a = np.array([[0.0], [0.4], [-2.0]])  # -> corrections 0, +0.2, -0.5 (clipped to -1)
    q = baselines.ECMSParams(s_residual=0.5)
    learned, rule = baselines.LearnedECMS(lambda o: a, q), baselines.RuleBased()
    assert baselines.ECMS(q).learned_factor(a, env.soc) == pytest.approx(
        baselines.ECMS().equivalence_factor(env.soc) + [0.0, 0.2, -0.5])
    for _ in range(30):
        acted = learned(obs, env)
        for i, shift in enumerate((0.0, 0.2, -0.5)):  # A-ECMS with its s0 moved: the same feedback, shifted
            assert np.array_equal(acted[i], baselines.ECMS(baselines.ECMSParams(s0=q.s0 + shift))(obs, env)[i])
        zero = baselines.LearnedECMS(lambda o: np.zeros((3, 1)), q)
        assert np.array_equal(zero(obs, env), baselines.ECMS()(obs, env))
        obs, *_ = env.step(rule(obs, env))


@pytest.mark.parametrize("q", [None, baselines.ECMSParams(s_residual=0.5)], ids=["factor", "residual"])
def test_factor_action_steps_ecms_at_the_factor_of_the_action_across_episodes(q):
    import gymnasium as gym

    from pasac_lag_hev import hev_gym as hg

    env, factor = baselines.FactorAction(hg.GymHEVEnv(cycle="tiny"), q), baselines.ECMS(q).learned_factor
    assert isinstance(env, gym.ActionWrapper) and env.action_space.shape == (1,)
    core = he.HEVVecEnv(1, he.EnvConfig(cycle="tiny", random_reset=False), P)
    steps = 0
    for episode in range(2):  # the second episode: the wrapper reads the state of the new one
        obs, info = env.reset(seed=3 + episode)
        ref, _ = core.reset(options={"soc0": info["soc"], "start": info["start"]})
        assert np.allclose(obs, ref[0], rtol=1e-6)
        done = False
        while not done:
            a = np.array([np.sin(steps)], dtype=np.float32)
            obs, reward, terminated, truncated, _ = env.step(a)
            ref, ref_reward, *_ = core.step(baselines.ECMS()(ref, core, factor(a, core.soc)))
            assert np.allclose(obs, ref[0], rtol=1e-6) and reward == pytest.approx(ref_reward[0])
            done, steps = terminated or truncated, steps + 1
    assert steps == 2 * core.cursor.n_steps


def test_calibrated_ecms_is_charge_sustaining_on_whvc_without_violations():
    traj = ev.rollout(baselines.ECMS(), "whvc", 0.6, time_policy=False)
    assert traj.psi[0] == 0
    assert abs(traj.soc_final[0] - 0.6) < 0.03
    assert traj.soc[0].min() >= P.soc_min and traj.soc[0].max() <= P.soc_max


def test_rule_based_has_no_violations_on_whvc():
    traj = ev.rollout(baselines.RuleBased(), "whvc", ev.correction_soc0s(P), time_policy=False)
    assert traj.psi.tolist() == [0] * 7  # nominal run and all six correction runs
    steps = traj.steps
    assert np.all(steps["clutch"][steps["t_w"] < 0] == 0)  # braking: clutch open, regeneration first
    assert np.any(steps["clutch"] == 1) and np.any((steps["clutch"] == 0) & (steps["t_w"] > 0))  # both modes used
    assert abs(traj.soc_final[0] - 0.6) < 0.05


def test_rule_based_reads_only_obs_gear_soc_and_the_current_interval():
    env = he.HEVVecEnv(4, he.EnvConfig(cycle="whvc", random_reset=True), P)
    obs, _ = env.reset(seed=3)
    rule = baselines.RuleBased()
    v, a = env.interval()
    bare = SimpleNamespace(gear=env.gear.copy(), soc=env.soc.copy(), params=P, interval=lambda: (v.copy(), a.copy()))
    np.testing.assert_array_equal(rule(obs, env), rule(obs, bare))


def test_calibration_picks_the_least_gap_among_admissible_points():
    dp_result = SimpleNamespace(fuel_kg=0.025, soc_final=0.59)
    grid = calibrate.CalibrationGrid(s0=(1.8, 2.0), k_p=(10.0, 20.0), cycle="tiny", cs_tol=0.2)
    best, rows = calibrate.calibrate_ecms(dp_result, grid)
    assert len(rows) == 4
    admissible = [r for r in rows if r["admissible"]]
    assert admissible and (best.s0, best.k_p) == min(((r["gap"], r["s0"], r["k_p"]) for r in admissible))[1:]
    with pytest.raises(RuntimeError, match="no grid point"):
        calibrate.calibrate_ecms(dp_result, replace(grid, cs_tol=0.0))


def test_validation_scoring_picks_the_least_score_among_points_without_violations(monkeypatch):
    grid = calibrate.CalibrationGrid(s0=(1.4, 1.9), k_p=(0.0, 5.0))
    best, rows = calibrate.score_ecms_on_validation(grid, validation=("tiny",), n=2)
    assert [(r["s0"], r["k_p"]) for r in rows] == [(1.4, 0.0), (1.4, 5.0), (1.9, 0.0), (1.9, 5.0)]
    one = ev.validate(baselines.ECMS(baselines.ECMSParams(s0=1.4, k_p=5.0)), ("tiny",), P, n=2)
    assert rows[1]["score"] == one["score"] and rows[1]["violation_steps"] == one["cost"]
    assert len({r["score"] for r in rows}) == 4  # distinct, so the choice below is not a tie
    assert (best.s0, best.k_p) == min((r["score"], r["s0"], r["k_p"]) for r in rows if r["violation_steps"] == 0)[1:]
    real = ev.validate  # a point that violates is never chosen, however low its score
    low = {"s0": best.s0, "k_p": best.k_p}
    monkeypatch.setattr(ev, "validate", lambda policy, *a, **k: {**real(policy, *a, **k), "cost": 1.0} if (
        policy.params.s0, policy.params.k_p) == (low["s0"], low["k_p"]) else real(policy, *a, **k))
    again, _ = calibrate.score_ecms_on_validation(grid, validation=("tiny",), n=2)
    assert (again.s0, again.k_p) != (best.s0, best.k_p)
    monkeypatch.setattr(ev, "validate", lambda *a, **k: {**real(*a, **k), "cost": 0.5})
    with pytest.raises(RuntimeError, match="every grid point violates"):
        calibrate.score_ecms_on_validation(grid, validation=("tiny",), n=2)


def test_make_rejects_unknown_names():
    assert isinstance(baselines.make("ecms"), baselines.ECMS)
    assert isinstance(baselines.make("rule"), baselines.RuleBased)
    with pytest.raises(ValueError, match="unknown baseline"):
        baselines.make("mpc")


@pytest.mark.parametrize("cmd", ["calibrate", "validate"])
def test_cli_never_overwrites_a_result_without_force(tmp_path, capsys, cmd):
    out = tmp_path / "done.json"
    out.write_text("{}")
    with pytest.raises(SystemExit) as stop:
        calibrate.main([cmd, "--out", str(out)])
    assert stop.value.code == 2 and "exists; add --force" in capsys.readouterr().err
    assert out.read_text() == "{}"


def test_record_writes_the_rows_reproduce_tables_and_never_over_a_file_without_force(tmp_path, capsys):
    from pasac_lag_hev import dp_results, report

    dp_result = dp.solve(dp.DPArgs(cycle="tiny", n_soc=41, te_step=25.0))
    dp_results.save(dp_result, tmp_path / "dp_tiny.npz")
    calibrate.main(["record", "--cycles", "tiny", "--results-dir", str(tmp_path)])
    rows, missing = report.baseline_rows({"tiny": dp_result}, tmp_path, ("tiny",))
    assert missing == [] and [r["algo"] for r in rows] == list(baselines.NAMES)
    assert rows[0]["fuel_o_kg"] == pytest.approx(ev.evaluate(baselines.make("ecms"), "tiny", dp_result)["fuel_o_kg"])
    kept = (tmp_path / "baselines_tiny.json").read_bytes()
    with pytest.raises(SystemExit) as exc:
        calibrate.main(["record", "--cycles", "tiny", "--results-dir", str(tmp_path)])
    assert exc.value.code == 2 and "exists; add --force" in capsys.readouterr().err
    assert (tmp_path / "baselines_tiny.json").read_bytes() == kept
