"""Parallel hybrid electric truck: its physics (paper Sec. 4.1-4.2, Eqs. 27-33, 37-38, 40-43).

Paper map
---------
Eq. (27)      wheel torque demand                      -> ``wheel_torque``
Eq. (28)      shaft (motor / transmission) speed       -> ``shaft_speed``
Eq. (29)      torque balance through clutch and gears  -> ``drivetrain`` (``t_m``, ``t_b``)
Eq. (30)      engine speed, idling when declutched     -> ``engine_speed_from_shaft``
Fig. 3a/3b    fuel map, motor efficiency, limits       -> ``fuel_rate``, ``motor_efficiency``
Eq. (31)      battery current and SOC                  -> ``battery`` (``battery_factors``: at fixed SOC)
Eq. (33)      operating constraints                    -> the ``viol_*`` flags
Eq. (35), Eqs. (19)-(20)  composite hybrid action      -> ``decode_action``
Eq. (36)      reward -m_f dot                          -> ``hev_env``; the project's SOC price -> ``soc_price_reward``
Eqs. (37)-(38) cost indicators                         -> ``StepResult.cost``
Eqs. (40)-(43) PASAC penalty reward                    -> ``penalty``

Symbols (paper -> code, unit)
-----------------------------
v -> v [m/s]; a -> a [m/s^2]; T_w -> t_w [Nm]; omega -> omega [rad/s]; omega_e -> omega_e [rad/s];
i_g -> i_g [-]; i_d -> i_d [-]; eta_f (eta_d in Eq. 29) -> eta_f; eta_g -> eta_g; rho (clutch) -> clutch {0,1};
zeta (shift) -> shift {-1,0,+1}; T_e,d -> t_e [Nm] (engine driving torque); T_e,i -> t_e_idle [Nm];
T_m -> t_m [Nm]; T_b -> t_b [Nm]; m_f dot -> fuel_rate [kg/s]; eta_m -> eta_m [-]; E -> ocv [V];
R_b -> r_b [Ohm]; I_b -> i_b [A]; Q_max -> q_max [Ah]; SOC -> soc [-].

Every function takes numpy arrays of any (broadcastable) batch shape, so the environments (``hev_env``: the
CMDP of Eqs. 34-36; ``hev_gym``: its Gymnasium views), DP, the baselines and the shield all run exactly this
physics.

Component maps: the numbers published by the paper's first author for this truck, repository
``xujinming01/PAPPOLag`` (MIT licence, Copyright (c) 2025 Jinming Xu); see ``data/PROVENANCE.md``.
Linear interpolation inside the maps; a point outside a map is evaluated at the map's edge and *flagged*
(it is always also a constraint violation), never silently extrapolated.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np


MAPS_DIR = Path(__file__).resolve().parent / "data" / "maps"
N_GEARS = 6
N_DISCRETE = 6  # (shift in {down, none, up}) x (clutch in {0, 1}), Eq. (19)
ACTION_DIM = N_DISCRETE + 1  # + engine torque, Eq. (20)
OBS_DIM = 6  # Eq. (34)
SOC_0 = 0.6  # [-] nominal initial SOC of evaluation and DP (Table 3 caption)
#: Our choice: the fuel value of one unit of SOC [kg] for the training reward's SOC price and the model-selection
#: score. The paper's Table 3 implies ~0.44 (PASAC-Lag seed 0: Fuel_o - Fuel_e over SOC_o - SOC_e); the same
#: energy priced like the ECMS baseline's s0 = 1.9 is 0.45.
K_EQ = 0.45


# --- Parameters (Table 1 + component maps) ------------------------------------------------------------------

def _csv(path: Path) -> list[list[str]]:
    with path.open(newline="") as f:
        return list(csv.reader(f))


def _maps(maps_dir: Path = MAPS_DIR) -> dict:
    """The CSVs of ``maps_dir``: 2-D maps (first row the column axis, first column the row axis), curves by column
    name, and the driveline's name,value rows."""
    def table(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # (row axis, column axis, values)
        head, *rows = _csv(maps_dir / name)
        values = np.array(rows, dtype=float)
        return values[:, 0].copy(), np.array(head[1:], dtype=float), values[:, 1:].copy()  # contiguous

    def columns(name: str) -> dict[str, np.ndarray]:
        head, *rows = _csv(maps_dir / name)
        return dict(zip(head, np.array(rows, dtype=float).T.copy()))

    te_axis, we_axis, fuel = table("engine_fuel_rate_kg_s.csv")
    tm_axis, wm_axis, eff = table("motor_efficiency.csv")
    te_max, tm_max = columns("engine_max_torque.csv"), columns("motor_max_torque.csv")
    batt = columns("battery_cell_ocv_r.csv")
    line = {r[0]: float(r[1]) for r in _csv(maps_dir / "driveline_params.csv")[1:]}
    return dict(
        fuel_te=te_axis, fuel_we=we_axis, fuel_map=fuel,
        te_max_w=te_max["w_rad_s"], te_max=te_max["Te_max_Nm"],
        eff_tm=tm_axis, eff_wm=wm_axis, eff_map=eff,
        tm_max_w=tm_max["w_rad_s"], tm_max=tm_max["Tm_max_Nm"], tm_min=tm_max["Tm_min_Nm"],
        batt_soc=batt["SOC"], batt_ocv=batt["OCV_cell_V"], batt_r=batt["R_cell_mOhm"] * 1e-3,
        gear_ratios=np.array([line[f"gear_{k}"] for k in range(1, N_GEARS + 1)]),
        t_e_idle=line["Te_idle"], omega_e_idle=line["w_e_idle"],
        n_cells=int(line["N_cells_series"]), q_max=line["Q_cell"],
    )


@dataclass(frozen=True)
class HEVParams:
    """Truck parameters: Table 1 scalars plus the component maps of Figs. 3-4 (loaded from ``data/maps``)."""

    omega_max: float = 250.0
    """Maximum motor/engine angular velocity [rad/s] (Table 1)."""
    t_b_max: float = 6000.0
    """Maximum mechanical brake torque [Nm] (Table 1)."""
    i_d: float = 4.11
    """Final drive ratio [-] (Table 1)."""
    eta_f: float = 0.931
    """Final drive efficiency [-] (Table 1; written eta_d in Eq. 29)."""
    eta_g: float = 0.931
    """Transmission efficiency [-] (Table 1)."""
    mass: float = 5000.0
    """Vehicle mass m [kg] (Table 1)."""
    area: float = 6.73
    """Frontal area A [m^2] (Table 1)."""
    r_wheel: float = 0.5715
    """Tyre radius r [m] (Table 1)."""
    mu_roll: float = 0.01
    """Rolling resistance coefficient mu [-] (Table 1)."""
    rho_air: float = 1.1985
    """Air density rho [kg/m^3] (Table 1)."""
    c_d: float = 0.65
    """Air drag coefficient C_d [-] (Table 1)."""
    grade: float = 0.0
    """Road grade theta [rad] (Table 1)."""
    g: float = 9.81
    """Gravitational acceleration [m/s^2]."""
    soc_min: float = 0.4
    """Lower SOC bound [-] (Sec. 5.1: the DP SOC grid spans 0.4..0.8)."""
    soc_max: float = 0.8
    """Upper SOC bound [-] (Sec. 5.1)."""
    soc0: float = SOC_0
    """Nominal initial SOC for evaluation [-] (Table 3 caption)."""
    loss_on_regen: bool = True
    """Our choice: driveline losses act in the direction of power flow (Eq. 29 divides by eta_f*eta_g when
    driving, multiplies when braking); the paper's Eq. (29) as printed divides in both directions."""
    maps: dict = field(default_factory=_maps, repr=False, compare=False)
    """Component maps (Figs. 3-4) and driveline data (gear ratios, idle point, cell count, capacity)."""

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("maps", "loss_on_regen"):
                continue
            number = isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v)
            if not (number and (f.name == "grade" or v > 0 or (f.name.startswith("soc") and v == 0))):
                raise ValueError(f"HEVParams.{f.name}: must be a finite number{'' if f.name == 'grade' else ' > 0'}, "
                                 f"got {v!r}")
        if not 0.0 <= self.soc_min < self.soc0 < self.soc_max <= 1.0:
            raise ValueError(f"HEVParams: needs 0 <= soc_min < soc0 < soc_max <= 1, got soc_min {self.soc_min}, "
                             f"soc0 {self.soc0}, soc_max {self.soc_max}")
        if not {0.0 < self.eta_f <= 1.0, 0.0 < self.eta_g <= 1.0} == {True}:
            raise ValueError(f"HEVParams: efficiencies must lie in (0, 1], got eta_f {self.eta_f}, eta_g {self.eta_g}")

    # the driveline data of the maps, by name
    gear_ratios = property(lambda self: self.maps["gear_ratios"])  # i_g of gears 1..6 [-]
    t_e_idle = property(lambda self: self.maps["t_e_idle"])  # T_e,i [Nm]: runs the auxiliaries (Sec. 4.1)
    omega_e_idle = property(lambda self: self.maps["omega_e_idle"])  # omega_e,i [rad/s] (Eq. 30)
    q_max = property(lambda self: self.maps["q_max"])  # Q_max [Ah] (Table 1)
    n_cells = property(lambda self: self.maps["n_cells"])  # cells in series [-]


# --- Map look-ups on regular grids (vectorized, clamped at the edges; callers flag out-of-range points) -----

def _interp2(x: np.ndarray, y: np.ndarray, xs: np.ndarray, ys: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``table[i, j]`` at (x along xs, y along ys); xs, ys regular grids."""
    # np.minimum(np.maximum()) rather than np.clip: the same result, less overhead on small arrays
    fx = np.minimum(np.maximum((x - xs[0]) / (xs[1] - xs[0]), 0.0), len(xs) - 1.0)
    fy = np.minimum(np.maximum((y - ys[0]) / (ys[1] - ys[0]), 0.0), len(ys) - 1.0)
    ix = np.minimum(fx.astype(np.intp), len(xs) - 2)
    iy = np.minimum(fy.astype(np.intp), len(ys) - 2)
    wx, wy = fx - ix, fy - iy
    v00, v01, v10, v11 = table[ix, iy], table[ix, iy + 1], table[ix + 1, iy], table[ix + 1, iy + 1]
    return (v00 * (1 - wy) + v01 * wy) * (1 - wx) + (v10 * (1 - wy) + v11 * wy) * wx


def engine_max_torque(p: HEVParams, omega_e: np.ndarray) -> np.ndarray:
    """T_e,max(omega_e) [Nm] (Fig. 3a, blue line); clamped outside 100..250 rad/s."""
    return np.interp(omega_e, p.maps["te_max_w"], p.maps["te_max"])


def motor_limits(p: HEVParams, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_m,min, T_m,max)(omega) [Nm] (Fig. 3b, blue lines)."""
    m = p.maps
    return np.interp(omega, m["tm_max_w"], m["tm_min"]), np.interp(omega, m["tm_max_w"], m["tm_max"])


def fuel_rate(p: HEVParams, omega_e: np.ndarray, t_e_total: np.ndarray) -> np.ndarray:
    """m_f dot = f_f(omega_e, T_e) [kg/s] (Fig. 3a), T_e the engine's whole brake torque incl. idle torque.
    Our choice: above the map's top speed (an overspeed, always an omega violation) the edge's rate is scaled by
    omega_e / omega_top, i.e. the fuel per revolution of the edge: an overspeed never makes engine work cheaper
    (read at the edge alone, a first gear at 600 rad/s would deliver 2.4 times the power the fuel pays for)."""
    m = p.maps
    overspeed = np.maximum(omega_e / m["fuel_we"][-1], 1.0)
    return _interp2(t_e_total, omega_e, m["fuel_te"], m["fuel_we"], m["fuel_map"]) * overspeed


def motor_efficiency(p: HEVParams, omega: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    """eta_m = f_eta(omega, T_m) [-] (Fig. 3b)."""
    m = p.maps
    return _interp2(t_m, omega, m["eff_tm"], m["eff_wm"], m["eff_map"])


def battery_ocv_r(p: HEVParams, soc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pack open-circuit voltage E [V] and resistance R_b [Ohm] vs SOC (Fig. 4, 112 cells in series)."""
    m = p.maps
    n = p.n_cells
    return n * np.interp(soc, m["batt_soc"], m["batt_ocv"]), n * np.interp(soc, m["batt_soc"], m["batt_r"])


# --- Physics of one control interval ------------------------------------------------------------------------

def shaft_speed(p: HEVParams, v: np.ndarray, i_g: np.ndarray) -> np.ndarray:
    """Eq. (28): shaft (= motor = transmission input) speed omega [rad/s] at speed v [m/s] in gear ratio i_g."""
    return v / p.r_wheel * p.i_d * i_g


def engine_speed_from_shaft(p: HEVParams, omega: np.ndarray, clutch: np.ndarray) -> np.ndarray:
    """Eq. (30): omega_e [rad/s], the shaft speed when engaged, the idle speed omega_e,i when declutched. Our
    choice: with the clutch engaged below idle speed the clutch slips and the engine stays at omega_e,i (a launch
    through a slipping clutch): the slip power is lost, the fuel map stays in range."""
    return np.where(clutch > 0, np.maximum(omega, p.omega_e_idle), p.omega_e_idle)


def wheel_torque(p: HEVParams, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Eq. (27): wheel torque demand T_w [Nm] at interval-mean speed v [m/s] and acceleration a [m/s^2]."""
    moving = v > 0.0  # our choice: rolling resistance acts only while the truck moves (none at standstill)
    f_aero = 0.5 * p.rho_air * p.c_d * p.area * v * v  # [N]
    f_roll = np.where(moving, p.mu_roll * p.mass * p.g * np.cos(p.grade), 0.0)  # [N]
    f_grade = p.mass * p.g * np.sin(p.grade)  # [N]
    return (f_aero + f_roll + f_grade + p.mass * a) * p.r_wheel


class Drive(NamedTuple):
    """SOC-independent outputs of one interval (what DP precomputes once per gear x input)."""

    t_w: np.ndarray  # [Nm] wheel torque demand, Eq. (27)
    omega: np.ndarray  # [rad/s] shaft = motor speed, Eq. (28)
    omega_e: np.ndarray  # [rad/s] engine speed, Eq. (30)
    t_e: np.ndarray  # [Nm] engine driving torque delivered to the shaft (0 when declutched)
    t_m: np.ndarray  # [Nm] motor torque, Eq. (29)
    t_b: np.ndarray  # [Nm] mechanical brake torque at the wheel, >= 0
    fuel_rate: np.ndarray  # [kg/s]
    eta_m: np.ndarray  # [-] motor efficiency at (omega, t_m)
    p_batt: np.ndarray  # [W] battery terminal power, > 0 discharging
    viol_omega: np.ndarray  # bool: omega outside [0, omega_max] (Eq. 33)
    viol_tm: np.ndarray  # bool: t_m outside [T_m,min, T_m,max](omega) (Eq. 33)
    viol_te: np.ndarray  # bool: t_e + idle torque above T_e,max(omega_e) (excluded by the action space)


def drivetrain(p: HEVParams, v: np.ndarray, a: np.ndarray, gear: np.ndarray, clutch: np.ndarray,
               t_e: np.ndarray) -> Drive:
    """Eqs. (27)-(30) and the motor map for one interval: everything that does not depend on SOC.
    v: interval-mean speed [m/s]; a: acceleration [m/s^2]; gear: index 0..5; clutch: 0/1;
    t_e: requested engine driving torque T_e,d [Nm] (>= 0; ignored while declutched)."""
    i_g, eta = p.gear_ratios[gear], p.eta_f * p.eta_g
    ratio = p.i_d * i_g
    t_w = wheel_torque(p, v, a)
    omega = shaft_speed(p, v, i_g)  # Eq. (28)
    omega_e = engine_speed_from_shaft(p, omega, clutch)  # Eq. (30)
    t_e = np.where(clutch > 0, t_e, 0.0)  # our choice: a declutched engine only idles, T_e,d = 0
    t_e_total = t_e + p.t_e_idle  # the idle torque T_e,i always runs the auxiliaries
    viol_te = t_e_total > engine_max_torque(p, omega_e) + 1e-9

    # Eq. (29), shaft torque the engine and motor must supply, losses in the direction of power flow
    if p.loss_on_regen:
        t_shaft = np.where(t_w >= 0.0, t_w / (ratio * eta), t_w * eta / ratio)
        shaft_to_wheel = np.where(t_w >= 0.0, ratio * eta, ratio / eta)  # [Nm wheel per Nm shaft]
    else:
        t_shaft = t_w / (ratio * eta)
        shaft_to_wheel = ratio * eta + 0.0 * t_w
    t_m_min, t_m_max = motor_limits(p, omega)
    t_m = t_shaft - t_e  # braking too: a requested T_e,d is delivered and the motor absorbs it (decision 7)
    # Braking split (Sec. 4.3): regeneration first within the motor's limit, the rest by the mechanical brake
    # up to T_b,max; whatever the brake cannot take stays on the motor (and is a T_m violation).
    braking = t_w < 0.0
    brake_shaft = np.where(braking, np.maximum(t_m_min - t_m, 0.0), 0.0)  # [Nm at the shaft]
    t_b = np.minimum(brake_shaft * shaft_to_wheel, p.t_b_max)  # [Nm at the wheel]
    t_m = t_m + t_b / shaft_to_wheel
    eta_m = motor_efficiency(p, omega, t_m)
    p_mech = t_m * omega  # [W]
    p_batt = np.where(t_m >= 0.0, p_mech / eta_m, p_mech * eta_m)  # Eq. (31): eta_m^sgn(-T_m)
    viol_omega = (omega > p.omega_max) | (omega < 0.0)
    viol_tm = (t_m > t_m_max + 1e-9) | (t_m < t_m_min - 1e-9)
    return Drive(t_w, omega, omega_e, t_e, t_m, t_b, fuel_rate(p, omega_e, t_e_total), eta_m, p_batt,
                 viol_omega, viol_tm, viol_te)


def battery(p: HEVParams, soc: np.ndarray, p_batt: np.ndarray, dt: float = 1.0
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (31): battery current I_b [A] and the next SOC after dt [s] -> (soc_next, i_b, over_power). ``over_power``
    flags a demand above the pack's maximum power E^2 / (4 R_b); there the current is held at the maximum-power
    current E / (2 R_b) (the flag is counted as a T_m violation)."""
    ocv, r_b = battery_ocv_r(p, soc)
    disc = ocv * ocv - 4.0 * r_b * p_batt
    over_power = disc < 0.0
    i_b = (ocv - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * r_b)  # [A], > 0 discharging
    soc_next = soc - i_b * dt / (p.q_max * 3600.0)  # Eq. (31), Q_max in As
    return soc_next, i_b, over_power


def battery_factors(p: HEVParams, soc: np.ndarray, dt: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (31) at fixed SOC as a function of P_b alone, for many P_b at the same SOC (DP's grid nodes):
    E - sqrt(E^2 - 4 R_b P_b) = E - sqrt(4 R_b) sqrt(P_max - P_b), so SOC' = base + gain * sqrt(P_max - P_b).
    Returns (P_max = E^2 / (4 R_b) [W], the pack's maximum power; gain [1/sqrt(W)]; base [-]); equal to ``battery``
    to a few ulps (tested)."""
    ocv, r_b = battery_ocv_r(p, soc)
    scale = dt / (2.0 * r_b * p.q_max * 3600.0)  # [1/A] Q_max in As
    return ocv * ocv / (4.0 * r_b), np.sqrt(4.0 * r_b) * scale, soc - ocv * scale


class StepResult(NamedTuple):
    """All outputs of one interval: the drivetrain plus battery, SOC and the cost indicators of Eq. (38)."""

    drive: Drive
    soc_next: np.ndarray
    i_b: np.ndarray
    cost_omega: np.ndarray  # I(omega), Eq. (38)
    cost_tm: np.ndarray  # I(T_m), Eq. (38); includes a battery over-power demand
    cost_soc: np.ndarray  # I(SOC) of the SOC reached at the end of the interval, Eq. (38)

    @property
    def cost(self) -> np.ndarray:
        """Eq. (37): c = I(omega) + I(SOC) + I(T_m)."""
        return self.cost_omega + self.cost_tm + self.cost_soc


def step_physics(p: HEVParams, v: np.ndarray, a: np.ndarray, gear: np.ndarray, clutch: np.ndarray,
                 t_e: np.ndarray, soc: np.ndarray, dt: float = 1.0) -> StepResult:
    """One interval of the powertrain: ``drivetrain`` then ``battery``, with the indicators of Eq. (38)."""
    d = drivetrain(p, v, a, gear, clutch, t_e)
    soc_next, i_b, over_power = battery(p, soc, d.p_batt, dt)
    cost_soc = (soc_next < p.soc_min) | (soc_next > p.soc_max)
    return StepResult(d, soc_next, i_b, d.viol_omega.astype(float), (d.viol_tm | over_power).astype(float),
                      cost_soc.astype(float))


def soc_outside(p: HEVParams, soc: np.ndarray) -> np.ndarray:
    """How far SOC lies outside [SOC_min, SOC_max] [-]; 0 inside (I(SOC) of Eq. 38 is soc_outside > 0)."""
    return np.maximum(p.soc_min - soc, 0.0) + np.maximum(soc - p.soc_max, 0.0)


def penalty(p: HEVParams, soc: np.ndarray, cost_omega: np.ndarray, cost_tm: np.ndarray, p_ref: float) -> np.ndarray:
    """Eqs. (40)-(43): p_omega + p_Tm + p_SOC [kg/s], to be subtracted from -m_f dot for PASAC.
    Our choices: Eqs. (41)-(42) are applied to the same two-sided indicators as the cost (Eq. 38, ``StepResult``
    or the env's ``info``), and the SOC term uses the SOC reached at the end of the interval (``soc``)."""
    p_soc = np.where(soc > p.soc_max, 10.0 * p_ref * np.abs(soc - p.soc_max) / (1.0 - p.soc_max),
                     np.where(soc < p.soc_min, 10.0 * p_ref * np.abs(soc - p.soc_min) / p.soc_min, 0.0))
    return 10.0 * p_ref * cost_omega + 10.0 * p_ref * cost_tm + p_soc


def reference_penalty(p: HEVParams) -> float:
    """p~ of Eq. (43), "the intermediate value of the fuel consumption rate" [kg/s]. Our choice: the midpoint of
    the fuel map's range, (min + max) / 2 = 0.0047 kg/s."""
    fuel = p.maps["fuel_map"]
    return float(0.5 * (fuel.min() + fuel.max()))


# --- Composite hybrid action (Eqs. 19-20, 35) ---------------------------------------------------------------

#: discrete index k -> (shift, clutch); k = 2 * (shift + 1) + clutch
SHIFTS = np.array([-1, -1, 0, 0, 1, 1])
CLUTCHES = np.array([0, 1, 0, 1, 0, 1])


def engine_speed(p: HEVParams, v: np.ndarray, gear: np.ndarray, clutch: np.ndarray) -> np.ndarray:
    """omega_e [rad/s] at speed v [m/s] for a gear index and clutch state: Eq. (28) then Eq. (30)."""
    return engine_speed_from_shaft(p, shaft_speed(p, v, p.gear_ratios[gear]), clutch)


def max_driving_torque(p: HEVParams, omega_e: np.ndarray) -> np.ndarray:
    """Upper bound of T_e,d [Nm]: T_e,max(omega_e) minus the idle torque that the auxiliaries take."""
    return engine_max_torque(p, omega_e) - p.t_e_idle


def decode_action(p: HEVParams, action: np.ndarray, gear: np.ndarray, v: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Composite action (..., 7) -> (new gear index, clutch, shift, T_e,d [Nm]).
    ``action[..., :6]`` are scores of the joint (shift, clutch) choice, k = 2 * (shift + 1) + clutch, taken by
    argmax (Sec. 3.2.3); ``action[..., 6]`` in [-1, 1] maps linearly to T_e,d in [0, T_e,max(omega_e) - T_e,i]
    (Eq. 35). Values outside [-1, 1] are clipped. Our choice: a shift beyond the first or sixth gear is ignored."""
    k = np.argmax(action[..., :N_DISCRETE], axis=-1)
    shift, clutch = SHIFTS[k], CLUTCHES[k]
    new_gear = np.minimum(np.maximum(gear + shift, 0), N_GEARS - 1)
    u = np.minimum(np.maximum(action[..., N_DISCRETE], -1.0), 1.0)
    t_e = 0.5 * (u + 1.0) * max_driving_torque(p, engine_speed(p, v, new_gear, clutch))
    return new_gear, clutch, shift, t_e


def encode_action(p: HEVParams, shift: np.ndarray, clutch: np.ndarray, t_e_frac: np.ndarray) -> np.ndarray:
    """Inverse of ``decode_action`` for rule-based policies: (shift, clutch, T_e,d / max) -> action (..., 7)."""
    shift, clutch, t_e_frac = np.broadcast_arrays(np.asarray(shift), np.asarray(clutch), np.asarray(t_e_frac))
    action = np.full(shift.shape + (ACTION_DIM,), -1.0)
    k = 2 * (shift + 1) + clutch
    np.put_along_axis(action[..., :N_DISCRETE], k[..., None].astype(np.intp), 1.0, axis=-1)
    action[..., N_DISCRETE] = 2.0 * np.clip(t_e_frac, 0.0, 1.0) - 1.0
    return action


def initial_gear(p: HEVParams, v: np.ndarray) -> np.ndarray:
    """Our choice for a reset mid-cycle: the lowest gear that keeps omega <= omega_max at speed v."""
    omega = shaft_speed(p, v[..., None], p.gear_ratios)  # (..., 6), Eq. (28)
    return np.argmax(omega <= p.omega_max, axis=-1)
