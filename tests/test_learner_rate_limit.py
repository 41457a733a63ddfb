"""The learner service under a rate limit: real storage on a thread, real actors, batches over Zenoh."""

from __future__ import annotations

from learner.rate_limiter import RateLimit, samples_allowed
from learner.d4pg.service import LearnerConfig, LearnerService
from tests.inprocess import running_storage
from learner.d4pg.config import AgentConfig

TINY = AgentConfig(recurrent=False, batch_size=4, sequence_length=6, n_step=2, embed_dim=8, torso_dim=16,
                   core_dim=16, num_atoms=11, v_max=10.0)


def _inserted(storage) -> int:
    return int(storage.metadata.query("SELECT sum(num_steps) FROM episodes WHERE complete").rows[0][0])


def _step_until_held(service: LearnerService, most: int) -> None:
    for _ in range(most):
        if not service.step() and service.rate_limited:
            return
    raise AssertionError(f"the learner was never held back in {most} steps")


def test_learner_trains_only_as_far_as_inserted_steps_allow(tmp_path, port):
    limit = RateLimit(samples_per_insert=0.5, min_steps_to_sample=40, tolerance=2)
    with running_storage(tmp_path / "nes", port, "ratelimit") as storage:
        storage.deliver("a0", 2, policy="random_watcher", task="reach")
        first = _inserted(storage)
        config = LearnerConfig(bus=storage.client_bus, policy_name="reach", task="reach", agent=TINY,
                               checkpoint_dir=tmp_path / "ckpt", publish_every=10_000, rate_limit=limit)
        service = LearnerService(config, storage.session)
        try:
            service.stream.wait_ready(timeout_s=30)
            _step_until_held(service, most=200)
            # e.g. 2 x 101 steps: 0.5 * (202 - 40) + 2 = 83 samples -> 20 updates of 4 rows
            assert service.learner.steps == samples_allowed(limit, first, 0) // TINY.batch_size > 0
            held_at = service.learner.steps
            assert not service.step() and service.learner.steps == held_at  # still held: nothing new arrived

            storage.deliver("a1", 1, policy="random_watcher", task="reach")
            second = _inserted(storage)
            assert service.inserted_steps(max_age_s=0) == second > first
            _step_until_held(service, most=200)
            assert service.learner.steps == samples_allowed(limit, second, 0) // TINY.batch_size > held_at
        finally:
            service.close()


def test_no_limit_means_no_waiting(tmp_path, port):
    with running_storage(tmp_path / "nes", port, "ratelimit2") as storage:
        storage.deliver("a0", 1, policy="random_watcher", task="reach")
        config = LearnerConfig(bus=storage.client_bus, policy_name="reach", task="reach", agent=TINY,
                               checkpoint_dir=tmp_path / "ckpt", publish_every=10_000)
        service = LearnerService(config, storage.session)
        try:
            service.stream.wait_ready(timeout_s=30)
            for _ in range(60):  # far more rows (240) than 0.5 per step of one episode would allow
                assert service.step()
            assert service.rate_limited == 0
        finally:
            service.close()
