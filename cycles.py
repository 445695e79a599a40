"""Driving cycles of the paper (Sec. 5.1 training cycle, Sec. 5.4 generalization cycles).

Paper map
---------
Sec. 5.1, Fig. 5   WHVC urban segment (t = 0..900 s, 901 samples): the training cycle.
Sec. 5.4, Table 4  HD-UDDS, CHTC-LT, JE05, HHDDT (cruise mode): the generalization cycles.

Symbols
-------
paper   code      unit
t       time      s
v       speed     m/s   (the CSV files hold km/h; converted at load, the only place km/h enters)
a       accel     m/s^2 (forward difference a_k = (v_{k+1} - v_k) / dt, last sample 0)

The traces live in ``data/cycles/`` with their provenance in ``data/PROVENANCE.md``. ``load`` takes a shipped name
(any case, '-' or '_') or a path to a user's ``time_s,speed_kmh`` CSV; every file is checked row by row against
the plausibility limits below, and an error names the file, the row and the limit.

CLI: ``python cycles.py`` prints a statistics table, ``python cycles.py --json`` prints it as JSON.
"""
from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data" / "cycles"
KMH = 1.0 / 3.6  # [m/s per km/h]

# name -> (file, number of samples to keep or None for all). The paper trains on the WHVC urban part only.
CYCLES: dict[str, tuple[str, int | None]] = {
    "whvc": ("WHVC.csv", 901),
    "whvc_full": ("WHVC.csv", None),
    "hd_udds": ("HD_UDDS.csv", None),
    "chtc_lt": ("CHTC_LT.csv", None),
    "je05": ("JE05.csv", None),
    "hhddt": ("HHDDT_cruise.csv", None),
    "hhddt_transient": ("HHDDT_transient.csv", None),
}
#: The cycles of Table 3 (training) and Table 4 (generalization), in the paper's order.
PAPER_CYCLES = ("whvc", "hd_udds", "chtc_lt", "je05", "hhddt")
SYNTHETIC = "tiny"
#: Our choice: the fastest plausible sample [km/h]. Heavy-duty test cycles stay below 100 km/h (97 km/h is the
#: fastest shipped), the truck's top speed at omega_max in 6th gear is 169 km/h; a faster sample is a unit error
#: (m/s, mph) or a corrupt row.
V_MAX_KMH = 150.0
#: Our choice: the largest plausible |acceleration| between 1 s samples [m/s^2], about g / 2: twice the steepest
#: shipped trace (HHDDT transient, 2.43 m/s^2); a larger step is a dropout or a spike, not a truck's driving.
A_MAX = 5.0


@dataclass(frozen=True)
class Cycle:
    """A driving cycle sampled at 1 Hz."""

    name: str
    time: np.ndarray  # [s], (N,)
    speed: np.ndarray  # [m/s], (N,)
    accel: np.ndarray  # [m/s^2], (N,) forward difference; accel[-1] = 0

    @property
    def dt(self) -> float:
        """Sample period [s]."""
        return float(self.time[1] - self.time[0])

    @property
    def n_steps(self) -> int:
        """Number of control intervals: N samples bound N - 1 intervals."""
        return len(self.time) - 1

    def __len__(self) -> int:
        return len(self.time)

    @property
    def digest(self) -> str:
        """A content hash of the trace (SHA-256 of its times and speeds as float64), first 16 hex digits: what a
        saved result records, so that a reader can tell an edited CSV or another cycle under the same name."""
        data = np.ascontiguousarray(np.stack([self.time, self.speed]), dtype=np.float64)
        return hashlib.sha256(data.tobytes()).hexdigest()[:16]


class Cursor:
    """The cycle as a periodic sequence of N - 1 intervals (sample N - 1 equals sample 0: both standstill)."""

    def __init__(self, cycle: Cycle):
        self.n_steps = n = cycle.n_steps
        self.dt = cycle.dt
        self.v0 = cycle.speed[:n]  # [m/s] speed at the interval start
        self.a = cycle.accel[:n]  # [m/s^2]
        self.v = 0.5 * (cycle.speed[:n] + cycle.speed[1:n + 1])  # [m/s] interval-mean speed: exact energy


class CycleError(ValueError):
    """A cycle file or name is not usable; the message names the file and the row."""


def _from_speed(name: str, time: np.ndarray, speed: np.ndarray) -> Cycle:
    accel = np.zeros_like(speed)
    accel[:-1] = np.diff(speed) / np.diff(time)
    return Cycle(name=name, time=time, speed=speed, accel=accel)


def read_csv(path: str | Path, name: str | None = None) -> Cycle:
    """Read a ``time_s,speed_kmh`` file, checking every row; errors name the file and the row.
    Besides the format (header, two numbers per row, uniform 1 s steps) a trace must be plausible: speeds in
    [0, V_MAX_KMH], |acceleration| <= A_MAX, and it starts and ends at standstill (episodes wrap around from the
    last sample to the first, ``Cursor``)."""
    path = Path(path)
    if not path.is_file():
        raise CycleError(f"{path}: file not found" if not path.exists() else f"{path}: not a file")
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:  # -sig: a byte-order mark (Excel's UTF-8) is no text
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CycleError(f"{path}: not a text CSV file ({exc})") from None
    header = rows[0] if rows else None
    if header is None or [h.strip() for h in header[:2]] != ["time_s", "speed_kmh"]:
        raise CycleError(f"{path}: row 1: header must be 'time_s,speed_kmh', got {header}")
    times, speeds = [], []
    for row_no, row in enumerate(rows[1:], start=2):
        if len(row) < 2:
            raise CycleError(f"{path}: row {row_no}: expected 2 columns (time_s, speed_kmh), got {row}")
        try:
            if "_" in row[0] + row[1]:  # Python's float() reads '1_0' as 10: no CSV number has an underscore
                raise ValueError
            t, v = float(row[0]), float(row[1])
        except ValueError:
            raise CycleError(f"{path}: row {row_no}: not a number: {row}") from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise CycleError(f"{path}: row {row_no}: NaN or infinite value: {row}")
        if not 0.0 <= v <= V_MAX_KMH:
            raise CycleError(f"{path}: row {row_no}: speed {v} km/h outside [0, {V_MAX_KMH:g}] km/h")
        times.append(t)
        speeds.append(v)
    if len(times) < 2:
        raise CycleError(f"{path}: needs at least 2 samples, has {len(times)}")
    time = np.asarray(times)
    steps = np.diff(time)
    bad = np.flatnonzero(np.abs(steps - 1.0) > 1e-9)
    if bad.size:
        row_no = int(bad[0]) + 3  # +1 header, +1 one-based, +1 the later sample of the pair
        raise CycleError(f"{path}: row {row_no}: time step {steps[bad[0]]} s, expected uniform 1 s sampling")
    for row_no, v in ((2, speeds[0]), (len(speeds) + 1, speeds[-1])):
        if v != 0.0:
            raise CycleError(f"{path}: row {row_no}: the trace must start and end at standstill (0 km/h), got {v} "
                             f"km/h (episodes wrap around from the last sample to the first)")
    cycle = _from_speed(name or path.stem, time - time[0], np.asarray(speeds) * KMH)
    bad = np.flatnonzero(np.abs(cycle.accel) > A_MAX)
    if bad.size:
        raise CycleError(f"{path}: row {int(bad[0]) + 3}: acceleration {cycle.accel[bad[0]]:.2f} m/s^2 beyond "
                         f"+-{A_MAX:g} m/s^2")
    return cycle


def synthetic(n_repeat: int = 1) -> Cycle:
    """A tiny 42-sample cycle for tests: accelerate to 36 km/h, cruise, brake to a stop, idle (41 intervals)."""
    # [m/s]: up to 10 m/s at 1 m/s^2, 10 s cruise, down at 1 m/s^2, 10 s idle
    lap = np.concatenate([np.linspace(0.0, 10.0, 11), np.full(10, 10.0), np.linspace(10.0, 0.0, 11)[1:], np.zeros(10)])
    speed = np.append(np.tile(lap, n_repeat), 0.0)
    return _from_speed(SYNTHETIC, np.arange(len(speed), dtype=float), speed)


#: Our choice, the project track's validation (free of every reported cycle): ``load("micro<k>")`` is the
#: 900 s micro-trip cycle of ``micro_trips(k)``; speeds and accelerations over the truck's operating range, never
#: a Table 3/4 trace nor ``whvc_full`` / ``hhddt_transient``.
MICRO = "micro"
V_TOP_KMH = 100.0  # our choice: the fastest micro-trip target, a heavy truck's highway speed (EU limiter 90 km/h)
A_UP, A_DOWN = 2.0, 2.5  # our choice [m/s^2]: the hardest launch of this 5 t truck at standstill, and firm braking


def micro_trips(seed: int, n_samples: int = 901) -> Cycle:
    """A synthetic truck cycle from a seeded micro-trip model (our choice, for validation): trips from standstill
    to standstill, each an idle of 5-40 s, then one to four target speeds drawn uniformly in [10, V_TOP_KMH] km/h,
    each reached at a rate drawn in [0.3, A_UP] m/s^2 (falling linearly to 30 % of it at V_TOP_KMH, as a truck's
    power allows) or [0.3, A_DOWN] m/s^2 down, and held 10-120 s with a mean-reverting speed walk (sigma 0.25 m/s
    per s, its rises within that power law too); then a stop at a rate drawn in [0.4, A_DOWN] m/s^2. A trip that does not
    fit the samples left is drawn anew (at most 50 times), then idle fills the end, so the trace starts and ends at
    standstill."""
    rng = np.random.default_rng([20_261_220, seed])
    v_top = V_TOP_KMH * KMH

    def ramp(v: float, target: float, rate: float) -> list[float]:
        out = []
        while abs(target - v) > 1e-9:
            limit = rate * (1.0 - 0.7 * v / v_top) if target > v else rate
            v = min(v + limit, target) if target > v else max(v - limit, target)
            out.append(v)
        return out

    def trip() -> list[float]:
        out = [0.0] * int(rng.integers(5, 41))
        v = 0.0
        for _ in range(int(rng.integers(1, 5))):
            target = rng.uniform(10.0 * KMH, v_top)
            out += ramp(v, target, rng.uniform(0.3, A_UP) if target > v else rng.uniform(0.3, A_DOWN))
            v = target
            for _ in range(int(rng.integers(10, 121))):
                step = min(0.25 * rng.standard_normal() - 0.05 * (v - target), A_UP * (1.0 - 0.7 * v / v_top))
                v = float(np.clip(v + step, 1.0, v_top))
                out.append(v)
        return out + ramp(v, 0.0, rng.uniform(0.4, A_DOWN))

    speed = [0.0]
    for _ in range(50):
        new = trip()
        if len(speed) + len(new) <= n_samples - 1:
            speed += new
    speed += [0.0] * (n_samples - len(speed))
    return _from_speed(f"{MICRO}{seed}", np.arange(n_samples, dtype=float), np.asarray(speed))


#: The project track's validation cycles (decision 23a: WHVC urban and micro0-7) and its further training traces
#: (decision 23b: micro1000-1014), their seeds fixed in advance and apart; no reported cycle is among them.
VALIDATION = ("whvc", *(f"{MICRO}{k}" for k in range(8)))
MIX = tuple(f"{MICRO}{k}" for k in range(1000, 1015))


def load(name: str | Path) -> Cycle:
    """Load a cycle: a name of ``CYCLES`` or ``'tiny'`` (synthetic, for tests), any case, or a path to a CSV.
    ``.name`` is the canonical name: the lower-case key of a shipped cycle; a CSV's file stem, with ``_csv``
    appended when the stem would be a shipped name (so a user's file never passes for a shipped cycle, e.g. when
    ``results/dp_<name>.npz`` is looked up)."""
    key = str(name).lower().replace("-", "_")
    if not key.strip():
        raise CycleError(f"cycle: expected a cycle name or a path to a time_s,speed_kmh CSV, got {name!r}")
    if key == SYNTHETIC:
        return synthetic()
    if key.startswith(MICRO) and key[len(MICRO):].isdigit():
        return micro_trips(int(key[len(MICRO):]))
    if key not in CYCLES:
        path = Path(name)
        if path.suffix.lower() == ".csv" or path.exists():
            shipped = path.stem.lower().replace("-", "_") in (*CYCLES, SYNTHETIC)
            return read_csv(path, name=path.stem + "_csv" if shipped else path.stem)
        valid = ", ".join(list(CYCLES) + [SYNTHETIC, f"{MICRO}<k> (generated, micro_trips)"])
        raise CycleError(f"unknown cycle {name!r}; valid names: {valid}, or a path to a time_s,speed_kmh CSV")
    file, n_keep = CYCLES[key]
    cycle = read_csv(DATA_DIR / file, name=key)  # n_keep: the WHVC urban part, samples t = 0..900
    return cycle if n_keep is None else _from_speed(key, cycle.time[:n_keep], cycle.speed[:n_keep])


def statistics(cycle: Cycle) -> dict:
    """Duration, distance (trapezoidal), mean and max speed and idle share of a cycle."""
    duration = float(cycle.time[-1] - cycle.time[0])  # [s]
    distance = float(np.sum(0.5 * (cycle.speed[1:] + cycle.speed[:-1]) * np.diff(cycle.time)))  # [m]
    return {"samples": len(cycle), "duration_s": duration, "distance_km": round(distance / 1000.0, 4),
            "mean_kmh": round(distance / duration * 3.6, 3), "max_kmh": round(float(cycle.speed.max()) * 3.6, 3),
            "idle_share": round(float(np.mean(cycle.speed == 0.0)), 4)}


if __name__ == "__main__":  # the statistics of the shipped cycles: python cycles.py [--json]
    from pasac_lag_hev.cli import cycles_main

    cycles_main()
