"""The simulated intervener (actors.policies.intervener): when the scripted expert takes over and hands back,
who acted on each step, and, over real storage, episodes typed `intervention` with every step's actor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from actors.cage import CageEnv
from actors.policies import make_policy
from actors.policies.intervener import InterventionRules, SimulatedIntervener, parse_rules
from actors.runner import run_episode, type_by_who_acted
from storage_service.client import NesReader
from tests.inprocess import running_storage
from wire.messages import Actor, EpisodeType, StepBatch

OBS = {"proprio": np.zeros(24, np.float32), "privileged": np.zeros(60, np.float32)}


class Recorder:
    """A base policy that returns zeros and counts its calls."""

    name = "agent-under-test"
    version = 7

    def __init__(self) -> None:
        self.calls = 0

    def reset(self, seed: int) -> None:
        self.calls = 0

    def act(self, observation):
        self.calls += 1
        return np.zeros(7, np.float32)


class Constant:
    """A stand-in expert: always the same recognisable action."""

    name = "expert"

    def reset(self, seed: int) -> None:
        pass

    def act(self, observation):
        return np.full(7, 0.5, np.float32)


def drive(intervener: SimulatedIntervener, progress: list[float]) -> list[Actor]:
    """Who acted on each step, feeding `progress` one value per step."""
    values = iter(progress)
    intervener.progress = lambda: next(values)
    intervener.reset(0)
    who = []
    for _ in progress:
        action = intervener.act(OBS)
        who.append(intervener.acted_by)
        assert np.all(action == (0.5 if intervener.acted_by == Actor.HUMAN else 0.0))
    return who


def test_a_stall_hands_the_robot_to_the_expert_for_its_hold_then_back():
    base = Recorder()
    rules = InterventionRules(stall_steps=5, min_gain=0.05, random_probability=0.0, hold_steps=(4, 4), warmup_steps=2)
    intervener = SimulatedIntervener(base, lambda seed: Constant(), progress=lambda: 0.0, rules=rules)
    who = drive(intervener, [0.1] * 20)
    # the policy drives 5 steps; at the 6th, stall_steps + 1 values show no gain: the expert's 4, then the policy
    assert who[:5] == [Actor.POLICY] * 5 and who[5:9] == [Actor.HUMAN] * 4 and who[9] == Actor.POLICY
    assert intervener.reasons[0] == "stall" and base.calls == 20  # asked every step, even while the expert drove


def test_a_fall_in_progress_takes_over_at_once():
    rules = InterventionRules(stall_steps=100, fall=0.15, random_probability=0.0, hold_steps=(3, 3), warmup_steps=0)
    intervener = SimulatedIntervener(Recorder(), lambda seed: Constant(), progress=lambda: 0.0, rules=rules)
    who = drive(intervener, [0.2, 0.4, 0.6, 0.6, 0.44, 0.44, 0.44, 0.44])
    assert who == [Actor.POLICY] * 4 + [Actor.HUMAN] * 3 + [Actor.POLICY]  # 0.44 < 0.6 - 0.15
    assert intervener.reasons == ["fall"]


def test_random_takeovers_are_seeded_and_bounded():
    rules = InterventionRules(stall_steps=1000, random_probability=0.2, hold_steps=(2, 5), max_interventions=3)
    runs = [drive(SimulatedIntervener(Recorder(), lambda seed: Constant(), lambda: 0.0, rules), [0.5] * 200)
            for _ in range(2)]
    assert runs[0] == runs[1]
    takeovers = sum(1 for a, b in zip([Actor.POLICY] + runs[0], runs[0]) if a == Actor.POLICY and b == Actor.HUMAN)
    assert takeovers == 3


def test_no_stall_takeover_once_the_task_is_done():
    rules = InterventionRules(stall_steps=3, random_probability=0.0, warmup_steps=0)
    assert set(drive(SimulatedIntervener(Recorder(), lambda s: Constant(), lambda: 0.0, rules), [1.0] * 30)) == {
        Actor.POLICY}


@pytest.mark.parametrize("changes,message", [
    ({"hold_steps": (5, 2)}, "hold_steps"), ({"fall": 1.5}, "fall"), ({"stall_steps": -1}, "stall_steps")])
def test_bad_rules_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        InterventionRules(**changes)


def test_rules_from_the_command_line_keep_the_rest_as_defaults():
    rules = parse_rules('{"hold_steps": [20, 60], "stall_steps": 40}')
    assert rules == InterventionRules(hold_steps=(20, 60), stall_steps=40)
    assert parse_rules("{}") == InterventionRules()


@pytest.mark.parametrize("text,message", [
    ("[1, 2]", "JSON object of fields"), ("{hold", "JSON object"), ('{"hold": [1, 2]}', r"unknown intervention rule\(s\) \['hold'\]"),
    ('{"hold_steps": 20}', r"hold_steps is \[low, high\]"), ('{"hold_steps": [30, 20]}', "hold_steps must satisfy"),
    ('{"stall_steps": 2.5}', "stall_steps must be an integer"), ('{"fall": true}', "fall must be in"),
    ("[" * 5000 + "]" * 5000, "JSON object")])
def test_bad_rules_from_the_command_line_are_refused_with_the_field(text, message):
    with pytest.raises(ValueError, match=message):
        parse_rules(text)


def test_in_the_cage_the_expert_rescues_a_policy_that_holds_still():
    env = CageEnv("lift_green", cameras=())
    intervener = SimulatedIntervener(Recorder(), lambda seed: make_policy("expert", "lift_green", seed),
                                     progress=lambda: env.task.progress(env.state()),
                                     rules=InterventionRules(random_probability=0.0, hold_steps=(60, 60)))
    messages = list(run_episode(env, intervener, actor_id="a0", seed=3))
    batches = [m for m in messages if isinstance(m, StepBatch)]
    acted = np.concatenate([b.acted_by for b in batches])
    progress = np.concatenate([b.progress for b in batches])
    first = int(np.argmax(acted == Actor.HUMAN))
    assert first > 0 and intervener.reasons[0] == "stall"
    assert progress[first + 59] > progress[first] + 0.2  # the expert's 60 steps moved the task on
    start = type_by_who_acted(messages[0], batches)
    assert start.episode_type == EpisodeType.INTERVENTION and start.policy_version == 7
    settings = json.loads(start.policy_config_json)
    assert settings["intervener"] == "simulated" and settings["expert"]["policy"] == "expert"
    assert settings["driver"] == {"policy": "agent-under-test"}
    assert settings["rules"]["hold_steps"] == [60, 60]


class Jitter:
    """A driver that gets nowhere: seeded noise on every action dimension."""

    name = "jitter"
    version = 0

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, observation):
        return np.clip(self.rng.normal(0.0, 0.5, 7), -1, 1).astype(np.float32)


def test_the_stacking_expert_finishes_what_it_takes_over_only_with_longer_holds():
    """The default 10-30 step holds hand back before the stacking expert (about 40 steps from a fresh start)
    has stacked, so such episodes never show a stack; 20-60 step holds do (docs/TELEOP.md)."""
    env = CageEnv("stack_green_on_red", cameras=())

    def stacked(rules: InterventionRules) -> list[bool]:
        intervener = SimulatedIntervener(Jitter(), lambda seed: make_policy("expert", "stack_green_on_red", seed),
                                         progress=lambda: env.task.progress(env.state()), rules=rules)
        ends = [list(run_episode(env, intervener, actor_id="a0", seed=seed))[-1] for seed in range(4)]
        return [end.env_success for end in ends]

    assert not any(stacked(InterventionRules()))
    assert sum(stacked(parse_rules('{"hold_steps": [20, 60]}'))) >= 3


def test_an_intervene_actor_stores_intervention_episodes_with_who_acted(tmp_path, port):
    """A real actor (intervene:lift_green, no learner: the agent holds still at v0) over real storage, its
    takeovers 40 steps long as its rules (given as on the command line) say."""
    rules = parse_rules('{"hold_steps": [40, 40], "random_probability": 0}')
    with running_storage(tmp_path / "nes", port, "intervene") as storage:
        storage.deliver("a0", 1, policy="intervene:lift_green", task="lift_green", intervention_rules=rules)
        rows = storage.metadata.query(
            "SELECT episode_type, policy_name, policy_config_json ->> '$.intervener', num_steps, "
            "policy_config_json ->> '$.driver.policy', policy_config_json ->> '$.driver.exploration_noise' "
            "FROM episodes").rows
        [(recorded,)] = storage.metadata.query("SELECT policy_config_json ->> '$.rules' FROM episodes").rows
        with NesReader(storage.config.data_dir) as nes:
            [episode] = nes.episodes("SELECT episode_id FROM episodes")
            steps = episode.data().steps
    # the driver's own settings (its exploration noise) are recorded with the intervener's
    assert rows == [("intervention", "lift_green", "simulated", 201, "agent", 0.0)]
    assert set(np.unique(steps.acted_by)) == {int(Actor.POLICY), int(Actor.HUMAN)}
    assert json.loads(recorded)["hold_steps"] == [40, 40] and json.loads(recorded)["random_probability"] == 0
    human = np.asarray(steps.acted_by) == int(Actor.HUMAN)
    edges = np.flatnonzero(np.diff(np.r_[0, human.astype(int), 0]))  # starts and ends of the expert's runs
    runs = [(b, e) for b, e in zip(edges[::2], edges[1::2]) if e < len(human)]  # those the episode did not cut
    assert runs and all(e - b == 40 for b, e in runs)
