"""Fixed-ratio sequence batches from NES (paper Sec. II-E): a share of every batch from the target task.

    sampler = FixedRatioSampler(metadata, data_dir, SamplerConfig(task_filter="task = 'lift_green' AND complete"))
    batch = sampler.sample()   # TrainingBatch: round(B * task_share) rows from the task, the rest from all of NES

The rule (docs/BATCHES.md): a subset is the episodes a SQL condition selects that also have the
chosen reward. Within a subset every window start is equally likely: an episode of T time steps
offers starts 0 .. T - 2 (each window holds at least one transition), so an episode is drawn with
weight T - 1 and a start uniformly within it. A window of L steps running past the episode's end is
padded (mask 0, zeros). Episodes are read from their files on demand and kept in an LRU of
`cache_episodes`; the store is never loaded whole. The id lists are re-queried every
`refresh_every_s`, so new episodes, sketches and annotations join. With several storages on one
database, an episode whose file another storage holds is read through `fetch` (from that storage, over
the bus); while it cannot be (that storage is down), the episode sits out until the next refresh.
"""

from __future__ import annotations

import collections
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from storage_service.metadata import EpisodeRow, MetadataStore
from wire.episode_file import EpisodeData, read_episode_file
from wire.messages import EPISODE_ID_RE, IDENTIFIER_RE, TrainingBatch

log = logging.getLogger(__name__)

REWARD_SOURCE_RE = re.compile(
    r"^(env|sketch:(?P<annotator>[A-Za-z0-9_.-]{1,64})|annotation:(?P<task>[A-Za-z0-9_.-]{1,64}):(?P<version>latest|[0-9]{1,9}))$"
)
MAX_FILTER_CHARS = 2000
MAX_CANDIDATES = 1_000_000  # episode ids held per subset


class SamplerError(ValueError):
    """The sampler cannot produce batches for this config (bad filter, empty subset, bad source)."""


class EpisodeUnavailable(Exception):
    """An episode's file is held by another storage that cannot hand it over now (not running, no answer)."""


class SamplerEmpty(SamplerError):
    """The config is fine but the store holds nothing it can draw yet (no episode, no reward model).

    Transient: a learner started before its data keeps asking until episodes or a model arrive.
    """


@dataclass(frozen=True)
class SamplerConfig:
    """What a learner asks storage to sample. Every field travels as JSON in a batch request."""

    task_filter: str
    """SQL condition over `episodes` selecting the target task's data, e.g. "task = 'lift_green' AND complete"."""
    all_filter: str = "complete"
    """SQL condition over `episodes` selecting "all of NES"."""
    task_share: float = 0.25
    """Fraction of each batch from the task subset: exactly round(batch_size * task_share) rows (Python round)."""
    batch_size: int = 32
    """Sequences per batch (B)."""
    sequence_length: int = 10
    """Time steps per sequence (L); past an episode's end a sequence is padded with mask 0."""
    reward_source: str = "env"
    """"env" (the file's reward), "sketch:<annotator>" or "sketch:any" (that annotator's / anyone's latest
    sketch), or "annotation:<task>:<version>" / "annotation:<task>:latest" (a reward model's predictions)."""
    streams: tuple[str, ...] = ()
    """Observation streams to send, e.g. ("proprio", "privileged") for a state learner; () = all of them."""
    refresh_every_s: float = 30.0
    """How often the subsets are re-queried so that new episodes and rewards join."""
    cache_episodes: int = 256
    """Decoded episodes kept in memory (LRU)."""
    seed: int = 0
    """Seeds the sampler's generator: the same store and config give the same batches."""
    safety_terminal: bool = False
    """Treat an episode the env's safety check ended (`end_reason` "safety") as a failure: its last step's
    discount becomes 0, so nothing is bootstrapped past the cut. False (as recorded): the cut is a
    truncation, bootstrapped like a time limit."""

    def __post_init__(self) -> None:
        for name in ("task_filter", "all_filter"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip() or len(value) > MAX_FILTER_CHARS:
                raise SamplerError(f"{name} must be a non-empty SQL condition of at most {MAX_FILTER_CHARS} characters")
            _check_condition(name, value)
        _check_number("task_share", self.task_share, 0.0, 1.0)
        _check_int("batch_size", self.batch_size, 1, 4096)
        _check_int("sequence_length", self.sequence_length, 1, 10_000)
        if not isinstance(self.reward_source, str) or not REWARD_SOURCE_RE.match(self.reward_source):
            raise SamplerError(f"reward_source must be env, sketch:<annotator|any> or annotation:<task>:<version|latest>, "
                               f"got {self.reward_source!r}")
        if isinstance(self.streams, str) or not isinstance(self.streams, (tuple, list)):
            raise SamplerError("streams must be a list of stream names")
        object.__setattr__(self, "streams", tuple(self.streams))
        for s in self.streams:
            if not isinstance(s, str) or not IDENTIFIER_RE.match(s):
                raise SamplerError(f"streams: {s!r} is not a stream name")
        if len(set(self.streams)) != len(self.streams):
            raise SamplerError("streams: duplicate names")
        _check_number("refresh_every_s", self.refresh_every_s, 0.0, 86_400.0)
        _check_int("cache_episodes", self.cache_episodes, 1, 100_000)
        _check_int("seed", self.seed, 0, 2**63 - 1)
        if not isinstance(self.safety_terminal, bool):
            raise SamplerError(f"safety_terminal must be true or false, got {self.safety_terminal!r}")

    @property
    def task_rows(self) -> int:
        return round(self.batch_size * self.task_share)

    @classmethod
    def from_dict(cls, values: object) -> SamplerConfig:
        if not isinstance(values, dict):
            raise SamplerError("the sampler config must be a JSON object")
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise SamplerError(f"unknown sampler setting {sorted(unknown)[0]!r}")
        try:
            return cls(**values)
        except TypeError as e:  # a missing task_filter
            raise SamplerError(str(e)) from None


def _check_condition(name: str, condition: str) -> None:
    """A condition must stay inside the parentheses it is put in: balanced, no comments, no statement end.

    (Read-only enforcement is the metadata store's; this only keeps the sampler's own conditions applied.)
    """
    depth, quote, i = 0, "", 0
    while i < len(condition):
        ch = condition[i]
        if quote:
            quote = "" if ch == quote else quote  # a doubled quote closes and reopens: still balanced
        elif ch in "'\"":
            quote = ch
        elif ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                break
        elif condition.startswith(("--", "/*"), i) or ch == ";":
            raise SamplerError(f"{name} must be one SQL condition, without comments or ';'")
        i += 1
    if depth != 0 or quote:
        raise SamplerError(f"{name} has unbalanced parentheses or quotes")


def _check_int(name: str, value: object, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise SamplerError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")


def _check_number(name: str, value: object, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        raise SamplerError(f"{name} must be a number in [{lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class _Subset:
    """Candidate episodes of one filter, with the cumulative count of window starts they offer."""

    episode_ids: list[str]
    num_steps: np.ndarray  # (N,) int64, time steps per episode
    cum_starts: np.ndarray  # (N,) int64, cumulative sum of num_steps - 1

    @classmethod
    def of(cls, rows: list[tuple[str, int]]) -> _Subset:
        num_steps = np.array([n for _, n in rows], np.int64)
        return cls([e for e, _ in rows], num_steps, np.cumsum(num_steps - 1))

    def draw(self, rng: np.random.Generator, n: int) -> list[tuple[str, int]]:
        """n (episode id, start step) pairs, every window start of the subset equally likely."""
        if n == 0:
            return []
        flat = rng.integers(0, int(self.cum_starts[-1]), size=n)
        which = np.searchsorted(self.cum_starts, flat, side="right")
        before = np.concatenate([[0], self.cum_starts])[which]
        return [(self.episode_ids[i], int(f - b)) for i, f, b in zip(which, flat, before)]


@dataclass(frozen=True)
class _Episode:
    """The arrays of one episode that batches need: steps (T, ...), rewards already from the source."""

    step_type: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    action: np.ndarray
    observations: dict[str, np.ndarray]


class FixedRatioSampler:
    """Samples TrainingBatches from the store; not thread-safe (the batch server holds a lock per sampler)."""

    def __init__(self, metadata: MetadataStore, data_dir: str | Path, config: SamplerConfig, *,
                 clock: Callable[[], float] = time.monotonic, storage_id: str = "",
                 fetch: Callable[[EpisodeRow], EpisodeData] | None = None) -> None:
        """storage_id, fetch: the files of rows stored by another storage (`row.storage_id` neither
        `storage_id` nor '') and of rows from before schema v8 not under `data_dir` are read by `fetch`."""
        self.metadata = metadata
        self.data_dir = Path(data_dir)
        self.storage_id = storage_id
        self.fetch = fetch
        self._unavailable: set[str] = set()  # excluded until the next refresh: their storage is away
        self.config = config
        self._clock = clock
        self._rng = np.random.default_rng(config.seed)
        self._cache: collections.OrderedDict[str, _Episode] = collections.OrderedDict()
        self._excluded: set[str] = set()  # episodes whose file or shapes cannot go into a batch
        self._layout: tuple | None = None  # (action_dim, {stream: (dtype, shape)}) of the first episode read
        self._next_batch_id = 0
        self._annotation_version: int | None = None
        self.stats: collections.Counter[str] = collections.Counter()
        self.refresh()

    # --- candidate lists ---------------------------------------------------------------------------
    def refresh(self) -> None:
        """Re-query both subsets; raise SamplerError if a filter is bad or a needed subset is empty."""
        self._excluded -= self._unavailable  # their storage may be back
        self._unavailable.clear()
        source = REWARD_SOURCE_RE.match(self.config.reward_source)
        if source["task"] is not None and source["version"] == "latest":
            model = self.metadata.latest_reward_model(source["task"])
            if model is None:
                raise SamplerEmpty(f"reward_source {self.config.reward_source}: task {source['task']!r} has no reward model")
            if model.version != self._annotation_version:
                self._cache.clear()  # cached rewards are the previous version's
            self._annotation_version = model.version
        elif source["task"] is not None:
            self._annotation_version = int(source["version"])
        self._all = self._query(self.config.all_filter, "all_filter")
        self._task = self._query(self.config.task_filter, "task_filter")
        if not self._all.episode_ids and self.config.task_rows < self.config.batch_size:
            raise SamplerEmpty(f"all_filter {self.config.all_filter!r} selects no episode with {self._reward_text()}")
        if not self._task.episode_ids and self.config.task_rows > 0:
            raise SamplerEmpty(f"task_filter {self.config.task_filter!r} selects no episode with {self._reward_text()}")
        self._refreshed_at = self._clock()
        self.stats["refreshes"] += 1

    def _reward_text(self) -> str:
        return "a data file and at least 2 steps" + ("" if self.config.reward_source == "env"
                                                     else f" and reward {self.config.reward_source}")

    def _query(self, condition: str, name: str) -> _Subset:
        sql, params = _candidates_sql(condition, self.config.reward_source, self._annotation_version)
        try:
            result = self.metadata.query(sql, params, max_rows=MAX_CANDIDATES)
        except Exception as e:  # ReadOnlyViolation, QueryError, QueryTimeout: the caller's filter is at fault
            raise SamplerError(f"{name} {condition!r} is refused: {type(e).__name__}: {e}") from None
        if result.truncated:
            log.warning("sampler: %s selects more than %d episodes; sampling from the first %d", name,
                        MAX_CANDIDATES, MAX_CANDIDATES)
        rows, seen = [], set()
        for row in result.rows:
            # The filter is the caller's SQL: trust nothing in the rows beyond well-formed ids and counts.
            if len(row) != 2 or not isinstance(row[0], str) or not EPISODE_ID_RE.match(row[0]):
                raise SamplerError(f"{name} {condition!r} does not select episodes")
            if row[0] in seen or row[0] in self._excluded or not isinstance(row[1], int) or row[1] < 2:
                continue
            seen.add(row[0])
            rows.append((row[0], row[1]))
        return _Subset.of(rows)

    # --- sampling ------------------------------------------------------------------------------------
    def sample(self) -> TrainingBatch:
        """One batch: exactly `config.task_rows` task rows first, then the rest from all of NES."""
        if self._clock() - self._refreshed_at >= self.config.refresh_every_s:
            self.refresh()
        c = self.config
        while True:
            picks = self._task.draw(self._rng, c.task_rows) + self._all.draw(self._rng, c.batch_size - c.task_rows)
            episodes = []
            for eid, _ in picks:
                episodes.append(self._episode(eid))
                if episodes[-1] is None:
                    break
            if episodes[-1] is not None:
                break
            self._drop_excluded()  # then draw the whole batch again, so a batch is always full
        batch_id = self._next_batch_id
        self._next_batch_id += 1
        self.stats["batches"] += 1
        return _assemble(batch_id, picks, episodes, c.task_rows, c.sequence_length, c.reward_source)

    def _drop_excluded(self) -> None:
        keep = lambda s: _Subset.of([(e, int(n)) for e, n in zip(s.episode_ids, s.num_steps) if e not in self._excluded])  # noqa: E731
        self._all, self._task = keep(self._all), keep(self._task)
        if (not self._all.episode_ids and self.config.task_rows < self.config.batch_size) or (
                not self._task.episode_ids and self.config.task_rows > 0):
            raise SamplerEmpty("no episode left that fits the batch (see the storage log for the excluded ones)")

    @property
    def cached_episodes(self) -> int:
        return len(self._cache)

    def _episode(self, episode_id: str) -> _Episode | None:
        """The episode's arrays from the cache or its file; None (and excluded) if it cannot be used."""
        if episode_id in self._excluded:
            return None
        if episode_id in self._cache:
            self._cache.move_to_end(episode_id)
            self.stats["cache_hits"] += 1
            return self._cache[episode_id]
        try:
            episode = self._load(episode_id)
        except EpisodeUnavailable as e:
            log.warning("sampler: leaving out episode %s until the next refresh: %s", episode_id, e)
            self._excluded.add(episode_id)
            self._unavailable.add(episode_id)
            self.stats["episodes_unavailable"] += 1
            return None
        except Exception as e:  # a missing or corrupt file, a reward of the wrong length, other shapes
            log.warning("sampler: excluding episode %s: %s", episode_id, e)
            self._excluded.add(episode_id)
            self.stats["episodes_excluded"] += 1
            return None
        self._cache[episode_id] = episode
        while len(self._cache) > self.config.cache_episodes:
            self._cache.popitem(last=False)
        return episode

    def _load(self, episode_id: str) -> _Episode:
        row = self.metadata.get_episode(episode_id)  # the file path storage wrote, not one a filter returned
        if row is None or not row.file_path:
            raise FileNotFoundError("no data file")
        local = self.data_dir / row.file_path
        if self.fetch is not None and row.storage_id != self.storage_id and (row.storage_id or not local.is_file()):
            data = self.fetch(row)  # another storage holds the file
            self.stats["episodes_fetched"] += 1
        else:
            data = read_episode_file(local)
        self.stats["episodes_loaded"] += 1
        steps = data.steps
        if steps is None or steps.num_steps < 2 or steps.num_steps != row.num_steps:
            raise ValueError(f"the file holds {steps.num_steps if steps else 0} steps, the row says {row.num_steps}")
        streams = self.config.streams or tuple(steps.observations)
        missing = [s for s in streams if s not in steps.observations]
        if missing:
            raise ValueError(f"has no stream {missing[0]!r}")
        observations = {s: steps.observations[s] for s in streams}
        layout = (steps.action.shape[1], {s: (a.dtype.str, a.shape[1:]) for s, a in observations.items()})
        if self._layout is None:
            self._layout = layout
        elif layout != self._layout:
            raise ValueError(f"action/stream layout {layout} differs from the batch's {self._layout}")
        reward = self._reward(episode_id, steps.reward)
        if reward.shape != steps.reward.shape:
            raise ValueError(f"{len(reward)} reward values for {steps.num_steps} steps")
        discount = steps.discount
        if self.config.safety_terminal and row.end_reason == "safety":
            discount = discount.copy()
            discount[-1] = 0.0  # the cut as a failure: no value after it
            self.stats["safety_terminals"] += 1
        return _Episode(steps.step_type, reward, discount, steps.action, observations)

    def _reward(self, episode_id: str, env_reward: np.ndarray) -> np.ndarray:
        source = REWARD_SOURCE_RE.match(self.config.reward_source)
        if source["annotator"] is not None:
            sketches = [s for s in self.metadata.sketches(episode_id)
                        if source["annotator"] == "any" or s.annotator == source["annotator"]]
            if not sketches:
                raise ValueError(f"no sketch for {self.config.reward_source}")
            return sketches[-1].values.astype(np.float32)  # the latest (ids ascend)
        if source["task"] is not None:
            values = self.metadata.annotation(episode_id, source["task"], self._annotation_version)
            if values is None:
                raise ValueError(f"no annotation {source['task']} v{self._annotation_version}")
            return values.astype(np.float32)
        return env_reward


def _candidates_sql(condition: str, reward_source: str, annotation_version: int | None) -> tuple[str, tuple]:
    """The query of one subset: (episode_id, num_steps) of episodes matching `condition` that have the reward."""
    source = REWARD_SOURCE_RE.match(reward_source)
    sql = (f"SELECT episode_id, num_steps FROM episodes WHERE ({condition}) "
           f"AND file_path <> '' AND num_steps >= 2")
    params: tuple = ()
    if source["annotator"] == "any":
        sql += " AND EXISTS (SELECT 1 FROM reward_sketches s WHERE s.episode_id = episodes.episode_id)"
    elif source["annotator"] is not None:
        sql += " AND EXISTS (SELECT 1 FROM reward_sketches s WHERE s.episode_id = episodes.episode_id AND s.annotator = ?)"
        params = (source["annotator"],)
    elif source["task"] is not None:
        sql += (" AND EXISTS (SELECT 1 FROM reward_annotations a WHERE a.episode_id = episodes.episode_id "
                "AND a.task = ? AND a.version = ?)")
        params = (source["task"], annotation_version)
    return sql + " ORDER BY episode_id", params


def _assemble(batch_id: int, picks: list[tuple[str, int]], episodes: list[_Episode], task_rows: int,
              length: int, reward_source: str) -> TrainingBatch:
    """Stack the windows; steps past an episode's end stay zero with mask 0."""
    first = episodes[0]
    b = len(picks)
    out = {
        "step_type": np.zeros((b, length), np.uint8),
        "reward": np.zeros((b, length), np.float32),
        "discount": np.zeros((b, length), np.float32),
        "action": np.zeros((b, length, first.action.shape[1]), np.float32),
        "mask": np.zeros((b, length), np.uint8),
    }
    observations = {name: np.zeros((b, length, *a.shape[1:]), a.dtype) for name, a in first.observations.items()}
    for i, ((_, start), ep) in enumerate(zip(picks, episodes)):
        stop = min(start + length, len(ep.step_type))
        n = stop - start
        for name in ("step_type", "reward", "discount", "action"):
            out[name][i, :n] = getattr(ep, name)[start:stop]
        out["mask"][i, :n] = 1
        for name, arr in ep.observations.items():
            observations[name][i, :n] = arr[start:stop]
    for arr in (*out.values(), *observations.values()):
        arr.flags.writeable = False  # handed over as is: the message makes no copy of a read-only array
    return TrainingBatch(batch_id=batch_id, episode_ids=tuple(e for e, _ in picks),
                         start_steps=tuple(s for _, s in picks), task_rows=task_rows, reward_source=reward_source,
                         observations=observations, **out)
