"""Scripted demonstrators' mistakes (actors.policies.mistakes): the "paper" profile acts as the experts always
did; each counterfactual mistake is seen to happen in the real cage; the settings are validated and
recorded on every episode, through storage into NES's policy_config_json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from actors.cage import CageEnv
from actors.cage import PRIVILEGED_LAYOUT, PROPRIO_LAYOUT
from actors.cage.env import unpack_privileged, unpack_proprio
from actors.policies import make_policy
from actors.policies.experts import LiftExpert
from actors.policies.mistakes import PROFILES, Mistakes, mistakes_from, parse_mistakes
from actors.runner import run_episode
from tests.inprocess import running_storage
from wire.messages import EpisodeStart


def rollout(task: str, policy, seed: int, steps: int = 200) -> list[tuple[dict, dict, np.ndarray]]:
    """(proprio, privileged, action) of every step of one episode."""
    env = CageEnv(task, cameras=())
    policy.reset(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        action = policy.act(obs)
        out.append((unpack_proprio(obs["proprio"]), unpack_privileged(obs["privileged"]), action))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    env.close()
    return out


def synthetic(t: int) -> dict[str, np.ndarray]:
    """Observation t of a made-up approach (no physics, so the digests below do not move with MuJoCo)."""
    proprio = np.zeros(24, np.float32); priv = np.zeros(60, np.float32)
    def put(arr, layout, key, value):
        s = layout[key]; arr[s] = value
    put(proprio, PROPRIO_LAYOUT, "pinch_pos", [0.1 - 0.001 * t, -0.05 + 0.0005 * t, 0.16 - 0.0012 * t])
    put(proprio, PROPRIO_LAYOUT, "pinch_quat", [1, 0, 0, 0])
    put(proprio, PROPRIO_LAYOUT, "finger_width", [0.03 if t < 60 else 0.002])
    for i, obj in enumerate(("red", "green", "blue")):
        put(priv, PRIVILEGED_LAYOUT, f"{obj}_pos", [0.02 * i, 0.01 * i, 0.02 + 0.0003 * max(0, t - 70)])
        put(priv, PRIVILEGED_LAYOUT, f"{obj}_quat", [np.cos(0.1 * i), 0, 0, np.sin(0.1 * i)])
        put(priv, PRIVILEGED_LAYOUT, f"{obj}_half_extents", [0.02, 0.015 + 0.005 * i, 0.02])
    put(priv, PRIVILEGED_LAYOUT, "target", [0.05, 0.03, 0.06])
    return {"proprio": proprio, "privileged": priv}


# sha256[:16] of the float32 actions, seeds 0-2 x 120 synthetic steps, computed with the experts as they were
# before mistakes existed (commit 252118e); they also depend on numpy's Generator streams.
BEFORE_MISTAKES = {"lift_green": "dea3038de1e843b0", "stack_green_on_red": "dea3038de1e843b0",
                   "reach": "67031b0a1680f521", "push_button": "1b264ed840e84cac", "lift_cloth": "4d94b512b4123718"}
WATCHER_BEFORE_MISTAKES = "3ac228ab96e77d13"


@pytest.mark.parametrize("task", sorted(BEFORE_MISTAKES))
def test_the_paper_profile_acts_exactly_as_the_experts_did_before_mistakes(task):
    import hashlib

    for name, expected in (("expert", BEFORE_MISTAKES[task]), ("random_watcher", WATCHER_BEFORE_MISTAKES)):
        h = hashlib.sha256()
        for seed in range(3):
            policy = make_policy(name, task, seed, mistakes_from("paper"))
            policy.reset(seed)
            for t in range(120):
                h.update(np.asarray(policy.act(synthetic(t)), np.float32).tobytes())
        assert h.hexdigest()[:16] == expected, f"{task} {name}"


def test_the_paper_profile_is_the_default_and_keeps_the_gripper_exact_and_level():
    assert LiftExpert(seed=0).mistakes == Mistakes().with_task_defaults(0.3, (0.03, 0.05))
    for policy in (make_policy("expert", "lift_green", 3), make_policy("random_watcher", "lift_green", 3)):
        actions = np.array([a for _, _, a in rollout("lift_green", policy, 3, 80)])
        assert set(np.abs(actions[:, 6])) == {1.0}  # exactly open or closed
    again = [a for _, _, a in rollout("lift_green", make_policy("expert", "lift_green", 3), 3, 80)]
    assert np.array_equal(np.array(again), np.array([a for _, _, a in rollout(
        "lift_green", make_policy("expert", "lift_green", 3, mistakes_from("paper")), 3, 80)]))


def test_the_same_seed_and_settings_give_the_same_episode():
    m = mistakes_from("counterfactual", drop=0.5, early_close=0.5)
    first = [a for _, _, a in rollout("lift_green", LiftExpert(mistakes=m), 5)]
    second = [a for _, _, a in rollout("lift_green", LiftExpert(mistakes=m), 5)]
    assert np.array_equal(np.array(first), np.array(second))


def _closed(action: np.ndarray) -> bool:
    return bool(action[6] > 0)


def test_an_early_close_closes_above_the_object_and_the_expert_tries_again():
    expert = LiftExpert(mistakes=mistakes_from("paper", early_close=1.0, max_attempts=2, sloppy_probability=0.0))
    steps = rollout("lift_green", expert, 0, 120)
    first_close = next(i for i, (_, _, a) in enumerate(steps) if _closed(a))
    p, s, _ = steps[first_close]
    top = s["green_pos"][2] + s["green_half_extents"][2]
    assert p["pinch_pos"][2] - 0.012 > top  # the fingertips (12 mm below the pinch point) above the object
    assert expert._attempts == 2  # noticed the empty grasp and started again


def test_a_late_close_waits_at_the_grasp_point():
    lead = {}
    for late in ((0, 0), (6, 6)):
        expert = LiftExpert(mistakes=mistakes_from("paper", late_close_steps=late, sloppy_probability=0.0))
        steps = rollout("lift_green", expert, 1, 120)
        lead[late[0]] = next(i for i, (_, _, a) in enumerate(steps) if _closed(a))
    assert lead[6] - lead[0] == 6


def test_a_drop_lets_the_object_fall_and_the_expert_grasps_it_again():
    expert = LiftExpert(mistakes=mistakes_from("paper", drop=1.0, max_attempts=2, sloppy_probability=0.0))
    steps = rollout("lift_green", expert, 2, 200)
    z = np.array([s["green_pos"][2] for _, s, _ in steps])
    lifted = np.flatnonzero(z > z[0] + 0.02)
    assert len(lifted), "never lifted"
    after_first_lift = z[lifted[0]:]
    fell = np.flatnonzero(after_first_lift < z[0] + 0.01)
    assert len(fell), "the object never fell back"
    assert after_first_lift[fell[0]:].max() > z[0] + 0.05, "it was not grasped and lifted again"
    assert expert._attempts == 2


def test_counterfactual_varies_every_action_dimension_and_twitches():
    m = mistakes_from("counterfactual", spurious_toggle=0.05)
    actions = np.concatenate([np.array([a for _, _, a in rollout("lift_green", LiftExpert(mistakes=m), seed)])
                              for seed in range(3)])
    magnitudes = np.abs(actions[:, 6])
    assert magnitudes.min() >= 0.3 - 1e-6 and magnitudes.max() <= 1.0 and magnitudes.std() > 0.1
    assert actions[:, 3:5].std() > 0.25  # roll and pitch: tilted aims + noise 0.3 (paper: noise 0.15 only)
    sign = np.sign(actions[:, 6])
    flips = np.flatnonzero(sign[1:] != sign[:-1])
    assert len(flips) >= 9  # 3 episodes: each open->close->... plus twitches of 1-3 steps


@pytest.mark.parametrize("text,message", [
    ("bogus", "unknown mistakes profile"),
    ("paper,drop=2", "drop must be a probability"),
    ("paper,speed=1", "unknown mistakes setting 'speed'"),
    ("paper,late_close_steps=[3,1]", "late_close_steps"),
    ("paper,gripper_magnitude=[0,1]", "gripper_magnitude"),
    ("paper,max_attempts=0", "max_attempts"),
    ("paper,drop", "expected FIELD=VALUE"),
])
def test_bad_settings_are_clear_errors(text, message):
    with pytest.raises(ValueError, match=message):
        parse_mistakes(text)


def test_settings_parse_with_lists_and_round_trip_as_json():
    m = parse_mistakes("counterfactual,drop=0.3,late_close_steps=[2,8]")
    assert m.drop == 0.3 and m.late_close_steps == (2, 8) and m.profile == "counterfactual"
    assert Mistakes(**{k: tuple(v) if isinstance(v, list) else v for k, v in m.to_json_dict().items()}) == m
    assert set(PROFILES) == {"paper", "counterfactual"}


def test_every_episode_records_its_policy_settings_and_nes_slices_by_them(tmp_path, port):
    m = mistakes_from("counterfactual", drop=0.4)
    start = next(run_episode(CageEnv("lift_green", cameras=()), LiftExpert(mistakes=m), actor_id="a", seed=0))
    assert isinstance(start, EpisodeStart)
    recorded = json.loads(start.policy_config_json)
    assert recorded == {"policy": "expert", "task": "lift_green", "mistakes": {
        **m.to_json_dict(), "sloppy_probability": 0.3, "sloppy_offset_m": [0.03, 0.05]}}
    with running_storage(tmp_path / "nes", port, "mistakes") as storage:
        storage.deliver("a0", 1, task="lift_green", mistakes=m)
        storage.deliver("a1", 1, task="lift_green")  # the paper profile
        rows = storage.metadata.query(
            "SELECT actor_id, policy_config_json ->> '$.mistakes.profile', policy_config_json ->> '$.mistakes.drop' "
            "FROM episodes ORDER BY actor_id").rows
    assert rows == [("a0", "counterfactual", 0.4), ("a1", "paper", 0.0)]
