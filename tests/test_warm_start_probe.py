"""benchmarks/warm_start_probe.py: a probe holds what it names and scales the actor's step, nothing else."""
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import pasac_lag as pl  # noqa: E402
import warm_start_probe as wp  # noqa: E402
from test_pasac_lag import filled_buffer, tiny_args  # noqa: E402


def _steps(tmp_path, **probe):
    torch.manual_seed(0)  # the networks' initial weights
    agent, gen = pl.Agent(tiny_args(tmp_path)), torch.Generator().manual_seed(0)
    batch = (*filled_buffer().sample(64, gen), *(torch.randn(64, 7, generator=gen) for _ in range(2)))
    state = {**agent.state, "lam": torch.tensor(1.0)}  # off the projection's bound: one step moves it either way
    return state, agent.step(state, *batch)[0], wp.probed_step(agent.step, **probe)(state, *batch)[0]


def test_held_entries_and_their_moments_stay_and_the_rest_steps_as_printed(tmp_path):
    old, printed, probed = _steps(tmp_path, hold=("actor", "lam"))
    for k, v in old["actor"].items():
        assert torch.equal(probed["actor"][k], v) and torch.equal(probed["m"]["actor"][k], old["m"]["actor"][k])
        assert not torch.equal(printed["actor"][k], v)
    assert torch.equal(probed["lam"], old["lam"]) and not torch.equal(printed["lam"], old["lam"])
    for k in printed["critics"]:
        assert torch.equal(probed["critics"][k], printed["critics"][k])
    assert torch.equal(probed["log_alpha"]["log_alpha"], printed["log_alpha"]["log_alpha"])


def test_a_scaled_actor_step_moves_the_actor_that_fraction_of_the_way(tmp_path):
    old, printed, probed = _steps(tmp_path, actor_step=0.1)
    for k, v in old["actor"].items():
        torch.testing.assert_close(probed["actor"][k] - v, 0.1 * (printed["actor"][k] - v))
    assert all(torch.equal(probed["critics"][k], printed["critics"][k]) for k in printed["critics"])
