"""Bring your own environment and policy (docs/PLUGINS.md), piece by piece: the specs an episode records
(control period, action bounds, streams) round trip through the wire and the episode file and old
episodes still read; `module:callable` and entry-point loading, with one-line refusals; the online
learner's features and action scaling built from a recorded spec."""

from __future__ import annotations

import dataclasses
import json
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

from actors import plugins
from actors.config import ActorConfig
from actors.runner import control_period_of, run_episode
from deploy.cli import main as flywheel
from tests.samples import start as sample_start
from wire import codec
from wire.bus import BusConfig
from wire.episode_file import read_episode_file, write_episode_file
from wire.errors import WireError
from wire.messages import EpisodeEnd, EpisodeStart, StepBatch

ENV = "InvertedPendulum-v5"

POLICY_MODULE = '''
import numpy as np

class Swing:
    """Pushes the cart one way for a while, then the other."""
    name = "swing"

    def __init__(self, env):
        self.high = float(env.action_space.high[0])

    def reset(self, seed):
        self.t = 0

    def act(self, observation):
        self.t += 1
        return np.array([self.high if self.t % 4 < 2 else -self.high], np.float32)

    def settings(self):
        return {"period_steps": 4}


def no_act(env):
    return object()


def wrong_width(env):
    class P:
        def act(self, observation):
            return np.zeros(3, np.float32)
    return P()


def make_cartpole_like(max_episode_steps=30):
    import gymnasium as gym
    return gym.make("InvertedPendulum-v5", max_episode_steps=max_episode_steps)


def unbounded(env=None):
    import gymnasium as gym

    class Free(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        metadata = {"render_fps": 10}
    return Free()
'''

BROKEN_MODULE = "raise RuntimeError('this module is broken')\n"


@pytest.fixture
def user_code(tmp_path, monkeypatch):
    """A user's package on sys.path (`my_lab_policies`), with an installed entry point `swing` in the
    flywheel.policies group (a dist-info folder, as pip would leave it)."""
    (tmp_path / "my_lab_policies.py").write_text(textwrap.dedent(POLICY_MODULE))
    (tmp_path / "my_lab_broken.py").write_text(BROKEN_MODULE)
    info = tmp_path / "my_lab_policies-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-lab-policies\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[flywheel.policies]\nswing = my_lab_policies:Swing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in ("my_lab_policies", "my_lab_broken"):
        sys.modules.pop(name, None)


def _split(messages):
    return messages[0], [m for m in messages if isinstance(m, StepBatch)], messages[-1]


# --- what an episode records ------------------------------------------------------------------------


def test_plugin_episode_records_the_envs_rate_bounds_streams_and_the_type_asked_for(user_code, tmp_path):
    env = plugins.make_env(ENV)
    policy = plugins.plugin_policy("my_lab_policies:Swing", env)
    messages = list(run_episode(env, policy, actor_id="a0", seed=3, task="pendulum", episode_type="scripted"))
    start, batches, end = _split(messages)
    assert (start.task, start.env_name, start.episode_type, start.policy_name) == ("pendulum", ENV, "scripted", "swing")
    assert start.control_period_s == 0.04  # the env's dt: frame_skip 2 x timestep 0.02 s, not the cage's 0.1
    assert (start.action_low, start.action_high) == ((-3.0,), (3.0,))
    assert [(s.name, s.kind, s.dtype, s.shape) for s in start.streams] == [("state", "other", "float64", (4,))]
    assert start.policy_config_json == '{"factory":"my_lab_policies:Swing","period_steps":4,"policy":"plugin"}'
    assert {float(a) for b in batches for a in b.action[:-1].ravel()} <= {-3.0, 3.0}
    # through the codec and the episode file, and back
    assert codec.decode(codec.encode(start)) == start
    path = write_episode_file(tmp_path / "e.mcap", start, batches, end)
    assert read_episode_file(path).start == start
    env.close()


def _encoded_without(msg, *names: str) -> bytes:
    """`msg`'s wire bytes with header fields `names` left out, as a peer that predates them sends it."""
    raw = codec.encode(msg)
    _, _, kind, _, header_len, _ = codec.PREFIX.unpack_from(raw, 0)
    header = json.loads(raw[codec.PREFIX.size:codec.PREFIX.size + header_len])
    for name in names:
        del header["fields"][name]
    body = json.dumps(header, separators=(",", ":")).encode()
    pad = (-(codec.PREFIX.size + len(body))) % codec.ALIGN
    total = codec.PREFIX.size + len(body) + pad
    return codec.PREFIX.pack(codec.MAGIC, codec.CODEC_VERSION, kind, 0, len(body), total) + body + b"\0" * pad


def test_plugin_an_episode_without_recorded_bounds_reads_as_the_cages_range():
    start = sample_start()
    old = codec.decode(_encoded_without(start, "action_low", "action_high"))
    assert old == dataclasses.replace(start, action_low=(), action_high=())
    low, high = old.action_bounds()
    assert low.tolist() == [-1.0] * start.action_dim and high.tolist() == [1.0] * start.action_dim
    # the episode file's metadata is the same fields as JSON, read by keyword: a missing one is its default
    values = {k: v for k, v in codec.scalar_fields(start).items() if not k.startswith("action_")} | {
        "action_dim": start.action_dim, "streams": start.streams}
    assert EpisodeStart(**values).action_bounds()[0].tolist() == [-1.0] * start.action_dim


@pytest.mark.parametrize("low, high, fragment", [
    ((-1.0,), (), "given together"),
    ((0.0, 0.0), (1.0, 1.0), "action_dim"),
    ((2.0,), (1.0,), "at least its action_low"),
    ((float("nan"),), (1.0,), "finite"),
])
def test_plugin_bad_action_bounds_are_refused(low, high, fragment):
    start = sample_start()
    with pytest.raises(WireError, match=fragment):
        dataclasses.replace(start, action_dim=1, action_low=low, action_high=high)


def test_plugin_control_period_comes_from_the_env_or_is_asked_for():
    assert control_period_of(gym.make("Pendulum-v1")) == 0.05  # its dt
    assert control_period_of(gym.make("CartPole-v1")) == 0.02  # no dt: 1 / its render_fps of 50

    class Silent(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    with pytest.raises(ValueError, match="--control-period-s"):
        control_period_of(Silent())


# --- loading: module:callable, entry points, one-line refusals ---------------------------------------


def test_plugin_policy_by_entry_point_name(user_code):
    assert plugins.installed_policies()["swing"] == "my_lab_policies:Swing"
    assert plugins.is_plugin_policy("swing") and plugins.is_plugin_policy("my_lab_policies:Swing")
    assert not any(plugins.is_plugin_policy(p) for p in ("expert", "random_watcher", "online:x", "agent:x",
                                                           "file:x.safetensors", "intervene:x", "nonsense"))
    env = plugins.make_env(ENV)
    policy = plugins.plugin_policy("swing", env)
    policy.reset(0)
    assert policy.name == "swing" and policy.act(np.zeros(4)).tolist() == [3.0]
    assert policy.settings()["factory"] == "swing"


@pytest.mark.parametrize("spec, fragment", [
    ("no_such_module_here:make", "cannot import 'no_such_module_here'"),
    ("my_lab_policies:Nope", "has no attribute 'Nope'"),
    ("my_lab_broken:make", "importing 'my_lab_broken' failed: RuntimeError: this module is broken"),
    ("my_lab_policies:no_act", "has no act(observation)"),
    ("my_lab_policies:POLICY_NAME_THAT_IS_NOT_THERE", "has no attribute"),
])
def test_plugin_policy_loading_errors_are_one_line(user_code, spec, fragment):
    env = plugins.make_env(ENV)
    with pytest.raises(plugins.PluginError) as e:
        plugins.plugin_policy(spec, env)
    assert fragment in str(e.value) and "\n" not in str(e.value)


def test_plugin_policy_of_the_wrong_width_is_refused_on_its_first_action(user_code):
    env = plugins.make_env(ENV)
    policy = plugins.plugin_policy("my_lab_policies:wrong_width", env)
    with pytest.raises(plugins.PluginError, match="expected 1 finite values"):
        policy.act(np.zeros(4))


@pytest.mark.parametrize("spec, fragment", [
    ("NoSuchEnv-v0", "doesn't exist"),
    ("InvertedPendulum-v9", "v9"),
    ("my_lab_policies:unbounded", "unbounded"),
    ("sys:getrecursionlimit", "is not a gymnasium.Env"),
])
def test_plugin_env_loading_errors_are_one_line(user_code, spec, fragment):
    with pytest.raises(plugins.PluginError) as e:
        plugins.make_env(spec)
    assert fragment in str(e.value) and "\n" not in str(e.value)


def test_plugin_env_by_module_callable_with_kwargs(user_code):
    env = plugins.make_env("my_lab_policies:make_cartpole_like", {"max_episode_steps": 7})
    policy = plugins.plugin_policy("swing", env)
    start, batches, end = _split(list(run_episode(env, policy, actor_id="a0", seed=0)))
    assert end.num_steps <= 8 and start.max_steps == 7


def test_plugin_actor_config_refuses_what_only_the_cage_has():
    bus = BusConfig(connect=("tcp/127.0.0.1:7447",))
    for policy in ("expert", "random_watcher", "intervene:x"):
        with pytest.raises(ValueError, match="runs in the cage only"):
            ActorConfig(bus=bus, env=ENV, task="p", policy=policy)
    for policy in ("agent:x", "file:p.safetensors", "online:x"):  # D4PG's networks read any env's streams
        assert ActorConfig(bus=bus, env=ENV, task="p", policy=policy).policy == policy
    with pytest.raises(ValueError, match="for a Gymnasium env"):
        ActorConfig(bus=bus, control_period_s=0.05)
    assert ActorConfig(bus=bus, env=ENV, task="p", policy="online:p", control_period_s=0.05).env == ENV


@pytest.mark.parametrize("argv, fragment", [
    (["actor", "--env", "NoSuchEnv-v0", "--policy", "online:p"], "env 'NoSuchEnv-v0'"),
    (["actor", "--env", ENV, "--policy", "no_such_module_here:make"], "cannot import"),
    (["actor", "--env", ENV, "--policy", "expert"], "runs in the cage only"),
    (["actor", "--task", "InvertedPendulum-v5"], "the cage's tasks are"),
    (["eval", "--env", ENV, "--policy", "my_lab_policies:no_act"], "has no act(observation)"),
], ids=["unknown-env", "unknown-policy", "cage-policy", "task-without-env", "eval-bad-policy"])
def test_plugin_cli_refusals_are_one_line_and_exit_2(user_code, argv, fragment, capsys):
    assert flywheel([*argv, "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"flywheel {argv[0]}: ") and err.count("\n") == 1 and fragment in err, err


# --- the online learner's inputs from a recorded spec ------------------------------------------------


def test_plugin_features_and_actions_from_the_recorded_spec():
    pytest.importorskip("torch")
    from actors.policies.agent import EnvSpec
    from actors.policies.online import OnlinePolicy
    from learner.online.networks import (OnlineActorConfig, OnlineActorNet, StateFeatures, actor_from_safetensors,
                                         actor_to_safetensors, features_of_streams)
    from learner.online.service import spec_problems, unit_actions

    env = plugins.make_env(ENV)
    start = next(run_episode(env, _Zero(), actor_id="a0", seed=0))
    features = features_of_streams(start.streams)
    assert features.parts == (("state", (0, 1, 2, 3)),) and features.dim == 4
    assert features({"state": np.arange(8.0).reshape(2, 4)}).tolist() == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert spec_problems(start, features, 1) == []
    assert spec_problems(start, features, 7) == ["action_dim 1 != the learner's 7"]
    assert "does not hold" in spec_problems(start, StateFeatures(streams=(("state", (9,)),)), 1)[0]

    # [-3, 3] -> [-1, 1] for the learner, and back for the actor: 1.5 -> 0.5 -> 1.5
    assert unit_actions(np.array([[1.5], [-3.0], [3.0], [9.0]], np.float32), start).ravel().tolist() == [0.5, -1, 1, 1]
    online = OnlinePolicy.__new__(OnlinePolicy)
    online.env_spec = EnvSpec.of(env)
    assert online._to_env(np.array([0.5], np.float32)).tolist() == [1.5]

    # the weights carry the streams; the cage's features read exactly as before ("streams" left out)
    config = OnlineActorConfig("sac", 1, (8,), features)
    tensors = {k: v for k, v in OnlineActorNet(config).state_dict().items()}
    net = actor_from_safetensors(actor_to_safetensors(config, tensors), 1 << 20)
    assert net.config == config
    cage = StateFeatures((0, 1), (2,))
    assert cage.to_json_dict() == {"proprio_indices": [0, 1], "privileged_indices": [2]}
    assert StateFeatures(**cage.to_json_dict()) == cage
    with pytest.raises(ValueError, match="not proprio or privileged"):
        StateFeatures(streams=(("proprio", (0,)),))
    with pytest.raises(ValueError, match="no 1-D state stream"):
        features_of_streams([s for s in sample_start().streams if s.kind == "camera"])


class _Zero:
    name = "zero"

    def reset(self, seed):
        pass

    def act(self, observation):
        return np.zeros(1, np.float32)


def test_plugin_episode_end_is_unchanged():
    assert "action_low" not in {f.name for f in dataclasses.fields(EpisodeEnd)}
    assert {"action_low", "action_high"} <= {f.name for f in dataclasses.fields(EpisodeStart)}


def test_plugin_env_in_flywheel_up_toml_plans_env_actors_and_the_online_learner(tmp_path):
    from deploy.up import config_from_toml, plan

    config = config_from_toml(textwrap.dedent(f"""
        env = "{ENV}"
        [sketcher]
        enabled = false
        [reward]
        enabled = false
        [learner]
        kind = "online"
        method = "sac-demo"
        [[actors]]
        policy = "online"
        episodes = "forever"
        count = 2
    """))
    assert config.task == ENV  # its episodes go under the env's id
    specs = {s.name: s.argv for s in plan(config, tmp_path)}
    assert set(specs) == {"storage", "learner", "actor-0", "actor-1"}
    assert specs["learner"][:6] == ("online", "serve", "--policy-name", ENV, "--task", ENV)
    actor = specs["actor-1"]
    assert actor[actor.index("--env") + 1] == ENV and actor[actor.index("--policy") + 1] == f"online:{ENV}"
    with pytest.raises(ValueError, match="turn off"):
        config_from_toml(f'env = "{ENV}"\n[[actors]]\npolicy = "online"\n')
    # the paper's loop on the env: people's sketches (no oracle), the reward service, D4PG, agent actors
    d4pg = config_from_toml(textwrap.dedent(f"""
        env = "{ENV}"
        [sketcher]
        enabled = false
        [[actors]]
        policy = "agent"
        episodes = "forever"
    """))
    specs = {s.name: s.argv for s in plan(d4pg, tmp_path)}
    assert set(specs) == {"storage", "reward", "learner", "actor-0"}
    assert specs["reward"][:3] == ("reward", "--tasks", ENV)
    learner = specs["learner"]
    assert learner[:5] == ("learner", "--policy-name", ENV, "--task", ENV)
    assert learner[learner.index("--reward-source") + 1] == f"annotation:{ENV}:latest"
    actor = specs["actor-0"]
    assert actor[actor.index("--env") + 1] == ENV and actor[actor.index("--policy") + 1] == f"agent:{ENV}"
    with pytest.raises(ValueError, match="not 'intervene'"):
        config_from_toml(f'env = "{ENV}"\n[sketcher]\nenabled = false\n[[actors]]\npolicy = "intervene"\n')
    with pytest.raises(ValueError, match="not 'expert'"):
        config_from_toml(f'env = "{ENV}"\n[sketcher]\nenabled = false\n[reward]\nenabled = false\n'
                         '[learner]\nkind = "online"\n[[actors]]\npolicy = "expert"\n')
