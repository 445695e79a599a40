"""sweep.py: a local Ray of two workers on the tiny cycle (skipped without Ray), and the resumability of the
sequential path: finished runs skipped, interrupted ones resumed exactly, nothing overwritten unasked."""
import dataclasses
import json
import shutil

import pytest
import torch

from pasac_lag_hev import files
from pasac_lag_hev import runner
from pasac_lag_hev import sweep
from pasac_lag_hev import report as tb
from test_ensemble import looped

TINY = dict(cycle="tiny", total_episodes=16, num_envs=8, learning_starts=200, batch_size=64, checkpoint_every=1,
            updates_per_transition=0.125, mix=(), validation=())


def config(tmp_path, **kw):
    return sweep.SweepConfig(**{"seeds": (0, 1), "checkpoints": tmp_path / "ckpt", "runs": tmp_path / "runs",
                                "cycles": ("whvc",), "local": True, **kw})


def actor(path):
    return torch.load(path, weights_only=True)["actor"]


def same_weights(a, b) -> bool:
    a, b = actor(a), actor(b)
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_ray_sweep_of_two_workers_on_the_tiny_cycle(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed: pip install -r requirements-ray.txt")
    try:
        report = sweep.sweep(config(tmp_path, local=False, num_cpus=2, ensemble=2), TINY, say=lambda line: None)
        assert ray.cluster_resources()["CPU"] == 2
    finally:
        ray.shutdown()
    assert report["runs"] == {f"{a}_seed{s}": "trained" for s in (0, 1) for a in tb.ALGOS}
    assert [(r["strategy"], r["seed"]) for r in report["table3"]][:4] == [("dp", None), ("pasac-lag", 0),
                                                                         ("pasac-lag", 1), ("pasac-lag", "mean")]
    assert {(r["algo"], r["seed"], r["cycle"]) for r in report["rows"]} == {(a, s, "whvc") for a in tb.ALGOS
                                                                          for s in (0, 1)}
    assert report["means"]["table3"]["pasac"]["n_seeds"] == 2 and report["problems"] == []
    # a Ray task trains exactly what the same task trains here, in this process: the two PASAC seeds as one
    # vmapped ensemble (equal to runs trained alone to float rounding only, tests/test_ensemble.py)
    jobs = [j for j in sweep.plan(config(tmp_path / "here"), TINY)[0] if j.args.algo == "pasac"]
    for job, result in zip(jobs, sweep.train_run(*jobs)):
        sweep.write_export(job, result, force=False)
        assert same_weights(job.export, tmp_path / "ckpt" / "project" / f"{job.name}.pt"), job.name
    text = sweep.format_report(report)
    assert "4 runs (4 trained)" in text and "over 2 seed(s): Gap 95 % CI" in text


def test_finished_runs_are_skipped_and_exports_carry_log_and_command(tmp_path):
    cfg = config(tmp_path, evaluate=False, algos=("pasac",))
    first = sweep.sweep(cfg, TINY, say=lambda line: None)
    assert first["runs"] == {"pasac_seed0": "trained", "pasac_seed1": "trained"}
    export = tmp_path / "ckpt" / "project" / "pasac_seed1.pt"
    meta = files.load_checkpoint(export)["meta"]
    assert meta["command"].startswith("python pasac_lag.py train --preset project --algo pasac --seed 1 --run-dir")
    assert "--total-episodes 16" in meta["command"]
    assert len(tb.read_log(tb.log_path("pasac", 1, tmp_path / "ckpt" / "project"))["episode"]) == 16
    assert meta["log_digest"] == files.digest(tb.log_path("pasac", 1, tmp_path / "ckpt" / "project").read_bytes())  # its own log
    before = export.read_bytes()
    again = sweep.sweep(cfg, TINY, say=lambda line: None)
    assert set(again["runs"].values()) == {"skipped: export exists"} and export.read_bytes() == before
    # an export saved before `device` was a setting is still this sweep's (where a run trains is free)
    ckpt = torch.load(export, weights_only=True)
    del ckpt["args"]["device"]
    torch.save(ckpt, export)
    assert sweep.plan(cfg, TINY)[0] == []
    # one saved before `shield` existed trained without it: this sweep's, and not a shielded sweep's
    del ckpt["args"]["shield"]
    torch.save(ckpt, export)
    assert sweep.plan(cfg, TINY)[0] == []
    with pytest.raises(ValueError, match=r"pasac_seed1.pt exists, trained with other settings \(shield False != "):
        sweep.plan(config(tmp_path, evaluate=False, algos=("pasac",), seeds=(1,)), {**TINY, "shield": True})
    # an export lost, its run folder kept: exported again from the folder, no training
    export.unlink()
    third = sweep.sweep(cfg, TINY, say=lambda line: None)
    assert third["runs"]["pasac_seed1"] == "exported from its run folder" and same_weights(
        export, tmp_path / "runs" / "pasac_tiny_seed1" / "policy_best.pt")
    # the same exports asked for with other settings: refused before any training, not mixed in
    with pytest.raises(ValueError, match=r"pasac_seed0.pt exists, trained with other settings \(gamma 0.5 != 0.9\)"):
        sweep.plan(cfg, {**TINY, "gamma": 0.9})


def test_an_interrupted_run_is_resumed_exactly(tmp_path):
    cfg = config(tmp_path, evaluate=False, algos=("pasac-lag",), seeds=(0,))
    (job,), _ = sweep.plan(cfg, TINY)
    runner.train(job.args, max_rounds=1)  # interrupted after its first round, state.pt written
    assert sweep.sweep(cfg, TINY, say=lambda line: None)["runs"] == {"pasac-lag_seed0": "resumed"}
    whole = config(tmp_path / "whole", evaluate=False, algos=("pasac-lag",), seeds=(0,))
    sweep.sweep(whole, TINY, say=lambda line: None)
    assert same_weights(job.export, tmp_path / "whole" / "ckpt" / "project" / "pasac-lag_seed0.pt")


def test_runs_trained_as_ensembles_in_a_task_equal_runs_trained_alone(tmp_path, monkeypatch):
    looped(monkeypatch)  # the runs' steps in turn, so that each equals its run alone bit for bit on any CPU
    alone = config(tmp_path / "alone", evaluate=False, algos=("pasac-lag",), seeds=(0, 1, 2))
    sweep.sweep(alone, TINY, say=lambda line: None)
    cfg = config(tmp_path, evaluate=False, algos=("pasac-lag",), seeds=(0, 1, 2), ensemble=3)
    todo, _ = sweep.plan(cfg, TINY)
    runner.train_many([j.args for j in todo[:2]], max_rounds=1)  # seeds 0 and 1 interrupted after a round
    # one task: seeds 0 and 1 resumed as one ensemble, seed 2 trained anew
    report = sweep.sweep(cfg, TINY, say=lambda line: None)
    assert report["runs"] == {"pasac-lag_seed0": "resumed", "pasac-lag_seed1": "resumed", "pasac-lag_seed2": "trained"}
    for job in todo:
        assert same_weights(job.export, tmp_path / "alone" / "ckpt" / "project" / job.export.name), job.name
        ours, theirs = tb.read_log(job.log), tb.read_log(tmp_path / "alone" / "ckpt" / "project" / job.log.name)
        assert all((ours[k] == theirs[k]).all() for k in ours if k != "wall_s"), job.name


def test_a_run_killed_before_its_first_checkpoint_is_set_aside_not_deleted(tmp_path):
    cfg = config(tmp_path, evaluate=False, algos=("pasac",), seeds=(0,))
    (job,), _ = sweep.plan(cfg, TINY)
    run_dir = tmp_path / "runs" / "pasac_tiny_seed0"
    run_dir.mkdir(parents=True)
    (run_dir / "manifest.json").write_text(json.dumps({"args": dataclasses.asdict(job.args), "changes": []}))
    (run_dir / "log.csv").write_text("partial")
    assert sweep.sweep(cfg, TINY, say=lambda line: None)["runs"] == {"pasac_seed0": "trained"}
    assert (tmp_path / "runs" / "pasac_tiny_seed0.unfinished-1" / "log.csv").read_text() == "partial"
    assert job.export.is_file()


def test_force_and_a_failed_run_that_does_not_stop_the_others(tmp_path):
    cfg = config(tmp_path, evaluate=False, algos=("pasac",))
    sweep.sweep(cfg, TINY, say=lambda line: None)
    shutil.rmtree(tmp_path / "runs" / "pasac_tiny_seed1")
    kept = (tmp_path / "ckpt" / "project" / "pasac_seed0.pt").read_bytes()
    # seed 0's folder holds a finished 16-episode run: 24 episodes resume it, which pasac_lag refuses (a changed
    # setting); seed 1, its folder gone, trains anew and --force overwrites its export
    report = sweep.sweep(dataclasses.replace(cfg, force=True), {**TINY, "total_episodes": 24},
                         say=lambda line: None)
    assert report["runs"]["pasac_seed0"].startswith("failed: CheckpointError") and "total_episodes" in \
        report["runs"]["pasac_seed0"]
    assert (tmp_path / "ckpt" / "project" / "pasac_seed0.pt").read_bytes() == kept
    assert report["runs"]["pasac_seed1"] == "trained"
    assert len(tb.read_log(tb.log_path("pasac", 1, tmp_path / "ckpt" / "project"))["episode"]) == 24


def test_without_ray_the_cli_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sweep.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--checkpoints", str(tmp_path)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and "pip install -r requirements-ray.txt" in err


def test_bad_settings_are_refused_before_training(tmp_path, capsys):
    with pytest.raises(ValueError, match="--algos"):
        sweep.plan(config(tmp_path, algos=("sac",)))
    with pytest.raises(ValueError, match="total_episodes"):
        sweep.plan(config(tmp_path), {"total_episodes": 0})
    with pytest.raises(ValueError, match="set per run"):
        sweep.plan(config(tmp_path), {"seed": 3})
    for flags, named in ((["--cycles", "tiny"], "--cycles"), (["--ensemble", "0"], "--ensemble")):
        with pytest.raises(SystemExit) as exc:
            sweep.main(["--local", *flags, "--checkpoints", str(tmp_path)])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and len(err.strip().splitlines()) == 1 and named in err
    assert not (tmp_path / "runs").exists()


def test_the_progress_line_reads_each_running_runs_log(tmp_path):
    jobs, _ = sweep.plan(config(tmp_path, algos=("pasac",)), TINY)  # 2 rounds of 8 episodes a run
    log = tmp_path / "runs" / "pasac_tiny_seed1" / "log.csv"
    log.parent.mkdir(parents=True)
    row = dict.fromkeys(files.LOG_FIELDS, 0) | {"wall_s": 90.0}
    log.write_text(",".join(files.LOG_FIELDS) + "\n" + "\n".join(",".join(map(str, row.values())) for _ in range(8)))
    line = sweep.progress_line(jobs, {"pasac_seed0": "trained"})
    assert line == "sweep: 1 of 2 runs done; rounds: pasac_seed1 1/2; about 2 min left"  # 90 s a round, 1 to go
    assert sweep.progress_line(jobs, {}).startswith("sweep: 0 of 2 runs done; rounds: pasac_seed0 0/2, pasac_seed1")
    assert all(job.args.progress for job in jobs)  # --local: each run prints its own rounds
