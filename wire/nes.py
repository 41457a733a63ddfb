"""The client side of NES's queryables, for any process that reads or annotates the store remotely.

    nes = NesClient(session, Keys("default"))
    result = nes.query("SELECT episode_id FROM episodes WHERE task = ? AND complete", ["lift_green"])
    episode = nes.fetch_episode(result.rows[0][0])            # EpisodeData: start, end, every step
    nes.record(RewardSketch(...))                             # -> "stored" | "duplicate"

Request/reply formats are in docs/PROTOCOL.md (section 2). Every call has a timeout; a refusal or
an unreachable store raises NesError with storage's reason. With certificates, `record` requests
are signed, and storage records the signer's role with what it stores.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from wire import codec
from wire.bus import BusConfig, get_signed, open_session
from wire.episode_file import EpisodeData, read_episode_file
from wire.keys import Keys
from wire.messages import EPISODE_ID_RE, PolicyWeights, RewardAnnotation, RewardModelRecord, RewardSketch

RECORD_TYPES = (RewardSketch, RewardModelRecord, RewardAnnotation, PolicyWeights)


class NesError(RuntimeError):
    pass


@dataclass(frozen=True)
class Rows:
    columns: list[str]
    rows: list[tuple]
    truncated: bool = False  # storage cut the rows at max_rows or at its reply byte cap


def _json_value(value: object) -> str:
    return value.hex() if isinstance(value, (bytes, bytearray, memoryview)) else str(value)


def encode_query_reply(columns: Sequence[str], rows: Sequence[Sequence], truncated: bool,
                       max_bytes: int) -> tuple[bytes, bool]:
    """The nes/query reply, `{"columns": [..], "rows": [[..], ..], "truncated": bool}`, at most `max_bytes`.

    Rows are kept whole, in order, while they fit; the first that would not fit and every row after it
    are left out, and `truncated` is then true. Bytes values travel as hex, other non-JSON values as
    text. Returns the reply and its `truncated`. Raises ValueError if not even the column names fit.
    """
    head = '{"columns":' + json.dumps(list(columns)) + ',"rows":['
    size = len(head) + len('],"truncated":false}')  # ASCII: json.dumps escapes everything else
    if size > max_bytes:
        raise ValueError(f"the column names alone exceed the reply's {max_bytes} bytes")
    parts = []
    for row in rows:
        text = json.dumps(list(row), default=_json_value)
        if size + len(text) + 1 > max_bytes:
            truncated = True
            break
        parts.append(text)
        size += len(text) + 1
    return (head + ",".join(parts) + f'],"truncated":{"true" if truncated else "false"}}}').encode(), truncated


class NesClient:
    def __init__(self, session: zenoh.Session, keys: Keys, *, timeout_s: float = 10.0) -> None:
        self.session = session
        self.keys = keys
        self.timeout_s = timeout_s

    def _ask(self, key: str, payload: bytes) -> bytes:
        # signed with this session's certificate where the key is a signed request (nes/record).
        # The first answer is the answer; with several storages (docs/CLUSTER.md) a refusal from one that
        # does not hold an episode gives way to the holder's answer, so every reply is looked at.
        error = None
        for reply in get_signed(self.session, key, payload, self.timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            error = error or reply.err.payload.to_string()
        if error is not None:
            raise NesError(error)
        raise NesError(f"no storage answered on {key} within {self.timeout_s} s")

    def query(self, sql: str, params: Sequence = (), *, max_rows: int = 10_000, max_bytes: int | None = None) -> Rows:
        """Read-only SQL, run by storage (placeholders are `?`). At most `max_rows` rows and a reply of
        at most `max_bytes` (storage's own cap when None, or when smaller); `truncated` says if rows were cut."""
        request = {"sql": sql, "params": list(params), "max_rows": max_rows}
        if max_bytes is not None:
            request["max_bytes"] = max_bytes
        body = json.loads(self._ask(self.keys.nes_query(), json.dumps(request).encode()))
        return Rows(columns=body["columns"], rows=[tuple(r) for r in body["rows"]],
                    truncated=bool(body.get("truncated", False)))  # absent from storage before the flag

    def fetch_episode(self, episode_id: str) -> EpisodeData:
        """An episode's file, fetched and decoded (raises NesError if storage has none)."""
        if not EPISODE_ID_RE.match(episode_id):
            raise ValueError(f"not an episode id: {episode_id!r}")
        return read_episode_file(self._ask(self.keys.nes_episode(), episode_id.encode()))

    def record(self, msg: RewardSketch | RewardModelRecord | RewardAnnotation | PolicyWeights) -> str:
        """Store a record (a policy version: its name, version, step and hash); returns "stored",
        or "duplicate" if the store already had it."""
        if not isinstance(msg, RECORD_TYPES):
            raise TypeError(f"cannot record a {type(msg).__name__}")
        return json.loads(self._ask(self.keys.nes_record(), codec.encode(msg)))["status"]


def storage_status(endpoint: str, namespace: str, *, storage_id: str = "storage-0", timeout_s: float = 1.0) -> dict | None:
    """The storage service's counters from its status queryable, or None if it does not answer (yet)."""
    with open_session(BusConfig(namespace=namespace, connect=(endpoint,))) as session:
        for reply in session.get(Keys(namespace).status("storage", storage_id), timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    return None
