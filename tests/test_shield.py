"""Tests of shield.py against the environment itself: random states of every shipped cycle, random actions, the
shielded action stepped by ``HEVVecEnv.step``, and a brute-force search over a finer action grid as the oracle."""
import numpy as np
import pytest

import cycles
import evaluation as ev
import hev_env as he
import hev_model as hm
from pasac_lag_hev import shield

P = hm.HEVParams()
N_STATES = 200
N_BRUTE = 201  # torque fractions of the brute-force oracle per choice (finer than the shield's 33)


def random_states(cycle: str, n: int, seed: int):
    """An env on ``cycle`` restored to n random states (start, SOC around the window, gear, clutch)."""
    rng = np.random.default_rng(seed)
    env = he.HEVVecEnv(n, he.EnvConfig(cycle=cycle, random_reset=False), P)
    env.reset()
    state = {"start": rng.integers(0, env.cursor.n_steps, n), "t": 0, "soc": rng.uniform(0.38, 0.82, n),
             "gear": rng.integers(0, hm.N_GEARS, n), "clutch": rng.integers(0, 2, n)}
    return env, state, env.restore(state), rng.uniform(-1.2, 1.2, (n, hm.ACTION_DIM))


def outside(soc):
    """Distance of SOC outside [SOC_min, SOC_max] [-]."""
    return np.maximum(P.soc_min - soc, 0.0) + np.maximum(soc - P.soc_max, 0.0)


def env_cost(env, state, action, with_outside=False):
    """Eq. (37) cost of each row's action, by the environment's own step from ``state`` (and the next SOC's
    distance outside the window)."""
    env.restore(state)
    _, _, cost, *_, info = env.step(action)
    return (cost, outside(info["soc"])) if with_outside else cost


def brute_force(env, state, n_frac=N_BRUTE, with_outside=False):
    """Cost (N, 6, n_frac) of every choice x torque fraction (encode_action), on the env's own interval data."""
    j, c = state["start"], env.cursor
    frac = np.linspace(0.0, 1.0, n_frac)
    action = hm.encode_action(P, hm.SHIFTS[:, None], hm.CLUTCHES[:, None], frac[None, :])  # (6, F, 7)
    v, a, gear, soc = (np.asarray(x)[:, None, None] for x in (c.v[j], c.a[j], state["gear"], state["soc"]))
    new_gear, clutch, _, t_e = hm.decode_action(P, action[None], gear, v)
    res = hm.step_physics(P, v, a, new_gear, clutch, t_e, soc, c.dt)
    return (res.cost, outside(res.soc_next)) if with_outside else (res.cost, 2.0 * frac - 1.0)


@pytest.mark.parametrize("cycle", list(cycles.CYCLES))
def test_shielded_action_never_violates_where_an_admissible_action_exists(cycle):
    env, state, obs, action = random_states(cycle, N_STATES, seed=sorted(cycles.CYCLES).index(cycle))
    out, info = shield.Shield(P, env.cursor.dt)(obs, action)
    cost, out_soc = env_cost(env, state, out, with_outside=True)
    brute, _ = brute_force(env, state)
    exists = (brute == 0).any(axis=(1, 2))
    assert np.all(cost[exists] == 0)  # never violates where an admissible action exists
    assert np.array_equal(info["infeasible"], ~exists)  # flagged exactly where none exists
    assert np.array_equal(info["cost"], cost)  # the predicted violations are the env's
    assert np.all(info["cost"][~exists] == brute[~exists].min(axis=(1, 2)))  # the fewest violations
    # and among those the next SOC nearest the window, at least as near as on the shield's own torque grid
    brute33, brute_out = brute_force(env, state, n_frac=shield.ShieldConfig.n_grid, with_outside=True)
    least = brute33.min(axis=(1, 2), keepdims=True)
    best_out = np.where(brute33 == least, brute_out, np.inf).min(axis=(1, 2))
    assert np.all(out_soc[~exists] <= best_out[~exists] + 1e-12) and np.any(out_soc[~exists] > 0)
    kept = env_cost(env, state, action) == 0
    assert kept.sum() > N_STATES // 2 and np.array_equal(out[kept], action[kept]) and not info["changed"][kept].any()
    assert np.all(info["changed"][~kept & exists])  # a violating action with an admissible alternative is replaced
    print(f"{cycle}: {int((~exists).sum())} of {N_STATES} random states without an admissible action")


def test_the_replacement_is_the_nearest_admissible_action():
    """Nearest: the best-ranked choice that has an admissible torque, with the admissible torque closest to u."""
    for cycle in ("whvc", "hhddt"):
        env, state, obs, action = random_states(cycle, N_STATES, seed=7)
        out, info = shield.Shield(P, env.cursor.dt)(obs, action)
        brute, u_grid = brute_force(env, state)
        ok = brute == 0  # (N, 6, F)
        rank = np.argsort(np.argsort(-action[:, :6], axis=1, kind="stable"), axis=1)
        has = ok.any(axis=2)  # (N, 6)
        rows = np.flatnonzero(has.any(axis=1))
        best_choice = np.argmin(np.where(has, rank, 99), axis=1)
        choice = np.argmax(out[:, :6], axis=1)
        assert np.array_equal(choice[rows], best_choice[rows])
        u_a, u_s = np.clip(action[:, 6], -1, 1), np.clip(out[:, 6], -1, 1)
        engaged = rows[hm.CLUTCHES[choice[rows]] == 1]
        dist = np.where(ok[engaged, choice[engaged]], np.abs(u_grid - u_a[engaged, None]), np.inf).min(axis=1)
        # no farther than the oracle's nearest grid value (up to the refinement's resolution, 2/32/16^2)
        assert np.all(np.abs(u_s[engaged] - u_a[engaged]) <= dist + 2.0 / 32 / 256 + 1e-12)
        assert np.any(np.abs(u_s[engaged] - u_a[engaged]) > 0)  # some torque was clipped
        open_ = rows[hm.CLUTCHES[choice[rows]] == 0]
        assert np.array_equal(u_s[open_], u_a[open_])  # a declutched engine ignores the torque: kept


def test_with_choice_makes_the_choice_the_argmax_and_keeps_the_other_scores():
    action = np.array([[0.1, 0.9, -0.3, 0.5, 0.9, -1.0, 0.2]])  # a tie at the top (indices 1 and 4)
    choice = np.arange(6)[None, :]
    out = shield.Shield.with_choice(action, choice, np.full((1, 6), -0.5))
    assert np.array_equal(np.argmax(out[0, :, :6], axis=1), np.arange(6))
    assert np.all(out[0, :, 6] == -0.5) and np.all(np.abs(out[0, :, :6]) <= 1.0)
    swapped = out[0, 2, :6]  # choice 2 takes the top score 0.9, the old top (index 1) its -0.3
    assert swapped[2] == 0.9 and swapped[1] == -0.3 and swapped[3] == 0.5 and 0.9 - swapped[4] < 1e-15


def test_shielded_policy_counts_the_steps_without_an_admissible_action():
    rng = np.random.default_rng(3)
    policy = shield.shielded(lambda obs, env: rng.uniform(-1, 1, (len(obs), hm.ACTION_DIM)))
    traj = ev.rollout(policy, "tiny", [0.41, 0.6, 0.79], P, time_policy=False)
    (env, infeasible), = policy.infeasible.items()
    violated = (traj.steps["cost_tm"] + traj.steps["cost_omega"] + traj.steps["cost_soc"]) > 0
    assert np.array_equal(infeasible, violated.sum(axis=1))  # every violation is a counted infeasible step
    assert policy.changed[env].sum() > 0 and env.num_envs == 3


def test_an_infeasible_state_keeps_the_fewest_violations():
    """First gear at the cycle's top speed: no shift brings omega under omega_max, I(omega) = 1 is the least."""
    env, state, _, action = random_states("whvc", 1, seed=0)
    state = {**state, "start": np.array([int(np.argmax(env.cursor.v))]), "gear": np.array([0]),
             "soc": np.array([0.6])}
    out, info = shield.Shield(P, 1.0)(env.restore(state), action)
    brute, _ = brute_force(env, state)
    assert info["infeasible"][0] and info["cost"][0] == brute.min() == env_cost(env, state, out)[0] >= 1


def test_bad_input_is_one_clear_error():
    sh = shield.Shield(P)
    obs = he.HEVVecEnv(2, he.EnvConfig(cycle="tiny"), P).reset(seed=0)[0]
    act = np.zeros((2, hm.ACTION_DIM))
    with pytest.raises(ValueError, match=r"obs: expected shape \(N, 6\)"):
        sh(obs[0], act)
    bad = obs.copy()
    bad[1, 4] = 2.5
    with pytest.raises(ValueError, match="obs: row 1: i_g = 2.5 is none of the gear ratios"):
        sh(bad, act)
    bad[1, 4], bad[0, 3] = obs[1, 4], np.nan
    with pytest.raises(ValueError, match="obs: row 0: NaN"):
        sh(bad, act)
    with pytest.raises(ValueError, match=r"action: expected shape \(2, 7\)"):
        sh(obs, act[:, :6])
    assert sh(obs.astype(np.float32), act)[0].shape == (2, 7)  # a float32 observation (Gymnasium's) is read
    with pytest.raises(ValueError, match="ShieldConfig.n_grid must be an integer >= 2"):
        shield.ShieldConfig(n_grid=1)
    with pytest.raises(ValueError, match="dt must be"):
        shield.Shield(P, dt=0.0)
