"""FixedRatioSampler against a real SQLite MetadataStore and real episode files."""

from __future__ import annotations

import numpy as np
import pytest

from storage_service.metadata import EpisodeRow, open_metadata
from storage_service.sampler import FixedRatioSampler, SamplerConfig, SamplerError
from storage_service.service import episode_path
from tests import samples
from wire.episode_file import read_episode_file, write_episode_file
from wire.messages import EndReason, EpisodeEnd, StepBatch, StepType, StreamSpec

STREAMS = (
    StreamSpec("wrist", "camera", "uint8", (4, 6, 3)),
    StreamSpec("proprio", "proprio", "float32", (5,)),
    StreamSpec("privileged", "privileged", "float64", (2, 3)),
)
TASK = "task = 'lift_green' AND complete"


def add_episode(metadata, data_dir, n: int, *, seed: int, task: str = "lift_green", terminal: bool = True,
                end_reason: EndReason | None = None) -> str:
    """Write an n-step episode file and its row; step values are distinct per episode and step."""
    eid = samples.episode_id(1000 + seed)
    rng = np.random.default_rng(seed)
    step_type = np.full(n, StepType.MID, np.uint8)
    step_type[0], step_type[-1] = StepType.FIRST, StepType.LAST
    discount = np.ones(n, np.float32)
    discount[-1] = 0.0 if terminal else 1.0
    reward = rng.random(n, dtype=np.float32)
    reward[0] = 0
    action = rng.uniform(-1, 1, (n, 7)).astype(np.float32)
    action[-1] = 0
    obs = {"wrist": rng.integers(0, 256, (n, 4, 6, 3), dtype=np.uint8),
           "proprio": (seed * 1000 + np.arange(n, dtype=np.float32)[:, None] + np.arange(5) / 10).astype(np.float32),
           "privileged": rng.normal(size=(n, 2, 3))}
    start = samples.start(eid, task=task, streams=STREAMS, max_steps=1000, seed=seed)
    half = n // 2
    batches = [
        StepBatch(eid, i, first, step_type[first:stop], reward[first:stop], discount[first:stop], action[first:stop],
                  np.zeros(stop - first, np.uint8), np.full(stop - first, np.nan, np.float32),
                  np.zeros(stop - first, np.uint8), {k: v[first:stop] for k, v in obs.items()})
        for i, (first, stop) in enumerate(((0, half), (half, n)))
    ]
    end = EpisodeEnd(eid, n, 2, end_reason or (EndReason.TERMINAL if terminal else EndReason.TIME_LIMIT), False,
                     float(reward.sum()), start.start_time_ns + 1)
    path = episode_path(data_dir / "episodes", eid)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_episode_file(path, start, batches, end)
    metadata.record_episode(EpisodeRow.from_messages(start, end, file_path=str(path.relative_to(data_dir)),
                                                     file_bytes=path.stat().st_size, complete=True, stored_time_ns=1))
    return eid


@pytest.fixture
def store(tmp_path):
    """8 reach episodes and 3 lift_green episodes of various lengths."""
    data_dir = tmp_path / "nes"
    with open_metadata(None, data_dir) as metadata:
        reach = [add_episode(metadata, data_dir, 6 + i, seed=i, task="reach") for i in range(8)]
        lift = [add_episode(metadata, data_dir, 5 + 3 * i, seed=100 + i) for i in range(3)]
        yield metadata, data_dir, reach, lift


def config(**changes) -> SamplerConfig:
    values = dict(task_filter=TASK, batch_size=16, sequence_length=4, streams=("proprio", "privileged"))
    values.update(changes)
    return SamplerConfig(**values)


def test_config_is_validated():
    for bad in (dict(task_share=1.5), dict(batch_size=0), dict(sequence_length=0), dict(reward_source="sketch"),
                dict(reward_source="annotation:lift:next"), dict(streams="proprio"), dict(streams=("a/b",)),
                dict(task_filter=" "), dict(cache_episodes=0), dict(seed=-1), dict(batch_size=True)):
        with pytest.raises(SamplerError):
            config(**bad)
    with pytest.raises(SamplerError, match="unknown sampler setting"):
        SamplerConfig.from_dict({"task_filter": TASK, "ratio": 0.3})
    with pytest.raises(SamplerError, match="task_filter"):
        SamplerConfig.from_dict({})
    assert SamplerConfig.from_dict({"task_filter": TASK, "streams": ["proprio"]}).streams == ("proprio",)
    assert config(batch_size=32).task_rows == 8 and config(batch_size=10).task_rows == 2  # round(2.5) is 2


@pytest.mark.parametrize("batch_size,share", [(32, 0.25), (16, 0.25), (7, 0.5), (5, 0.0), (4, 1.0)])
def test_exact_ratio(store, batch_size, share):
    metadata, data_dir, reach, lift = store
    sampler = FixedRatioSampler(metadata, data_dir, config(batch_size=batch_size, task_share=share))
    for _ in range(5):
        batch = sampler.sample()
        k = round(batch_size * share)
        assert batch.task_rows == k and batch.batch_size == batch_size
        assert set(batch.episode_ids[:k]) <= set(lift)  # task rows only from the task subset
        assert set(batch.episode_ids[k:]) <= set(reach + lift)


def test_windows_match_the_files_bit_for_bit_and_pad_past_the_end(store):
    metadata, data_dir, reach, lift = store
    sampler = FixedRatioSampler(metadata, data_dir, config(sequence_length=6, streams=()))
    padded = 0
    for _ in range(10):
        batch = sampler.sample()
        assert set(batch.observations) == {"wrist", "proprio", "privileged"}
        for i, (eid, start) in enumerate(zip(batch.episode_ids, batch.start_steps)):
            steps = read_episode_file(episode_path(data_dir / "episodes", eid)).steps
            n = min(6, steps.num_steps - start)
            assert 2 <= n and start <= steps.num_steps - 2  # every window holds a transition
            assert batch.mask[i].tolist() == [1] * n + [0] * (6 - n)
            for name in ("step_type", "reward", "discount", "action"):
                assert getattr(batch, name)[i, :n].tobytes() == getattr(steps, name)[start : start + n].tobytes()
                assert not getattr(batch, name)[i, n:].any()
            for name, arr in batch.observations.items():
                assert arr[i, :n].tobytes() == steps.observations[name][start : start + n].tobytes()
                assert arr.dtype == steps.observations[name].dtype
            padded += n < 6
            if n < 6:
                assert batch.step_type[i, n - 1] == StepType.LAST
    assert padded > 0


def test_streams_are_restricted(store):
    metadata, data_dir, _, _ = store
    batch = FixedRatioSampler(metadata, data_dir, config()).sample()
    assert set(batch.observations) == {"proprio", "privileged"}
    assert batch.observations["proprio"].shape == (16, 4, 5) and batch.observations["privileged"].dtype == np.float64
    with pytest.raises(SamplerError, match="no episode left"):
        FixedRatioSampler(metadata, data_dir, config(streams=("depth",))).sample()


def test_window_starts_are_uniform_over_transitions(store):
    metadata, data_dir, reach, lift = store
    sampler = FixedRatioSampler(metadata, data_dir, config(batch_size=64, task_share=1.0, sequence_length=2))
    counts = {}
    for _ in range(60):
        batch = sampler.sample()
        for eid, s in zip(batch.episode_ids, batch.start_steps):
            counts[eid, s] = counts.get((eid, s), 0) + 1
    # lift episodes have 5, 8, 11 steps: 4 + 7 + 10 = 21 starts, each expected 64 * 60 / 21 ~ 183 times
    assert len(counts) == 21
    assert min(counts.values()) > 120 and max(counts.values()) < 250


def test_reward_sources_are_substituted(store):
    metadata, data_dir, reach, lift = store
    n_steps = {eid: metadata.get_episode(eid).num_steps for eid in reach + lift}
    # alice sketches two lift episodes (the second one twice: the latest counts), bob one reach episode
    metadata.add_sketch(lift[0], "alice", "lift_green", np.full(n_steps[lift[0]], 0.25, np.float32))
    metadata.add_sketch(lift[1], "alice", "lift_green", np.full(n_steps[lift[1]], 0.1, np.float32))
    metadata.add_sketch(lift[1], "alice", "lift_green", np.linspace(0, 1, n_steps[lift[1]], dtype=np.float32))
    metadata.add_sketch(reach[0], "bob", "reach", np.full(n_steps[reach[0]], 0.75, np.float32))
    metadata.add_reward_model("lift_green", 1, 3, {})
    metadata.add_reward_model("lift_green", 2, 3, {})
    for eid in lift + reach[:2]:
        metadata.add_annotation(eid, "lift_green", 1, np.full(n_steps[eid], -1.0, np.float32))
    for eid in lift:
        metadata.add_annotation(eid, "lift_green", 2, np.arange(n_steps[eid], dtype=np.float32) * 2)

    def rewards(source: str, **changes):
        batch = FixedRatioSampler(metadata, data_dir, config(reward_source=source, **changes)).sample()
        assert batch.reward_source == source
        return batch

    batch = rewards("sketch:alice")
    assert set(batch.episode_ids) <= {lift[0], lift[1]}  # episodes without alice's sketch are excluded
    for i, (eid, s) in enumerate(zip(batch.episode_ids, batch.start_steps)):
        n = int(batch.mask[i].sum())
        expected = (np.full(n_steps[eid], 0.25, np.float32) if eid == lift[0]
                    else np.linspace(0, 1, n_steps[eid], dtype=np.float32))[s : s + n]
        assert batch.reward[i, :n].tobytes() == expected.tobytes()
    assert set(rewards("sketch:any", task_share=0.5).episode_ids) <= {lift[0], lift[1], reach[0]}
    with pytest.raises(SamplerError, match="selects no episode"):
        rewards("sketch:carol")
    batch = rewards("annotation:lift_green:1")
    assert set(batch.episode_ids) <= set(lift + reach[:2]) and (batch.reward[batch.mask == 1] == -1).all()
    for source in ("annotation:lift_green:2", "annotation:lift_green:latest"):
        batch = rewards(source)
        assert set(batch.episode_ids) <= set(lift)
        for i, s in enumerate(batch.start_steps):
            n = int(batch.mask[i].sum())
            assert batch.reward[i, :n].tolist() == [2.0 * t for t in range(s, s + n)]
    with pytest.raises(SamplerError, match="no reward model"):
        rewards("annotation:stack:latest")
    env = rewards("env")
    assert env.reward[0, 1] == read_episode_file(episode_path(data_dir / "episodes", env.episode_ids[0])).steps.reward[
        env.start_steps[0] + 1]


def test_task_subset_by_reward_model_rating(store):
    """A task filter on `reward_latest`: the task rows are the episodes the newest model rates highly,
    and a new model's ratings take over at the next refresh."""
    metadata, data_dir, reach, lift = store
    n_steps = {eid: metadata.get_episode(eid).num_steps for eid in lift}
    now = [0.0]
    rated = ("task = 'lift_green' AND complete AND EXISTS (SELECT 1 FROM reward_latest r WHERE "
             "r.episode_id = episodes.episode_id AND r.task = 'lift_green' AND r.max_value >= 0.9)")
    metadata.add_reward_model("lift_green", 1, 3, {})
    for eid, peak in zip(lift, (0.95, 0.5, 0.2)):
        metadata.add_annotation(eid, "lift_green", 1, np.linspace(0, peak, n_steps[eid]))
    sampler = FixedRatioSampler(metadata, data_dir, config(task_filter=rated, refresh_every_s=60), clock=lambda: now[0])
    task_rows = {e for _ in range(20) for e in sampler.sample().episode_ids[:4]}
    assert task_rows == {lift[0]}
    metadata.add_reward_model("lift_green", 2, 6, {})  # v2 rates lift[2] a success; it has not annotated lift[0]
    metadata.add_annotation(lift[2], "lift_green", 2, np.linspace(0, 1, n_steps[lift[2]]))
    now[0] = 61.0
    task_rows = {e for _ in range(20) for e in sampler.sample().episode_ids[:4]}
    assert task_rows == {lift[2]}


def test_new_episodes_join_after_a_refresh(store):
    metadata, data_dir, reach, lift = store
    now = [0.0]
    sampler = FixedRatioSampler(metadata, data_dir, config(task_share=1.0, refresh_every_s=60), clock=lambda: now[0])
    new = add_episode(metadata, data_dir, 40, seed=500)
    seen = {e for _ in range(20) for e in sampler.sample().episode_ids}
    assert new not in seen and seen == set(lift)  # not yet re-queried
    now[0] = 61.0
    seen = {e for _ in range(20) for e in sampler.sample().episode_ids}
    assert new in seen and sampler.stats["refreshes"] == 2


def test_cache_is_bounded(store):
    metadata, data_dir, reach, lift = store
    sampler = FixedRatioSampler(metadata, data_dir, config(cache_episodes=3, task_share=0.0))
    for _ in range(20):
        sampler.sample()
        assert sampler.cached_episodes <= 3
    assert sampler.stats["episodes_loaded"] > len(reach + lift)  # evicted episodes were read again
    roomy = FixedRatioSampler(metadata, data_dir, config(cache_episodes=100, task_share=0.0))
    for _ in range(20):
        roomy.sample()
    assert roomy.stats["episodes_loaded"] == roomy.cached_episodes <= len(reach + lift)


def test_determinism_under_seed(store):
    metadata, data_dir, _, _ = store
    a = [FixedRatioSampler(metadata, data_dir, config(seed=3)).sample() for _ in range(2)]
    assert a[0] == a[1]
    s1, s2 = FixedRatioSampler(metadata, data_dir, config(seed=3)), FixedRatioSampler(metadata, data_dir, config(seed=4))
    assert [s1.sample().start_steps for _ in range(3)] != [s2.sample().start_steps for _ in range(3)]


def test_bad_filters_are_refused(store):
    metadata, data_dir, _, _ = store
    for bad in ("no_such_column = 1", "1; DELETE FROM episodes", "task = 'x') OR (1",
                "complete AND episode_id IN (SELECT episode_id FROM episodes) AND 0 = 1"):
        with pytest.raises(SamplerError):
            FixedRatioSampler(metadata, data_dir, config(task_filter=bad))
    with pytest.raises(SamplerError):
        FixedRatioSampler(metadata, data_dir, config(all_filter="1) UNION SELECT 'x', 5 --"))
    assert metadata.count_episodes() == 11


def test_episodes_with_missing_files_are_excluded(store):
    metadata, data_dir, reach, lift = store
    episode_path(data_dir / "episodes", lift[0]).unlink()
    sampler = FixedRatioSampler(metadata, data_dir, config(task_share=1.0))
    seen = {e for _ in range(10) for e in sampler.sample().episode_ids}
    assert lift[0] not in seen and sampler.stats["episodes_excluded"] == 1


@pytest.mark.parametrize("safety_terminal", [False, True])
def test_a_safety_cut_is_a_failure_only_when_asked(tmp_path, safety_terminal):
    """Episodes the env's safety check cut are recorded as truncations (discount 1 on LAST); with
    safety_terminal their LAST discount is 0 in every batch, and a time limit's stays 1."""
    data_dir = tmp_path / "nes"
    with open_metadata(None, data_dir) as metadata:
        cut = add_episode(metadata, data_dir, 5, seed=1, terminal=False, end_reason=EndReason.SAFETY)
        timed = add_episode(metadata, data_dir, 5, seed=2, terminal=False)
        sampler = FixedRatioSampler(metadata, data_dir, config(sequence_length=4, safety_terminal=safety_terminal))
        last = {cut: set(), timed: set()}
        for _ in range(20):
            batch = sampler.sample()
            for i, eid in enumerate(batch.episode_ids):
                for t in np.flatnonzero(batch.step_type[i] == StepType.LAST):
                    last[eid].add(float(batch.discount[i, t]))
        assert last[cut] == ({0.0} if safety_terminal else {1.0})
        assert last[timed] == {1.0}
        assert sampler.stats["safety_terminals"] == (1 if safety_terminal else 0)  # the file's array is left as is
        assert read_episode_file(episode_path(data_dir / "episodes", cut)).steps.discount[-1] == 1.0


def test_safety_terminal_travels_in_the_learners_request_only_when_set():
    from learner.d4pg.service import LearnerConfig
    from wire.bus import BusConfig

    bus = BusConfig(connect=("tcp/127.0.0.1:7447",))
    assert "safety_terminal" not in LearnerConfig(bus).sampler()  # a storage from before the setting still answers
    request = LearnerConfig(bus, safety_terminal=True).sampler()
    assert SamplerConfig.from_dict(request).safety_terminal is True
    with pytest.raises(SamplerError, match="safety_terminal"):
        SamplerConfig.from_dict({**request, "safety_terminal": "yes"})
