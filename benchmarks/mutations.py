"""Mutation check of the tests that pin Algorithm 1: each mutation changes one line, and some test must fail.

Every mutation is applied to a fresh copy of the tracked tree in a temporary folder (the checkout is never
touched), then the named test files run there; a mutation the tests do not notice is reported as SURVIVED.

    python benchmarks/mutations.py            # the table; exit 1 if any mutation survived
    python benchmarks/mutations.py --json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = "tests/test_pasac_lag.py"

#: (what the mutation does, file, the exact source text, its replacement, the tests that must catch it); a tuple
#: of texts and one of replacements make one mutation of several edits
MUTATIONS = [
    ("l.11: entropy term added to the cost target", "pasac_lag.py",
     "targets.append(cost + cfg.gamma * qc_next[0])",
     "targets.append(cost + cfg.gamma * (qc_next[0] - alpha * logp_next))", TESTS),
    ("Eq. 15: max instead of min over the twin targets", "pasac_lag.py",
     "y = rew + cfg.gamma * (torch.min(q1_next, q2_next)", "y = rew + cfg.gamma * (torch.max(q1_next, q2_next)",
     TESTS),
    ("l.9: no entropy term in the Q target", "pasac_lag.py",
     "(torch.min(q1_next, q2_next) - alpha * logp_next)", "(torch.min(q1_next, q2_next))", TESTS),
    ("l.9/l.11: no target networks (targets = online critics)", "pasac_lag.py",
     "net.q(obs_next, act_next, target=True)",
     "net.q(obs_next, act_next, detach=True)", TESTS),
    ("l.11: no gamma in the cost target", "pasac_lag.py",
     "cost + cfg.gamma * qc_next[0]", "cost + qc_next[0]", TESTS),
    ("temperature loss with its sign flipped", "pasac_lag.py",
     "_descend(net.alpha_opt, -(net.log_alpha", "_descend(net.alpha_opt, (net.log_alpha", TESTS),
    ("l.14: multiplier step ignores Q_phi", "pasac_lag.py",
     "(cfg.cost_limit - qc_mean)", "(cfg.cost_limit - 0 * qc_mean)", TESTS),
    ("l.14: buffer actions and policy actions swapped", "pasac_lag.py",
     "qc = qc_pi if cfg.lam_on_policy else", "qc = qc_pi if not cfg.lam_on_policy else", TESTS),
    ("l.14: Q_phi of the buffer's actions before the l.11 step", "pasac_lag.py",
     ("critic_loss = ((net.q(obs, act) - ", "else net.q(obs, act, detach=True)[..., 2, :]"),
     ("critic_loss = (((q_pre := net.q(obs, act)) - ", "else q_pre.detach()[..., 2, :]"), TESTS),
    ("Eq. 26: multiplier not projected onto lam >= 0", "pasac_lag.py", "min=0.0)", "min=-1e9)", TESTS),
    ("Eq. 23: actor objective without the cost term", "pasac_lag.py",
     "objective = objective - net.lam[..., None] * (qc[0] - net.args.cost_limit)", "objective = objective", TESTS),
    ("Eq. 25: actor step not rescaled by 1/(1+lam)", "pasac_lag.py",
     "return -objective.mean(-1) / (1.0 + net.lam), logp", "return -objective.mean(-1), logp", TESTS),
    ("l.13: soft update with 1 - tau", "pasac_lag.py",
     "torch._foreach_lerp_(net._target, net._online, cfg.tau)",
     "torch._foreach_lerp_(net._target, net._online, 1.0 - cfg.tau)", TESTS),
    ("Eq. 17: log-probability without the tanh correction", "pasac_lag.py",
     "return (log_normal - log_det).sum(-1)", "return log_normal.sum(-1)", TESTS),
    ("l.6: the reset observation stored as s_{t+1} at the time limit", "pasac_lag.py",
     'obs_next=np.stack(info["final_obs"]) if trunc[0] else obs_next', "obs_next=obs_next", TESTS),
    ("SOC price charged with the wrong sign", "hev_model.py",
     "return reward - drawn / dt * reward_scale", "return reward + drawn / dt * reward_scale", TESTS),
    ("paper preset trains on the SOC price", "pasac_lag.py",
     '"soc_value": 0.0,  # Eq. (36)', '"soc_value": 0.45,  # Eq. (36)', TESTS),
    ("shielded training ignores the shield", "pasac_lag.py",
     "    if run.shield is None:\n        return act", "    if True:\n        return act", TESTS),
    ("selection scored on the nominal run instead of validation episodes", "pasac_lag.py",
     'drawn["soc"], params, time_policy=False, start=drawn["start"])',
     "np.full(n, 0.6), params, time_policy=False, start=np.zeros(n, int))", TESTS),
    ("Sec. 5.3: SOC fit on 6 instead of 7 points", "evaluation.py",
     "keep = (np.arange(len(dsoc)) != nominal) | fit_nominal",
     "keep = ((np.arange(len(dsoc)) != nominal) | fit_nominal) & (np.arange(len(dsoc)) > 0)", "tests/test_evaluation.py"),
]


def run_one(src: str, old: str, new: str, tests: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        for rel in files.split():
            if rel.endswith(".py") or rel.startswith(("data/", "results/", "checkpoints/")) or rel == "pytest.ini":
                (Path(tmp) / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / rel, Path(tmp) / rel)
        path = Path(tmp) / src
        text = path.read_text()
        for o, n in zip(*((old, new) if isinstance(old, tuple) else ((old,), (new,)))):  # one or several edits
            if text.count(o) != 1:
                return f"NOT APPLIED ({o!r} found {text.count(o)} times)"
            text = text.replace(o, n)
        path.write_text(text)
        out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", tests],
                             cwd=tmp, capture_output=True, text=True, env={**os.environ, "HEV_QUICK": "1"})
        failed = [line.split("::")[-1].split(" ")[0] for line in out.stdout.splitlines() if line.startswith("FAILED")]
        return f"caught by {failed[0]}" if out.returncode != 0 and failed else (
            "SURVIVED" if out.returncode == 0 else f"caught (pytest exit {out.returncode})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the table as JSON")
    parser.add_argument("--only", default="", help="run only the mutations whose description contains this text")
    ns = parser.parse_args()
    rows = [{"mutation": what, "file": src, "result": run_one(src, old, new, tests)}
            for what, src, old, new, tests in MUTATIONS if ns.only in what]
    if ns.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            print(f"| {r['mutation']} | {r['file']} | {r['result']} |")
    return int(any(r["result"] == "SURVIVED" or r["result"].startswith("NOT") for r in rows))


if __name__ == "__main__":
    sys.exit(main())
