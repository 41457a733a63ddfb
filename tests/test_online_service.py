"""The online learner service against real storage on a thread: which episodes it takes, the replay-ratio
hold, the broadcast a late-joining `online:` actor picks up, and versions above the recorded ones."""

from __future__ import annotations

from actors.policies.online import OnlinePolicy
from learner.online.config import method_config
from learner.online.cage import state_features
from learner.online.service import OnlineLearnerService, OnlineServiceConfig
from learner.rate_limiter import samples_allowed
from tests.inprocess import running_storage
from wire.keys import Keys

TINY = dict(hidden_dims=(8, 8), num_initial_demos=2, random_interactions=50, pretrain_updates=5, batch_size=8,
            replay_ratio=1.0, replay_capacity=10_000)


def _service(storage, **overrides) -> OnlineLearnerService:
    config = OnlineServiceConfig(bus=storage.client_bus, online=method_config("ddpg-r2", **TINY), features=state_features,
                                 publish_every=5, poll_interval_s=0.01, **overrides)
    return OnlineLearnerService(config, storage.session)


def _step_until_held(service: OnlineLearnerService, most: int = 500) -> None:
    for _ in range(most):
        if not service.step() and service.started and service.counts["rate_limited"]:
            return
    raise AssertionError("the online learner was never held back")


def test_takes_demos_and_its_agent_episodes_holds_to_the_ratio_and_broadcasts(tmp_path, port):
    with running_storage(tmp_path / "nes", port, "online") as storage:
        demo = storage.deliver("demo", 4, policy="expert")
        storage.deliver("rw", 1, policy="random_watcher")       # neither a demo nor this policy's: ignored
        storage.deliver("o0", 2, policy="online:reach")          # no weights yet: random actions, version 0
        service = _service(storage)
        try:
            _step_until_held(service)
            assert service.counts["demos"] == sum(demo.successes) >= 2  # failed expert episodes are dropped
            assert service.counts["random_episodes"] == 2 and service.counts["agent_episodes"] == 0
            assert service.counts["bad_episodes"] == 0 and len(service.seen) == 4 + 2
            # after pre-training, batch 8 at ratio 1: one update per 8 agent steps ingested since the start (+2 batches)
            assert service.online_steps == 0
            assert service.trainer.summary.updates == 5 + samples_allowed(service.limit, 1, 0) // 8 == 7
            assert service.version == 5 and service.published == 1
            agent = OnlinePolicy("reach", storage.session, Keys("online"))  # a late joiner: the latest, by query
            try:
                assert agent.version == 5 and agent._net.config.algorithm == "ddpg"
            finally:
                agent.close()
            storage.deliver("o1", 1, policy="online:reach")  # now with v5: a learned episode, more updates allowed
            _step_until_held(service)
            assert service.counts["agent_episodes"] == 1 and service.trainer.summary.updates > 7
            assert service.status()["success_rate"] in (0.0, 1.0)
        finally:
            service.close()
        again = _service(storage, learner_id="online-1")  # a restart: versions go on above the recorded ones
        try:
            assert again.base_version == service.version
        finally:
            again.close()
