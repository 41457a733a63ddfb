"""The D4PG pixel agent on the frozen pre-trained encoder, distributed (`flywheel learner --encoder`): the learner
service trains on the encoder's features of camera frames stored in NES plus proprio, checkpoints name the encoder
(another one is refused on resume), and an `agent:` actor runs the encoded policy it received over the bus, refusing
hostile or mismatched encoder weights while it keeps its policy. Real storage, real Zenoh sessions, real MuJoCo."""

from __future__ import annotations

import json
import logging
import pickle

import numpy as np
import pytest
import safetensors.torch
import torch

from actors.cage import CageEnv
from actors.policies.agent import AgentPolicy, EnvSpec
from actors.runner import observation_streams
from deploy import cli
from learner.d4pg.config import AgentConfig
from learner.d4pg.service import CheckpointMismatch, LearnerConfig, LearnerService
from learner.d4pg.vision import encoder_agent
from learner.pve.training import WEIGHTS_FILE, file_sha256
from tests.cluster import Cluster, wait_for
from tests.inprocess import running_storage
from tests.pve_fixtures import encoders  # noqa: F401 (a fixture)
from tests.test_nes_processes import wait_exit, wait_ready
from wire import codec
from wire.bus import declare_data_publisher
from wire.keys import Keys
from wire.messages import PolicyWeights

CAMERAS = ("front_left", "wrist")
TINY = AgentConfig(recurrent=False, batch_size=4, sequence_length=6, n_step=2, embed_dim=8, torso_dim=16, core_dim=16,
                   num_atoms=11, v_max=10.0, actor_lr=3e-3, critic_lr=3e-3, target_update_period=5, discount=0.5)
"""Tiny and quick to learn: with targets following every 5 updates and discount 0.5, the critic's cross entropy
falls from ~2.39 (near uniform, ln 11 = 2.40) to ~0.2-1.1 in 40 updates on reach's stored rewards (measured)."""

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def _service(storage, encoder_dir, ckpt, **overrides) -> LearnerService:
    agent, weights = encoder_agent(TINY, encoder_dir)
    config = LearnerConfig(bus=storage.client_bus, policy_name="reach", task="reach", agent=agent,
                           image_encoder=weights, checkpoint_dir=ckpt, **{"publish_every": 10, **overrides})
    return LearnerService(config, storage.session)


def _wait(predicate, what: str, timeout_s: float = 10.0) -> None:
    wait_for(predicate, timeout_s, what, interval_s=0.02)


def _forged(weights: PolicyWeights, version: int, change) -> bytes:
    """`weights`' payload as version `version`, its tensors and AgentConfig changed by `change(tensors, config)`."""
    data = weights.safetensors
    meta = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])["__metadata__"]
    tensors, config = safetensors.torch.load(data), json.loads(meta["config"])
    change(tensors, config)
    body = safetensors.torch.save(tensors, metadata={**meta, "config": json.dumps(config)})
    return codec.encode(PolicyWeights.from_bytes("reach", version, version, body))


def _nan_in_encoder(tensors, _config):
    name = next(k for k in tensors if k.startswith("encoder.image_encoder.") and tensors[k].is_floating_point())
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")


def _feature_dim_changed(_tensors, config):  # the config's encoder no longer fits the tensors it carries
    config["image_encoder"]["feature_dim"] = 16


def _encoder_over_the_cap(_tensors, config):
    config["image_encoder"]["channels"] = [4096, 4096]


def _encoder_tensor_missing(tensors, _config):
    del tensors[next(k for k in tensors if k.startswith("encoder.image_encoder."))]


HOSTILE = [(_nan_in_encoder, "non-finite values"), (_feature_dim_changed, "shape"),
           (_encoder_over_the_cap, "over the limit"), (_encoder_tensor_missing, "missing")]


def test_pve_learner_trains_on_stored_frames_and_an_agent_actor_runs_the_encoded_policy(encoders, tmp_path, port, caplog):
    ckpt, keys = tmp_path / "ckpt", Keys("d4pve")
    with running_storage(tmp_path / "nes", port, "d4pve") as storage:
        storage.deliver("demo", 2, policy="expert", cameras=CAMERAS)
        storage.deliver("watch", 1, policy="random_watcher", cameras=CAMERAS)
        service = _service(storage, encoders[0], ckpt)
        try:
            learner = service.learner
            frozen = {k: v.clone() for k, v in learner.critic.encoder.image_encoder.state_dict().items()}
            service.stream.wait_ready(timeout_s=30)
            losses = []
            while learner.steps < 40:
                if service.step():
                    losses.append(service.metrics["critic_loss"])
            assert service.published == 4 and np.isfinite(losses).all()
            assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses  # the critic learns from the features
            after = learner.critic.encoder.image_encoder.state_dict()
            assert all(torch.equal(frozen[k], after[k]) for k in after)  # frozen through 40 updates
            meta = json.loads(sorted(ckpt.glob("ckpt-*"))[-1].joinpath("meta.json").read_text())
            assert meta["config"]["image_encoder_sha256"] == file_sha256(encoders[0] / WEIGHTS_FILE)

            # a late-joining agent: actor fetches v40 over the bus, the encoder inside, and acts as the learner's policy
            env = CageEnv("reach", cameras=CAMERAS)
            agent = AgentPolicy("reach", storage.session, keys, env_spec=EnvSpec.of(env))
            try:
                assert agent.version == 40 and agent.rejected == 0 and agent._net.config == learner.config
                obs, _ = env.reset(seed=3)
                agent.reset(3)
                with torch.no_grad():
                    ours = learner.policy.step({k: torch.from_numpy(np.array(v)).unsqueeze(0)
                                                for k, v in observation_streams(obs).items()
                                                if k in learner.config.input_keys})[0][0].numpy()
                np.testing.assert_allclose(agent.act(obs), ours, atol=1e-5)

                # hostile or mismatched encoder weights, each a newer version on the bus: one log line, refused,
                # the actor keeps v40
                publisher = declare_data_publisher(storage.session, keys.policy("reach"))
                good = codec.decode(service._latest)  # the v40 broadcast itself
                try:
                    for i, (change, message) in enumerate(HOSTILE):
                        caplog.clear()
                        publisher.put(_forged(good, 100 + i, change))
                        _wait(lambda: agent._pending is not None, "the forged weights to arrive")
                        with caplog.at_level(logging.ERROR, logger="actors.policies.agent"):
                            agent.reset(0)
                        assert agent.version == 40 and agent.rejected == i + 1, message
                        lines = [r.getMessage() for r in caplog.records if r.name == "actors.policies.agent"]
                        assert len(lines) == 1 and f"rejected weights v{100 + i}" in lines[0] and message in lines[0], lines
                        assert "\n" not in lines[0]
                        np.testing.assert_allclose(agent.act(obs), ours, atol=1e-5)  # still the policy it had
                finally:
                    publisher.undeclare()
            finally:
                agent.close()
                env.close()
            wrist_only = CageEnv("reach", cameras=("wrist",))
            blind = AgentPolicy("reach", storage.session, keys, env_spec=EnvSpec.of(wrist_only))
            try:  # an actor that renders no front_left refuses the encoded policy rather than act blind
                assert blind.version == 0 and blind.rejected == 1
            finally:
                blind.close()
                wrist_only.close()

            storage.deliver("agent0", 1, policy="agent:reach", cameras=CAMERAS)  # the actor service, as processes run it
            rows = storage.metadata.query("SELECT policy_version FROM episodes WHERE actor_id = 'agent0'").rows
            assert [int(r[0]) for r in rows] == [40]
        finally:
            service.close()

        sha = [file_sha256(e / WEIGHTS_FILE)[:12] for e in encoders]
        with pytest.raises(CheckpointMismatch) as e:  # another encoder
            _service(storage, encoders[1], ckpt, learner_id="learner-1")
        assert f"trained with encoder sha256 {sha[0]} on front_left, wrist; this run has encoder sha256 {sha[1]} on " \
               "front_left, wrist: give the same --encoder" in str(e.value) and "\n" not in str(e.value)
        agent, weights = encoder_agent(TINY, encoders[0], ("wrist",))
        with pytest.raises(CheckpointMismatch, match=f"this run has encoder sha256 {sha[0]} on wrist:"):  # other cameras
            LearnerService(LearnerConfig(bus=storage.client_bus, policy_name="reach", task="reach", agent=agent,
                                         image_encoder=weights, checkpoint_dir=ckpt, learner_id="learner-2"),
                           storage.session)
        with pytest.raises(CheckpointMismatch, match="this run has no pre-trained encoder:"):  # the state agent
            LearnerService(LearnerConfig(bus=storage.client_bus, policy_name="reach", task="reach", agent=TINY,
                                         checkpoint_dir=ckpt, learner_id="learner-3"), storage.session)
        resumed = _service(storage, encoders[0], ckpt, learner_id="learner-4")  # the same encoder resumes
        try:
            assert resumed.learner.steps == 40 and resumed.learner.run_id == learner.run_id
        finally:
            resumed.close()


@pytest.mark.parametrize("encoder, extra, message", [
    ("missing", (), "No such file"),
    ("pickle", (), "not safetensors"),
    ("policy", (), "not a vision encoder file"),
    ("v1", ("--encoder-cameras", "back_left"), "was trained on front_left, wrist, not on back_left"),
    ("v1", ("--state-inputs", "relative"), "--state-inputs relative reads the objects' privileged state"),
    (None, ("--encoder-cameras", "wrist"), "--encoder-cameras: give --encoder too"),
])
def test_pve_learner_cli_refuses_an_unusable_encoder_in_one_line_before_the_bus(encoders, tmp_path, capsys, port,
                                                                                 encoder, extra, message):
    paths = {"v1": encoders[0], "missing": tmp_path / "nowhere", "pickle": tmp_path / "pickle", "policy": tmp_path / "policy"}
    paths["pickle"].mkdir()
    (paths["pickle"] / WEIGHTS_FILE).write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    paths["policy"].mkdir()  # a policy's safetensors where the encoder's belong
    (paths["policy"] / WEIGHTS_FILE).write_bytes(safetensors.torch.save({"w": torch.zeros(2)}, metadata={"format": "flywheel-policy/1"}))
    flags = () if encoder is None else ("--encoder", str(paths[encoder]))
    rc = cli.main(["learner", "--task", "reach", *flags, *extra, "--checkpoint-dir", str(tmp_path / "ckpt"),
                   "--namespace", "d4pve", "--connect", f"tcp/127.0.0.1:{port}"])  # nothing listens: refused before
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("flywheel learner: ") and message in err and "\n" not in err, err
    assert not (tmp_path / "ckpt").exists()


def test_pve_learner_cli_refuses_a_camera_the_store_lacks_in_one_line(encoders, tmp_path, capsys, port):
    with running_storage(tmp_path / "nes", port, "d4lack") as storage:
        storage.deliver("wrist-only", 1, policy="expert", cameras=("wrist",))
        rc = cli.main(["learner", "--task", "reach", "--encoder", str(encoders[0]), "--checkpoint-dir",
                       str(tmp_path / "ckpt"), "--namespace", "d4lack", "--connect", f"tcp/127.0.0.1:{port}"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.startswith("flywheel learner: task reach: its episodes record wrist (episode ")
        assert "not front_left, which the agent reads" in err and "--encoder-cameras" in err and "\n" not in err, err
        assert not (tmp_path / "ckpt").exists()


# --- processes ------------------------------------------------------------------------------------------

LEARN = ("--batch-size", "4", "--sequence-length", "6", "--publish-every", "5", "--log-every", "5")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_pve_learner_and_agent_actors_as_processes_run_the_encoded_policy(encoders, tmp_path):
    c = Cluster(tmp_path, namespace="d4pve")
    try:
        c.storage()
        wait_ready(c)
        c.actor("demo", 2, policy="expert", seed=1000, cameras=",".join(CAMERAS))
        c.actor("agent", "forever", policy="agent:reach", seed=2000, cameras=",".join(CAMERAS))
        learner = c.learner("--encoder", str(encoders[0]), *LEARN)
        wait_for(lambda: "reading encoder" in c.log("learner") and "published reach v" in c.log("learner"), 240,
                 "the encoder learner's first broadcast", interval_s=0.5)
        wait_for(lambda: c.rows("SELECT policy_version FROM episodes WHERE actor_id = 'agent' AND complete "
                                "AND policy_version > 0"), 240, "an agent episode on a broadcast version", interval_s=0.5)
        assert "rejected weights" not in c.log("agent")
        c.kill(learner)
        other = c._spawn(["learner", "--policy-name", "reach", "--task", "reach", "--checkpoint-dir", str(tmp_path / "learner"),
                          "--encoder", str(encoders[1]), *LEARN, "--namespace", c.namespace, "--connect", c.endpoint],
                         "learner-b")  # the checkpoints were written with another encoder
        assert wait_exit(other, 120, c, "learner-b") == 2
        assert "trained with encoder sha256" in c.log("learner-b") and "give the same --encoder" in c.log("learner-b")
    finally:
        c.stop_all()
