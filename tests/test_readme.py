"""The README's library example runs as printed (so the README stays true)."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_loop_on_the_agent_and_replay_runs_and_scores():
    block = (ROOT / "README.md").read_text().split("```python\n", 1)[1].split("```", 1)[0]
    assert "agent.gradient_step(" in block and "policies.score(" in block
    out = subprocess.run([sys.executable, "-c", block], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] in ("True", "False") and float(out.stdout.split()[-1]) > -1.0  # validity, gap
