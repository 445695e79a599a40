import csv
from pathlib import Path

import pytest

from studies import validation_sweep as vs

FIELDS = ("episode", "env_steps", "val_fuel_kg", "val_cost", "val_score")


def _log(path, scores, per_round=2):
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for k, score in enumerate(scores):
            for i in range(per_round):
                w.writerow({"episode": k * per_round + i + 1, "env_steps": 100 * (k + 1), "val_fuel_kg": 0.7,
                            "val_cost": 0.0, "val_score": score})
    return path


def test_best_round_is_the_first_best_within_the_episodes_scored(tmp_path):
    log = _log(tmp_path / "log.csv", [3.0, 1.0, 2.0, 1.0, 0.5])
    assert vs.best_round(log) == {"score": 0.5, "round": 5, "fuel_kg": 0.7, "psi": 0.0, "last": 0.5,
                                "episodes": 10, "total": 10}
    first_four = vs.best_round(log, episodes=8)
    assert (first_four["score"], first_four["round"], first_four["last"]) == (1.0, 2, 1.0)
    with pytest.raises(ValueError, match="fewer than --episodes 12"):
        vs.best_round(log, episodes=12)
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="bad.csv: not a training log"):
        vs.best_round(tmp_path / "bad.csv")
