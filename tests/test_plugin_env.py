"""Bring your own environment (docs/PLUGINS.md), as processes: storage, Gymnasium's InvertedPendulum-v5
(from gymnasium[mujoco]) run by an `online:` actor, and the online learner reading the env's specs
from NES. From the store alone: the episodes carry the env's specs and 25 Hz control period, the
learner's versions rise and the `online:` actor's return improves over its random start; the oracle
sketcher refuses the task in one line (it needs a progress measure; the D4PG learner and the reward
service run it: tests/test_plugin_d4pg_loop.py)."""

from __future__ import annotations

import json
import os
import subprocess
import time

import pytest

from tests.cluster import FLYWHEEL, ROOT, Cluster
from tests.test_nes_processes import wait_exit, wait_ready
from wire.episode_file import read_episode_file

pytestmark = pytest.mark.slow

ENV = "InvertedPendulum-v5"
LEARNER = ("--method", "sac-demo", "--hidden", "64,64", "--random-steps", "500", "--pretrain-updates", "0",
           "--publish-every", "50", "--set", "actor_lr=0.001", "--set", "critic_lr=0.001",
           "--set", "temperature_lr=0.001", "--set", "initial_temperature=0.1")
"""Plain SAC on the env's 4 state values: small networks and faster rates than the cage's defaults, which
learn the pendulum in a few hundred updates on a CPU (docs/PLUGINS.md)."""
LAST = 20
"""The last LAST learned episodes' mean return is compared against the random episodes' (version 0)."""
TARGET_RETURN = 60.0
"""What the last LAST learned episodes must average, and at least 5x the random episodes' mean (about 5:
the pole falls within ~6 steps of random pushes). In three runs of 900 updates they averaged 165-197."""
DEADLINE_S = 300
"""Learning goes on until the target is met or this passes: ~60-90 s of training here, longer under load."""
EPISODES_SQL = ("SELECT policy_version, total_reward, num_steps, episode_type, file_path FROM episodes "
                f"WHERE task = '{ENV}' AND policy_name = 'pend' AND complete ORDER BY start_time_ns, episode_id")


def returns(c: Cluster) -> tuple[list[float], list[tuple[int, float]]]:
    """The `online:` actor's episodes: the random ones' returns, and (version, return) of the learned ones."""
    rows = [r for r in c.rows(EPISODES_SQL) if r[3] == "agent"]
    return [r for v, r, *_ in rows if v == 0], [(v, r) for v, r, *_ in rows if v > 0]


def mean(values) -> float:
    values = list(values)
    return sum(values) / len(values) if values else 0.0


def improved(random: list[float], learned: list[tuple[int, float]]) -> bool:
    return bool(random) and len(learned) >= LAST and \
        mean(r for _, r in learned[-LAST:]) >= max(5 * mean(random), TARGET_RETURN)


def test_plugin_env_online_actor_return_improves(tmp_path):
    began = time.monotonic()
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        learner = c._spawn(["online", "serve", "--policy-name", "pend", "--task", ENV, *LEARNER,
                            "--namespace", c.namespace, "--connect", c.endpoint], "online")
        actor = c._spawn(["actor", "--actor-id", "pend0", "--env", ENV, "--policy", "online:pend", "--seed", "7",
                          "--episodes", "forever", "--namespace", c.namespace, "--connect", c.endpoint,
                          "--spool-dir", str(tmp_path / "spool"), "--resend-after-s", "3"], "pend0")
        while not improved(*returns(c)) and time.monotonic() - began < DEADLINE_S:
            assert learner.poll() is None and actor.poll() is None, c.log("online")[-2000:] + c.log("pend0")[-2000:]
            time.sleep(2.0)
        actor.terminate()
        wait_exit(actor, 30, c, "pend0")
        # evaluated while the learner still serves its newest weights: its mean action, stored as evaluation
        evaluation = c.run_cli("eval", "--env", ENV, "--policy", "online:pend", "--actor-id", "eval0",
                               "--spool-dir", str(tmp_path / "spool"), "--json")
        learner.terminate()
        assert wait_exit(learner, 30, c, "online") == 0, c.log("online")[-3000:]
        random_returns, learned = returns(c)
        rows = c.rows(EPISODES_SQL)
        assert "inputs state[4], 1 actions in [-3] .. [3], every 0.04 s" in c.log("online")

        # the episodes as recorded: the env's specs and rate, typed as the actor said (agent)
        start = read_episode_file(c.data_dir / rows[-1][4]).start
        assert (start.env_name, start.task, start.control_period_s, start.action_dim) == (ENV, ENV, 0.04, 1)
        assert (start.action_low, start.action_high) == ((-3.0,), (3.0,))
        assert [(s.name, s.kind, s.dtype, s.shape) for s in start.streams] == [("state", "other", "float64", (4,))]

        versions = [v for v, _ in learned]
        assert versions == sorted(versions) and len(set(versions)) >= 3, versions
        first, last = mean(random_returns), mean(r for _, r in learned[-LAST:])
        assert evaluation.returncode == 0, evaluation.stderr[-2000:]
        result = json.loads(evaluation.stdout.strip().splitlines()[-1])
        figures = {"wall_s": round(time.monotonic() - began, 1), "random_episodes": len(random_returns),
                   "random_mean_return": round(first, 1), "learned_episodes": len(learned),
                   f"last_{LAST}_mean_return": round(last, 1), "versions": len(set(versions)),
                   "eval_mean_return": round(result["mean_return"].get("default", 0.0), 1),
                   "newest_version": versions[-1] if versions else 0}
        print(json.dumps(figures))
        assert improved(random_returns, learned), figures
        assert result["task"] == ENV and min(result["versions"]) >= versions[-1], result
        assert result["mean_return"]["default"] >= max(3 * first, 30.0), result
        stored = c.rows(f"SELECT condition, count(*) FROM episodes WHERE task = '{ENV}' AND episode_type = "
                        "'evaluation' GROUP BY condition")
        assert stored == [("default", 10)], stored

        # what needs the cage's progress measure says so in one line
        oracle = subprocess.run([*FLYWHEEL, "oracle-sketch", "--task", ENV, "--annotators", "1", "--namespace",
                                 c.namespace, "--connect", c.endpoint], cwd=ROOT, capture_output=True, text=True,
                                timeout=120, env={**os.environ, "MUJOCO_GL": "egl"})
        err = oracle.stderr
        assert oracle.returncode == 2 and "needs a task with a progress measure" in err, err[-2000:]
        assert len(err.strip().splitlines()) == 1, err[-2000:]
    finally:
        c.stop_all()
