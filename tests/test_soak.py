"""The bounded soak (2 minutes here; `python -m scripts.soak --minutes N` by hand): the whole
system with random moves, a process killed and restarted every 25 s and garbage on every key."""

import json
import os
import subprocess
import sys

import pytest

from scripts.soak import within_state_loss
from zenoh_helpers import REPO

pytestmark = pytest.mark.slow

MINUTES = 2
MEMORY_GROWTH_MB = 150  # per service run after the warm-up; a leak of a frame per frame would pass 1 GB


def test_two_minutes_of_faults_and_garbage_crash_nothing(tmp_path):
    result = subprocess.run([sys.executable, "-m", "scripts.soak", "--minutes", str(MINUTES), "--out",
                             str(tmp_path), "--json", str(tmp_path / "soak.json")], cwd=REPO,
                            env={**os.environ, "MUJOCO_GL": "egl"}, capture_output=True, text=True,
                            timeout=60 * MINUTES + 600)
    numbers = json.loads((tmp_path / "soak.json").read_text())
    assert result.returncode == 0, result.stdout + result.stderr
    assert numbers["crashed"] == [] and numbers["tracebacks"] == {}
    assert within_state_loss(numbers) and numbers["goals_beyond_limits"] == 0
    assert numbers["faults"] and all(f["recovered"] for f in numbers["faults"])
    assert numbers["states"] > 100 and numbers["goals"] > 100 and numbers["moves"] >= 1
    assert all(growth < MEMORY_GROWTH_MB for growth in numbers["memory_growth_mb"].values()), numbers
    assert f"| state seq gaps within a run / states lost in them | {numbers['state_seq_gaps']} / " in result.stdout
