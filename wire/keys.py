"""Every Zenoh key expression of the system, built here and nowhere else.

All keys live under `flywheel/<namespace>/`, so two clusters on one network never see each
other's traffic. Segments that come from data (actor ids, episode ids, policy names) are checked,
so no caller can smuggle a wildcard (`*`, `**`, `$*`) or an extra `/` into a key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from wire.errors import WireError
from wire.messages import EPISODE_ID_RE, IDENTIFIER_RE

ROOT = "flywheel"
NAMESPACE_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,62}$")
ROLE_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
EPISODE_PARTS = ("start", "steps", "end")
ACTOR_PATTERN_RE = re.compile(r"^(\*|(?!\$\*$)(?!.*\$\*\$\*)(?=.{1,64}$)[A-Za-z0-9_.-]*(\$\*[A-Za-z0-9_.-]*)*)$")
"""A storage's share of the actors (`flywheel storage --actors`): `*` (every actor), an actor id, or an
actor id pattern with Zenoh's sub-chunk wildcard `$*` (`robot1-$*`: every id that begins `robot1-`)."""
BATCH_NUMBER_RE = re.compile(r"[0-9]{1,7}")
"""The `<n>` of `steps/<n>`: ASCII digits only (str.isdigit also takes "²", which int() refuses, and "٣")."""


def _segment(name: str, value: str, pattern: re.Pattern = IDENTIFIER_RE) -> str:
    if not isinstance(value, str) or not pattern.match(value):
        raise WireError(name, f"{value!r} is not a valid key segment (pattern {pattern.pattern})")
    return value


@dataclass(frozen=True)
class EpisodeKey:
    """A parsed episode key: `flywheel/<ns>/episodes/<actor>/<episode>/<part>[/<batch>]`."""

    actor_id: str
    episode_id: str
    part: str  # "start" | "steps" | "end"
    batch_index: int | None = None


@dataclass(frozen=True)
class Keys:
    """Key builders for one cluster namespace."""

    namespace: str = "default"

    def __post_init__(self) -> None:
        _segment("namespace", self.namespace, NAMESPACE_RE)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.namespace}"

    # --- episodes: actors put, storage subscribes -------------------------------------------
    def episode_start(self, actor_id: str, episode_id: str) -> str:
        return f"{self._episode(actor_id, episode_id)}/start"

    def episode_steps(self, actor_id: str, episode_id: str, batch_index: int) -> str:
        if isinstance(batch_index, bool) or not isinstance(batch_index, int) or batch_index < 0:
            raise WireError("batch_index", f"must be a non-negative integer, got {batch_index!r}")
        return f"{self._episode(actor_id, episode_id)}/steps/{batch_index}"

    def episode_end(self, actor_id: str, episode_id: str) -> str:
        return f"{self._episode(actor_id, episode_id)}/end"

    def all_episodes(self) -> str:
        return f"{self.prefix}/episodes/**"

    def episodes_of(self, actor_pattern: str) -> str:
        """The episode keys of the actors `actor_pattern` (ACTOR_PATTERN_RE) matches; `*`: every actor's."""
        if actor_pattern == "*":
            return self.all_episodes()
        return f"{self.prefix}/episodes/{_segment('actor pattern', actor_pattern, ACTOR_PATTERN_RE)}/**"

    def _episode(self, actor_id: str, episode_id: str) -> str:
        actor = _segment("actor_id", actor_id)
        episode = _segment("episode_id", episode_id, EPISODE_ID_RE)
        return f"{self.prefix}/episodes/{actor}/{episode}"

    def parse_episode_key(self, key: str) -> EpisodeKey:
        """Split an episode key; raise WireError for anything that is not one of ours."""
        head = f"{self.prefix}/episodes/"
        if not isinstance(key, str) or not key.startswith(head):
            raise WireError("key", f"{key!r} is not an episode key of namespace {self.namespace!r}")
        parts = key[len(head) :].split("/")
        if len(parts) not in (3, 4) or parts[2] not in EPISODE_PARTS or (len(parts) == 4) != (parts[2] == "steps"):
            raise WireError("key", f"{key!r} is not <actor>/<episode>/start|end or <actor>/<episode>/steps/<n>")
        actor = _segment("key.actor_id", parts[0])
        episode = _segment("key.episode_id", parts[1], EPISODE_ID_RE)
        batch = None
        if len(parts) == 4:
            if not BATCH_NUMBER_RE.fullmatch(parts[3]):
                raise WireError("key.batch_index", f"{parts[3]!r} is not a batch number")
            batch = int(parts[3])
        return EpisodeKey(actor, episode, parts[2], batch)

    # --- acknowledgements: storage puts, each actor subscribes to its own ------------------
    def ack(self, actor_id: str, episode_id: str) -> str:
        return f"{self.prefix}/acks/{_segment('actor_id', actor_id)}/{_segment('episode_id', episode_id, EPISODE_ID_RE)}"

    def acks_for(self, actor_id: str) -> str:
        return f"{self.prefix}/acks/{_segment('actor_id', actor_id)}/*"

    # --- policies: the learner puts and serves the latest; actors subscribe and query -------
    def policy(self, name: str) -> str:
        return f"{self.prefix}/policy/{_segment('policy name', name)}"

    def all_policies(self) -> str:
        return f"{self.prefix}/policy/*"

    # --- store queries, liveliness, errors ---------------------------------------------------
    def nes_query(self) -> str:
        """Queryable: read-only SQL (JSON request and reply)."""
        return f"{self.prefix}/nes/query"

    def nes_episode(self) -> str:
        """Queryable: an episode's MCAP file, by episode id."""
        return f"{self.prefix}/nes/episode"

    def nes_record(self) -> str:
        """Queryable: store a reward sketch, reward model record or reward annotation."""
        return f"{self.prefix}/nes/record"

    def nes_batches(self) -> str:
        """Queryable: fixed-ratio training batches (JSON request, TrainingBatch replies; docs/BATCHES.md)."""
        return f"{self.prefix}/nes/batches"

    def alive(self, role: str, process_id: str) -> str:
        return f"{self.prefix}/alive/{_segment('role', role, ROLE_RE)}/{_segment('process id', process_id)}"

    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    def status(self, role: str, process_id: str) -> str:
        """Queryable of a process's counters (JSON)."""
        return f"{self.prefix}/status/{_segment('role', role, ROLE_RE)}/{_segment('process id', process_id)}"

    def all_status(self) -> str:
        return f"{self.prefix}/status/**"

    def errors(self, role: str, process_id: str) -> str:
        return f"{self.prefix}/errors/{_segment('role', role, ROLE_RE)}/{_segment('process id', process_id)}"

    def all_errors(self) -> str:
        return f"{self.prefix}/errors/**"
