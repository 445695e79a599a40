"""Tests of reproduce.py: the paper's numbers as typed in, the Sec. 5.3 check, the table builders on a tiny
trained checkpoint and a coarse DP in tmp_path (never the shipped checkpoints), missing and corrupt inputs."""
import csv
import dataclasses
import importlib.util
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

import dp
from pasac_lag_hev import dp_results
import evaluation as ev
from pasac_lag_hev import report as fg
from pasac_lag_hev import files
from pasac_lag_hev import policies
import reproduce as rp
from pasac_lag_hev import runner
from pasac_lag_hev import report as tb


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """A checkpoints folder holding one tiny PASAC-Lag policy (seed 0) with its log, and a results folder with a
    coarse WHVC DP and the stored baselines. ~4 s."""
    root = tmp_path_factory.mktemp("shipped")
    ckpt, results = root / "checkpoints" / "project", root / "results"
    ckpt.mkdir(parents=True)
    results.mkdir()
    out = runner.train(runner.args_for(cycle="tiny", total_episodes=8, num_envs=8, learning_starts=100,
                                         run_dir=str(root / "run"), progress=False))
    shutil.copy(out["policy"], ckpt / "pasac-lag_seed0.pt")
    shutil.copy(root / "run" / "log.csv", ckpt / "pasac-lag_seed0_log.csv")
    coarse = dp.solve(dp.DPArgs(cycle="whvc", n_soc=41, te_step=25.0))  # fast; the tables only need a reference
    dp_results.save(coarse, dp_results.dp_path("whvc", results))
    shutil.copy(tb.RESULTS / "baselines_whvc.json", results / "baselines_whvc.json")
    return SimpleNamespace(ckpt=ckpt, results=results, dp=coarse)


@pytest.fixture(scope="module")
def report(shipped, tmp_path_factory):
    figures = tmp_path_factory.mktemp("figures")
    config = rp.ReproduceConfig(checkpoints=shipped.ckpt, results=shipped.results, figures=figures,
                                cycles=("whvc",), solve_missing_dp=False)
    return rp.reproduce(config)


# ---------------------------------------------------------------------------------------------------------
# The paper's numbers
# ---------------------------------------------------------------------------------------------------------

def test_paper_tables_are_self_consistent():
    """The typed-in gaps must follow from the typed-in fuels (a transcription check): Gap = Fuel_e / DP - 1."""
    fuel_dp = tb.PAPER_TABLE3["dp"]["fuel_e_kg"]
    for algo in tb.ALGOS:
        for seed, row in tb.PAPER_TABLE3[algo].items():
            assert row["fuel_e_kg"] / fuel_dp - 1.0 == pytest.approx(row["gap"], abs=6e-4), (algo, seed)
    for name, table in tb.PAPER_TABLE4.items():
        assert table["dp"] == dp.PAPER_FUEL_KG[name]
        for algo in tb.ALGOS:
            assert table[algo]["fuel_e_kg"] / table["dp"] - 1.0 == pytest.approx(table[algo]["gap"], abs=6e-4)


def test_sec53_check_finds_the_swapped_averages():
    check = tb.sec53_check()
    assert round(100 * check["table_mean_gap"]["pasac-lag"], 2) == 11.11
    assert round(100 * check["table_mean_gap"]["pasac"], 2) == 9.32
    assert round(100 * check["table_mean_gap_from_fuel"]["pasac-lag"], 2) == 11.11
    assert round(100 * check["table_mean_gap_from_fuel"]["pasac"], 2) == 9.32
    assert check["text_swaps_them"] is True
    unswapped = tb.sec53_check(text_gap={"pasac-lag": 0.1111, "pasac": 0.0932})
    assert unswapped["text_swaps_them"] is False


# ---------------------------------------------------------------------------------------------------------
# Inputs: missing and malformed
# ---------------------------------------------------------------------------------------------------------

def test_missing_checkpoints_are_listed(tmp_path):
    found, missing = tb.find_checkpoints(tmp_path)
    assert found == {} and len(missing) == 6
    (tmp_path / "pasac_seed2.pt").write_bytes(b"x")
    found, missing = tb.find_checkpoints(tmp_path)
    assert list(found) == [("pasac", 2)] and len(missing) == 5
    assert not any(m.endswith("pasac_seed2.pt") for m in missing)


def test_corrupt_checkpoint_is_reported_not_raised(shipped, tmp_path):
    shutil.copy(shipped.ckpt / "pasac-lag_seed0.pt", tmp_path / "pasac-lag_seed0.pt")
    (tmp_path / "pasac_seed1.pt").write_bytes(b"not a checkpoint")
    shutil.copy(shipped.ckpt / "pasac-lag_seed0.pt", tmp_path / "pasac_seed2.pt")  # a Lag policy under PASAC's name
    found, _ = tb.find_checkpoints(tmp_path)
    rows, _, problems = policies.evaluate_checkpoints(found, {"tiny": shipped.dp}, cycle_names=("tiny",),
                                                time_cycles=())
    assert [(r["algo"], r["seed"]) for r in rows] == [("pasac-lag", 0)]
    assert len(problems) == 2
    assert any("pasac_seed1.pt" in p and "not a readable torch checkpoint" in p for p in problems)
    assert any("pasac_seed2.pt" in p and "not what its name says" in p for p in problems)


def test_read_log_names_the_bad_column_and_row(shipped, tmp_path):
    good = shipped.ckpt / "pasac-lag_seed0_log.csv"
    log = tb.read_log(good)
    assert set(log) == set(files.LOG_FIELDS) and len(log["episode"]) == 8
    rows = list(csv.DictReader(good.open()))
    bad = tmp_path / "bad.csv"

    def write(rows):
        with bad.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)

    rows[3]["cost"] = "oops"
    write(rows)
    with pytest.raises(ValueError, match=r"bad.csv: row 5, column 'cost'"):
        tb.read_log(bad)
    rows[3]["cost"], rows[2]["wall_s"] = "1", "nan"  # Table 2 would print "nan"
    write(rows)
    with pytest.raises(ValueError, match=r"bad.csv: row 4, column 'wall_s': 'nan' is not a finite number"):
        tb.read_log(bad)
    (tmp_path / "short.csv").write_text("episode,wall_s\n1,2\n")
    with pytest.raises(ValueError, match="missing columns"):
        tb.read_log(tmp_path / "short.csv")


def test_missing_dp_is_reported_or_solved(tmp_path):
    dps, source = dp_results.references(("tiny",), tmp_path, solve_missing=False)
    assert dps == {} and "missing" in source["tiny"]
    dps, source = dp_results.references(("tiny",), tmp_path, solve_missing=True)
    assert dps["tiny"].fuel_kg > 0 and source["tiny"].startswith("solved now")
    assert not (tmp_path / "dp_tiny.npz").exists()  # solved in memory, never written


# ---------------------------------------------------------------------------------------------------------
# Tables on a real (tiny) policy
# ---------------------------------------------------------------------------------------------------------

def test_report_has_the_tables_and_lists_what_is_missing(report, shipped):
    assert {"checkpoints", "logs", "dp", "table2", "table3", "table4", "means", "sec53_check", "rows",
            "figures", "wall_s"} <= set(report)
    assert len(report["checkpoints"]["found"]) == 1 and len(report["checkpoints"]["missing"]) == 5
    assert len(report["logs"]["missing"]) == 5
    t3 = report["table3"]
    assert [(r["strategy"], r["seed"]) for r in t3] == [("dp", None), ("pasac-lag", 0), ("pasac-lag", "mean"),
                                                        ("ecms", None), ("rule", None)]
    for r in t3:
        assert {"soc_o", "fuel_o_kg", "soc_e", "fuel_e_kg", "gap", "psi", "violations"} <= set(r)
        assert r["soc_e"] == pytest.approx(shipped.dp.soc_final)  # every row corrected to OUR DP's final SOC
        assert r["gap"] == pytest.approx(r["fuel_e_kg"] / shipped.dp.fuel_kg - 1.0, rel=1e-12)
    assert t3[1]["paper"] == tb.PAPER_TABLE3["pasac-lag"][0]
    assert t3[3]["paper"] is None  # baselines are not in the paper
    assert report["table4"] == {}  # no generalization cycle asked for
    text = rp.format_report(report)
    assert "MISSING" in text and "swaps the two averages" in text and "0.7292" in text


def test_table3_row_equals_a_direct_evaluation(report, shipped):
    actor, _ = policies.load_policy(shipped.ckpt / "pasac-lag_seed0.pt")
    direct = ev.evaluate(ev.rl_policy(actor), "whvc", shipped.dp, time_policy=False)
    row = report["table3"][1]
    for key in ("soc_o", "fuel_o_kg", "fuel_e_kg", "gap"):
        assert row[key] == pytest.approx(direct[key], rel=1e-12), key
    assert row["violations"] == direct["violations"] and row["psi"] == direct["psi"]
    mean = report["table3"][2]
    assert mean["fuel_e_kg"] == pytest.approx(row["fuel_e_kg"]) and mean["seeds"] == [0]


def test_baselines_are_recorrected_to_the_current_dp(shipped):
    stored = json.loads((tb.RESULTS / "baselines_whvc.json").read_text())["ecms"]
    shifted = SimpleNamespace(fuel_kg=1.0, soc_final=stored["soc_e"] + 0.01)
    rows, missing = tb.baseline_rows({"whvc": shifted}, tb.RESULTS, ("whvc",))
    ecms = next(r for r in rows if r["algo"] == "ecms")
    assert missing == []
    assert ecms["fuel_e_kg"] == pytest.approx(stored["fuel_e_kg"] + 0.01 * stored["k_eq_kg_per_soc"], rel=1e-9)
    assert ecms["gap"] == pytest.approx(ecms["fuel_e_kg"] - 1.0, rel=1e-12)


def test_table2_times_come_from_the_log_and_the_rollout(report, shipped):
    t2 = {r["strategy"]: r for r in report["table2"]}
    log = tb.read_log(shipped.ckpt / "pasac-lag_seed0_log.csv")
    assert t2["pasac-lag"]["train_h"] == pytest.approx(log["wall_s"][-1] / 3600.0)
    assert 0.0 < t2["pasac-lag"]["exec_ms"] < 50.0
    assert t2["pasac"]["train_h"] is None and t2["pasac"]["exec_ms"] is None  # nothing shipped
    assert t2["dp"]["exec_ms"] == pytest.approx(shipped.dp.solve_s * 1e3)


def test_means_and_json(report):
    m = report["means"]["table3"]["pasac-lag"]
    assert m["gap"] == pytest.approx(report["table3"][1]["gap"]) and m["paper_gap"] == pytest.approx(0.0919)
    parsed = json.loads(rp.to_json(report))  # strict JSON: NaN would not parse back as a number
    assert parsed["sec53_check"]["text_swaps_them"] is True and "trajectories" not in parsed


def test_figures_are_written(report):
    assert set(report["figures"]) == {"fig6", "fig7", "fig8", "fig9"}
    for path in report["figures"].values():
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert report["figure_seed"] == {"pasac-lag": 0}


# ---------------------------------------------------------------------------------------------------------
# Fig. 6 helpers
# ---------------------------------------------------------------------------------------------------------

def test_trailing_mean_against_a_loop():
    x = np.random.default_rng(0).normal(size=37)
    expected = [x[max(0, i - 4):i + 1].mean() for i in range(len(x))]
    np.testing.assert_allclose(fg.trailing_mean(x, 5), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="window"):
        fg.trailing_mean(x, 0)


def test_seed_band_is_mean_and_std_over_seeds():
    ep = np.arange(1, 11, dtype=float)
    logs = {("pasac", 0): {"episode": ep, "return": np.full(10, 1.0)},
            ("pasac", 1): {"episode": ep, "return": np.full(10, 3.0)},
            ("pasac", 2): {"episode": ep[:6], "return": np.full(6, 5.0)}}
    episodes, mean, std, seeds = fg.seed_band(logs, "pasac", "return", window=3)
    assert seeds == [0, 1, 2] and len(episodes) == 6  # cut to the episodes every seed has
    np.testing.assert_allclose(mean, 3.0)
    np.testing.assert_allclose(std, np.std([1.0, 3.0, 5.0]))


def test_cli_json_without_figures(shipped, capsys):
    rp.main(["--json", "--no-figures", "--checkpoints", str(shipped.ckpt.parent), "--results", str(shipped.results),
             "--cycles", "whvc"])
    parsed = json.loads(capsys.readouterr().out)
    assert len(parsed["project"]["checkpoints"]["missing"]) == 5
    assert "figures" not in parsed["project"]
    assert "retrain --preset paper" in parsed["paper"]["note"]  # no paper checkpoints in this folder


def test_table_rows_take_their_flag_from_the_evaluation():
    row = {"algo": "pasac", "seed": 0, "cycle": "whvc", "soc_o": 0.6, "fuel_o_kg": 0.7, "soc_e": 0.59,
           "fuel_e_kg": 0.69, "gap": 0.01, "violations": {"tm": 0, "omega": 0, "soc": 0}, "k_eq_kg_per_soc": 0.45,
           "valid": True, "reason": None}
    assert tb.table3([row], SimpleNamespace(fuel_kg=0.68, soc_final=0.59, solve_s=1.0))[1]["flag"] is None
    bad = {**row, "valid": False, "reason": "k_eq -0.10 <= 0"}
    t3 = tb.table3([bad], SimpleNamespace(fuel_kg=0.68, soc_final=0.59, solve_s=1.0))
    assert t3[1]["flag"] == "k_eq -0.10 <= 0" and t3[2]["flag"] == "includes flagged seed(s) 0"


def test_selected_episode_is_the_end_of_the_shipped_round():
    logs = {("pasac", 1): {"env_steps": np.repeat([100.0, 200.0, 300.0], 8)}}
    rows = [{"algo": "pasac", "seed": 1, "policy_meta": {"round": 2}},
            {"algo": "pasac", "seed": 2, "policy_meta": {"round": 1}}]  # no log: no mark
    assert fg.selected_episodes(logs, rows) == {("pasac", 1): 16}


# ---------------------------------------------------------------------------------------------------------
# The main job's inputs, each checked where it is read, and the CLI's user errors
# ---------------------------------------------------------------------------------------------------------

def test_retrain_retrains_everything_only_with_force_and_missing_only_otherwise(tmp_path):
    import torch

    ckpt, runs = tmp_path / "checkpoints", tmp_path / "runs"
    (ckpt / "project").mkdir(parents=True)
    torch.save({"args": dataclasses.asdict(runner.args_for("project", algo="pasac", seed=1)), "actor": {}},
               ckpt / "project" / "pasac_seed1.pt")  # a shipped checkpoint of the project's settings
    with pytest.raises(ValueError, match=r"overwrite 1 tracked checkpoint.*pasac_seed1.pt.*--force"):
        rp.retrain_plan("project", checkpoints=ckpt, runs=runs)
    every = rp.retrain_plan("project", force=True, checkpoints=ckpt, runs=runs)
    assert sorted(j.name for j in every) == sorted(f"{a}_seed{s}" for a in tb.ALGOS for s in tb.SEEDS)
    assert [j.export.exists() for j in every].count(True) == 1
    missing = rp.retrain_plan("project", missing_only=True, checkpoints=ckpt, runs=runs)
    assert len(missing) == 5 and "pasac_seed1" not in [j.name for j in missing]
    job = rp.retrain_plan("paper", checkpoints=ckpt, runs=runs)[0]
    assert job.command.startswith("python pasac_lag.py train --preset paper --algo pasac-lag --seed 0")
    assert job.export == ckpt / "paper" / "pasac-lag_seed0.pt" and job.args.run_dir == str(runs / "paper" /
                                                                                          "pasac-lag_seed0")
    in_process = importlib.util.find_spec("ray") is None  # without Ray each run trains here and prints its rounds
    assert job.args.total_episodes == 3000 and job.args.threads == 1 and job.args.progress == in_process
    assert rp.retrain_plan("project", checkpoints=ckpt, runs=runs, force=True)[0].args.run_dir == str(
        runs / "pasac-lag_whvc_seed0")
    with pytest.raises(ValueError, match="--parallel"):
        rp.train_all(0)


def test_retrain_missing_trains_through_the_sweep_and_is_resumable(tmp_path, monkeypatch, capsys):
    """--retrain-missing on a folder missing one checkpoint trains exactly that run (sequentially, as without
    Ray; tiny settings patched into the plan), and a second call finds nothing to train."""
    ckpt, plan, config = tmp_path / "checkpoints", rp.sweep.plan, rp.retrain_config
    monkeypatch.setattr(rp, "retrain_config", lambda *a, **k: dataclasses.replace(config(*a, **k), local=True))
    monkeypatch.setattr(rp.sweep, "plan", lambda c, overrides=None: plan(
        dataclasses.replace(c, seeds=(0,), algos=("pasac",)),
        dict(cycle="tiny", total_episodes=8, num_envs=8, learning_starts=100, batch_size=64)))
    status = rp.train_all(track="project", missing_only=True, checkpoints=ckpt, runs=tmp_path / "runs")
    assert status == {"pasac_seed0": "trained"} and (ckpt / "project" / "pasac_seed0.pt").is_file()
    assert rp.train_all(track="project", missing_only=True, checkpoints=ckpt, runs=tmp_path / "runs") == {}
    out = capsys.readouterr().out
    assert "Ray is not installed: training 1 run(s) one after another" in out and "nothing to train" in out


def cli_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        rp.main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    return err


def test_cli_user_errors_exit_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rp, "reproduce", lambda *a, **k: pytest.fail("evaluated before checking the paths"))
    assert "--parallel: must be >= 1" in cli_error(["--retrain", "--parallel", "0"], capsys)
    assert "choose one" in cli_error(["--retrain", "--retrain-missing"], capsys)
    assert "no such folder" in cli_error(["--checkpoints", str(tmp_path / "nope")], capsys)
    (tmp_path / "figs").write_text("a file, not a folder")
    assert "is not a folder" in cli_error(["--figures", str(tmp_path / "figs")], capsys)
    assert "invalid choice" in cli_error(["--preset", "both"], capsys)


def test_corrupt_dp_result_is_named_and_solved_in_memory(tmp_path):
    dp_results.save(dp.solve(dp.DPArgs(cycle="tiny")), tmp_path / "dp_tiny.npz")
    data = (tmp_path / "dp_tiny.npz").read_bytes()
    (tmp_path / "dp_tiny.npz").write_bytes(data[:100])  # truncated
    dps, source = dp_results.references(("tiny",), tmp_path)
    assert dps["tiny"].fuel_kg > 0 and source["tiny"].startswith("solved now") and "dp_tiny.npz" in source["tiny"]
    assert (tmp_path / "dp_tiny.npz").read_bytes() == data[:100]  # never rewritten
    paper = dp_results.references(("tiny",), tmp_path / "none", params=tb.hm.HEVParams(loss_on_regen=False))[0]
    assert paper["tiny"].loss_on_regen is False


def test_log_cut_mid_row_is_named_and_skipped(shipped, tmp_path):
    shutil.copy(shipped.ckpt / "pasac-lag_seed0_log.csv", tmp_path / "pasac-lag_seed0_log.csv")
    text = (shipped.ckpt / "pasac-lag_seed0_log.csv").read_text()
    (tmp_path / "pasac_seed0_log.csv").write_text(text[: text.rindex(",")])  # the last row cut mid-row
    logs, missing = tb.find_logs(tmp_path, seeds=(0,))
    assert list(logs) == [("pasac-lag", 0)]
    assert any("pasac_seed0_log.csv: row 9" in m and "cut short" in m and "skipped" in m for m in missing)


def test_invalid_baselines_file_is_named_and_skipped(tmp_path):
    (tmp_path / "baselines_whvc.json").write_text('{"ecms": {"fit_soc0": [0.6]')  # cut short
    stored = json.loads((tb.RESULTS / "baselines_hd_udds.json").read_text())
    del stored["rule"]["fit_dsoc"]
    (tmp_path / "baselines_hd_udds.json").write_text(json.dumps(stored))
    ref = SimpleNamespace(fuel_kg=1.0, soc_final=0.6)
    rows, missing = tb.baseline_rows({"whvc": ref, "hd_udds": ref}, tmp_path, ("whvc", "hd_udds"))
    assert [(r["cycle"], r["algo"]) for r in rows] == [("hd_udds", "ecms")]
    assert any("baselines_whvc.json: not valid JSON" in m for m in missing)
    assert any("baselines_hd_udds.json: invalid 'rule' entry" in m and "fit_dsoc" in m for m in missing)
    (tmp_path / "baselines_whvc.json").write_text((tb.RESULTS / "baselines_hhddt.json").read_text())  # HHDDT's runs
    rows, missing = tb.baseline_rows({"whvc": ref}, tmp_path, ("whvc",))
    assert rows == [] and any("baselines_whvc.json: records cycle 'hhddt', not 'whvc'" in m for m in missing)


def test_checkpoint_of_another_track_is_skipped(shipped):
    found, _ = tb.find_checkpoints(shipped.ckpt, seeds=(0,))
    rows, _, problems = policies.evaluate_checkpoints(found, {"tiny": shipped.dp}, ("tiny",), time_cycles=(),
                                                track="paper")
    assert rows == [] and "belongs to the project track" in problems[0]


def test_paper_track_evaluates_each_checkpoint_on_its_physics(shipped, tmp_path):
    import torch

    ckpt, results = tmp_path / "checkpoints" / "paper", tmp_path / "results" / "paper"
    ckpt.mkdir(parents=True)
    results.mkdir(parents=True)
    state = torch.load(shipped.ckpt / "pasac-lag_seed0.pt", weights_only=True)
    state["args"].update(loss_on_regen=False, preset="paper")
    state.setdefault("meta", {})["track"] = "paper"
    torch.save(state, ckpt / "pasac-lag_seed0.pt")
    paper_physics = tb.hm.HEVParams(loss_on_regen=False)
    dp_results.save(dp.solve(dp.DPArgs(cycle="whvc", n_soc=41, te_step=25.0), paper_physics), results / "dp_whvc.npz")
    shutil.copy(shipped.ckpt / "pasac-lag_seed0.pt", ckpt / "pasac_seed0.pt")  # refused: holds another algorithm
    shutil.copy(shipped.ckpt / "pasac-lag_seed0_log.csv", ckpt / "pasac_seed0_log.csv")  # its own log beside it
    report = rp.reproduce(rp.ReproduceConfig(checkpoints=ckpt, results=results, figures=None, cycles=("whvc",),
                                             baselines=False, track="paper"))
    assert "holds algo='pasac-lag'" in report["checkpoints"]["problems"][0]
    assert [r["algo"] for r in report["rows"]] == ["pasac-lag"]
    assert report["logs"]["found"] == [] and "its checkpoint was refused" in report["logs"]["missing"][-1]
    assert report["table2"][2]["train_h"] is None  # the refused run's log feeds neither Table 2 nor Fig. 6
    direct = ev.evaluate(ev.rl_policy(policies.load_policy(ckpt / "pasac-lag_seed0.pt")[0]), "whvc",
                         dp_results.load(results / "dp_whvc.npz"), params=paper_physics, time_policy=False)
    assert report["rows"][0]["fuel_o_kg"] == pytest.approx(direct["fuel_o_kg"], rel=1e-12)
    text = rp.format_report(report)
    assert text.startswith("Paper track") and "Table 3 (paper track)" in text and "Table 2 (paper track)" in text
    # the project track's DP file is on the other physics: the paper track never uses it
    dps, source = dp_results.references(("whvc",), shipped.results, params=paper_physics, solve_missing=False)
    assert dps == {} and "loss_on_regen=True" in source["whvc"]


def test_a_figure_the_tables_would_change_is_kept_without_force(shipped, tmp_path):
    """A tracked figure drawn from other checkpoints is never replaced silently: without ``force`` the file stays
    and is listed as skipped; with it, it is replaced; an equal one is left as it is."""
    config = rp.ReproduceConfig(checkpoints=shipped.ckpt, results=shipped.results, figures=tmp_path,
                                cycles=("whvc",), solve_missing_dp=False)
    first = rp.reproduce(config)
    path = tmp_path / "fig7_soc_whvc.png"
    drawn = path.read_bytes()
    assert rp.reproduce(config)["figures_skipped"] == first["figures_skipped"] and path.read_bytes() == drawn
    path.write_bytes(b"another track's figure")
    kept = rp.reproduce(config)
    assert path.read_bytes() == b"another track's figure"
    assert any("fig7_soc_whvc: " in s and "would change; kept" in s for s in kept["figures_skipped"])
    rp.reproduce(dataclasses.replace(config, force=True))
    assert path.read_bytes() == drawn
