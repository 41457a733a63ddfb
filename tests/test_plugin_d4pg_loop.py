"""The paper's loop on your own env (docs/PLUGINS.md), as processes: storage; Gymnasium's InvertedPendulum-v5
run by `flywheel actor --env` (uniformly random actions first); a person's sketches of its episodes through
the sketch UI's HTTP API (scripted here: how upright the pole is); the reward service training a model on
the env's recorded streams and annotating every episode; the D4PG learner training on those annotations
(offline, as the paper's loop does between deployments) and broadcasting weights; an `agent:` actor on the
env running the newest; `flywheel eval --env` of the learner's policy as a file. From the store alone:
annotations of every episode, finite and in [0, 1]; weights versions above 0; agent episodes that record
the learner's version and the env's spec, and whose return beats the random episodes'. What needs the
cage's layouts or progress measure still says so in one line."""

from __future__ import annotations

import http.client
import json
import os
import subprocess
import time

import numpy as np
import pytest

from tests.cluster import FLYWHEEL, ROOT, Cluster, wait_for
from tests.test_nes_processes import wait_exit, wait_ready
from wire.bus import free_port
from wire.episode_file import read_episode_file

pytestmark = pytest.mark.slow

ENV = "InvertedPendulum-v5"
RANDOM_EPISODES = 100
"""Uniformly random episodes sketched and learned from (the pole falls within ~5-10 steps of random pushes:
about 650 steps in all)."""
UPDATES = 500
"""D4PG updates in all (the CLI's feed-forward agent, batches of 32 sequences of 10 steps); a version is
published every PUBLISH_EVERY. Offline on 100 random episodes with the sketch itself as the reward, 300-600
updates gave a noise-free return of 48.5-73.0 against the random episodes' 6.6
(`python -m learner.experiments.plugin_offline`, docs/PLUGINS.md)."""
PUBLISH_EVERY = 50
MARGIN_S = 240
"""Each stage waits at most this long (several heavy processes share 2 cores in CI)."""
AGENT_EPISODES = 10
"""Episodes of the deployed policy whose mean return is compared with the random episodes'."""
IMPROVEMENT = 2.0
"""The deployed policy's mean return must be at least this many times the random episodes' (see UPDATES).
Runs of the same seeds differ (the reward model's training is not bit-reproducible): with the learner started
once all 100 episodes are annotated, 31.6 and 53.4 in two runs against random's 5.64; 16.2 in a CI run that
started it before."""
UPRIGHT = 0.2
"""InvertedPendulum-v5 ends an episode once the pole leans more than 0.2 rad."""


def upright_sketch(state: np.ndarray) -> list[float]:
    """A scripted annotator: 1 with the pole upright, falling to 0 as it leans to where the episode ends."""
    return np.clip(1.0 - np.abs(state[:, 1]) / UPRIGHT, 0.0, 1.0).astype(float).tolist()


def post_sketch(port: int, body: dict) -> dict:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        connection.request("POST", "/api/sketches", body=json.dumps(body).encode(),
                           headers={"Content-Type": "application/json"})
        response = connection.getresponse()
        answer = json.loads(response.read())
        assert response.status == 200, answer
        return answer
    finally:
        connection.close()


def ui_answers(port: int) -> bool:
    try:
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        connection.request("GET", "/api/config")
        return connection.getresponse().status == 200
    except OSError:
        return False


def mean(values) -> float:
    values = list(values)
    return sum(values) / len(values) if values else float("nan")


def test_plugin_d4pg_and_reward_service_learn_from_sketches_of_another_env(tmp_path):
    began = time.monotonic()
    c = Cluster(tmp_path)
    bus = ["--namespace", c.namespace, "--connect", c.endpoint]
    ui_port = free_port()
    try:
        c.storage()
        wait_ready(c)
        # the actor, the sketch page and the reward service at once: each waits for what it needs
        randoms = c._spawn(["actor", "--actor-id", "rnd0", "--env", ENV, "--policy", "online:nobody", "--seed", "1",
                            "--episodes", str(RANDOM_EPISODES), "--spool-dir", str(tmp_path / "spool"),
                            "--resend-after-s", "3", *bus], "rnd0")
        ui = c._spawn(["sketch", "--port", str(ui_port), *bus], "sketch")
        reward = c._spawn(["reward", "--tasks", ENV, "--model-dir", str(tmp_path / "reward_models"),
                           "--min-sketches", str(RANDOM_EPISODES), "--retrain-every", "100000", "--train-steps", "300",
                           "--poll-interval-s", "0.5", *bus], "reward")
        assert wait_exit(randoms, MARGIN_S, c, "rnd0") == 0, c.log("rnd0")[-2000:]
        stored = c.rows("SELECT episode_id, file_path, num_steps, total_reward FROM episodes WHERE actor_id = 'rnd0' "
                        "AND complete ORDER BY start_time_ns")
        assert len(stored) == RANDOM_EPISODES, stored

        # a person's sketches, through the sketch UI's HTTP API, as the page sends them
        wait_for(lambda: ui.poll() is not None or ui_answers(ui_port), 60, "the sketch UI")
        assert ui.poll() is None, c.log("sketch")[-2000:]
        for episode_id, path, num_steps, _ in stored:
            state = read_episode_file(c.data_dir / path).steps.observations["state"]
            values = upright_sketch(state)
            assert len(values) == num_steps
            answer = post_sketch(ui_port, {"episode_id": episode_id, "task": ENV, "annotator": "person-0",
                                           "values": values})
            assert answer["status"] == "stored", answer
        assert c.rows(f"SELECT count(*) FROM reward_sketches WHERE task = '{ENV}'") == [(RANDOM_EPISODES,)]

        # the reward service: a model of the env's streams, every random episode annotated with it
        random_ids = {r[0] for r in stored}

        def annotated():
            assert reward.poll() is None, c.log("reward")[-3000:]
            rows = c.rows(f"SELECT episode_id FROM reward_annotations WHERE task = '{ENV}' AND version = 1")
            return random_ids <= {r[0] for r in rows}

        wait_for(annotated, MARGIN_S, "annotations of every random episode", interval_s=1.0)
        assert f"trained {ENV} v1 on {RANDOM_EPISODES} sketches (inputs state[4])" in c.log("reward"), \
            c.log("reward")[-2000:]
        config = json.loads((tmp_path / "reward_models" / ENV / "v1" / "config.json").read_text())
        assert config["streams"] == [["state", 4]] and config["variant"] == "state", config

        # the learner once every episode is annotated: started earlier, its first batches would come from the few
        # annotated so far (its sampler re-queries every 30 s, longer than 500 updates take), and its return with
        # them (16.2 in one CI run against 40-66 from all 100)
        learner = c._spawn(["learner", "--task", ENV, "--policy-name", "pend", "--reward-source",
                            f"annotation:{ENV}:latest", "--updates", str(UPDATES), "--publish-every",
                            str(PUBLISH_EVERY), "--batch-size", "32", "--sequence-length", "10", "--linger",
                            "--checkpoint-dir", str(tmp_path / "learner"), *bus], "learner")

        # the learner: its networks from the recorded spec, versions published, the last served (--linger)
        def learned():
            assert learner.poll() is None, c.log("learner")[-3000:]
            return f"done at step {UPDATES}" in c.log("learner")

        wait_for(learned, MARGIN_S, f"{UPDATES} learner updates", interval_s=1.0)
        # an agent actor of the env joins late: the newest weights, its episodes typed agent (no noise: as it acts)
        agent = c._spawn(["actor", "--actor-id", "agent0", "--env", ENV, "--policy", "agent:pend", "--seed", "100",
                          "--episodes", "forever", "--spool-dir", str(tmp_path / "spool"), "--resend-after-s", "3",
                          *bus], "agent0")

        def deployed():
            assert agent.poll() is None, c.log("agent0")[-3000:]
            return len(c.rows(f"SELECT 1 FROM episodes WHERE actor_id = 'agent0' AND complete "
                              f"AND policy_version = {UPDATES}")) >= AGENT_EPISODES

        wait_for(deployed, MARGIN_S, f"{AGENT_EPISODES} agent episodes of v{UPDATES}", interval_s=1.0)
        assert "inputs state[4], 1 actions in [-3] .. [3]" in c.log("learner"), c.log("learner")[-2000:]
        versions = [v for (v,) in c.rows("SELECT version FROM policies WHERE name = 'pend' ORDER BY version")]
        assert versions[0] > 0 and versions[-1] == UPDATES and len(versions) >= UPDATES // PUBLISH_EVERY, versions

        # the learner's policy as a file (its checkpoint's), evaluated on the env's own initial states
        from learner.d4pg.checkpoint import load_latest_checkpoint
        from learner.d4pg.weights import policy_to_safetensors

        trained = load_latest_checkpoint(tmp_path / "learner")
        assert trained.steps == UPDATES and trained.config.streams == (("state", 4),)
        policy_file = tmp_path / "pend-d4pg.safetensors"
        policy_file.write_bytes(policy_to_safetensors(trained))
        evaluation = c.run_cli("eval", "--env", ENV, "--policy", f"file:{policy_file}", "--actor-id", "eval0",
                               "--spool-dir", str(tmp_path / "spool"), "--json")
        agent.terminate()
        wait_exit(agent, 30, c, "agent0")
        learner.terminate()
        assert wait_exit(learner, 30, c, "learner") == 0, c.log("learner")[-3000:]
        assert evaluation.returncode == 0, evaluation.stderr[-2000:]
        result = json.loads(evaluation.stdout.strip().splitlines()[-1])
        assert result["task"] == ENV and min(result["versions"]) == UPDATES, result

        # the store: annotations finite in [0, 1] for the random and agent episodes alike
        agent_rows = c.rows("SELECT episode_id, policy_version, total_reward, file_path, episode_type FROM episodes "
                            "WHERE actor_id = 'agent0' AND complete ORDER BY start_time_ns")
        values = []
        for episode_id, path in [(r[0], r[1]) for r in stored] + [(r[0], r[3]) for r in agent_rows]:
            rows = c.rows(f"SELECT step_values FROM reward_annotations WHERE episode_id = '{episode_id}' "
                          f"AND task = '{ENV}' AND version = 1")
            if rows:
                values.append(np.frombuffer(rows[0][0], "<f4"))
        assert len(values) >= RANDOM_EPISODES
        flat = np.concatenate(values)
        assert np.isfinite(flat).all() and flat.min() >= 0.0 and flat.max() <= 1.0, (flat.min(), flat.max())

        # the agent's episodes: typed agent, the learner's versions, the env's spec
        assert {r[4] for r in agent_rows} == {"agent"}
        learned_rows = [r for r in agent_rows if r[1] > 0]
        assert learned_rows and set(r[1] for r in learned_rows) <= set(versions), learned_rows[:3]
        start = read_episode_file(c.data_dir / learned_rows[-1][3]).start
        assert (start.env_name, start.task, start.policy_name, start.policy_version) == (ENV, ENV, "pend", UPDATES)
        assert [(s.name, s.shape) for s in start.streams] == [("state", (4,))]
        assert (start.action_low, start.action_high) == ((-3.0,), (3.0,))
        assert json.loads(start.policy_config_json) == {"policy": "agent", "name": "pend", "exploration_noise": 0.0}

        random_return = mean(r[3] for r in stored)
        last = [r[2] for r in agent_rows if r[1] == UPDATES]
        figures = {"wall_s": round(time.monotonic() - began, 1), "random_episodes": len(stored),
                   "random_mean_return": round(random_return, 2), "agent_episodes": len(agent_rows),
                   f"agent_v{UPDATES}_episodes": len(last), f"agent_v{UPDATES}_mean_return": round(mean(last), 2),
                   "eval_mean_return": round(result["mean_return"]["default"], 2), "versions": versions,
                   "annotation_range": [round(float(flat.min()), 3), round(float(flat.max()), 3)]}
        print(json.dumps(figures))
        assert mean(last) >= IMPROVEMENT * random_return, figures
        assert result["mean_return"]["default"] >= IMPROVEMENT * random_return, figures

        # what needs the cage's layouts or its progress measure says so in one line, exit 2
        refusals = {"needs a task with a progress measure": ("oracle-sketch", "--task", ENV, "--annotators", "1"),
                    "--state-inputs relative reads the cage's": ("learner", "--task", ENV, "--state-inputs", "relative",
                                                                 "--checkpoint-dir", str(tmp_path / "relative")),
                    "the pixel reward network reads the cage's": ("reward", "--tasks", ENV, "--variant", "pixel",
                                                                  "--model-dir", str(tmp_path / "pixel"))}
        running = {fragment: subprocess.Popen([*FLYWHEEL, *argv, *bus], cwd=ROOT, stdout=subprocess.PIPE,
                                              stderr=subprocess.PIPE, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
                   for fragment, argv in refusals.items()}
        for fragment, proc in running.items():
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 2 and fragment in err and len(err.strip().splitlines()) == 1, err[-2000:]
    finally:
        c.stop_all()
