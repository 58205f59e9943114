"""The README's first command, in its reduced --smoke mode."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_quickstart_smoke_runs_end_to_end(tmp_path):
    """From its own directory with a relative --out, as a user runs it (Minari mishandles relative roots)."""
    script = str(REPO / "scripts" / "quickstart.py")
    done = subprocess.run([sys.executable, script, "--smoke", "--no-progress", "--out", "qs"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    assert "| dataset | FutureDD | DD |" in out and "| hopper-medium-expert (D2) |" in out
    assert "short demo run" in out and "phases: collect" in out
    assert (tmp_path / "qs" / "scores.png").stat().st_size > 1000
    assert len(list((tmp_path / "qs" / "results").rglob("*.json"))) == 2
