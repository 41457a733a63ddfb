"""Checkpoints of the online learner: the save/load round trip, half-written and damaged saves, a config
mismatch, resuming the service against real storage on a thread, and a SIGKILLed `flywheel online serve`
that resumes where its checkpoint left it (versions only rise, no second pre-training)."""

from __future__ import annotations

import dataclasses
import json
import re
import threading

import numpy as np
import pytest
import safetensors.torch
import torch

from learner.checkpoint import checkpoints
from learner.online.checkpoint import (CheckpointMismatch, load_latest_online_checkpoint, restore_trainer,
                                       save_online_checkpoint, trainer_tensors)
from learner.online.config import method_config
from learner.online.cage import state_features
from learner.online.service import OnlineLearnerService, OnlineServiceConfig, checkpoint_identity
from learner.online.trainer import OnlineTrainer
from tests.cluster import Cluster, wait_for
from tests.inprocess import running_storage
from tests.test_nes_processes import wait_exit, wait_ready
from wire import codec
from wire.bus import BusConfig, open_session
from wire.keys import Keys

TINY = dict(hidden_dims=(8, 8), num_initial_demos=2, random_interactions=10, pretrain_updates=3, batch_size=8,
            replay_ratio=1.0, replay_capacity=1000, success_window=5)
OBS, ACT = 5, 2


def _trainer(method: str = "sac-stir2", **overrides) -> OnlineTrainer:
    return OnlineTrainer(method_config(method, **{**TINY, **overrides}), OBS, ACT)


def _episode(rng: np.random.Generator, steps: int = 12):
    return (rng.normal(size=(steps + 1, OBS)).astype(np.float32), rng.uniform(-1, 1, (steps, ACT)).astype(np.float32),
            np.zeros(steps, np.float32), False)


def _trained(method: str = "sac-stir2", updates: int = 6) -> OnlineTrainer:
    """A trainer with demos, agent episodes (some successful), a frozen normaliser and `updates` updates."""
    trainer, rng = _trainer(method), np.random.default_rng(0)
    for _ in range(2):
        trainer.add_demo_episode(*_episode(rng), success=True)
    for i in range(3):
        trainer.add_agent_episode(*_episode(rng), success=bool(i % 2))
        trainer.record_episode(12, bool(i % 2), 0.0)
    trainer.start_training()
    for _ in range(updates):
        trainer.update()
    return trainer


def _identity(trainer: OnlineTrainer) -> dict:
    return {"online": trainer.config.to_json_dict(), "obs_dim": OBS, "action_dim": ACT}


def _save(tmp_path, trainer: OnlineTrainer, **state):
    return save_online_checkpoint(tmp_path, trainer, _identity(trainer), {"version": trainer.summary.updates, **state},
                                  run_id="run-a")


@pytest.mark.parametrize("method", ["sac-stir2", "ddpg-r2"])
def test_round_trip_gives_identical_tensors_and_counters(tmp_path, method):
    trainer = _trained(method)
    assert load_latest_online_checkpoint(tmp_path, _identity(trainer)) is None
    path = _save(tmp_path, trainer, online_steps=17)
    assert path.name == "ckpt-0000000006"
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "tensors.safetensors"]
    saved, layouts = trainer_tensors(trainer)

    fresh = _trainer(method)
    checkpoint = load_latest_online_checkpoint(tmp_path, _identity(fresh))
    assert checkpoint.updates == 6 and checkpoint.service == {"version": 6, "online_steps": 17}
    assert checkpoint.meta["run_id"] == "run-a"
    restore_trainer(fresh, checkpoint)
    loaded, loaded_layouts = trainer_tensors(fresh)
    assert saved.keys() == loaded.keys() and json.loads(json.dumps(layouts)) == loaded_layouts  # (betas: a list)
    for name, value in saved.items():
        assert torch.equal(value, loaded[name]), name
    names = set(saved)
    assert {"normaliser/obs_mean", "normaliser/obs_std", "target_critics/0.net.0.weight", "actor_opt/0/exp_avg"} <= names
    assert ("log_alpha" in names) == method.startswith("sac")
    assert ("value/net.0.weight" in names) == (method == "sac-stir2")  # SAIL's value network (SAC only)
    assert not torch.equal(fresh.learner.obs_std, torch.ones(OBS))  # the frozen normaliser came back
    assert fresh.summary.updates == fresh.learner.steps == 6
    assert list(fresh.successes) == list(trainer.successes) == [False, True, False]
    for field in ("bonus", "best_success", "best_at", "decay_start"):
        assert getattr(fresh.schedule, field) == getattr(trainer.schedule, field)
    assert fresh.rng.bit_generator.state == trainer.rng.bit_generator.state
    assert not list(tmp_path.rglob("*.pt")) and not list(tmp_path.rglob("*.pkl"))


def test_keeps_two_and_a_save_killed_midway_is_ignored_and_removed(tmp_path):
    trainer = _trained()
    for _ in range(3):
        _save(tmp_path, trainer)
        trainer.update()
    assert [p.name for p in checkpoints(tmp_path)] == ["ckpt-0000000007", "ckpt-0000000008"]
    stale = tmp_path / ".tmp-ckpt-killed"  # what a SIGKILL between writing and renaming leaves
    stale.mkdir()
    (stale / "tensors.safetensors").write_bytes(b"\x00" * 10)
    checkpoint = load_latest_online_checkpoint(tmp_path, _identity(trainer))
    assert checkpoint.updates == 8 and not stale.exists()


@pytest.mark.parametrize("damage", ["truncate_tensors", "drop_meta", "garble_meta"])
def test_a_damaged_checkpoint_falls_back_to_the_one_before(tmp_path, damage):
    trainer = _trained()
    _save(tmp_path, trainer)
    trainer.update()
    newest = _save(tmp_path, trainer)
    tensors, meta = newest / "tensors.safetensors", newest / "meta.json"
    if damage == "truncate_tensors":
        tensors.write_bytes(tensors.read_bytes()[: tensors.stat().st_size // 2])
    elif damage == "drop_meta":
        meta.unlink()
    else:
        meta.write_text(meta.read_text()[:40])
    assert load_latest_online_checkpoint(tmp_path, _identity(trainer)).updates == 6


def test_a_config_mismatch_is_an_error_naming_the_fields(tmp_path):
    trainer = _trained()
    _save(tmp_path, trainer)
    other = _identity(_trainer(hidden_dims=(16, 16)))
    with pytest.raises(CheckpointMismatch, match=r"online\.hidden_dims: checkpoint \[8, 8\], now \[16, 16\]"):
        load_latest_online_checkpoint(tmp_path, other)
    with pytest.raises(CheckpointMismatch, match="action_dim"):
        load_latest_online_checkpoint(tmp_path, {**_identity(trainer), "action_dim": 7})


# --- the service against real storage on a thread ------------------------------------------------------

SERVICE_TINY = dict(hidden_dims=(8, 8), num_initial_demos=2, random_interactions=50, pretrain_updates=5, batch_size=8,
                    replay_ratio=1.0, replay_capacity=10_000)


def _service(storage, checkpoint_dir, **overrides) -> OnlineLearnerService:
    online = method_config("ddpg-r2", **{**SERVICE_TINY, **overrides.pop("online", {})})
    config = OnlineServiceConfig(bus=storage.client_bus, online=online, features=state_features, publish_every=5,
                                 poll_interval_s=0.01, checkpoint_dir=checkpoint_dir, **overrides)
    return OnlineLearnerService(config, storage.session)


def _stopped_run(service: OnlineLearnerService) -> None:
    stop = threading.Event()
    stop.set()
    service.run(stop)


def _step_until(service: OnlineLearnerService, predicate, most: int = 500) -> None:
    for _ in range(most):
        service.step()
        if predicate():
            return
    raise AssertionError("the online learner never got there")


def test_the_service_resumes_counters_weights_and_versions_and_refills_from_nes(tmp_path, port):
    ckpt = tmp_path / "ckpt"
    with running_storage(tmp_path / "nes", port, "online") as storage:
        demo = storage.deliver("demo", 4, policy="expert")
        storage.deliver("o0", 2, policy="online:reach")  # version 0: the random interactions
        first = _service(storage, ckpt)
        try:
            _step_until(first, lambda: first.counts["rate_limited"])
            held = first.counts["rate_limited"]
            storage.deliver("o1", 1, policy="online:reach")  # a learned version: more updates, the success rate
            _step_until(first, lambda: first.counts["agent_episodes"] == 1 and first.counts["rate_limited"] > held)
            _stopped_run(first)  # as at SIGTERM: what was learned since the last broadcast goes out, checkpointed
            updates, version = first.trainer.summary.updates, first.version
            saved = load_latest_online_checkpoint(ckpt, checkpoint_identity(first.config))
            assert saved.updates == updates > 5 and saved.service["version"] == version == first.base_version + updates
            assert saved.service["pretraining_done"] and saved.service["started"]
            steps, successes = first.online_steps, list(first.trainer.successes)
            assert steps > 0 and len(successes) == 1
        finally:
            first.close()

        mismatched = dataclasses.replace(first.config, online=dataclasses.replace(first.config.online, discount=0.9))
        with pytest.raises(CheckpointMismatch, match="online.discount"):
            OnlineLearnerService(mismatched, storage.session)

        again = _service(storage, ckpt, learner_id="online-1")
        try:
            assert again.resumed_from.updates == saved.updates and again.trainer.summary.updates == saved.updates
            assert again.run_id == first.run_id and not again.started and again.status()["refilling"]
            # late joiners get the checkpoint's weights, the version already published
            assert codec.decode(again._latest).version == saved.service["version"]
            saved_actor = {k[len("actor/"):]: v for k, v in saved.tensors.items() if k.startswith("actor/")}
            for name, value in again.trainer.learner.actor.state_dict().items():
                assert torch.equal(value, saved_actor[name])
            _step_until(again, lambda: again.started)
            # every stored episode of the task is back in the buffers; none is counted twice
            assert again.counts["demos"] == sum(demo.successes) and again.counts["random_episodes"] == 2
            assert again.counts["agent_episodes"] == 1 and len(again.seen) == 4 + 2 + 1
            assert again.online_steps == saved.service["online_steps"] and list(again.trainer.successes) == successes
            held = again.counts["rate_limited"]
            storage.deliver("o2", 1, policy="online:reach")
            _step_until(again, lambda: again.counts["agent_episodes"] == 2 and again.counts["rate_limited"] > held)
            _stopped_run(again)
            assert again.published >= 1 and again.version > version and again.trainer.summary.updates > saved.updates
            # no second pre-training: only the replay ratio's updates for o2's steps (plus the tolerance)
            assert again.trainer.summary.updates - saved.updates <= again.online_steps - saved.service["online_steps"]
        finally:
            again.close()


# --- processes: SIGKILL the learner and restart it --------------------------------------------------------

LEARNER = ("--method", "ddpg-r2", "--hidden", "8,8", "--demos", "1", "--random-steps", "20", "--pretrain-updates", "10",
           "--replay-ratio", "8", "--set", "batch_size=8", "--publish-every", "10", "--seed", "0")
PUBLISHED = re.compile(r"published reach v(\d+) \((\d+) updates\)")


def _serve(c: Cluster, log_name: str, checkpoint_dir, *extra: str):
    return c._spawn(["online", "serve", "--policy-name", "reach", "--task", "reach", *LEARNER,
                     "--checkpoint-dir", str(checkpoint_dir), *extra, "--namespace", c.namespace,
                     "--connect", c.endpoint], log_name)


def _published(c: Cluster, log_name: str) -> list[tuple[int, int]]:
    return [(int(v), int(u)) for v, u in PUBLISHED.findall(c.log(log_name))]


@pytest.mark.slow
def test_a_sigkilled_learner_resumes_from_its_checkpoint(tmp_path):
    c, ckpt = Cluster(tmp_path), tmp_path / "online_ckpt"
    try:
        c.storage()
        wait_ready(c)
        c.actor("demo", 3, policy="expert", seed=1000)
        c.actor("explorer", "forever", policy="online:reach", seed=2000)
        first = _serve(c, "online-a", ckpt)
        wait_for(lambda: len(_published(c, "online-a")) >= 3, 60, "three published versions", interval_s=0.2)
        c.kill(first)
        before = _published(c, "online-a")
        saved = load_latest_online_checkpoint(ckpt, checkpoint_identity(_config_of(c)))
        recorded = [v for (v,) in c.rows("SELECT version FROM policies WHERE name = 'reach'")]
        earlier = max([v for v, _ in before] + recorded + [saved.service["version"]])
        assert saved.updates > 0 and saved.service["pretraining_done"]
        assert "pre-training updates" in c.log("online-a")

        keys = Keys(c.namespace)
        with open_session(BusConfig(namespace=c.namespace, connect=(c.endpoint,))) as session:
            second = _serve(c, "online-b", ckpt)
            wait_for(lambda: f"resumed at update {saved.updates} from checkpoint" in c.log("online-b"), 60,
                     "the restarted learner to resume")
            latest = _latest_weights(session, keys)  # right after resume: the checkpoint's actor, not a new version
            assert latest.version == saved.service["version"] and latest.learner_step == saved.updates
            tensors = safetensors.torch.load(latest.safetensors)
            for name, value in saved.tensors.items():
                if name.startswith("actor/"):
                    assert torch.equal(tensors["actor." + name[len("actor/"):]], value), name
            wait_for(lambda: _published(c, "online-b"), 60, "a version published after the resume", interval_s=0.2)
        (version, updates), *_ = _published(c, "online-b")
        assert version > earlier and updates == saved.updates + 10  # the update count goes on from S
        log_b = c.log("online-b")
        assert "buffers refilled from NES" in log_b and "pre-training updates" not in log_b

        c.kill(second)  # another config on the same checkpoint directory: a clear error, exit 2
        mismatched = _serve(c, "online-c", ckpt, "--hidden", "16,16")
        assert wait_exit(mismatched, 60, c, "online-c") == 2
        assert "online.hidden_dims: checkpoint [8, 8], now [16, 16]" in c.log("online-c")
    finally:
        c.stop_all()


def _config_of(c: Cluster) -> OnlineServiceConfig:
    """The service config `_serve`'s command line builds (for the checkpoint's identity)."""
    online = method_config("ddpg-r2", hidden_dims=(8, 8), num_initial_demos=1, random_interactions=20,
                           pretrain_updates=10, replay_ratio=8.0, batch_size=8, seed=0)
    return OnlineServiceConfig(bus=BusConfig(namespace=c.namespace, connect=(c.endpoint,)), online=online,
                               features=state_features)


def _latest_weights(session, keys: Keys):
    for reply in session.get(keys.policy("reach"), timeout=5.0):
        if reply.ok is not None:
            return codec.decode(reply.ok.payload.to_bytes())
    raise AssertionError("no weights answered the query")
