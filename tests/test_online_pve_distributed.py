"""SAC-PVE distributed: the encoder's weights travel with the online actor's, validated like them; the service
featurises stored frames exactly as the actor does live; a checkpoint refuses another encoder; and, as processes,
`flywheel online serve --encoder` with an `online:` actor running the encoded policy it received over the bus."""

from __future__ import annotations

import json

import numpy as np
import pytest
import safetensors.torch
import torch

from actors.cage import CageEnv
from actors.policies.agent import EnvSpec
from actors.policies.experts import EXPERTS
from actors.policies.online import OnlinePolicy
from actors.runner import observation_streams, run_episode
from deploy import cli
from learner.online.cage import cage_encoder, robot_features
from learner.online.checkpoint import CheckpointMismatch
from learner.online.config import method_config
from learner.online.loop import _episode
from learner.online.networks import actor_from_safetensors
from learner.online.sac import OnlineLearner
from learner.online.service import OnlineLearnerService, OnlineServiceConfig, episode_transitions, spec_problems
from tests.cluster import Cluster, wait_for
from tests.inprocess import running_storage
from tests.pve_fixtures import encoders  # noqa: F401 (a fixture)
from tests.test_nes_processes import wait_exit, wait_ready
from wire.episode_file import read_episode_file, write_episode_file
from wire.keys import Keys
from wire.messages import EpisodeEnd, EpisodeStart, PolicyWeights, StepBatch
from wire.policy_weights import WeightsError

CAMERAS = ("front_left", "wrist")
MAX = 64 << 20


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def _learner(encoder_dir, method: str = "sac-stir2"):
    config = method_config(method, hidden_dims=(16, 16), encoder=str(encoder_dir))
    frozen = cage_encoder(config)
    learner = OnlineLearner(config, frozen.dim, 7)
    learner.set_normaliser(np.linspace(-1, 1, frozen.dim), np.full(frozen.dim, 2.0))
    return learner, frozen


@pytest.mark.parametrize("method", ["sac-stir2", "ddpg-r2"])
def test_pve_actor_weights_carry_the_encoder_and_act_like_the_learner(encoders, method):
    learner, frozen = _learner(encoders[0], method)
    net = actor_from_safetensors(learner.actor_safetensors(frozen), MAX)
    assert net.config.features == frozen.spec and not any(p.requires_grad for p in net.encoder.parameters())
    for name, value in frozen.encoder.state_dict().items():
        assert torch.equal(net.encoder.state_dict()[name], value), name
    env = CageEnv("reach", cameras=CAMERAS)
    obs, _ = env.reset(seed=5)
    for _ in range(3):
        features = net.features(observation_streams(obs))  # the actor's side: the encoder runs on its frames
        np.testing.assert_allclose(features, frozen(obs), atol=1e-6)
        np.testing.assert_allclose(net.act(features, explore=False, rng=np.random.default_rng(0)),
                                   learner.act(frozen(obs), explore=False), atol=1e-5)
        obs = env.step(env.action_space.sample())[0]
    env.close()


def test_pve_actor_weights_with_a_bad_encoder_or_an_env_without_its_cameras_are_refused(encoders):
    learner, frozen = _learner(encoders[0])
    good = learner.actor_safetensors(frozen)
    tensors = safetensors.torch.load(good)
    meta = json.loads(good[8:8 + int.from_bytes(good[:8], "little")])["__metadata__"]
    config = json.loads(meta["config"])

    def refused(data: bytes, match: str) -> None:
        with pytest.raises(WeightsError, match=match):
            actor_from_safetensors(data, MAX)

    def with_config(change) -> bytes:
        c = json.loads(json.dumps(config))
        change(c)
        return safetensors.torch.save(tensors, metadata={**meta, "config": json.dumps(c)})

    refused(safetensors.torch.save({k: v for k, v in tensors.items() if k != "encoder.project.weight"}, metadata=meta),
            "missing")
    refused(safetensors.torch.save({**tensors, "encoder.project.weight": tensors["encoder.project.weight"][:, :-1].contiguous()},
                                   metadata=meta), "shape")
    nan = {**tensors, "encoder.norm.weight": tensors["encoder.norm.weight"].clone()}
    nan["encoder.norm.weight"][0] = float("nan")
    refused(safetensors.torch.save(nan, metadata=meta), "non-finite values in .'encoder.norm.weight'")
    refused(with_config(lambda c: c["features"]["encoder"].update(channels=[4096, 4096])), "over the limit")
    refused(with_config(lambda c: c["features"].update(cameras=["back_left"])), "cameras must be distinct ones of")
    refused(with_config(lambda c: c["features"].update(encoder_sha256="0" * 12)), "sha256")
    # an actor whose env does not render the encoder's cameras refuses the weights rather than act blind
    weights = PolicyWeights.from_bytes("reach", 5, 5, good)
    blind = OnlinePolicy("reach", None, None, env_spec=EnvSpec.of(CageEnv("reach", cameras=("wrist",))))
    with pytest.raises(WeightsError, match="camera 'front_left' is not recorded"):
        blind._build(weights)
    sighted = OnlinePolicy("reach", None, None, env_spec=EnvSpec.of(CageEnv("reach", cameras=CAMERAS)))
    assert sighted._build(weights).config.features == frozen.spec


def test_pve_stored_frames_give_the_in_process_features(encoders, tmp_path):
    """An expert episode with cameras, through the actors' runner and an episode file, featurised by the service's
    code, equals the in-process loop's live features: the stored frames are the rendered ones."""
    frozen = cage_encoder(method_config("sac-demo", encoder=str(encoders[0])))
    env, seed = CageEnv("reach", cameras=CAMERAS), 11
    msgs = list(run_episode(env, EXPERTS["reach"](seed=seed), actor_id="a", seed=seed))
    start, end = msgs[0], msgs[-1]
    assert isinstance(start, EpisodeStart) and isinstance(end, EpisodeEnd)
    assert spec_problems(start, frozen, 7) == []
    path = write_episode_file(tmp_path / "e.mcap", start, [m for m in msgs if isinstance(m, StepBatch)], end)
    feats, actions, rewards, _ = episode_transitions(read_episode_file(path), frozen)
    expert = EXPERTS["reach"](seed=seed)
    expert.reset(seed)
    ref = _episode(env, lambda obs, _features, _frames: expert.act(obs), frozen, seed)
    assert feats.shape == ref[0].shape == (len(actions) + 1, 2 * 8 + robot_features.dim)
    np.testing.assert_allclose(feats, ref[0], atol=1e-5)
    np.testing.assert_allclose(actions, ref[1], atol=1e-6)
    blind = CageEnv("reach", cameras=())
    start_blind = next(iter(run_episode(blind, EXPERTS["reach"](seed=1), actor_id="b", seed=1)))
    assert any("camera 'front_left' is not recorded" in p for p in spec_problems(start_blind, frozen, 7))
    env.close()
    blind.close()


TINY = dict(hidden_dims=(8, 8), num_initial_demos=2, random_interactions=30, pretrain_updates=5, batch_size=8,
            replay_ratio=1.0, replay_capacity=10_000)


def _service(storage, encoder_dir, **overrides) -> OnlineLearnerService:
    online = method_config("ddpg-r2", encoder=str(encoder_dir), **TINY)
    config = OnlineServiceConfig(bus=storage.client_bus, online=online, features=cage_encoder(online), publish_every=5,
                                 poll_interval_s=0.01, **overrides)
    return OnlineLearnerService(config, storage.session)


def _step_until_published(service: OnlineLearnerService, most: int = 500) -> None:
    for _ in range(most):
        service.step()
        if service.published:
            return
    raise AssertionError("the online learner never published")


def test_pve_service_learns_from_stored_frames_and_an_actor_runs_the_encoded_policy_it_received(encoders, tmp_path, port):
    ckpt = tmp_path / "ckpt"
    with running_storage(tmp_path / "nes", port, "pve") as storage:
        demo = storage.deliver("demo", 3, policy="expert", cameras=CAMERAS)
        storage.deliver("o0", 1, policy="online:reach", cameras=CAMERAS)  # no weights yet: version 0, random
        service = _service(storage, encoders[0], checkpoint_dir=ckpt)
        try:
            _step_until_published(service)
            assert service.counts["demos"] == sum(demo.successes) >= 2 and service.counts["bad_episodes"] == 0
            buf = service.trainer.agent_buffer
            assert buf.obs.shape[1] == 2 * 8 + robot_features.dim and np.isfinite(buf.obs[: len(buf)]).all()
            assert service.version == 5
            # a late-joining actor fetches v5 by query, the encoder inside; then runs an episode with it
            agent = OnlinePolicy("reach", storage.session, Keys("pve"),
                                 env_spec=EnvSpec.of(CageEnv("reach", cameras=CAMERAS)))
            try:
                assert agent.version == 5 and agent.rejected == 0
                assert agent._net.config.features == service.config.features.spec
            finally:
                agent.close()
            storage.deliver("o1", 1, policy="online:reach", cameras=CAMERAS)
            rows = storage.metadata.query("SELECT policy_version FROM episodes WHERE actor_id = 'o1'").rows
            assert [int(r[0]) for r in rows] == [5]  # the episode ran the broadcast encoded policy
            for _ in range(200):
                service.step()
                if service.counts["agent_episodes"]:
                    break
            assert service.counts["agent_episodes"] == 1 and service.counts["bad_episodes"] == 0
        finally:
            service.close()
        assert any(ckpt.iterdir())
        with pytest.raises(CheckpointMismatch, match="encoder_sha256"):  # the same checkpoints, another encoder
            _service(storage, encoders[1], checkpoint_dir=ckpt, learner_id="online-1")
        resumed = _service(storage, encoders[0], checkpoint_dir=ckpt, learner_id="online-2")  # the same: resumes
        try:
            assert resumed.resumed_from is not None
            assert resumed.resumed_from.updates == service.version - service.base_version >= 5  # the last broadcast's
        finally:
            resumed.close()


@pytest.mark.parametrize("task, encoder, extra, message", [
    ("reach", "missing", (), "No such file"),
    ("reach", "v1", ("--encoder-cameras", "back_left"), "was trained on front_left, wrist, not on back_left"),
    ("pendulum", "v1", (), "--encoder: the distributed learner reads an encoder's features on the cage's reach, push_button"),
])
def test_pve_serve_refuses_an_unusable_encoder_in_one_line_before_the_bus(encoders, tmp_path, capsys, port, task,
                                                                           encoder, extra, message):
    path = encoders[0] if encoder == "v1" else tmp_path / "nowhere"
    rc = cli.main(["online", "serve", "--task", task, "--encoder", str(path), *extra, "--namespace", "pve",
                   "--connect", f"tcp/127.0.0.1:{port}"])  # nothing listens there: refused before any connection
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("flywheel online: ") and message in err and "\n" not in err, err


# --- processes ------------------------------------------------------------------------------------------

SERVE = ("--method", "ddpg-r2", "--hidden", "8,8", "--demos", "1", "--random-steps", "20", "--pretrain-updates", "5",
         "--replay-ratio", "8", "--set", "batch_size=8", "--publish-every", "5", "--seed", "0")


def _serve(c: Cluster, log_name: str, encoder_dir, ckpt, *extra: str):
    return c._spawn(["online", "serve", "--policy-name", "reach", "--task", "reach", *SERVE, "--encoder", str(encoder_dir),
                     "--checkpoint-dir", str(ckpt), *extra, "--namespace", c.namespace, "--connect", c.endpoint], log_name)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_pve_serve_and_online_actors_as_processes_run_the_encoded_policy(encoders, tmp_path):
    c, ckpt = Cluster(tmp_path), tmp_path / "online_ckpt"
    try:
        c.storage()
        wait_ready(c)
        c.actor("demo", 2, policy="expert", seed=1000, cameras=",".join(CAMERAS))
        c.actor("explorer", "forever", policy="online:reach", seed=2000, cameras=",".join(CAMERAS))
        learner = _serve(c, "online-a", encoders[0], ckpt)
        wait_for(lambda: "reading encoder" in c.log("online-a") and "published reach v" in c.log("online-a"), 240,
                 "the encoder learner's first broadcast", interval_s=0.5)

        def learned_episodes() -> list:
            return c.rows("SELECT policy_version FROM episodes WHERE actor_id = 'explorer' AND complete "
                          "AND policy_version > 0")
        wait_for(lambda: learned_episodes(), 240, "an explorer episode on a broadcast version", interval_s=0.5)
        assert "rejected weights" not in c.log("explorer")
        c.kill(learner)
        other = _serve(c, "online-b", encoders[1], ckpt)  # the checkpoints were written with another encoder
        assert wait_exit(other, 120, c, "online-b") == 2
        assert "features.encoder_sha256: checkpoint" in c.log("online-b")
    finally:
        c.stop_all()
