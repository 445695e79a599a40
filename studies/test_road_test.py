"""studies/road_test.py: the road target per seed, per-cycle means, and rows kept by the policy file's digest."""
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

from pasac_lag_hev import files
from studies import road_test


def _rows(gap, psi=0, valid=True, on_gap=None):
    return [{"cycle": c, "gap": gap if not s else (on_gap if on_gap is not None else gap), "psi": psi,
             "violations": {"tm": psi, "omega": 0, "soc": 0}, "valid": valid, "shield": s, "infeasible": 0}
            for s in (False, True) for c in road_test.CYCLES]


def test_target_needs_every_cycle_safe_and_within_six_percent_shield_off():
    assert road_test.meets_target({"rows": _rows(0.06)})
    assert not road_test.meets_target({"rows": _rows(0.0601)})
    assert not road_test.meets_target({"rows": _rows(0.01, psi=1)})
    assert not road_test.meets_target({"rows": _rows(0.01, valid=False)})
    rows = _rows(0.01, on_gap=0.5)
    assert road_test.meets_target({"rows": rows})  # the shield's rows do not count
    rows[3] = {**rows[3], "gap": 0.07}  # one cycle off target, shield off
    assert not road_test.meets_target({"rows": rows})


def test_per_cycle_means_over_seeds_and_sums_violations():
    results = [{"algo": "pasac-lag", "seed": 0, "rows": _rows(0.02, psi=1)},
               {"algo": "pasac-lag", "seed": 1, "rows": _rows(0.04, psi=2)},
               {"algo": "pasac", "seed": 0, "rows": _rows(0.5)}]
    cells = road_test.per_cycle(results, "pasac-lag", False)
    assert cells["hhddt"]["mean"] == pytest.approx(0.03) and cells["hhddt"]["gaps"] == [0.02, 0.04]
    assert cells["whvc"]["violations"] == {"tm": 3, "omega": 0, "soc": 0}
    assert cells["je05"]["ci"][0] >= 0.02 and cells["je05"]["ci"][1] <= 0.04
    assert "pasac-lag: 0 of 2 seeds meet the target" in road_test.format_report(results)


def test_rows_are_kept_by_digest_and_a_misnamed_policy_is_refused(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(road_test, "seven_cycles", lambda *a, **k: calls.append(a[2:4]) or _rows(0.01))
    monkeypatch.setattr(road_test.dp_results, "references", lambda *a, **k: ({}, {}))
    folder, cache = tmp_path / "ckpt", tmp_path / "cache"
    folder.mkdir()
    shutil.copy(ROOT / "checkpoints" / "project" / "pasac-lag_seed0.pt", folder / "pasac-lag_seed0.pt")
    first = road_test.score_folder(folder, ["pasac-lag"], [0, 1], cache)
    digest = files.digest((folder / "pasac-lag_seed0.pt").read_bytes())
    assert [p.name for p in cache.iterdir()] == [f"pasac-lag_seed0_{digest}.json"]
    assert road_test.score_folder(folder, ["pasac-lag"], [0, 1], cache) == first and calls == [("pasac-lag", 0)]
    shutil.copy(ROOT / "checkpoints" / "project" / "pasac-lag_seed1.pt", folder / "pasac-lag_seed0.pt")  # another policy
    with pytest.raises(files.CheckpointError, match="seed 1, not what its name says"):
        road_test.score_folder(folder, ["pasac-lag"], [0], cache)
