"""Tests of policies.py: a policy by name or checkpoint, with the physics its args say, and the one-row CLI."""
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import dp
from pasac_lag_hev import dp_results
from pasac_lag_hev import files
from pasac_lag_hev import policies
from pasac_lag_hev import runner


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    out = runner.train(runner.args_for(cycle="tiny", total_episodes=8, num_envs=8, learning_starts=100,
                                      run_dir=str(root / "run"), progress=False))
    return out["policy"]


def test_load_baseline_and_checkpoint(checkpoint):
    ecms = policies.load("ecms")
    assert ecms.algo == "ecms" and ecms.track == "project" and ecms.params.loss_on_regen is True
    rl = policies.load(checkpoint)
    assert rl.algo == "pasac-lag" and rl.seed == 0 and rl.track == "project"
    assert rl.params.loss_on_regen is True  # absent from the args: the default physics


def test_checkpoint_track_and_physics_come_from_its_file(checkpoint, tmp_path):
    import torch

    ckpt = torch.load(checkpoint, weights_only=True)
    ckpt["args"].update(loss_on_regen=False, preset="paper")
    ckpt.setdefault("meta", {})["track"] = "paper"
    torch.save(ckpt, tmp_path / "paper.pt")
    loaded = policies.load(tmp_path / "paper.pt")
    assert loaded.track == "paper" and loaded.params.loss_on_regen is False
    ckpt["meta"]["track"] = "other"
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(files.CheckpointError, match="track 'other'"):
        policies.load(tmp_path / "bad.pt")
    ckpt["meta"].update(track="paper", seed=ckpt["args"]["seed"] + 1)  # another seed's meta on these weights
    torch.save(ckpt, tmp_path / "mixed.pt")
    with pytest.raises(files.CheckpointError, match="its meta says seed .*, its settings"):
        policies.load(tmp_path / "mixed.pt")


def test_cli_without_results_dir_takes_the_tracks_dp_or_solves_it(capsys):
    """``pasac-lag-score --baseline rule --cycle tiny``: no --results-dir, so DP comes from the track's folder or is
    solved in memory (tiny has no file: solved), the same DP ``policies.score`` uses."""
    policies.main(["--baseline", "rule", "--cycle", "tiny", "--json", "--allow-invalid"])
    row = json.loads(capsys.readouterr().out)
    assert row["cycle"] == "tiny" and row["fuel_dp_kg"] == pytest.approx(dp.solve(dp.DPArgs(cycle="tiny")).fuel_kg)


def test_cli_prints_the_row_as_json(tmp_path, capsys, checkpoint):
    dp_results.save(dp.solve(dp.DPArgs(cycle="tiny")), tmp_path / "dp_tiny.npz")
    policies.main(["--baseline", "ecms", "--cycle", "tiny", "--results-dir", str(tmp_path), "--json",
                   "--allow-invalid"])  # tiny is too short for a trustworthy SOC correction: ECMS lands below DP
    row = json.loads(capsys.readouterr().out)
    assert row["algo"] == "ecms" and row["cycle"] == "tiny" and row["track"] == "project"
    assert row["fuel_e_kg"] > 0 and row["violations"] == {"tm": 0, "omega": 0, "soc": 0} and "valid" in row
    policies.main(["--checkpoint", str(checkpoint), "--cycle", "tiny", "--results-dir", str(tmp_path), "--json",
                   "--allow-invalid"])
    out, err = capsys.readouterr()
    row = json.loads(out)
    assert row["algo"] == "pasac-lag" and row["seed"] == 0
    assert ("warning: invalid SOC correction" in err) == (not row["valid"])
    policies.main(["--checkpoint", str(checkpoint), "--cycle", "tiny", "--results-dir", str(tmp_path),
                   "--allow-invalid"])
    assert capsys.readouterr().out.startswith("tiny     pasac-lag")
    assert row["shield"] is False and row["infeasible_steps"] is None is row["shield_changed_steps"]


def test_cli_shield_wraps_any_policy_and_counts_steps_without_an_admissible_action(tmp_path, capsys, checkpoint):
    dp_results.save(dp.solve(dp.DPArgs(cycle="tiny")), tmp_path / "dp_tiny.npz")
    for source in (["--checkpoint", str(checkpoint)], ["--baseline", "rule"]):
        policies.main([*source, "--cycle", "tiny", "--results-dir", str(tmp_path), "--json", "--shield",
                       "--allow-invalid"])
        row = json.loads(capsys.readouterr().out)
        assert row["shield"] is True and row["infeasible_steps"] >= 0 and row["shield_changed_steps"] >= 0
        # with the shield, a step violates only where no admissible action existed
        assert row["psi"] >= row["infeasible_steps"] and (row["psi"] == 0) == (row["infeasible_steps"] == 0)
    rows = []
    for flags in ([], ["--shield"]):  # ECMS never violates: the shield keeps every one of its actions
        policies.main(["--baseline", "ecms", "--cycle", "tiny", "--results-dir", str(tmp_path), "--json", *flags,
                       "--allow-invalid"])
        rows.append(json.loads(capsys.readouterr().out))
    assert rows[0]["psi"] == 0 and rows[0]["fit_fuel_kg"] == rows[1]["fit_fuel_kg"]
    policies.main(["--baseline", "ecms", "--cycle", "tiny", "--results-dir", str(tmp_path), "--shield",
                   "--allow-invalid"])
    assert capsys.readouterr().out.rstrip().endswith("shield=true infeasible=0")


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    def error(argv):
        with pytest.raises(SystemExit) as exc:
            policies.main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        return err

    assert "unknown cycle" in error(["--baseline", "rule", "--cycle", "no_such_cycle"])
    err = error(["--baseline", "rule", "--cycle", "tiny", "--results-dir", str(tmp_path)])
    assert "dp_tiny.npz not found" in err and "dp.py" in err
    (tmp_path / "dp_tiny.npz").write_bytes(b"not an npz file")
    assert "dp_tiny.npz cannot be read" in error(["--baseline", "rule", "--cycle", "tiny", "--results-dir",
                                                  str(tmp_path)])
    assert "missing.pt: file not found" in error(["--checkpoint", str(tmp_path / "missing.pt"), "--cycle", "tiny"])
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert "not a readable torch checkpoint" in error(["--checkpoint", str(tmp_path / "junk.pt"), "--cycle", "tiny"])
    assert "invalid choice" in error(["--baseline", "mpc"])
    if importlib.util.find_spec("stable_baselines3") is not None:  # optional: the learned ECMS's model
        factor = str(Path(__file__).resolve().parents[1] / "checkpoints" / "history" / "ablation" / "rl-ecms_seed0.zip")
        assert "its action is ECMS's equivalence factor" in error(["--sb3", factor, "--cycle", "tiny"])


def test_score_any_policy_on_raw_or_scaled_observations(tmp_path):
    """One call scores a user's policy against DP solved for the cycle; 'scaled' hands it ScaleObservation's
    float32 observations, 'raw' Eq. (34)'s: the same actions give the same row either way."""
    seen = {}

    def keep_in_fourth(obs):  # shift 'none', clutch engaged, a little torque: legal on the tiny cycle
        seen.setdefault(obs.dtype.name, obs[0].copy())
        return np.tile([-1, -1, -1, 1, -1, -1, -0.5], (len(obs), 1))

    raw = policies.score(keep_in_fourth, "tiny", results_dir=tmp_path)
    scaled = policies.score(keep_in_fourth, "tiny", observations="scaled", results_dir=tmp_path)
    assert raw["fit_fuel_kg"] == scaled["fit_fuel_kg"] and raw["gap"] == scaled["gap"]
    np.testing.assert_allclose(seen["float32"], (seen["float64"] - [0, 0, 0, 0.6, 2, 0.5]) / [15, 1, 2000, 0.2, 3, 1],
                               rtol=1e-6)
    assert raw["fuel_dp_kg"] == pytest.approx(dp.solve(dp.DPArgs(cycle="tiny")).fuel_kg)  # solved: no file there
    with pytest.raises(ValueError, match="observations: expected 'raw' or 'scaled'"):
        policies.score(keep_in_fourth, "tiny", observations="normalized")


def test_cli_scores_an_importable_callable_and_exits_1_on_an_invalid_row(tmp_path, capsys, monkeypatch):
    (tmp_path / "mine.py").write_text("import numpy as np\n\ndef coast(obs):\n    return np.zeros((len(obs), 7))\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))
    argv = ["--callable", "mine:coast", "--cycle", "tiny", "--results-dir", str(tmp_path), "--json"]
    with pytest.raises(SystemExit) as exc:
        policies.main(argv)
    out, err = capsys.readouterr()
    row = json.loads(out)
    assert exc.value.code == 1 and row["algo"] == "mine:coast" and not row["valid"] and "warning" in err
    policies.main(argv + ["--allow-invalid"])  # asked: exit 0
    assert json.loads(capsys.readouterr().out)["fit_fuel_kg"] == row["fit_fuel_kg"]
    for bad, says in ((["--callable", "mine"], "expected module:function"),
                      (["--callable", "mine:nothing"], "AttributeError"),
                      (["--callable", "nowhere:coast"], "ModuleNotFoundError"),
                      (["--callable", "mine:coast", "--shield"], "--shield: applies to --checkpoint")):
        with pytest.raises(SystemExit) as exc:
            policies.main(bad + ["--cycle", "tiny"])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and says in err and len(err.strip().splitlines()) == 1
