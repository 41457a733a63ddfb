"""A tiny `flywheel bench soak`: two actors for 40 s, storage SIGKILLed (and the learner), the actors'
link cut once, a drain; nothing acknowledged is lost, nothing is stored twice, every file reads back."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.cluster import ROOT

pytestmark = pytest.mark.slow


def test_tiny_soak_loses_duplicates_and_corrupts_nothing(tmp_path):
    cmd = [sys.executable, "-m", "deploy.cli", "bench", "soak", "--actors", "2", "--minutes", "0.67",
           "--kill-every-s", "16", "--flap-s", "3", "--warmup-s", "5", "--seed", "3", "--dir", str(tmp_path)]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["name"] == "soak", run.stderr[-3000:]
    assert any(k["service"] == "storage" for k in result["kills"]), result["kills"]
    assert result["link_flaps"] and result["restarts"].get("storage", 0) >= 1
    assert result["acknowledged"] > 0
    assert result["lost"] == 0 and result["duplicated"] == 0 and result["corrupt"] == 0, result
    assert result["files_read_back"] > 0
    # what the actors counted as acknowledged is what their spools let go
    assert result["acknowledged_by_actor_counters"] == result["acknowledged"]
    assert result["unacknowledged_left_in_spools"] == 0 and result["dead_letters"] == 0
    assert set(result["rss_mb"]) == {"storage", "learner", "s0", "s1"}
    assert run.returncode == 0
