"""Driving cycles (cycles.py) against the published figures of the schedules, and bad-file handling.

The published numbers below are copied from the "published" column of data/PROVENANCE.md, which cites the
schedule itself (UN GTR No. 4 for WHVC, 40 CFR 86 App. I for HD-UDDS, the CARB HHDDT schedule, ...).
Each tolerance is the rounding of the published figure unless the provenance states a larger known
disagreement (JE05 mean speed 1.5 % high, HHDDT transient distance 0.3 % low).
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cycles
from pasac_lag_hev import cli

REPO = Path(__file__).resolve().parents[1]
MPH = 1.609344  # [km/h per mph]
MI = 1.609344  # [km per mile]


def stats(name):
    return cycles.statistics(cycles.load(name))


def segment_stats(name, first, last):
    """Statistics of samples first..last (inclusive) of a cycle, re-based to t = 0."""
    c = cycles.load(name)
    sl = slice(first, last + 1)
    return cycles.statistics(cycles.Cycle(name, c.time[sl] - c.time[first], c.speed[sl], c.accel[sl]))


# ---------------------------------------------------------------------------------------------------------
# Identity of the shipped traces
# ---------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, samples", [("whvc", 901), ("hd_udds", 1061), ("chtc_lt", 1653),
                                           ("je05", 1830), ("hhddt", 2084)])
def test_paper_sample_counts(name, samples):
    # PROVENANCE.md: the paper's authors use exactly these sample counts in their public code
    c = cycles.load(name)
    assert len(c) == samples
    assert c.n_steps == samples - 1
    assert c.dt == 1.0
    assert c.speed[0] == 0.0 and c.speed[-1] == 0.0  # standstill to standstill: the env's periodic cursor needs it


def test_paper_cycles_order():
    assert cycles.PAPER_CYCLES == ("whvc", "hd_udds", "chtc_lt", "je05", "hhddt")


def test_whvc_is_urban_part_of_full_trace():
    urban, full = cycles.load("whvc"), cycles.load("whvc_full")
    assert len(full) == 1801
    np.testing.assert_array_equal(urban.speed, full.speed[:901])
    np.testing.assert_array_equal(urban.time, np.arange(901.0))


def test_units_and_forward_difference():
    # independent read of the raw file: km/h -> m/s only at load, accel is the forward difference, last = 0
    raw = np.loadtxt(REPO / "data" / "cycles" / "JE05.csv", delimiter=",", skiprows=1)
    c = cycles.load("je05")
    np.testing.assert_allclose(c.speed, raw[:, 1] / 3.6, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.accel[:-1], np.diff(raw[:, 1] / 3.6), rtol=0, atol=1e-12)
    assert c.accel[-1] == 0.0


def test_name_is_normalized():
    assert cycles.load("HD-UDDS").name == "hd_udds"


def test_tiny_synthetic_cycle():
    c = cycles.load("tiny")
    assert c.speed.max() == 10.0  # [m/s] = 36 km/h cruise
    assert c.speed[0] == 0.0 and c.speed[-1] == 0.0
    np.testing.assert_allclose(c.accel[:10], 1.0)  # 1 m/s^2 ramp


# ---------------------------------------------------------------------------------------------------------
# Statistics vs the published figures (data/PROVENANCE.md, "published" column)
# ---------------------------------------------------------------------------------------------------------

def test_whvc_urban_vs_gtr4():
    # UN GTR No. 4 (WHVC), urban part: mean 21.3 km/h, max 66.2 km/h (rounded to 0.1 -> tolerance 0.05)
    s = stats("whvc")
    assert s["duration_s"] == 900.0
    assert s["mean_kmh"] == pytest.approx(21.3, abs=0.05)
    assert s["max_kmh"] == pytest.approx(66.2, abs=0.05)


@pytest.mark.parametrize("first, last, mean, vmax", [(900, 1380, 43.6, 75.9), (1380, 1800, 76.7, 87.8)])
def test_whvc_rural_motorway_vs_gtr4(first, last, mean, vmax):
    # UN GTR No. 4: rural 43.6 / 75.9 km/h, motorway 76.7 / 87.8 km/h (mean / max). The segment means move by
    # up to 0.2 % with the boundary convention (whether sample 900 / 1380 belongs to both parts), so 0.25 %.
    s = segment_stats("whvc_full", first, last)
    assert s["mean_kmh"] == pytest.approx(mean, rel=0.0025)
    assert s["max_kmh"] == pytest.approx(vmax, abs=0.05)


def test_hd_udds_vs_cfr():
    # 40 CFR 86 App. I: 1060 s, 5.55 mi, mean 18.86 mph, max 58 mph, 33 % idle
    s = stats("hd_udds")
    assert s["duration_s"] == 1060.0
    assert s["distance_km"] / MI == pytest.approx(5.55, abs=0.005)
    assert s["mean_kmh"] / MPH == pytest.approx(18.86, abs=0.005)
    assert s["max_kmh"] / MPH == pytest.approx(58.0, abs=0.5)
    assert s["idle_share"] == pytest.approx(0.33, abs=0.005)


def test_chtc_lt_vs_gbt():
    # GB/T 38146.2: 1652 s (PROVENANCE.md: the other figures are not verified against a published source)
    assert stats("chtc_lt")["duration_s"] == 1652.0


def test_je05_vs_published():
    # JE05: ~1829 s, ~13.9 km, mean 26.94 km/h, max 88 km/h. PROVENANCE.md: this copy's mean is 1.5 % high,
    # so the mean gets 2 %; distance and max are checked to their published rounding.
    s = stats("je05")
    assert s["duration_s"] == 1829.0
    assert s["distance_km"] == pytest.approx(13.9, abs=0.05)
    assert s["mean_kmh"] == pytest.approx(26.94, rel=0.02)
    assert s["max_kmh"] == pytest.approx(88.0, abs=0.5)


def test_hhddt_cruise_vs_carb():
    # CARB HHDDT cruise mode: 2083 s, 23.1 mi, mean 39.9 mph, max 59.3 mph, 0.26 stops/mi
    c = cycles.load("hhddt")
    s = cycles.statistics(c)
    assert s["duration_s"] == 2083.0
    assert s["distance_km"] / MI == pytest.approx(23.1, abs=0.05)
    assert s["mean_kmh"] / MPH == pytest.approx(39.9, abs=0.05)
    assert s["max_kmh"] / MPH == pytest.approx(59.3, abs=0.05)
    stops = int(np.sum((c.speed[1:] == 0.0) & (c.speed[:-1] > 0.0)))
    assert stops / (s["distance_km"] / MI) == pytest.approx(0.26, abs=0.005)


def test_hhddt_transient_vs_epa():
    # CARB HHDDT transient (EPA Phase 2): 668 s, 2.85 mi, max 47.5 mph. PROVENANCE.md computes 2.842 mi
    # (0.3 % low), so the distance gets 0.01 mi.
    s = stats("hhddt_transient")
    assert s["duration_s"] == 668.0
    assert s["distance_km"] / MI == pytest.approx(2.85, abs=0.01)
    assert s["max_kmh"] / MPH == pytest.approx(47.5, abs=0.05)


def test_fuel_sanity_distance_ratio():
    # PROVENANCE.md: the DP fuel per km is 0.123-0.139 kg/km on all five cycles; that only holds if the
    # distances are the right ones (DP fuel [kg] from Tables 3-4)
    dp_fuel = {"whvc": 0.6678, "hd_udds": 1.2408, "chtc_lt": 1.9460, "je05": 1.7387, "hhddt": 4.9813}
    for name, fuel in dp_fuel.items():
        assert 0.12 <= fuel / stats(name)["distance_km"] <= 0.14, name


def test_statistics_on_hand_cycle():
    # 0 -> 36 km/h in 10 s, hold 10 s, stop in 10 s, idle 11 s: distance 50 + 100 + 50 m = 0.2 km
    s = stats("tiny")
    assert s["distance_km"] == pytest.approx(0.2, abs=1e-12)
    assert s["max_kmh"] == pytest.approx(36.0, abs=1e-9)
    assert s["mean_kmh"] == pytest.approx(200.0 / s["duration_s"] * 3.6, abs=1e-3)
    assert s["idle_share"] == pytest.approx(np.mean(cycles.load("tiny").speed == 0.0), abs=1e-4)


# ---------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------

FIELDS = {"samples", "duration_s", "distance_km", "mean_kmh", "max_kmh", "idle_share"}


def test_cli_json_subprocess():
    out = subprocess.run([sys.executable, "cycles.py", "--json"], cwd=REPO, capture_output=True, text=True,
                         check=True, timeout=60).stdout
    data = json.loads(out)
    assert set(data) == set(cycles.CYCLES)
    for name, s in data.items():
        assert set(s) == FIELDS, name
        assert s == cycles.statistics(cycles.load(name)), name
    assert [data[n]["samples"] for n in cycles.PAPER_CYCLES] == [901, 1061, 1653, 1830, 2084]


def test_cli_table_main(capsys):
    cli.cycles_main([])
    out = capsys.readouterr().out
    for name in cycles.CYCLES:
        assert name in out
    assert "21.28" in out  # WHVC urban mean [km/h]
    assert "'tiny'" in out and "'micro<k>'" in out  # every name load takes is named


# ---------------------------------------------------------------------------------------------------------
# Bad names and bad files: the error names the file and the row
# ---------------------------------------------------------------------------------------------------------

def test_unknown_name_lists_valid_names():
    with pytest.raises(cycles.CycleError) as err:
        cycles.load("nedc")
    msg = str(err.value)
    assert "'nedc'" in msg
    for name in list(cycles.CYCLES) + ["tiny", "micro<k>"]:
        assert name in msg
    assert isinstance(err.value, ValueError)


GOOD = "time_s,speed_kmh\n0,0\n1,3.6\n2,7.2\n3,0\n"


def test_good_temp_file_reads(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text(GOOD)
    c = cycles.read_csv(path)
    assert c.name == "ok"
    np.testing.assert_allclose(c.speed, [0.0, 1.0, 2.0, 0.0])
    np.testing.assert_allclose(c.accel, [1.0, 1.0, -2.0, 0.0])


def test_time_offset_is_removed(tmp_path):
    path = tmp_path / "late.csv"
    path.write_text("time_s,speed_kmh\n10,0\n11,3.6\n12,0\n")
    np.testing.assert_array_equal(cycles.read_csv(path).time, [0.0, 1.0, 2.0])


@pytest.mark.parametrize("text, row, words", [
    ("time,speed\n0,0\n1,0\n", 1, "header"),
    ("", 1, "header"),
    ("time_s,speed_kmh\n0,0\n1\n2,0\n", 3, "2 columns"),
    ("time_s,speed_kmh\n0,0\n1,nan\n2,0\n", 3, "NaN"),
    ("time_s,speed_kmh\n0,0\n1,inf\n2,0\n", 3, "infinite"),
    ("time_s,speed_kmh\n0,0\n1,fast\n2,0\n", 3, "not a number"),
    ("time_s,speed_kmh\n0,0\n1,1_0\n2,0\n", 3, "not a number"),  # float() would read 10
    ("time_s,speed_kmh\n0,0\n1,5\n2,-1\n3,0\n", 4, "speed -1.0 km/h outside [0, 150] km/h"),
    # plausibility: 150 km/h, 5 m/s^2 (18 km/h within 1 s), standstill at both ends
    ("time_s,speed_kmh\n0,0\n1,5\n2,9999\n3,0\n", 4, "speed 9999.0 km/h outside [0, 150] km/h"),
    ("time_s,speed_kmh\n0,0\n1,18\n2,36.1\n3,20\n4,0\n", 4, "acceleration 5.03 m/s^2 beyond +-5 m/s^2"),
    ("time_s,speed_kmh\n0,2\n1,3\n2,0\n", 2, "must start and end at standstill (0 km/h), got 2.0"),
    ("time_s,speed_kmh\n0,0\n1,3\n2,1\n", 4, "must start and end at standstill (0 km/h), got 1.0"),
    ("time_s,speed_kmh\n0,0\n1,5\n2,5\n4,0\n", 5, "time step"),
    ("time_s,speed_kmh\n0,0\n1,5\n1,5\n2,0\n", 4, "time step"),
])
def test_malformed_file_names_file_and_row(tmp_path, text, row, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(cycles.CycleError) as err:
        cycles.read_csv(path)
    msg = str(err.value)
    assert str(path) in msg
    assert f"row {row}:" in msg
    assert words in msg


def test_a_byte_order_mark_is_not_part_of_the_header(tmp_path):
    path = tmp_path / "excel.csv"
    path.write_bytes(b"\xef\xbb\xbftime_s,speed_kmh\r\n0,0\r\n1,3.6\r\n2,0\r\n")  # as Excel saves UTF-8 CSV
    np.testing.assert_allclose(cycles.read_csv(path).speed, [0.0, 1.0, 0.0])


def test_too_short_and_missing_file(tmp_path):
    path = tmp_path / "one.csv"
    path.write_text("time_s,speed_kmh\n0,0\n")
    with pytest.raises(cycles.CycleError, match="at least 2 samples"):
        cycles.read_csv(path)
    with pytest.raises(cycles.CycleError, match="not found"):
        cycles.read_csv(tmp_path / "absent.csv")


def test_binary_file_and_folder_give_one_line(tmp_path):
    path = tmp_path / "trace.csv"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(cycles.CycleError, match=r"trace.csv: not a text CSV file \(.*codec can't decode"):
        cycles.load(path)
    with pytest.raises(cycles.CycleError, match="not a file"):
        cycles.read_csv(tmp_path)


def test_a_csv_path_is_accepted_wherever_a_name_is(tmp_path):
    path = tmp_path / "My-Route.csv"
    path.write_text(GOOD)
    for arg in (path, str(path)):
        c = cycles.load(arg)
        assert c.name == "My-Route" and len(c) == 4
    # a user's file named like a shipped cycle never passes for it (e.g. for the results/dp_<name>.npz look-up)
    copy = tmp_path / "WHVC.csv"
    copy.write_text((REPO / "data" / "cycles" / "WHVC.csv").read_text())
    c = cycles.load(copy)
    assert c.name == "WHVC_csv" and len(c) == 1801  # the whole file, not the shipped urban part
    assert cycles.load("WHVC").name == "whvc"  # shipped: the canonical lower-case key
    with pytest.raises(cycles.CycleError, match="absent.csv: file not found"):
        cycles.load(tmp_path / "absent.csv")
    with pytest.raises(cycles.CycleError, match="or a path to a time_s,speed_kmh CSV"):
        cycles.load("whvc2")


def test_shipped_traces_are_within_the_plausibility_limits():
    for name in cycles.CYCLES:
        c = cycles.load(name)
        assert c.speed.max() * 3.6 <= 100.0 < cycles.V_MAX_KMH and np.abs(c.accel).max() <= 2.5 < cycles.A_MAX


def test_statistics_are_finite():
    for name in list(cycles.CYCLES) + ["tiny"]:
        assert all(math.isfinite(v) for v in stats(name).values()), name


def test_micro_trip_cycles_are_seeded_plausible_truck_traces_over_the_whole_speed_range(tmp_path):
    traces = [cycles.load(f"micro{k}") for k in range(8)]
    assert all(np.array_equal(c.speed, cycles.micro_trips(k).speed) for k, c in enumerate(traces))  # seeded
    assert not np.array_equal(traces[0].speed, traces[1].speed) and traces[3].name == "micro3"
    for c in traces:
        assert len(c) == 901 and c.speed[0] == c.speed[-1] == 0.0  # the training cycle's length, stop to stop
        kmh = c.speed / cycles.KMH
        assert kmh.max() <= cycles.V_TOP_KMH and -cycles.A_DOWN <= c.accel.min() and c.accel.max() <= cycles.A_UP
        up = c.accel > 0.05
        assert np.all(c.accel[up] <= cycles.A_UP * (1 - 0.7 * c.speed[up] / (cycles.V_TOP_KMH * cycles.KMH)) + 1e-9)
        path = tmp_path / f"{c.name}.csv"  # the file checks of a user's trace pass too
        path.write_text("time_s,speed_kmh\n" + "\n".join(f"{t:g},{float(v)!r}" for t, v in zip(c.time, kmh)))
        np.testing.assert_allclose(cycles.load(path).speed, c.speed, atol=1e-12)
    kmh = np.concatenate([c.speed for c in traces]) / cycles.KMH
    assert kmh.max() > 97.0 and np.mean(kmh > 66.2) > 0.2  # beyond WHVC urban's 66 km/h, most of the way to 100
    assert cycles.load("whvc").speed.max() / cycles.KMH < 66.3
