"""The D4PG learner and the reward service on your own env (docs/PLUGINS.md), piece by piece: their inputs
built from a recorded spec (every value of the 1-D streams, the action width and bounds), the configs
round trip and carry the streams an actor needs, hostile configs refused, the cage's configs, weights
files, checkpoints and reward models unchanged (read and acting as before these existed), and a policy
refused by an env whose spec is not the one it was trained on."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch

from actors import plugins
from actors.cage import CageEnv
from actors.policies.agent import AgentPolicy, EnvSpec
from actors.runner import run_episode
from deploy.cli import main as flywheel
from learner.d4pg.checkpoint import load_latest_checkpoint, save_checkpoint
from learner.d4pg.config import AgentConfig, to_env_actions, unit_actions, vector_streams_of
from learner.d4pg.data import to_learner_batch
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.main import agent_for_spec
from learner.d4pg.service import CheckpointMismatch, LearnerConfig, LearnerService, layout_of
from learner.d4pg.weights import policy_from_safetensors, policy_to_safetensors
from reward_service.networks import RewardModelConfig, build_reward_model, predict_rewards, shape_problem
from reward_service.service import LayoutError, model_config_for_spec
from reward_service.training import load_reward_model, reward_model_from_bytes, reward_model_to_bytes, train_reward_model
from tests.inprocess import running_storage
from tests.samples import start as sample_start
from wire.bus import BusConfig
from wire.cli import UserError
from wire.messages import StepType, TrainingBatch
from wire.policy_weights import WeightsError

ENV = "InvertedPendulum-v5"
ROOT = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).resolve().parent / "fixtures"
CAGE = json.loads((FIXTURES / "cage_layouts.json").read_text())
"""Observations and what the cage's networks made of them, recorded before streams and action bounds existed:
a reward model's predictions (fixtures/cage_reward_model), a committed policy file's first action, a
checkpoint's (fixtures/cage_d4pg_checkpoint)."""
CLI_AGENT = AgentConfig(recurrent=False, batch_size=8, sequence_length=6, torso_dim=16, core_dim=16, embed_dim=8)
MAX = 64 << 20


class _Hold:
    name = "hold"

    def __init__(self, width: int) -> None:
        self.width = width

    def reset(self, seed):
        pass

    def act(self, observation):
        return np.zeros(self.width, np.float32)


def _start_of(env, width: int):
    return next(run_episode(env, _Hold(width), actor_id="a0", seed=0))


@pytest.fixture(scope="module")
def pendulum():
    env = plugins.make_env(ENV)
    yield env, _start_of(env, 1)
    env.close()


@pytest.fixture(scope="module")
def cage():
    env = CageEnv("lift_green", cameras=())
    yield env, _start_of(env, 7)
    env.close()


def _pendulum_agent(pendulum) -> AgentConfig:
    return agent_for_spec(CLI_AGENT, pendulum[1])[0]


# --- inputs from the recorded spec ---------------------------------------------------------------------


def test_plugin_d4pg_inputs_and_actions_come_from_the_recorded_spec(pendulum, cage):
    agent, all_filter = agent_for_spec(CLI_AGENT, pendulum[1])
    assert (agent.streams, agent.state_dim, agent.input_keys) == ((("state", 4),), 4, ("state",))
    assert (agent.action_dim, agent.action_low, agent.action_high) == (1, (-3.0,), (3.0,))
    assert all_filter == f"env_name = '{ENV}' AND complete"
    # the cage's layout: the very config and every episode, as before
    same, everything = agent_for_spec(CLI_AGENT, cage[1])
    assert same is CLI_AGENT and everything == "complete"
    assert dict(vector_streams_of(cage[1].streams)) == {"proprio": 24, "privileged": 60}
    # the sampler asks for the streams the networks read; the cage's request is what it always was
    bus = BusConfig(connect=("tcp/127.0.0.1:7447",))
    request = LearnerConfig(bus=bus, task=ENV, agent=agent, all_filter=all_filter).sampler()
    assert request["streams"] == ["state"] and request["all_filter"] == all_filter
    assert LearnerConfig(bus=bus, agent=CLI_AGENT).sampler() == {
        "task_filter": "task = 'lift_green' AND complete", "task_share": 0.25, "batch_size": 8, "sequence_length": 6,
        "reward_source": "env", "streams": ["proprio", "privileged"], "seed": 0}
    assert layout_of(agent) != layout_of(CLI_AGENT)  # a checkpoint of the one is refused for the other


@pytest.mark.parametrize("change, fragment", [
    (dict(state_inputs="relative"), "--state-inputs relative reads the cage's proprio and privileged layouts only"),
    (dict(variant="pixel"), "the pixel variant reads the cage's cameras and proprio only"),
])
def test_plugin_d4pg_what_reads_the_cage_layouts_only_is_refused_in_one_line(pendulum, change, fragment):
    with pytest.raises(UserError) as e:
        agent_for_spec(AgentConfig(**{**CLI_AGENT.to_json_dict(), **change}), pendulum[1])
    assert fragment in str(e.value) and "streams state[4], 1 actions" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="relative"):
        AgentConfig(streams=(("state", 4),), state_inputs="relative")


def test_plugin_d4pg_spec_without_a_vector_stream_is_refused():
    cameras_only = sample_start(streams=tuple(s for s in sample_start().streams if s.kind == "camera"))
    with pytest.raises(UserError, match="at least one 1-D stream"):
        agent_for_spec(CLI_AGENT, cameras_only)


def test_plugin_d4pg_learns_in_unit_actions_and_acts_in_the_envs(pendulum):
    agent = _pendulum_agent(pendulum)
    low, high = agent.action_low, agent.action_high
    actions = np.array([[[-3.0], [1.5]], [[3.0], [0.0]]], np.float32)
    unit = unit_actions(actions, low, high)
    assert unit.ravel().tolist() == [-1.0, 0.5, 1.0, 0.0]
    assert np.allclose(to_env_actions(unit, low, high), actions)
    cage = np.linspace(-1, 1, 7).astype(np.float32)
    assert unit_actions(cage, (-1.0,) * 7, (1.0,) * 7) is cage and to_env_actions(cage, (), ()) is cage

    b, t = 8, 6
    rng = np.random.default_rng(0)
    step_type = np.full((b, t), StepType.MID, np.uint8)
    step_type[:, 0] = StepType.FIRST
    batch = TrainingBatch(batch_id=0, episode_ids=tuple(f"{i:032x}" for i in range(b)), start_steps=(0,) * b,
                          task_rows=2, reward_source="env", step_type=step_type,
                          reward=rng.uniform(0, 1, (b, t)).astype(np.float32), discount=np.ones((b, t), np.float32),
                          action=rng.uniform(-3, 3, (b, t, 1)).astype(np.float32), mask=np.ones((b, t), np.uint8),
                          observations={"state": rng.normal(size=(b, t, 4))})
    learner_batch = to_learner_batch(batch, low, high)
    assert np.abs(learner_batch["action"]).max() <= 1.0 and np.abs(learner_batch["action"]).max() > 0.5
    learner = D4PGLearner(agent, seed=0)
    metrics = learner.step(learner_batch)
    assert all(np.isfinite(v) for v in metrics.values())


# --- weights: what an actor needs, round trips, hostile configs ---------------------------------------


def test_plugin_d4pg_weights_carry_the_streams_and_the_actor_acts_in_the_envs_bounds(pendulum):
    env, _ = pendulum
    agent = _pendulum_agent(pendulum)
    assert AgentConfig.from_json_dict(json.loads(json.dumps(agent.to_json_dict()))) == agent
    data = policy_to_safetensors(D4PGLearner(agent, seed=1))
    meta = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])["__metadata__"]
    carried = json.loads(meta["config"])
    assert (carried["streams"], carried["action_low"], carried["action_high"]) == ([["state", 4]], [-3.0], [3.0])
    policy = policy_from_safetensors(data, MAX)
    assert policy.config == agent

    actor = AgentPolicy("pend", None, None, env_spec=EnvSpec.of(env))
    assert actor.act(np.zeros(4)).tolist() == [0.0]  # no weights yet: holds still (the middle of [-3, 3])
    actor._net = actor._build_checked(policy)
    actor.reset(0)
    obs, _ = env.reset(seed=0)
    action = actor.act(obs)  # the plain Box observation is the stream "state"
    with torch.no_grad():
        unit = policy.step({"state": torch.as_tensor(obs).unsqueeze(0)}, [])[0][0].numpy()
    assert action.shape == (1,) and -3.0 <= action[0] <= 3.0 and np.isclose(action[0], 3.0 * unit[0], atol=1e-6)


def _with_config(data: bytes, **changes) -> bytes:
    meta = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])["__metadata__"]
    config = {**json.loads(meta["config"]), **changes}
    return safetensors.torch.save(safetensors.torch.load(data), metadata={**meta, "config": json.dumps(config)})


def test_plugin_d4pg_a_checkpoint_of_other_inputs_is_refused_not_resumed(pendulum, tmp_path, port):
    save_checkpoint(tmp_path / "ckpt", D4PGLearner(_pendulum_agent(pendulum), seed=0))
    with running_storage(tmp_path / "nes", port, "ckpt") as storage:
        config = LearnerConfig(bus=storage.client_bus, agent=CLI_AGENT, checkpoint_dir=tmp_path / "ckpt")
        with pytest.raises(CheckpointMismatch) as e:
            LearnerService(config, storage.session)
    assert "networks read state[4] and act with 1 actions, not this task's proprio[24], privileged[60] and 7" \
        in str(e.value) and "--checkpoint-dir" in str(e.value)


@pytest.mark.parametrize("changes", [
    dict(streams="state"),
    dict(streams=[["state"]]),
    dict(streams=[["state", 4, 1]]),
    dict(streams=[["state", 0]]),
    dict(streams=[["state", 4.0]]),
    dict(streams=[["state", True]]),
    dict(streams=[["state", 10 ** 9]]),
    dict(streams=[["../etc", 4]]),
    dict(streams=[[7, 4]]),
    dict(streams=[["state", 4], ["state", 4]]),
    dict(streams=[[f"s{i}", 1] for i in range(1000)]),
    dict(streams=[[f"s{i}", 65536] for i in range(64)]),
    dict(action_low=[-3.0, -3.0]),
    dict(action_low=[float("nan")]),
    dict(action_low=["-3"]),
    dict(action_low=[3.0], action_high=[-3.0]),
    dict(action_low=[-1e300], action_high=[1e300]),
    dict(action_high=[]),
    dict(variant="pixel"),
    dict(state_inputs="relative"),
], ids=lambda c: json.dumps(c)[:60])
def test_plugin_d4pg_hostile_stream_and_bound_configs_are_weights_errors(pendulum, changes):
    data = policy_to_safetensors(D4PGLearner(_pendulum_agent(pendulum), seed=0))
    with pytest.raises(WeightsError):
        policy_from_safetensors(_with_config(data, **changes), MAX)
    actor = AgentPolicy("p", None, None, env_spec=EnvSpec.of(pendulum[0]))
    from wire import codec
    from wire.messages import PolicyWeights

    actor._offer(codec.encode(PolicyWeights.from_bytes("p", 1, 1, _with_config(data, **changes))))
    actor.reset(0)  # refused, counted, never raised: the actor keeps holding still
    assert actor.version == 0 and actor.rejected == 1


def test_plugin_d4pg_a_policy_refuses_an_env_whose_spec_is_not_its_own(pendulum, cage):
    pend_env, _ = pendulum
    pend = _pendulum_agent(pendulum)
    cases = [
        (pend, EnvSpec.of(cage[0]), "state of 4 values != the env's no such stream"),
        (CLI_AGENT, EnvSpec.of(pend_env), "proprio of 24 values != the env's no such stream"),
        (pend, EnvSpec.of(plugins.make_env("Pendulum-v1")), "state of 4 values != the env's [3]"),
        (AgentConfig(**{**pend.to_json_dict(), "action_low": [-1.0], "action_high": [1.0]}), EnvSpec.of(pend_env),
         "actions in [-1] .. [1] != the env's [-3] .. [3]"),
    ]
    for config, spec, fragment in cases:
        net = policy_from_safetensors(policy_to_safetensors(D4PGLearner(config, seed=0)), MAX)
        with pytest.raises(WeightsError, match="does not fit this actor's env") as e:
            AgentPolicy("p", None, None, env_spec=spec)._build_checked(net)
        assert fragment in str(e.value), str(e.value)


@pytest.fixture
def pendulum_file(pendulum, tmp_path):
    learner = D4PGLearner(_pendulum_agent(pendulum), seed=2)
    learner.steps = 7
    path = tmp_path / "pend.safetensors"
    path.write_bytes(policy_to_safetensors(learner))
    return path


@pytest.mark.parametrize("argv, fragment", [
    (["eval", "--env", "Pendulum-v1", "--policy", "file:{pend}"], "state of 4 values != the env's [3]"),
    (["actor", "--env", ENV, "--policy", "file:{cage}"], "proprio of 24 values != the env's no such stream"),
    (["eval", "--policy", "file:{pend}"], "state of 4 values != the env's no such stream"),
], ids=["eval-other-env", "actor-cage-file-on-pendulum", "eval-pendulum-file-in-the-cage"])
def test_plugin_d4pg_policy_files_of_another_env_are_refused_in_one_line(pendulum_file, argv, fragment, capsys):
    cage_file = ROOT / CAGE["policy_file"]
    argv = [a.format(pend=pendulum_file, cage=cage_file) for a in argv]
    assert flywheel([*argv, "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"flywheel {argv[0]}: ") and err.count("\n") == 1 and fragment in err, err


def test_plugin_d4pg_policy_file_runs_on_its_env(pendulum_file):
    env = plugins.make_env(ENV)
    policy = AgentPolicy.from_file(str(pendulum_file), env_spec=EnvSpec.of(env))
    messages = list(run_episode(env, policy, actor_id="a0", seed=0, task=ENV))
    assert messages[0].policy_version == 7 and json.loads(messages[0].policy_config_json)["config"]["streams"] == [
        ["state", 4]]
    actions = np.concatenate([m.action for m in messages[1:-1]])
    assert np.abs(actions).max() <= 3.0
    env.close()


# --- the cage's configs, files and checkpoints, unchanged -------------------------------------------


def same_floats(got, recorded) -> None:
    """What a stored file computes now against what it computed when recorded: equal up to float32 rounding.
    Bit for bit only holds on one CPU: torch picks its matmul kernels by the instruction set (a CI run's
    figures were bit-identical; on another machine the 5th action differed by 1.2e-7)."""
    np.testing.assert_allclose(np.asarray(got, np.float64), np.asarray(recorded, np.float64), rtol=1e-5, atol=1e-6)


def test_plugin_d4pg_cage_configs_read_and_act_as_before():
    assert not {"streams", "action_low", "action_high"} & set(AgentConfig().to_json_dict())
    obs = {k: torch.tensor(v[:1], dtype=torch.float32) for k, v in CAGE["observations"].items()}
    policy = policy_from_safetensors((ROOT / CAGE["policy_file"]).read_bytes(), MAX)
    assert policy.config.streams == () and policy.config.action_bounds() == ((-1.0,) * 7, (1.0,) * 7)
    with torch.no_grad():
        same_floats(policy.step(obs, [])[0][0], CAGE["policy_action_of_first_step"])
    agent = AgentPolicy.from_file(str(ROOT / CAGE["policy_file"]), env_spec=EnvSpec.of(CageEnv("lift_green", cameras=())))
    same_floats(agent.act({k: v[0].numpy() for k, v in obs.items()}), CAGE["policy_action_of_first_step"])


def test_plugin_d4pg_cage_checkpoint_resumes_as_before(tmp_path):
    shutil.copytree(FIXTURES / "cage_d4pg_checkpoint", tmp_path / "ckpt")
    learner = load_latest_checkpoint(tmp_path / "ckpt")
    assert learner.config.streams == () and learner.config.input_keys == ("proprio", "privileged")
    obs = {k: torch.tensor(v[:1], dtype=torch.float32) for k, v in CAGE["observations"].items()}
    with torch.no_grad():
        same_floats(learner.policy.step(obs, [])[0][0], CAGE["checkpoint_action_of_first_step"])


# --- the reward service ----------------------------------------------------------------------------


def test_plugin_reward_network_from_the_recorded_spec(pendulum, cage):
    config = model_config_for_spec("state", pendulum[1])
    assert (config.streams, config.input_keys, config.vector_dim) == ((("state", 4),), ("state",), 4)
    assert model_config_for_spec("state", cage[1]) == RewardModelConfig()
    assert model_config_for_spec("pixel", cage[1]) == RewardModelConfig(variant="pixel")
    assert model_config_for_spec("state", None) == RewardModelConfig()
    with pytest.raises(LayoutError, match="the pixel reward network reads the cage's cameras") as e:
        model_config_for_spec("pixel", pendulum[1])
    assert "\n" not in str(e.value)
    assert RewardModelConfig.from_json_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    for bad in (dict(streams=[["state", 0]]), dict(streams=[["a", 1], ["a", 1]]), dict(streams="state"),
                dict(streams=[["state", 4]], variant="pixel"), dict(streams=[["state", 4]], proprio_features=[0])):
        with pytest.raises(ValueError):
            RewardModelConfig.from_json_dict({**config.to_json_dict(), **bad})


def test_plugin_reward_model_trains_saves_and_annotates_on_the_envs_streams(pendulum, tmp_path):
    env, start = pendulum
    config = model_config_for_spec("state", start)
    examples = []
    for seed in range(6):
        messages = list(run_episode(env, _Hold(1), actor_id="a0", seed=seed))
        state = np.concatenate([m.observations["state"] for m in messages[1:-1]])
        sketch = np.clip(1 - np.abs(state[:, 1]) / 0.2, 0, 1)
        examples.append(({"state": state}, sketch))
    model, report = train_reward_model(examples, config, steps=30, seed=0)
    assert report.steps == 30
    again = reward_model_from_bytes(reward_model_to_bytes(model), config)
    rewards = predict_rewards(again, examples[0][0])
    assert rewards.shape == (len(examples[0][1]),) and np.isfinite(rewards).all() and ((rewards >= 0) & (rewards <= 1)).all()
    # another env's episode under the same name: not read, with the reason
    other = {"state": np.zeros((5, 3))}
    assert shape_problem(config, other) == "stream 'state' of shape [3], the model reads state[4]"
    with pytest.raises(ValueError, match="the model reads state"):
        predict_rewards(again, other)


def test_plugin_reward_cage_model_loads_and_predicts_as_before():
    directory = FIXTURES / "cage_reward_model"
    model = load_reward_model(directory)
    assert model.config.streams == () and model.config.input_keys == ("proprio", "privileged")
    assert model.config.to_json_dict() == json.loads((directory / "config.json").read_text())
    obs = {k: np.asarray(v, np.float32) for k, v in CAGE["observations"].items()}
    same_floats(predict_rewards(model, obs), CAGE["reward_predictions"])
    assert set(build_reward_model(model.config).state_dict()) == set(model.state_dict())
