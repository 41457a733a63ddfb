"""The episode runner: dm_env semantics on the wire, for the cage and for any Gymnasium env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from actors.cage import CageEnv
from actors.policies import make_policy
from actors.runner import run_episode, streams_of
from actors.sinks import McapDirectorySink
from wire import codec
from wire.episode_file import concat_batches, read_episode_file
from wire.messages import EndReason, EpisodeEnd, EpisodeStart, StepBatch, StepType, check_batch_matches_start


class _ZeroPolicy:
    name = "zero"

    def reset(self, seed):
        pass

    def act(self, observation):
        return np.zeros(7, np.float32)


def _split(messages):
    start, *batches, end = messages
    assert isinstance(start, EpisodeStart) and isinstance(end, EpisodeEnd)
    assert all(isinstance(b, StepBatch) for b in batches)
    return start, batches, end


def test_cage_episode_messages_follow_dm_env(tmp_path):
    env = CageEnv(task="reach", cameras=("wrist",))
    try:
        messages = list(run_episode(env, _ZeroPolicy(), actor_id="t0", seed=3, batch_steps=16))
    finally:
        env.close()
    start, batches, end = _split(messages)
    for b in batches:
        check_batch_matches_start(start, b)
        assert codec.decode(codec.encode(b)) == b
    steps = concat_batches(batches)
    assert start.task == "reach" and start.episode_type == "agent" and start.max_steps == env.max_steps
    assert [s.name for s in start.cameras] == ["wrist"]
    assert steps.num_steps == end.num_steps == env.max_steps + 1  # FIRST + one row per env step
    assert steps.step_type[0] == StepType.FIRST and steps.step_type[-1] == StepType.LAST
    assert (steps.step_type[1:-1] == StepType.MID).all()
    assert steps.reward[0] == 0 and steps.discount[-1] == 1.0  # a zero policy never reaches: time limit
    assert end.end_reason == EndReason.TIME_LIMIT and not end.env_success
    assert (steps.action[-1] == 0).all()
    assert [b.batch_index for b in batches] == list(range(end.num_batches))


def test_terminal_success_has_discount_zero():
    env = CageEnv(task="reach", cameras=())
    try:
        for seed in range(5):
            messages = list(run_episode(env, make_policy("expert", "reach", seed), actor_id="t0", seed=seed))
            start, batches, end = _split(messages)
            if end.env_success:
                break
    finally:
        env.close()
    steps = concat_batches(batches)
    assert end.end_reason == EndReason.TERMINAL and steps.discount[-1] == 0.0
    assert steps.reward[-1] == 100.0 and end.total_reward == 100.0
    assert start.episode_type == "scripted"


def test_any_gymnasium_env_streams():
    env = gym.make("Pendulum-v1")

    class PendulumPolicy:
        name = "swing"

        def reset(self, seed):
            pass

        def act(self, observation):
            return np.array([1.0], np.float32)

    start, batches, end = _split(list(run_episode(env, PendulumPolicy(), actor_id="gym", seed=0)))
    steps = concat_batches(batches)
    assert [s.name for s in start.streams] == ["state"] and start.action_dim == 1
    assert steps.num_steps == 201 and end.end_reason == EndReason.TIME_LIMIT
    assert np.isnan(steps.progress).all()  # Pendulum has no progress measure
    assert streams_of(env.observation_space)[0].kind == "other"


def test_recorded_file_equals_what_the_actor_produced(tmp_path):
    env = CageEnv(task="lift_green", cameras=("front_left", "back_left", "wrist"))
    sink = McapDirectorySink(tmp_path)
    produced = []
    try:
        for msg in run_episode(env, make_policy("random_watcher", "lift_green", 1), actor_id="t0", seed=1):
            produced.append(msg)
            sink.send(msg)
    finally:
        sink.close()
        env.close()
    start, batches, end = _split(produced)
    data = read_episode_file(sink.written[0])
    assert data.start == start and data.end == end and data.steps == concat_batches(batches)
    assert data.steps.observations["front_left"].std() > 5  # a real image, not a blank frame
