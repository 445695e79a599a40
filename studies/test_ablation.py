"""studies/ablation.py's table: means over seeds and cycles, violations summed, nothing dropped."""
from pathlib import Path

import pytest

import hev_env as he
from pasac_lag_hev import report
from studies import ablation


def _run(variant, seed, gap, tm=0, valid=True, wall=100.0, val=None):
    rows = [{"cycle": c, "gap": gap + 0.01 * i, "psi": tm, "violations": {"tm": tm, "omega": 0, "soc": 0},
             "valid": valid, "shield": s, "infeasible": int(s), "exec_ms_per_step": 0.1 if c == "whvc" else None}
            for s in (False, True) for i, c in enumerate(ablation.CYCLES)]
    return {"variant": variant, "seed": seed, "wall_s": wall, "rows": rows, "env_steps": 921600, "updates": 115200,
            "validation": val}


def test_summary_means_and_sums():
    results = [_run("pasac-lag", 0, 0.02, tm=1, val={"score": 3.0, "cost": 1.0}),
               _run("pasac-lag", 1, 0.04, tm=2, wall=300.0, val={"score": 5.0, "cost": 2.0})]
    rows = {(r["variant"], r["shield"]): r for r in ablation.summary(results)}
    r = rows[("pasac-lag", False)]
    assert r["seeds"] == [0, 1]
    assert abs(r["whvc_gap"] - 0.03) < 1e-12  # mean of the seeds' WHVC gaps (whvc is the first cycle)
    assert abs(r["table4_gap"] - (0.03 + 0.025)) < 1e-12  # the four Table 4 cycles: offsets 0.01..0.04
    assert abs(r["extra_gap"] - (0.03 + 0.055)) < 1e-12  # whvc_full and hhddt_transient: offsets 0.05, 0.06
    assert r["psi"] == {"tm": 3 * len(ablation.CYCLES), "omega": 0, "soc": 0}
    assert r["psi_per_seed"] == 1.5 * len(ablation.CYCLES)
    assert r["train_s"] == 200.0 and r["infeasible"] == 0
    assert (r["val_score"], r["val_cost"], r["env_steps"]) == (4.0, 1.5, 921600)  # means over the seeds
    assert rows[("pasac-lag", True)]["infeasible"] == 2 * len(ablation.CYCLES)
    assert ("sac", False) not in rows  # a variant without runs gets no row


def test_table_marks_invalid_corrections():
    table = report.ablation_table(ablation.summary([_run("sac", 0, 0.1, valid=False)]))
    assert "| sac | no | 1 | 0.92 M / 0.12 M |  | 10.00% |" in table and table.splitlines()[2].endswith(" * |")


def test_table_refuses_an_evaluation_of_another_policy_file(tmp_path, monkeypatch):
    monkeypatch.setattr(ablation, "RUNS", tmp_path)
    monkeypatch.setattr(ablation, "SHIPPED", tmp_path / "ckpt")
    (tmp_path / "eval").mkdir()
    (tmp_path / "ckpt").mkdir()
    ablation.policy_file("pasac-lag", 0).write_bytes(b"weights")
    run = {**_run("pasac-lag", 0, 0.02), "policy_digest": ablation.policy_digest("pasac-lag", 0)}
    (tmp_path / "eval" / "pasac-lag_seed0.json").write_text(ablation.json.dumps(run))
    assert [r["seed"] for r in ablation.gather()] == [0]
    ablation.policy_file("pasac-lag", 0).write_bytes(b"retrained")
    with pytest.raises(ablation.files.CheckpointError, match="pasac-lag_seed0.json: scored another"):
        ablation.gather()
    ablation.policy_file("pasac-lag", 0).unlink()
    with pytest.raises(ablation.files.CheckpointError, match="pasac-lag_seed0.pt, which is missing"):
        ablation.gather()
    ablation.policy_file("pasac-lag", 0).write_bytes(b"weights")
    del run["policy_digest"]  # an evaluation that does not say what it scored
    (tmp_path / "eval" / "pasac-lag_seed0.json").write_text(ablation.json.dumps(run))
    with pytest.raises(ablation.files.CheckpointError, match="scored another"):
        ablation.gather()


def test_evaluate_takes_the_shipped_tables_runs_whose_policy_is_unchanged(tmp_path, monkeypatch):
    monkeypatch.setattr(ablation, "RUNS", tmp_path)
    monkeypatch.setattr(ablation, "SHIPPED", tmp_path / "ckpt")
    (tmp_path / "ckpt").mkdir()
    for seed in (0, 1):
        ablation.policy_file("pasac-lag", seed).write_bytes(b"weights")
    shipped = [{**_run("pasac-lag", 0, 0.02), "policy_digest": ablation.policy_digest("pasac-lag", 0)},
               {**_run("pasac-lag", 1, 0.02), "policy_digest": ablation.files.digest(b"older weights")},
               {**_run("ecms", None, 0.001), "policy_digest": None}]
    table = tmp_path / "ablation.json"
    table.write_text(ablation.json.dumps({"summary": [], "runs": shipped}))
    scored = []
    monkeypatch.setattr(ablation.dp_results, "references", lambda cycles: ({c: None for c in cycles}, {}))
    monkeypatch.setattr(ablation, "load", lambda variant, seed: (None, {}))
    monkeypatch.setattr(ablation.ev, "validate", lambda *a, **k: {"score": 1.0, "cost": 0.0})
    monkeypatch.setattr(ablation.road_test, "seven_cycles",
                        lambda policy, dps, variant, seed: scored.append((variant, seed)) or [])
    ablation.evaluate_all(table)
    # the baselines (nothing to check their rows against) and the changed policy; the unchanged one taken verbatim
    assert scored == [("ecms", None), ("rule", None), ("pasac-lag", 1)]
    assert ablation.json.loads((tmp_path / "eval" / "pasac-lag_seed0.json").read_text()) == shipped[0]


def test_rl_ecms_trains_selects_on_validation_and_drives_through_ecms(tmp_path, monkeypatch):
    """A short run of the rl-ecms variant: its files, what its meta records, and a best round whose logged validation
    score is what the exported policy scores again, driven through ECMS."""
    pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 not installed "
                        "(optional: pip install -r requirements-sb3.txt)")
    from stable_baselines3 import SAC

    out = tmp_path / "ckpt" / "rl-ecms_seed0.zip"
    ablation.train_sac(0, tmp_path / "run", out, "rl-ecms", cycle="tiny", num_envs=8, total_episodes=16, mix=(),
                       validation=("tiny", "micro0"))
    meta = ablation.json.loads(out.with_suffix(".json").read_text())
    assert meta["variant"] == "rl-ecms" and meta["settings"]["validation"] == ["tiny", "micro0"]
    assert meta["settings"]["updates_per_transition"] == ablation.RL_ECMS["updates_per_transition"]
    assert meta["settings"]["target_entropy"] == -1.0 and meta["ecms"]["s_range"] == [0.0, 4.0]
    model = SAC.load(out, device="cpu")
    assert model.action_space.shape == (1,)  # the equivalence factor
    policy = ablation.policy_of(ablation.sb3_actor(model), "rl-ecms")
    assert isinstance(policy, ablation.baselines.LearnedECMS)
    log = (out.parent / "rl-ecms_seed0_log.csv").read_text().splitlines()
    scores = [float(r.split(",")[-1]) for r in log[1:]]
    assert len(scores) == 2 and meta["best_val_score"] == pytest.approx(min(scores), abs=1e-6)
    assert meta["updates"] == meta["env_steps"] // 8 > 0  # 1/8: one gradient step per step of the 8 envs
    val = ablation.ev.validate(policy, ("tiny", "micro0"), ablation.hm.HEVParams())
    assert val["score"] == pytest.approx(min(scores), abs=1e-6)
    monkeypatch.setattr(ablation, "SHIPPED", out.parent)
    assert ablation.load("rl-ecms", 0)[1] == meta and ablation.load("rl-ecms", 0)[0].ecms.params.s_residual is None
    meta_file = out.with_suffix(".json")  # the loader drives ECMS at the settings the meta records
    ablation.files.write_json(meta_file, {**meta, "ecms": {**meta["ecms"], "s_residual": 0.3}})
    assert ablation.load("rl-ecms", 0)[0].ecms.params.s_residual == 0.3
    out.write_bytes(out.read_bytes() + b" ")  # a policy file the meta does not describe
    with pytest.raises(ablation.files.CheckpointError, match="rl-ecms_seed0.json: describes rl-ecms seed 0 digest"):
        ablation.load("rl-ecms", 0)


def test_an_sb3_run_refuses_a_fractional_schedule_and_an_existing_policy(tmp_path):
    pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 not installed "
                        "(optional: pip install -r requirements-sb3.txt)")
    out = tmp_path / "rl-ecms_seed0.zip"
    with pytest.raises(ValueError, match="updates_per_transition x num_envs must be a whole number >= 1 for SB3, "
                                         "got 0.125 x 4"):
        ablation.train_sac(0, tmp_path / "run", out, "rl-ecms", num_envs=4)
    out.write_bytes(b"a finished policy")
    with pytest.raises(FileExistsError, match="rl-ecms_seed0.zip exists; not overwritten"):
        ablation.train_sac(0, tmp_path / "run", out, "rl-ecms")
    assert out.read_bytes() == b"a finished policy" and not (tmp_path / "run").exists()
    out.unlink()
    with ablation.runner.claimed(tmp_path / "locks" / "run"), pytest.raises(
            ablation.files.CheckpointError, match="another process is training in this folder"):
        ablation.train_sac(0, tmp_path / "run", out, "rl-ecms", cycle="tiny", mix=(), validation=())  # a second
    assert not (tmp_path / "run").exists()


def test_the_sb3_envs_train_on_the_project_reward_and_the_rl_ecms_one_on_the_mix():
    """``sb3_env``: sac's is ``HEVTruck-v0`` with the SOC price as it always was; rl-ecms' drives the mix, acts on
    the factor through ECMS and is rewarded with the same SOC price."""
    import gymnasium as gym
    import numpy as np

    hg = ablation.hg
    sac = ablation.runner.args_for("project", **ablation.SB3["sac"])
    env, ref = ablation.sb3_env(sac, "sac"), hg.ScaleObservation(gym.make("HEVTruck-v0", reward="soc_price"))
    rng = np.random.default_rng(0)
    for x in (env, ref):
        x.reset(seed=5)
    for _ in range(50):
        action = rng.uniform(-1, 1, 7).astype(np.float32)
        (o1, r1, *_), (o2, r2, *_) = env.step(action), ref.step(action)
        assert np.array_equal(o1, o2) and r1 == r2
    rl = ablation.runner.args_for("project", **ablation.SB3["rl-ecms"])
    env = ablation.sb3_env(rl, "rl-ecms")
    assert env.action_space.shape == (1,) and env.unwrapped.config.mix == ablation.MIX
    traces = {env.reset(seed=k)[1]["trace"] for k in range(40)}
    assert len(traces) > 5  # episodes drive WHVC and the mix's cycles
    _, reward, *_, info = env.step(np.array([0.5], dtype=np.float32))
    price = he.soc_price_reward(ablation.hm.HEVParams(), -info["fuel_rate"] * rl.reward_scale,
                                         info["soc_prev"], info["soc"], 1.0, rl.reward_scale, rl.soc_value,
                                         rl.soc_slope)
    assert reward == pytest.approx(price) and reward != pytest.approx(-info["fuel_rate"] * rl.reward_scale)
    residual = ablation.sb3_env(rl, "rl-ecms+residual")  # its factor corrects the A-ECMS feedback
    factor = next(w for w in (residual.env, residual.env.env) if isinstance(w, ablation.baselines.FactorAction))
    assert factor.ecms.params.s_residual == 0.95 and ablation.policy_of(None, "rl-ecms+residual").ecms.params == \
        factor.ecms.params and ablation.policy_of(None, "rl-ecms").ecms.params.s_residual is None


def test_table_json_is_never_replaced_without_force(tmp_path, monkeypatch, capsys):
    runs = [_run("ecms", None, 0.001)]
    monkeypatch.setattr(ablation, "gather", lambda: runs)
    out = tmp_path / "ablation.json"
    out.write_text("an earlier table")
    with pytest.raises(SystemExit) as stop:
        ablation.main(["table", "--json", str(out)])
    assert stop.value.code == 2 and "pass --force to replace it" in capsys.readouterr().err
    assert out.read_text() == "an earlier table"
    ablation.main(["table", "--json", str(out), "--force"])
    assert ablation.json.loads(out.read_text())["runs"] == runs
