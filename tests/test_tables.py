"""Statistics over seeds in tables.py: the percentile bootstrap against a case worked by hand, the IQM against its
definition, and where both reach the printed report."""
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from pasac_lag_hev import report as tb


def test_bootstrap_ci_of_a_hand_worked_case():
    """Values (0, 0, 0, 1): a resample's mean is K/4 with K ~ Binomial(4, 1/4), so P(mean <= 0) = 81/256 = 0.316,
    P(<= 0.5) = 243/256 = 0.949, P(<= 0.75) = 255/256 = 0.996: the 2.5 % quantile is 0 and the 97.5 % one 0.75,
    each more than 10 Monte-Carlo standard errors (0.002 at 10000 resamples) from the next mass."""
    assert tb.bootstrap_ci([0.0, 0.0, 0.0, 1.0]) == (0.0, 0.75)
    assert tb.bootstrap_ci([0.0, 0.0, 0.0, 1.0], level=0.8) == (0.0, 0.5)  # 10 %, 90 %: P(<= 0.25) = 0.738 < 0.9
    assert tb.bootstrap_ci([2.5]) == (2.5, 2.5)


def test_bootstrap_ci_is_seeded_and_covers_the_mean():
    x = np.random.default_rng(3).normal(size=10)
    lo, hi = tb.bootstrap_ci(x)
    assert tb.bootstrap_ci(x) == (lo, hi) and lo < x.mean() < hi
    assert tb.bootstrap_ci(x, seed=1) != (lo, hi)
    # the normal approximation mean +- 1.96 s / sqrt(n) (s with ddof = 0, as the bootstrap's plug-in) is close
    half = 1.96 * x.std() / np.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half) and hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    with pytest.raises(ValueError, match="bootstrap_ci"):
        tb.bootstrap_ci([])


def iqm_by_definition(values) -> float:
    """The mean of the middle half of the values, each repeated 4 times (so the quartiles fall between values)."""
    x = np.repeat(np.sort(values), 4)
    return float(x[len(x) // 4: 3 * len(x) // 4].mean())


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 10, 11])
def test_iqm_is_the_mean_of_the_middle_half(n):
    x = np.random.default_rng(n).normal(size=n) ** 3  # skewed, so a wrong weight shows
    assert tb.iqm(x) == pytest.approx(iqm_by_definition(x), rel=1e-12)


def test_iqm_by_hand():
    assert tb.iqm([4.0, 1.0, 2.0, 3.0]) == 2.5  # n = 4: the middle two
    assert tb.iqm([1.0, 2.0, 3.0, 4.0, 100.0, 5.0, 6.0, 7.0, 8.0, 9.0]) == pytest.approx(
        (0.5 * 3 + 4 + 5 + 6 + 7 + 0.5 * 8) / 5)  # n = 10: order statistics 3 and 8 count half
    with pytest.raises(ValueError, match="iqm"):
        tb.iqm([])


def test_mean_rows_and_means_carry_the_interval_and_the_iqm():
    def row(seed, gap, soc=0):
        return {"algo": "pasac", "seed": seed, "cycle": "whvc", "soc_o": 0.6, "fuel_o_kg": 0.7, "soc_e": 0.59,
                "fuel_e_kg": 0.68 * (1 + gap), "gap": gap, "violations": {"tm": 0, "omega": 0, "soc": soc},
                "k_eq_kg_per_soc": 0.45, "valid": True, "reason": None}
    gaps = [0.10, 0.12, 0.08, 0.30]
    t3 = tb.table3([row(s, g, soc=s) for s, g in enumerate(gaps)], SimpleNamespace(fuel_kg=0.68, soc_final=0.59,
                                                                                    solve_s=1.0))
    mean = next(r for r in t3 if r["seed"] == "mean")
    assert mean["ci95"]["gap"] == list(tb.bootstrap_ci(gaps)) and mean["iqm"]["gap"] == pytest.approx(0.11)
    assert mean["iqm"]["psi"] == pytest.approx(1.5) and mean["paper"]["gap"] == pytest.approx(0.0932, abs=1e-4)
    text = tb.format_table3(t3)
    assert "over 4 seed(s): Gap 95 % CI [" in text and "IQM 11.00%" in text
    m = tb.means(t3, {})["table3"]["pasac"]
    assert m["gap_ci95"] == mean["ci95"]["gap"] and m["gap_iqm"] == mean["iqm"]["gap"] and m["n_seeds"] == 4
    assert "IQM 11.00% over 4 seeds" in tb.format_means(tb.means(t3, {}))


def test_a_log_copied_in_from_another_run_is_refused(tmp_path):
    """Each shipped checkpoint records the digest of the log exported beside it: another seed's log under the name is
    skipped with a line naming both files, the checkpoint's own log is read."""
    for name in ("pasac-lag_seed0.pt", "pasac-lag_seed0_log.csv", "pasac-lag_seed1.pt", "pasac-lag_seed1_log.csv"):
        shutil.copy(tb.CHECKPOINTS / name, tmp_path / name)
    logs, missing = tb.find_logs(tmp_path, seeds=(0, 1))
    assert set(logs) == {("pasac-lag", 0), ("pasac-lag", 1)}
    shutil.copy(tmp_path / "pasac-lag_seed1_log.csv", tmp_path / "pasac-lag_seed0_log.csv")
    logs, missing = tb.find_logs(tmp_path, seeds=(0, 1))
    assert set(logs) == {("pasac-lag", 1)}
    assert any("pasac-lag_seed0_log.csv: not the log" in m and "pasac-lag_seed0.pt was exported with" in m
               for m in missing)
