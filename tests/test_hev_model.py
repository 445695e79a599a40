"""Powertrain physics and environment (hev_model.py) against hand-worked numbers and invariants.

Oracles used here, none of them calls the formula under test:
- three operating points worked by hand from Table 1 and the map CSVs (data/maps), every step written out;
- energy balances that must hold exactly: the Eq. (27) work over a whole cycle (kinetic energy returns to 0),
  the shaft power balance of Eq. (29) per step, the battery's terminal power and the Coulomb count of Eq. (31);
- N scalar environments against one vectorized environment, bit for bit;
- the PASAC penalty of Eqs. (40)-(43) worked by hand for each branch.
"""

import re

import numpy as np
import pytest

import cycles
import hev_env as he
import hev_model as hm

P = hm.HEVParams()
ETA = 0.931 * 0.931  # eta_f * eta_g (Table 1) = 0.866761
Q_AS = 6.5 * 3600.0  # [As] Q_max (Table 1)
IDLE_FUEL = 0.000475  # [kg/s] fuel map at (100 rad/s, 25 Nm): 0.0004 + 0.25 * (0.0007 - 0.0004)


def physics(v, a, gear, clutch, t_e, soc, params=P):
    """step_physics on 0-d arrays."""
    return hm.step_physics(params, np.asarray(v, float), np.asarray(a, float), np.asarray(gear),
                           np.asarray(clutch), np.asarray(t_e, float), np.asarray(soc, float))


def close(actual, expected, rel=1e-9, atol=0.0):
    np.testing.assert_allclose(actual, expected, rtol=rel, atol=atol)


# ---------------------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------------------

def test_table1_and_driveline_data():
    assert (P.omega_max, P.t_b_max, P.i_d, P.eta_f, P.eta_g) == (250.0, 6000.0, 4.11, 0.931, 0.931)
    assert (P.mass, P.area, P.r_wheel, P.mu_roll, P.rho_air, P.c_d, P.grade) == (
        5000.0, 6.73, 0.5715, 0.01, 1.1985, 0.65, 0.0)
    assert (P.q_max, P.n_cells) == (6.5, 112)
    np.testing.assert_array_equal(P.gear_ratios, [6.25, 3.583, 2.22, 1.36, 1.0, 0.74])
    assert (P.t_e_idle, P.omega_e_idle) == (25.0, 100.0)
    assert (P.soc_min, P.soc_max) == (0.4, 0.8)


def test_idle_fuel_and_reference_penalty_from_map():
    # the idle point lies between map rows 0 and 100 Nm in the 100 rad/s column
    close(hm.fuel_rate(P, np.asarray(100.0), np.asarray(25.0)), IDLE_FUEL)
    # Eq. (43) p~ = (min + max) / 2 of the fuel map = (0.0004 + 0.009) / 2
    close(hm.reference_penalty(P), 0.0047)


# ---------------------------------------------------------------------------------------------------------
# Operating points worked by hand (Table 1, data/maps/*.csv)
# ---------------------------------------------------------------------------------------------------------

def test_traction_point_by_hand():
    """v = 10 m/s, a = 0.5 m/s^2, 3rd gear (i_g = 2.22), clutch engaged, T_e,d = 150 Nm, SOC = 0.65."""
    # Eq. (27): F_aero = 0.5 * 1.1985 * 0.65 * 6.73 * 10^2 = 262.1419125 N
    #           F_roll = 0.01 * 5000 * 9.81 = 490.5 N,  m a = 5000 * 0.5 = 2500 N
    #           T_w = (262.1419125 + 490.5 + 2500) * 0.5715 = 1858.88485299375 Nm
    t_w = 1858.88485299375
    # Eq. (28): i_d i_g = 4.11 * 2.22 = 9.1242;  omega = 10 / 0.5715 * 9.1242 = 159.6535433070867 rad/s
    omega = 159.6535433070867
    # Eq. (29), driving (losses divide): T_e,d + T_m = T_w / (9.1242 * 0.866761) = 1858.88485 / 7.9085007162
    #           = 235.0489580390322 Nm  ->  T_m = 235.0489580390322 - 150 = 85.04895803903216 Nm
    t_m = 85.04895803903216
    # Eq. (30): clutch engaged and omega > 100 rad/s  ->  omega_e = omega
    # fuel map at (omega_e, 150 + 25 = 175 Nm): rows 100 / 200 Nm (weight 0.75 on 200), columns 150 / 175 rad/s,
    #   w = (159.6535433070867 - 150) / 25 = 0.3861417322834666
    #   row 100 Nm: 0.0010 + w * (0.0013 - 0.0010) = 0.00111584251968504
    #   row 200 Nm: 0.0018 + w * (0.0021 - 0.0018) = 0.00191584251968504
    #   m_f = 0.25 * 0.00111584251968504 + 0.75 * 0.00191584251968504 = 0.00171584251968504 kg/s
    fuel = 0.00171584251968504
    # motor map at (omega, 85.049 Nm): rows 0 / 100 Nm (weight 0.8504895803903216 on 100), same columns
    #   row 0: 0.85 flat;  row 100: 0.875 + w * (0.825 - 0.875) = 0.8556929133858266
    #   eta_m = 0.85 + 0.8504895803903216 * (0.8556929133858266 - 0.85) = 0.8548417635167102
    eta_m = 0.8548417635167102
    # Eq. (31) motoring: p_batt = T_m omega / eta_m = 85.04896 * 159.65354 / 0.85484 = 15884.07128080353 W
    p_batt = 15884.07128080353
    # battery at SOC 0.65 (between 0.6 and 0.7): OCV_cell = 3.89 V, R_cell = 1.295 mOhm
    #   E = 112 * 3.89 = 435.68 V,  R_b = 112 * 1.295e-3 = 0.14504 Ohm
    #   I_b = (E - sqrt(E^2 - 4 R_b p_batt)) / (2 R_b) = (435.68 - sqrt(180601.759605729)) / 0.29008
    #       = (435.68 - 424.972657480136) / 0.29008 = 36.91168822346929 A
    i_b = 36.91168822346929
    # SOC' = 0.65 - 36.91168822346929 * 1 s / (6.5 * 3600 As) = 0.65 - 0.0015774225736525 = 0.6484225774263475
    d_soc = -0.0015774225736525
    # engine limit at omega_e: 600 + w * (575 - 600) = 590.35 Nm > 175 Nm; motor limit 600 Nm > 85 Nm

    r = physics(10.0, 0.5, 2, 1, 150.0, 0.65)
    d = r.drive
    close(d.t_w, t_w)
    close(d.omega, omega)
    close(d.omega_e, omega)
    close(d.t_e, 150.0)
    close(d.t_m, t_m)
    assert d.t_b == 0.0
    close(d.fuel_rate, fuel)
    close(d.eta_m, eta_m)
    close(d.p_batt, p_batt)
    close(r.i_b, i_b)
    close(r.soc_next - 0.65, d_soc, rel=1e-8)
    close(r.soc_next, 0.6484225774263475)
    close(hm.engine_max_torque(P, d.omega_e), 590.3464566929133)
    assert (r.cost_omega, r.cost_tm, r.cost_soc, r.cost) == (0.0, 0.0, 0.0, 0.0)
    assert not d.viol_te


def test_regen_within_motor_limit_by_hand():
    """v = 9 m/s, a = -1.2 m/s^2, 3rd gear, clutch open, SOC = 0.55: all braking torque regenerated."""
    # Eq. (27): F_aero = 0.5 * 1.1985 * 0.65 * 6.73 * 81 = 212.334949125 N; F = 212.334949125 + 490.5 - 6000
    #           = -5297.165050875 N;  T_w = -5297.165050875 * 0.5715 = -3027.329826575062 Nm
    t_w = -3027.329826575062
    # Eq. (28): omega = 9 / 0.5715 * 9.1242 = 143.688188976378 rad/s (motor limit there: -600 Nm)
    omega = 143.688188976378
    # Eq. (29), braking (power flows wheel -> shaft, losses multiply): T_m = T_w * 0.866761 / 9.1242
    #           = -287.5837254567006 Nm, inside [-600, 600] -> T_b = 0
    t_m = -287.5837254567006
    # motor map: rows -300 / -200 Nm, weight (t_m + 300) / 100 = 0.1241627454329944 on -200;
    #   columns 125 / 150 rad/s, w = (143.688 - 125) / 25 = 0.7475275590551189
    #   row -300: 0.900 + w * (0.925 - 0.900) = 0.9186881889763781
    #   row -200: 0.900 + w * (0.910 - 0.900) = 0.9074752755905512
    #   eta_m = 0.9186881889763781 * 0.8758372545670056 + 0.9074752755905512 * 0.1241627454329944
    #         = 0.9172959628660915
    eta_m = 0.9172959628660915
    # Eq. (31) generating: p_batt = T_m omega eta_m = -287.58373 * 143.68819 * 0.91730 = -37904.85665209365 W
    p_batt = -37904.85665209365
    # SOC 0.55: OCV_cell 3.83 V, R_cell 1.29 mOhm -> E = 428.96 V, R_b = 0.14448 Ohm
    #   I_b = (428.96 - sqrt(428.96^2 + 4 * 0.14448 * 37904.857)) / 0.28896 = -85.88039173249497 A
    i_b = -85.88039173249497
    # SOC' = 0.55 + 85.88039173249497 / 23400 = 0.55 + 0.0036701022107904
    d_soc = 0.0036701022107904

    r = physics(9.0, -1.2, 2, 0, 300.0, 0.55)  # t_e is ignored while declutched
    d = r.drive
    close(d.t_w, t_w)
    close(d.omega, omega)
    assert d.omega_e == 100.0 and d.t_e == 0.0  # Eq. (30): declutched engine idles
    close(d.t_m, t_m)
    assert d.t_b == 0.0
    close(d.eta_m, eta_m)
    close(d.p_batt, p_batt)
    close(r.i_b, i_b)
    close(r.soc_next - 0.55, d_soc, rel=1e-8)
    close(d.fuel_rate, IDLE_FUEL)
    assert r.cost == 0.0


def test_engine_torque_requested_while_braking_is_absorbed_by_the_motor():
    """Decision 7: braking with the clutch engaged, a requested T_e,d is delivered and the motor takes it on top of
    the regenerated torque of the case above (T_m = -287.5837254567006 Nm): T_m = -287.58 - 150 Nm, no brake."""
    for t_e, t_m in ((0.0, -287.5837254567006), (150.0, -437.5837254567006)):
        d = physics(9.0, -1.2, 2, 1, t_e, 0.55).drive
        assert d.t_e == t_e and d.t_b == 0.0
        close(d.t_m, t_m)


def test_regen_beyond_motor_limit_mechanical_brake_by_hand():
    """v = 24 m/s, a = -1.5 m/s^2, 4th gear (i_g = 1.36), clutch open, SOC = 0.72: the brake takes the rest."""
    # Eq. (27): F_aero = 0.5 * 1.1985 * 0.65 * 6.73 * 576 = 1509.937416 N; F = 1509.937416 + 490.5 - 7500
    #           = -5499.562584 N;  T_w = -5499.562584 * 0.5715 = -3143.000016756 Nm
    t_w = -3143.000016756
    # Eq. (28): i_d i_g = 4.11 * 1.36 = 5.5896;  omega = 24 / 0.5715 * 5.5896 = 234.7338582677166 rad/s
    omega = 234.7338582677166
    # regen demand at the shaft: T_w * 0.866761 / 5.5896 = -487.3747383575654 Nm
    # motor limit (motor_max_torque.csv, 225 -> 250 rad/s: -330 -> -280 Nm):
    #   T_m,min = -330 + (234.7338582677166 - 225) / 25 * 50 = -310.5322834645668 Nm  -> exceeded
    t_m = -310.5322834645668
    # the brake takes the rest at the shaft, 487.3747383575654 - 310.5322834645668 = 176.8424548929985 Nm,
    # which is T_b = 176.8424548929985 * 5.5896 / 0.866761 = 1140.428083254674 Nm at the wheel (< 6000 Nm)
    t_b = 1140.428083254674
    # motor map at (omega, T_m,min): rows -400 / -300 Nm, weight (t_m + 400) / 100 = 0.8946771653543317 on -300;
    #   columns 225 / 250 rad/s, w = (234.734 - 225) / 25 = 0.3893543307086634
    #   row -400: 0.875 flat;  row -300: 0.825 + w * (0.850 - 0.825) = 0.8347338582677165
    #   eta_m = 0.875 * 0.1053228346456683 + 0.8347338582677165 * 0.8946771653543317 = 0.8389748024552048
    eta_m = 0.8389748024552048
    # p_batt = -310.53228 * 234.73386 * 0.83897 = -61154.92130046849 W
    p_batt = -61154.92130046849
    # SOC 0.72: OCV_cell = 3.92 + 0.2 * 0.08 = 3.936 V, R_cell = 1.31 - 0.2 * 0.01 = 1.308 mOhm
    #   E = 440.832 V, R_b = 0.146496 Ohm;  I_b = (E - sqrt(230168.6576273337)) / 0.292992 = -132.8601389785196 A
    i_b = -132.8601389785196
    d_soc = 132.8601389785196 / 23400.0  # = 0.0056777837170307

    r = physics(24.0, -1.5, 3, 0, 0.0, 0.72)
    d = r.drive
    close(d.t_w, t_w)
    close(d.omega, omega)
    close(d.t_m, t_m)
    close(hm.motor_limits(P, d.omega)[0], t_m)
    close(d.t_b, t_b)
    close(d.eta_m, eta_m)
    close(d.p_batt, p_batt)
    close(r.i_b, i_b)
    close(r.soc_next - 0.72, d_soc, rel=1e-8)
    close(d.fuel_rate, IDLE_FUEL)
    assert r.cost == 0.0  # the motor sits exactly on its limit: no violation


def test_brake_saturation_leaves_the_rest_on_the_motor():
    # a = -20 m/s^2 at 9 m/s in 3rd gear: T_w ~ -5.6e4 Nm, far beyond T_b,max + regen
    r = physics(9.0, -20.0, 2, 0, 0.0, 0.6)
    d = r.drive
    assert d.t_b == 6000.0  # T_b,max (Table 1)
    t_m_min = hm.motor_limits(P, d.omega)[0]
    assert d.t_m < t_m_min
    # what the motor carries is the demand minus the saturated brake, Eq. (29) braking
    close(d.t_m, (d.t_w + 6000.0) * ETA / (4.11 * 2.22))
    assert r.cost_tm == 1.0 and d.viol_tm


def test_slipping_clutch_launch_by_hand():
    # v = 1 m/s in 1st gear: omega = 1 / 0.5715 * 4.11 * 6.25 = 44.94750656 rad/s < 100 rad/s idle speed:
    # the engaged clutch slips, the engine stays at 100 rad/s and delivers T_e,d = 100 Nm to the shaft.
    # fuel at (100 rad/s, 125 Nm): 0.0007 + 0.25 * (0.00125 - 0.0007) = 0.0008375 kg/s
    r = physics(1.0, 0.2, 0, 1, 100.0, 0.6)
    d = r.drive
    close(d.omega, 1.0 / 0.5715 * 4.11 * 6.25)
    assert d.omega_e == 100.0
    close(d.fuel_rate, 0.0008375)
    close(d.t_m, d.t_w / (4.11 * 6.25 * ETA) - 100.0)


def test_standstill_needs_no_torque():
    # our choice in wheel_torque: no rolling resistance at standstill, so an idling truck asks for nothing
    assert hm.wheel_torque(P, np.asarray(0.0), np.asarray(0.0)) == 0.0
    close(hm.wheel_torque(P, np.asarray(1e-3), np.asarray(0.0)), (0.5 * 1.1985 * 0.65 * 6.73 * 1e-6 + 490.5) * 0.5715)
    r = physics(0.0, 0.0, 0, 0, 0.0, 0.6)
    assert r.drive.t_m == 0.0 and r.drive.p_batt == 0.0 and r.soc_next == 0.6 and r.cost == 0.0
    close(r.drive.fuel_rate, IDLE_FUEL)


def test_loss_direction_as_printed_in_eq29():
    # loss_on_regen=False: Eq. (29) literally, dividing by eta_f eta_g also when braking
    p = hm.HEVParams(loss_on_regen=False)
    r = physics(9.0, -1.2, 2, 0, 0.0, 0.55, params=p)
    close(r.drive.t_m, -3027.329826575062 / (9.1242 * 0.866761))  # = -382.7947... Nm
    assert abs(r.drive.t_m) > abs(physics(9.0, -1.2, 2, 0, 0.0, 0.55).drive.t_m)


def test_battery_over_power_is_flagged_and_capped():
    soc = np.asarray(0.6)
    e, r_b = hm.battery_ocv_r(P, soc)  # 112 * 3.86 V, 112 * 1.28 mOhm
    close(e, 432.32)
    close(r_b, 0.14336)
    p_max = e * e / (4 * r_b)  # [W] maximum deliverable power
    _, i_b, over = hm.battery(P, soc, np.asarray(1.01 * p_max))
    assert over
    close(i_b, e / (2 * r_b))
    _, _, over = hm.battery(P, soc, np.asarray(0.99 * p_max))
    assert not over


def test_battery_factors_restate_battery():
    # Eq. (31) at fixed SOC (DP's form): P_max by hand (432.32 V, 0.14336 Ohm at SOC 0.6), and SOC' within a few
    # ulps of hev_model.battery for charging and discharging powers below P_max
    p_max, gain, base = hm.battery_factors(P, np.asarray(0.6), 2.0)
    close(p_max, 432.32 ** 2 / (4 * 0.14336))
    p_batt = np.linspace(-100e3, 0.9 * p_max, 11)
    want = hm.battery(P, np.asarray(0.6), p_batt, 2.0)[0]
    got = base + gain * np.sqrt(p_max - p_batt)
    assert np.max(np.abs(got - want) / np.spacing(want)) <= 4.0


# ---------------------------------------------------------------------------------------------------------
# Energy balances
# ---------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", cycles.PAPER_CYCLES)
def test_whole_cycle_wheel_work_is_aero_plus_rolling(name):
    # With v the interval mean and a = v_{k+1} - v_k, m a v dt = m/2 (v_{k+1}^2 - v_k^2) telescopes to zero from
    # standstill to standstill, so sum T_w v / r dt = sum F_aero v dt + mu m g * distance exactly. Rolling is
    # switched off only where v = 0, where it contributes no work anyway.
    c = cycles.load(name)
    cur = cycles.Cursor(c)
    t_w = hm.wheel_torque(P, cur.v, cur.a)
    work = np.sum(t_w * cur.v / 0.5715 * cur.dt)  # [J]
    v_mean = 0.5 * (c.speed[1:] + c.speed[:-1])
    aero = np.sum(0.5 * 1.1985 * 0.65 * 6.73 * v_mean ** 3)  # [J], dt = 1 s
    rolling = 0.01 * 5000 * 9.81 * np.sum(v_mean)  # [J], mu m g * trapezoidal distance
    close(work, aero + rolling, rel=1e-9)
    close(np.sum(v_mean) / 1000.0, cycles.statistics(c)["distance_km"], rel=1e-4)  # the same distance


def run_episode(env, policy, **reset_kw):
    """Roll one whole episode; returns the stacked infos (dict of arrays) and the rewards and costs."""
    obs, _ = env.reset(**reset_kw)
    infos, rewards, costs = [], [], []
    done = False
    while not done:
        obs, reward, cost, terminated, truncated, info = env.step(policy(obs))
        infos.append(info)
        rewards.append(reward)
        costs.append(cost)
        done = np.all(terminated | truncated)
    return {k: np.array([i[k] for i in infos]) for k in infos[0]}, np.array(rewards), np.array(costs)


def random_policy(seed, shape):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.5, 1.5, shape + (hm.ACTION_DIM,))


def soc_rule(obs):
    """A hand rule: shift by shaft speed, clutch in above 6 m/s, engine share rising as the SOC falls."""
    v0, t_w, soc, i_g = obs[..., 0], obs[..., 2], obs[..., 3], obs[..., 4]
    omega = v0 / P.r_wheel * P.i_d * i_g
    shift = np.where(omega > 190.0, 1, np.where(omega < 110.0, -1, 0))
    clutch = (v0 > 6.0).astype(int)
    frac = np.where(t_w > 0.0, np.clip(0.3 + 3.0 * (0.6 - soc), 0.0, 1.0), 0.0)
    return hm.encode_action(P, shift, clutch, frac)


def test_episode_wheel_work_through_env():
    # the environment walks the whole cycle once: same balance from its own info
    env = he.HEVVecEnv(1, he.EnvConfig(cycle="whvc"))
    info, _, _ = run_episode(env, soc_rule, seed=0, options={"soc0": 0.6, "start": 0})
    c = cycles.load("whvc")
    v_mean = 0.5 * (c.speed[1:] + c.speed[:-1])
    close(info["v"][:, 0], v_mean, rel=1e-15)
    work = np.sum(info["t_w"] * info["v"] / 0.5715)
    close(work, np.sum(0.5 * 1.1985 * 0.65 * 6.73 * v_mean ** 3) + 490.5 * np.sum(v_mean), rel=1e-9)


@pytest.fixture(scope="module")
def random_episode():
    """Eight whole WHVC episodes under random actions (every branch of the physics gets visited)."""
    env = he.HEVVecEnv(8, he.EnvConfig(cycle="whvc"))
    return run_episode(env, random_policy(3, (8,)), seed=100)


def test_per_step_shaft_power_balance(random_episode):
    info, _, _ = random_episode
    t_w, t_b, v, omega = info["t_w"], info["t_b"], info["v"], info["omega"]
    shaft = (info["t_e"] + info["t_m"]) * omega  # [W] engine + motor at the shaft
    wheel = t_w * v / 0.5715  # [W] demanded at the wheel
    drive = t_w >= 0.0
    assert drive.any() and (~drive).any() and (t_b > 0).any()
    # driving: the shaft supplies the wheel plus the losses, P_shaft * eta = P_wheel
    np.testing.assert_allclose(shaft[drive] * ETA, wheel[drive], rtol=1e-9, atol=1e-6)
    # braking: the wheel power minus what the brake dissipates reaches the shaft reduced by the losses
    np.testing.assert_allclose(shaft[~drive], (t_w[~drive] + t_b[~drive]) * v[~drive] / 0.5715 * ETA,
                               rtol=1e-9, atol=1e-6)
    # the brake only acts while braking, within [0, T_b,max], and only once regeneration is saturated
    assert np.all(t_b[drive] == 0.0)
    assert np.all((t_b >= 0.0) & (t_b <= 6000.0))
    t_m_min = hm.motor_limits(P, omega)[0]
    np.testing.assert_allclose(info["t_m"][(t_b > 0) & (t_b < 6000.0)], t_m_min[(t_b > 0) & (t_b < 6000.0)],
                               rtol=1e-12)


def test_per_step_battery_balance(random_episode):
    info, _, _ = random_episode
    soc_prev, i_b, p_batt = info["soc_prev"], info["i_b"], info["p_batt"]
    e, r_b = hm.battery_ocv_r(P, soc_prev)
    ok = e * e >= 4 * r_b * p_batt  # inside the pack's power capability
    assert ok.all()
    np.testing.assert_allclose(e * i_b - r_b * i_b ** 2, p_batt, rtol=1e-9, atol=1e-6)
    # Eq. (31): p_batt = T_m omega eta_m^sgn(-T_m)
    t_m, omega, eta_m = info["t_m"], info["omega"], hm.motor_efficiency(P, info["omega"], info["t_m"])
    np.testing.assert_allclose(p_batt, np.where(t_m >= 0, t_m * omega / eta_m, t_m * omega * eta_m),
                               rtol=1e-12, atol=1e-9)
    # Coulomb count per step, before the environment clips the state to [0, 1]
    np.testing.assert_allclose(info["soc"] - soc_prev, -i_b * 1.0 / Q_AS, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(info["soc_prev"][1:], np.clip(info["soc"][:-1], 0.0, 1.0))


def test_soc_change_is_the_integrated_current():
    env = he.HEVVecEnv(2, he.EnvConfig(cycle="whvc"))
    info, _, _ = run_episode(env, soc_rule, seed=0, options={"soc0": [0.5, 0.7], "start": [0, 450]})
    assert np.all((info["soc"] > 0.0) & (info["soc"] < 1.0))  # never clipped
    close(info["soc"][-1] - np.array([0.5, 0.7]), -np.sum(info["i_b"], axis=0) / Q_AS, rel=1e-9)


# ---------------------------------------------------------------------------------------------------------
# Vectorized == scalar, reset, episode length
# ---------------------------------------------------------------------------------------------------------

def test_vector_env_equals_scalar_envs():
    n = 4
    seeds = [7, 8, 9, 10]
    vec = he.HEVVecEnv(n, he.EnvConfig(cycle="whvc"))
    scal = [he.HEVEnv(he.EnvConfig(cycle="whvc")) for _ in range(n)]
    obs_v, info_v = vec.reset(seed=7)  # int seed: env i gets 7 + i
    for i, env in enumerate(scal):
        obs, info = env.reset(seed=seeds[i])
        np.testing.assert_array_equal(obs, obs_v[i])
        assert info["soc"] == info_v["soc"][i] and info["start"] == info_v["start"][i]
    actions = np.random.default_rng(42).uniform(-1.5, 1.5, (vec.cursor.n_steps, n, hm.ACTION_DIM))
    for k in range(vec.cursor.n_steps):
        obs_v, rew_v, cost_v, term_v, trunc_v, info_v = vec.step(actions[k])
        for i, env in enumerate(scal):
            obs, rew, cost, term, trunc, info = env.step(actions[k, i])
            np.testing.assert_array_equal(obs, obs_v[i])
            assert (rew, cost, term, trunc) == (rew_v[i], cost_v[i], term_v[i], trunc_v[i])
            assert set(info) == set(info_v)
            for key in info:
                assert info[key] == info_v[key][i], key
    assert trunc_v.all()


def test_reset_is_reproducible_and_seeds_differ():
    env = he.HEVEnv()
    obs_a, info_a = env.reset(seed=123)
    obs_b, info_b = env.reset(seed=123)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert info_a == info_b
    obs_c, _ = env.reset(seed=124)
    assert not np.array_equal(obs_a, obs_c)
    # list seeds in the vectorized env
    vec = he.HEVVecEnv(3)
    obs_v, _ = vec.reset(seed=[5, 123, 9])
    np.testing.assert_array_equal(obs_v[1], obs_a)
    with pytest.raises(ValueError, match="expected 3 seeds"):
        vec.reset(seed=[1, 2])


def test_random_reset_ranges():
    vec = he.HEVVecEnv(2000, he.EnvConfig(cycle="whvc"))
    obs, info = vec.reset(seed=0)
    soc, start = info["soc"], info["start"]
    assert np.all((soc >= 0.4) & (soc <= 0.8))  # Sec. 5.1: SOC0 ~ U[SOC_min, SOC_max]
    assert soc.min() < 0.41 and soc.max() > 0.79
    assert abs(soc.mean() - 0.6) < 0.01  # uniform: sd of the mean 0.115 / sqrt(2000) = 0.0026
    assert np.all((start >= 0) & (start < 900))  # start ~ U over the 900 intervals
    assert start.min() < 10 and start.max() > 890
    np.testing.assert_array_equal(obs[:, 3], soc)
    np.testing.assert_array_equal(obs[:, 0], vec.cycle.speed[start])


def test_reset_options_and_first_observation():
    env = he.HEVEnv(he.EnvConfig(cycle="whvc"))
    c = env.cycle
    k = 200
    obs, info = env.reset(seed=0, options={"soc0": 0.55, "start": k})
    assert info["soc"] == 0.55 and info["start"] == k
    # Eq. (34): [v, a, T_w, SOC, i_g, clutch] of the interval k -> k + 1 about to be driven
    v0, v1 = c.speed[k], c.speed[k + 1]
    v_mean, a = 0.5 * (v0 + v1), v1 - v0
    t_w = (0.5 * 1.1985 * 0.65 * 6.73 * v_mean ** 2 + (490.5 if v_mean > 0 else 0.0) + 5000 * a) * 0.5715
    omega = v_mean / 0.5715 * 4.11 * np.array([6.25, 3.583, 2.22, 1.36, 1.0, 0.74])
    gear = int(np.flatnonzero(omega <= 250.0)[0])  # lowest gear within omega_max
    np.testing.assert_allclose(obs, [v0, a, t_w, 0.55, P.gear_ratios[gear], 0.0], rtol=1e-12)
    # fixed options without random reset
    env = he.HEVEnv(he.EnvConfig(cycle="whvc", random_reset=False))
    _, info = env.reset()
    assert info["soc"] == 0.6 and info["start"] == 0
    with pytest.raises(ValueError, match="soc0"):
        env.reset(options={"soc0": 1.5})
    with pytest.raises(ValueError, match="start"):
        env.reset(options={"start": 900})


def test_unknown_reset_option_names_the_key_and_the_valid_ones():
    env = he.HEVEnv(he.EnvConfig(cycle="tiny"))
    with pytest.raises(ValueError, match=r"options: unknown key\(s\) \['soc_0'\]; valid keys: soc0, start"):
        env.reset(options={"soc_0": 0.5})
    with pytest.raises(ValueError, match="valid keys"):
        he.HEVVecEnv(2, he.EnvConfig(cycle="tiny")).reset(options=[("soc0", 0.5)])


@pytest.mark.parametrize("kwargs, words", [
    ({"reward_scale": float("nan")}, "reward_scale must be a finite number > 0, got nan"),
    ({"reward_scale": 0.0}, "reward_scale must be a finite number > 0"),
    ({"reward_scale": -1}, "reward_scale must be a finite number > 0"),
    ({"reward_scale": "1000"}, "reward_scale must be a finite number > 0, got '1000'"),
    ({"random_reset": "no"}, "random_reset must be True or False"),
    ({"cycle": "whvc_urban"}, "unknown cycle 'whvc_urban'"),
    ({"cycle": "absent.csv"}, "absent.csv: file not found"),
])
def test_env_config_is_validated_at_construction(kwargs, words):
    with pytest.raises(ValueError) as err:
        he.EnvConfig(**kwargs)
    assert words in str(err.value)


def test_start_wraps_around_the_cycle():
    env = he.HEVEnv(he.EnvConfig(cycle="whvc"))
    start = 897
    info, _, _ = run_episode(env, random_policy(0, ()), seed=0, options={"start": start, "soc0": 0.6})
    cur = cycles.Cursor(env.cycle)
    assert len(info["v"]) == 900
    np.testing.assert_array_equal(info["v"], np.roll(cur.v, -start))
    np.testing.assert_array_equal(info["a"], np.roll(cur.a, -start))


def test_episode_length_truncation_and_step_after_end():
    env = he.HEVEnv(he.EnvConfig(cycle="tiny"))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(hm.ACTION_DIM))
    env.reset(seed=1)
    n = env.n_steps
    assert n == len(cycles.load("tiny")) - 1
    for k in range(n):
        _, _, _, terminated, truncated, _ = env.step(np.zeros(hm.ACTION_DIM))
        assert terminated is False
        assert truncated is (k == n - 1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(hm.ACTION_DIM))
    env.reset(seed=1)
    env.step(np.zeros(hm.ACTION_DIM))  # usable again


# ---------------------------------------------------------------------------------------------------------
# Composite action (Eqs. 19-20, 35)
# ---------------------------------------------------------------------------------------------------------

def test_all_six_discrete_choices_decode():
    shifts, clutches = np.meshgrid([-1, 0, 1], [0, 1], indexing="ij")
    shifts, clutches = shifts.ravel(), clutches.ravel()
    action = hm.encode_action(P, shifts, clutches, 0.5)
    assert action.shape == (6, 7)
    np.testing.assert_array_equal(np.argmax(action[:, :6], axis=1), 2 * (shifts + 1) + clutches)
    gear, clutch, shift, _ = hm.decode_action(P, action, np.full(6, 2), np.full(6, 10.0))
    np.testing.assert_array_equal(shift, shifts)
    np.testing.assert_array_equal(clutch, clutches)
    np.testing.assert_array_equal(gear, 2 + shifts)


def test_shift_beyond_first_or_sixth_gear_is_ignored():
    down, up = hm.encode_action(P, -1, 1, 0.0), hm.encode_action(P, 1, 1, 0.0)
    assert hm.decode_action(P, down, np.asarray(0), np.asarray(1.0))[0] == 0
    assert hm.decode_action(P, up, np.asarray(5), np.asarray(20.0))[0] == 5
    # through the environment: keep downshifting, the gear stops at 1 (info["gear"] is 1-based)
    env = he.HEVEnv(he.EnvConfig(cycle="whvc"))
    env.reset(seed=0, options={"start": 0})
    gears = [env.step(down)[5]["gear"] for _ in range(3)]
    assert gears == [1, 1, 1]
    gears = [env.step(up)[5]["gear"] for _ in range(7)]
    assert gears == [2, 3, 4, 5, 6, 6, 6]


def test_engine_torque_decoding_by_hand():
    # v = 10 m/s, 3rd gear, clutch engaged: omega_e = 159.6535433070867 rad/s,
    # T_e,max = 600 + (159.6535 - 150) / 25 * (575 - 600) = 590.3464566929133 Nm, so T_e,d in [0, 565.3464566929133]
    te_range = 565.3464566929133
    v, g = np.asarray(10.0), np.asarray(2)
    for u, expected in [(-1.0, 0.0), (0.0, 0.5 * te_range), (0.5, 0.75 * te_range), (1.0, te_range),
                        (3.0, te_range), (-7.0, 0.0)]:  # out-of-box u is clipped to [-1, 1]
        a = hm.encode_action(P, 0, 1, 0.0)
        a[6] = u
        close(hm.decode_action(P, a, g, v)[3], expected, rel=1e-12, atol=1e-12)
    # declutched: the range is taken at idle, 420 - 25 = 395 Nm (and ignored by the drivetrain)
    a = hm.encode_action(P, 0, 0, 0.5)
    close(hm.decode_action(P, a, g, v)[3], 197.5)
    # encode's fraction is the inverse map
    close(hm.decode_action(P, hm.encode_action(P, 0, 1, 0.3), g, v)[3], 0.3 * te_range, rel=1e-12)


def test_out_of_box_scores_and_torque_are_clipped_in_the_env():
    env = he.HEVEnv(he.EnvConfig(cycle="whvc"))
    base = hm.encode_action(P, 0, 1, 1.0)
    wild = base.copy()
    wild[:6] *= 50.0  # same argmax, far outside [-1, 1]
    wild[6] = 9.0  # clipped to 1
    env.reset(seed=0, options={"start": 100, "soc0": 0.6})
    out_a = env.step(base)
    env.reset(seed=0, options={"start": 100, "soc0": 0.6})
    out_b = env.step(wild)
    np.testing.assert_array_equal(out_a[0], out_b[0])
    assert out_a[1:5] == out_b[1:5]


def test_clutch_open_engine_idles():
    env = he.HEVEnv(he.EnvConfig(cycle="whvc"))
    env.reset(seed=0, options={"start": 100, "soc0": 0.6})
    *_, info = env.step(hm.encode_action(P, 0, 0, 1.0))  # full torque requested, clutch open
    assert info["t_e"] == 0.0 and info["omega_e"] == 100.0
    close(info["fuel_rate"], IDLE_FUEL)
    _, reward, *_ = env.step(hm.encode_action(P, 0, 0, 1.0))
    close(reward, -IDLE_FUEL * 1000.0)  # reward = -m_f * 1000 [g/s]


@pytest.mark.parametrize("bad, words", [
    (np.full(7, np.nan), "NaN or infinite entry at index (0,)"),
    (np.array([0, 0, 0, 0, 0, 0, np.inf]), "NaN or infinite entry at index (6,)"),
    (np.zeros(6), "expected shape (7,), got (6,)"),
    (np.zeros((1, 7)), "expected shape (7,), got (1, 7)"),
])
def test_bad_actions_raise(bad, words):
    env = he.HEVEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError) as err:
        env.step(bad)
    assert words in str(err.value) and "action" in str(err.value)


def test_bad_vector_action_shape_raises():
    vec = he.HEVVecEnv(4)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected shape \(4, 7\), got \(7,\)"):
        vec.step(np.zeros(7))
    with pytest.raises(ValueError, match="num_envs"):
        he.HEVVecEnv(0)


# ---------------------------------------------------------------------------------------------------------
# Constraint indicators (Eqs. 33, 37-38)
# ---------------------------------------------------------------------------------------------------------

def test_first_gear_at_speed_violates_omega():
    # 20 m/s in 1st gear: omega = 20 / 0.5715 * 4.11 * 6.25 = 898.95 rad/s > 250 rad/s
    r = physics(20.0, 0.0, 0, 1, 0.0, 0.6)
    close(r.drive.omega, 20.0 / 0.5715 * 4.11 * 6.25)
    assert r.cost_omega == 1.0
    assert physics(20.0, 0.0, 4, 1, 0.0, 0.6).cost_omega == 0.0  # 5th gear: 143.8 rad/s
    # in the environment: reset picks the lowest gear within omega_max, so one downshift at speed violates
    env = he.HEVEnv(he.EnvConfig(cycle="hhddt"))
    start = int(np.argmax(env.cycle.speed > 20.0)) + 5
    obs, _ = env.reset(seed=0, options={"start": start, "soc0": 0.6})
    assert obs[4] != P.gear_ratios[0]
    *_, cost, _, _, info = env.step(hm.encode_action(P, -1, 1, 0.0))
    assert info["cost_omega"] == 1.0 and info["omega"] > 250.0 and cost >= 1.0


def test_overspeed_costs_fuel_per_revolution_of_the_map_edge():
    # 1st gear at 20 m/s engaged: omega_e = 898.95 rad/s, 3.5958 times the map's 250 rad/s top speed;
    # the edge's rate f_f(250, 125 Nm) is scaled by that ratio, so the overspeed buys no cheap power
    r = physics(20.0, 0.0, 0, 1, 100.0, 0.6)
    edge = hm.fuel_rate(P, np.array(250.0), np.array(100.0 + P.t_e_idle))
    close(r.drive.fuel_rate, edge * (20.0 / 0.5715 * 4.11 * 6.25) / 250.0)
    assert r.cost_omega == 1.0
    inside = np.array([120.0, 180.0, 250.0])
    np.testing.assert_array_equal(  # inside the map: the plain bilinear table
        hm.fuel_rate(P, inside, np.full(3, 200.0)),
        hm._interp2(np.full(3, 200.0), inside, P.maps["fuel_te"], P.maps["fuel_we"], P.maps["fuel_map"]))


def test_motor_torque_demand_beyond_limit_with_clutch_open():
    # v = 10 m/s, a = 2 m/s^2, 3rd gear: T_w = (262.14 + 490.5 + 10000) * 0.5715 = 6145.1 Nm;
    # shaft demand 6145.1 / 7.9085 = 777.0 Nm > 600 Nm with the clutch open -> violation
    r = physics(10.0, 2.0, 2, 0, 0.0, 0.6)
    close(r.drive.t_m, (262.1419125 + 490.5 + 10000.0) * 0.5715 / (9.1242 * 0.866761))
    assert r.cost_tm == 1.0 and r.cost == 1.0
    # the engine takes 300 Nm of it with the clutch engaged: back within the limit
    assert physics(10.0, 2.0, 2, 1, 300.0, 0.6).cost_tm == 0.0


def test_soc_leaving_window_violates():
    assert physics(10.0, 0.5, 2, 1, 150.0, 0.4 + 1e-4).cost_soc == 1.0  # discharging 0.0016 below 0.4
    assert physics(10.0, 0.5, 2, 1, 150.0, 0.4 + 1e-2).cost_soc == 0.0
    assert physics(9.0, -1.2, 2, 0, 0.0, 0.8 - 1e-4).cost_soc == 1.0  # regenerating 0.0037 above 0.8
    assert physics(9.0, -1.2, 2, 0, 0.0, 0.8 - 1e-2).cost_soc == 0.0


def test_cost_is_the_sum_of_indicators():
    # 1st gear at 20 m/s (omega violated), a = 2 m/s^2 with the clutch open (T_m violated), SOC at 0.4
    r = physics(20.0, 2.0, 0, 0, 0.0, 0.4 + 1e-4)
    assert (r.cost_omega, r.cost_tm, r.cost_soc) == (1.0, 1.0, 1.0)
    assert r.cost == 3.0
    vec = he.HEVVecEnv(8)
    info, _, costs = run_episode(vec, random_policy(1, (8,)), seed=3)
    np.testing.assert_array_equal(costs, info["cost_omega"] + info["cost_tm"] + info["cost_soc"])
    assert costs.max() >= 2.0  # random actions do break several constraints at once


# ---------------------------------------------------------------------------------------------------------
# PASAC penalty (Eqs. 40-43)
# ---------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("soc, c_omega, c_tm, expected", [
    (0.6, 0, 0, 0.0),  # Eq. (43) first branch, nothing violated
    (0.8, 0, 0, 0.0),  # the window is closed: SOC_max itself is allowed
    (0.4, 0, 0, 0.0),
    (0.6, 1, 0, 0.047),  # Eq. (41): 10 p~ = 10 * 0.0047
    (0.6, 0, 1, 0.047),  # Eq. (42)
    (0.85, 0, 0, 0.01175),  # Eq. (43) SOC > max: 10 * 0.0047 * |0.85 - 0.8| / (1 - 0.8) = 0.047 * 0.25
    (0.30, 0, 0, 0.01175),  # Eq. (43) SOC < min: 10 * 0.0047 * |0.30 - 0.4| / 0.4 = 0.047 * 0.25
    (0.20, 0, 0, 0.0235),  # 0.047 * 0.2 / 0.4
    (0.90, 1, 1, 0.1175),  # all three: 0.047 + 0.047 + 0.047 * 0.1 / 0.2
])
def test_pasac_penalty_by_hand(soc, c_omega, c_tm, expected):
    p_ref = hm.reference_penalty(P)
    soc = np.asarray(soc, float)
    close(hm.penalty(P, soc, c_omega + 0 * soc, c_tm + 0 * soc, p_ref), expected, rel=1e-9, atol=1e-15)


def test_pasac_penalty_on_real_step_and_scaling():
    r = physics(20.0, 2.0, 0, 0, 0.0, 0.4 + 1e-4)  # all three violated, SOC ends below 0.4
    soc_excess = (0.4 - r.soc_next) / 0.4
    def pen(p_ref):
        return hm.penalty(P, r.soc_next, r.cost_omega, r.cost_tm, p_ref)

    close(pen(0.0047), 0.047 * (2.0 + soc_excess))
    close(pen(0.0094), 2.0 * pen(0.0047))  # linear in p~


def test_snapshot_restore_replays_the_episode():
    vec = he.HEVVecEnv(3, he.EnvConfig(cycle="whvc"))
    vec.reset(seed=4)
    actions = np.random.default_rng(8).uniform(-1, 1, (60, 3, hm.ACTION_DIM))
    for k in range(20):
        obs_20 = vec.step(actions[k])[0]
    state = vec.snapshot()
    first = [vec.step(actions[k]) for k in range(20, 60)]
    np.testing.assert_array_equal(vec.restore(state), obs_20)  # the observation the snapshot was taken at
    second = [vec.step(actions[k]) for k in range(20, 60)]
    for a, b in zip(first, second):
        for x, y in zip(a[:5], b[:5]):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("make, words", [
    (lambda: he.HEVVecEnv(2.5), "num_envs: must be an integer"),
    (lambda: he.HEVVecEnv("2"), "num_envs: must be an integer"),
    (lambda: he.HEVVecEnv(10**9), "num_envs: must be an integer in 1..1000000"),
    (lambda: he.EnvConfig(cycle=None), "cycle: expected a cycle name or a CSV path"),
    (lambda: hm.HEVParams(mass=-5000), "HEVParams.mass: must be a finite number > 0"),
    (lambda: hm.HEVParams(mass=float("nan")), "HEVParams.mass"),
    (lambda: hm.HEVParams(soc_min=0.8, soc_max=0.4), "needs 0 <= soc_min < soc0 < soc_max <= 1"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(seed=True), "seed: expected a non-negative integer"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(seed="abc"), "seed: expected"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(seed=-1), "seed: expected"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(options={"start": 2.7}), "options['start']: expected"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(options={"start": True}), "options['start']"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(options={"soc0": float("nan")}), "options['soc0']"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(options={"soc0": [0.5, 0.6]}), "expected one number or 3"),
    (lambda: he.HEVVecEnv(3, he.EnvConfig(cycle="tiny")).reset(options="soc0"), "options: expected a dict; valid keys"),
])
def test_bad_environment_inputs_name_the_argument(make, words):
    with pytest.raises(ValueError, match=re.escape(words)):
        make()


def test_restore_refuses_a_state_no_episode_can_be_in():
    env = he.HEVVecEnv(3, he.EnvConfig(cycle="tiny"))
    env.reset(seed=0)
    state = env.snapshot()
    np.testing.assert_array_equal(env.restore(state), env.observation())  # a real state restores
    for key, value in (("gear", np.array([9, 0, 0])), ("soc", np.array([0.5, 2.0, 0.5])), ("start", np.zeros(2))):
        with pytest.raises(ValueError, match=re.escape(f"restore: state[{key!r}]")):
            env.restore({**state, key: value})


def test_a_mix_of_traces_drives_each_episode_on_the_trace_drawn_for_it():
    names = ("whvc", "micro1000", "micro1001")
    env = he.HEVVecEnv(8, he.EnvConfig(cycle="whvc", mix=names[1:]))
    obs, info = env.reset(seed=3)
    assert len(set(info["trace"].tolist())) == 3  # all three traces drawn among 8 episodes
    refs = [he.HEVVecEnv(1, he.EnvConfig(cycle=names[k], random_reset=False)) for k in info["trace"]]
    ref_obs = [r.reset(options={"soc0": s, "start": t})[0][0] for r, s, t in zip(refs, info["soc"], info["start"])]
    np.testing.assert_array_equal(obs, np.stack(ref_obs))
    rng = np.random.default_rng(0)
    for k in range(60):
        act = rng.uniform(-1, 1, (8, hm.ACTION_DIM))
        if k == 30:  # mid-episode: a snapshot restored into a fresh env goes on the same traces
            state, env = env.snapshot(), he.HEVVecEnv(8, he.EnvConfig(cycle="whvc", mix=names[1:]))
            env.restore(state)
        out = env.step(act)
        ref = [r.step(a[None]) for r, a in zip(refs, act)]
        for j in (0, 1, 2):  # obs, reward, cost
            np.testing.assert_array_equal(out[j], np.concatenate([r[j] for r in ref]))
    same = he.HEVVecEnv(8, he.EnvConfig(cycle="whvc"))  # no mix: the draws and episodes of before, no trace key
    o, i = same.reset(seed=3)
    assert "trace" not in i and (i["start"] == info["start"]).all() and (i["soc"] == info["soc"]).all()
    with pytest.raises(ValueError, match=r"mix: 'tiny' has 41 intervals, the cycle 'whvc' 900"):
        he.EnvConfig(cycle="whvc", mix=("tiny",))
