"""The README stays true: its library example runs as printed, its tables are what the main job prints."""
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


def test_the_readme_tables_and_numbers_are_what_reproduce_prints(capsys):
    """The README's two tables are the block ``python reproduce.py --json`` computes from the shipped files, and
    every decimal in its results and shortcomings is one of their cells (change one digit: this fails). ~30 s."""
    import json
    import re

    import reproduce as rp
    from pasac_lag_hev import report as tb

    rp.main(["--json", "--no-figures"])
    tables = tb.format_headline(json.loads(capsys.readouterr().out)["headline"]["tables"])
    text = (ROOT / "README.md").read_text()
    assert text.split("<!-- reproduce: tables -->\n", 1)[1].split("\n<!-- /reproduce -->", 1)[0] == tables
    prose = text.split("## Results", 1)[1].split("## Use it as a library", 1)[0].replace(tables, "")
    assert set(re.findall(r"\d+\.\d+", prose)) <= set(re.findall(r"\d+\.\d+", tables))
