"""NES metadata schema: the SQL dialects, the tables, and the versioned migrations that build them.

The schema is written once, in SQL that SQLite and PostgreSQL both accept; the few places where they
differ (binary column type, auto-numbered key, parameter placeholder) live in `Dialect`. Migrations
are an ordered list; each is applied in its own transaction together with the `schema_version` row
that records it, so a crash mid-migration leaves the database at the previous version, never between.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


class MetadataError(Exception):
    """Base of every error the metadata store raises on purpose; `str(e)` is a one-line message."""


class SchemaTooNewError(MetadataError):
    """The database was migrated by newer code than this; opening it could corrupt it."""


@dataclass(frozen=True)
class Dialect:
    """What differs between the SQL backends. Everything else is shared SQL text."""

    name: str
    blob: str  # binary column type
    autoid: str  # column definition of an auto-numbered integer primary key
    placeholder: str  # parameter marker of the driver

    def sql(self, text: str) -> str:
        """`text` written with `?` markers, in this driver's marker style (our own SQL has no `?` literals)."""
        return text if self.placeholder == "?" else text.replace("?", self.placeholder)


SQLITE = Dialect("sqlite", blob="BLOB", autoid="INTEGER PRIMARY KEY", placeholder="?")
POSTGRES = Dialect("postgresql", blob="BYTEA", autoid="BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY", placeholder="%s")


# ---------------------------------------------------------------------------------------------
# migrations: append only; never edit a released step (databases in the field already ran it)

_V1_TABLES = """
CREATE TABLE episodes (
    episode_id TEXT PRIMARY KEY,
    task TEXT NOT NULL,
    episode_type TEXT NOT NULL,
    policy_name TEXT NOT NULL,
    policy_version BIGINT NOT NULL,
    actor_id TEXT NOT NULL,
    seed BIGINT NOT NULL,
    env_name TEXT NOT NULL,
    env_config_hash TEXT NOT NULL,
    condition TEXT NOT NULL,
    start_time_ns BIGINT NOT NULL,
    end_time_ns BIGINT,
    num_steps BIGINT,
    env_success BOOLEAN,
    total_reward DOUBLE PRECISION,
    end_reason TEXT,
    complete BOOLEAN NOT NULL,
    file_path TEXT NOT NULL,
    file_bytes BIGINT NOT NULL,
    stored_time_ns BIGINT NOT NULL
);
CREATE TABLE tags (
    episode_id TEXT NOT NULL REFERENCES episodes (episode_id) ON DELETE CASCADE,
    tag TEXT NOT NULL,
    created_time_ns BIGINT NOT NULL,
    PRIMARY KEY (episode_id, tag)
);
CREATE TABLE reward_sketches (
    id {autoid},
    episode_id TEXT NOT NULL REFERENCES episodes (episode_id) ON DELETE CASCADE,
    annotator TEXT NOT NULL,
    task TEXT NOT NULL,
    step_values {blob} NOT NULL,
    created_time_ns BIGINT NOT NULL
);
CREATE TABLE reward_models (
    task TEXT NOT NULL,
    version BIGINT NOT NULL,
    num_sketches BIGINT NOT NULL,
    metrics_json TEXT NOT NULL,
    created_time_ns BIGINT NOT NULL,
    PRIMARY KEY (task, version)
);
CREATE TABLE reward_annotations (
    episode_id TEXT NOT NULL REFERENCES episodes (episode_id) ON DELETE CASCADE,
    task TEXT NOT NULL,
    version BIGINT NOT NULL,
    step_values {blob} NOT NULL,
    created_time_ns BIGINT NOT NULL,
    PRIMARY KEY (episode_id, task, version),
    FOREIGN KEY (task, version) REFERENCES reward_models (task, version)
);
CREATE TABLE policies (
    name TEXT NOT NULL,
    version BIGINT NOT NULL,
    learner_step BIGINT NOT NULL,
    sha256 TEXT NOT NULL,
    created_time_ns BIGINT NOT NULL,
    PRIMARY KEY (name, version)
)
"""

# The slices users cut most (see `flywheel bench query`); each index named by the columns it covers.
_V2_INDEXES = """
CREATE INDEX episodes_task_time ON episodes (task, start_time_ns);
CREATE INDEX episodes_type_time ON episodes (episode_type, start_time_ns);
CREATE INDEX episodes_time ON episodes (start_time_ns);
CREATE INDEX episodes_task_type_success ON episodes (task, episode_type, env_success);
CREATE INDEX episodes_incomplete ON episodes (stored_time_ns) WHERE NOT complete;
CREATE INDEX tags_tag ON tags (tag, episode_id);
CREATE INDEX reward_sketches_episode ON reward_sketches (episode_id);
CREATE INDEX reward_sketches_task ON reward_sketches (task, created_time_ns);
CREATE INDEX reward_annotations_model ON reward_annotations (task, version)
"""


# Each annotation's summary as plain columns, so that SQL can slice episodes by what a reward model thinks
# of them (e.g. "agent episodes the newest lift_green model rates as successes"); `reward_latest` is
# every task's newest model's annotation. Rows stored before this step are filled in by `fill_summaries`.
_V3_SUMMARIES = """
ALTER TABLE reward_annotations ADD COLUMN max_value DOUBLE PRECISION;
ALTER TABLE reward_annotations ADD COLUMN final_value DOUBLE PRECISION;
ALTER TABLE reward_annotations ADD COLUMN mean_value DOUBLE PRECISION;
CREATE INDEX reward_annotations_max ON reward_annotations (task, version, max_value);
CREATE VIEW reward_latest AS
SELECT a.episode_id, a.task, a.version, a.max_value, a.final_value, a.mean_value FROM reward_annotations a
WHERE a.version = (SELECT max(m.version) FROM reward_models m WHERE m.task = a.task)
"""


# The acting policy's settings (noise, mistakes, who may take over) as a JSON object, so that a training
# set can be sliced by how its episodes were made; rows from before this step, or from policies that
# record none, hold '{}'.
_V4_POLICY_CONFIG = """
ALTER TABLE episodes ADD COLUMN policy_config_json TEXT NOT NULL DEFAULT '{{}}'
"""


# The digest of the messages an episode was stored from (storage_service.assembler: SHA-256 over each
# message's SHA-256, in order), so that a later episode under the same id is told apart from a resend of
# this one: a resend is a `duplicate`, anything else is `rejected` and the stored episode stands. NULL
# for rows stored before this step and for rows recorded from a start alone (no file).
_V5_CONTENT = """
ALTER TABLE episodes ADD COLUMN content_sha256 TEXT
"""


# Who wrote each record: the role of the certificate that signed the message it came from (wire.signing),
# "unverified" where storage runs without certificates, "unknown" for rows stored before this step.
_V6_WRITER = """
ALTER TABLE episodes ADD COLUMN writer_role TEXT NOT NULL DEFAULT 'unknown';
ALTER TABLE reward_sketches ADD COLUMN writer_role TEXT NOT NULL DEFAULT 'unknown';
ALTER TABLE reward_models ADD COLUMN writer_role TEXT NOT NULL DEFAULT 'unknown';
ALTER TABLE reward_annotations ADD COLUMN writer_role TEXT NOT NULL DEFAULT 'unknown';
ALTER TABLE policies ADD COLUMN writer_role TEXT NOT NULL DEFAULT 'unknown';
CREATE INDEX episodes_writer_role ON episodes (writer_role, start_time_ns)
"""


# For a store of a million episodes and more (`flywheel bench query --episodes 1000000`): each index is
# named by what it serves. A join from tags, sketches or annotations to `episodes` by id reads the usual
# columns from episodes_id_summary alone, in id order (SQLite's primary key index holds only the rowid,
# so without it each joined row costs a second, random lookup in the table). The two partial indexes
# hold only what samplers and learners draw from (complete, with a file). `episode_counts` keeps, per
# task and type, how many episodes there are, how many complete and successful, up to date by triggers
# in the writing transaction, so counting the store does not scan it.
_V7_SCALE = """
CREATE INDEX episodes_id_summary ON episodes
    (episode_id, task, episode_type, start_time_ns, num_steps, env_success, complete);
CREATE INDEX episodes_ready_task ON episodes (task, episode_id, num_steps) WHERE complete AND file_path <> '';
CREATE INDEX episodes_ready_task_stored ON episodes (task, stored_time_ns) WHERE complete AND file_path <> '';
CREATE INDEX reward_sketches_episode_task ON reward_sketches (episode_id, task);
CREATE TABLE episode_counts (
    task TEXT NOT NULL,
    episode_type TEXT NOT NULL,
    episodes BIGINT NOT NULL,
    complete_episodes BIGINT NOT NULL,
    successes BIGINT NOT NULL,
    PRIMARY KEY (task, episode_type)
);
INSERT INTO episode_counts (task, episode_type, episodes, complete_episodes, successes)
SELECT task, episode_type, count(*), sum(CASE WHEN complete THEN 1 ELSE 0 END),
       sum(CASE WHEN env_success THEN 1 ELSE 0 END) FROM episodes GROUP BY task, episode_type
"""
# One row's change to the counts, as SQL over {row} (NEW or OLD) with {sign} +1 or -1.
_COUNT_ADD = ("INSERT INTO episode_counts (task, episode_type, episodes, complete_episodes, successes) "
              "VALUES ({row}.task, {row}.episode_type, 1, CASE WHEN {row}.complete THEN 1 ELSE 0 END, "
              "CASE WHEN {row}.env_success THEN 1 ELSE 0 END) ON CONFLICT (task, episode_type) DO UPDATE SET "
              "episodes = episode_counts.episodes + 1, "
              "complete_episodes = episode_counts.complete_episodes + excluded.complete_episodes, "
              "successes = episode_counts.successes + excluded.successes")
_COUNT_REMOVE = ("UPDATE episode_counts SET episodes = episodes - 1, "
                 "complete_episodes = complete_episodes - CASE WHEN OLD.complete THEN 1 ELSE 0 END, "
                 "successes = successes - CASE WHEN OLD.env_success THEN 1 ELSE 0 END "
                 "WHERE task = OLD.task AND episode_type = OLD.episode_type")
_COUNTED = "task, episode_type, complete, env_success"  # the columns an UPDATE must change to move a count


def _v7_statements(d: Dialect) -> list[str]:
    statements = _statements(_V7_SCALE)(d)
    add_new = _COUNT_ADD.format(row="NEW")
    if d.name == "sqlite":
        return [*statements,
                f"CREATE TRIGGER episode_counts_insert AFTER INSERT ON episodes BEGIN {add_new}; END",
                f"CREATE TRIGGER episode_counts_update AFTER UPDATE OF {_COUNTED} ON episodes "
                f"BEGIN {_COUNT_REMOVE}; {add_new}; END",
                f"CREATE TRIGGER episode_counts_delete AFTER DELETE ON episodes BEGIN {_COUNT_REMOVE}; END"]
    # PostgreSQL: one row-level trigger function; names in it resolve by the writer's search_path.
    return [*statements,
            "CREATE FUNCTION episode_counts_apply() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
            f"IF TG_OP IN ('UPDATE', 'DELETE') THEN {_COUNT_REMOVE}; END IF; "
            f"IF TG_OP IN ('INSERT', 'UPDATE') THEN {add_new}; END IF; RETURN NULL; END $$",
            f"CREATE TRIGGER episode_counts_change AFTER INSERT OR DELETE OR UPDATE OF {_COUNTED} ON episodes "
            "FOR EACH ROW EXECUTE FUNCTION episode_counts_apply()"]


# Several storage services on one database (docs/CLUSTER.md, "Several storage services"): each episode row
# names the storage that holds its file (`storage_id`; '' for rows stored before this step, which belong to
# the storage whose data directory holds the file), and `storages` holds each service's registration: its
# namespace and the share of the actors' episode keys it ingests, checked at start-up against every other
# registration so that no two storages ever both own an episode.
_V8_STORAGES = """
ALTER TABLE episodes ADD COLUMN storage_id TEXT NOT NULL DEFAULT '';
CREATE INDEX episodes_storage ON episodes (storage_id, episode_id);
CREATE TABLE storages (
    storage_id TEXT PRIMARY KEY,
    namespace TEXT NOT NULL,
    actors TEXT NOT NULL,
    host TEXT NOT NULL,
    data_dir TEXT NOT NULL,
    registered_time_ns BIGINT NOT NULL
)
"""


# PostgreSQL keeps episode_counts per statement, not per row: v7's row trigger updated the same few counts
# rows once per inserted episode, and inside one transaction each update leaves a row version that later
# ones must step over, so a bulk load of 1M episodes slowed 20-fold (133 s per 100k rows against 6.7 s).
# These triggers add up the statement's transition tables (the rows it inserted, updated, deleted) and
# change each (task, type) count once per statement: one episode per statement (storage) costs the same,
# a COPY or multi-row INSERT of N episodes updates each count once. SQLite keeps its row triggers (it
# updates a row in place; its bulk load is not slowed).
_PG_COUNT_DELTA = ("SELECT task, episode_type, {sign} 1 AS n, {sign} CASE WHEN complete THEN 1 ELSE 0 END AS c, "
                   "{sign} CASE WHEN env_success THEN 1 ELSE 0 END AS s FROM {table}")
_PG_COUNT_APPLY = ("INSERT INTO episode_counts (task, episode_type, episodes, complete_episodes, successes) "
                   "SELECT task, episode_type, sum(n), sum(c), sum(s) FROM ({rows}) d GROUP BY task, episode_type "
                   "HAVING sum(n) <> 0 OR sum(c) <> 0 OR sum(s) <> 0 "
                   "ON CONFLICT (task, episode_type) DO UPDATE SET episodes = episode_counts.episodes + excluded.episodes, "
                   "complete_episodes = episode_counts.complete_episodes + excluded.complete_episodes, "
                   "successes = episode_counts.successes + excluded.successes")


def _v9_statements(d: Dialect) -> list[str]:
    if d.name == "sqlite":
        return []
    added = _PG_COUNT_DELTA.format(sign="", table="new_rows")
    removed = _PG_COUNT_DELTA.format(sign="-", table="old_rows")
    return [
        "DROP TRIGGER episode_counts_change ON episodes",
        "DROP FUNCTION episode_counts_apply()",
        # One function for the three triggers (each has only its own transition tables; a branch not taken
        # is never planned). Names resolve by the writer's search_path, as v7's did.
        "CREATE FUNCTION episode_counts_apply_statement() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
        f"IF TG_OP = 'INSERT' THEN {_PG_COUNT_APPLY.format(rows=added)}; "
        f"ELSIF TG_OP = 'DELETE' THEN {_PG_COUNT_APPLY.format(rows=removed)}; "
        f"ELSE {_PG_COUNT_APPLY.format(rows=f'{added} UNION ALL {removed}')}; END IF; RETURN NULL; END $$",
        "CREATE TRIGGER episode_counts_insert AFTER INSERT ON episodes REFERENCING NEW TABLE AS new_rows "
        "FOR EACH STATEMENT EXECUTE FUNCTION episode_counts_apply_statement()",
        # transition tables allow no column list: every UPDATE statement runs it; rows whose counted
        # columns did not change add up to zero and are skipped by the HAVING
        "CREATE TRIGGER episode_counts_update AFTER UPDATE ON episodes REFERENCING OLD TABLE AS old_rows "
        "NEW TABLE AS new_rows FOR EACH STATEMENT EXECUTE FUNCTION episode_counts_apply_statement()",
        "CREATE TRIGGER episode_counts_delete AFTER DELETE ON episodes REFERENCING OLD TABLE AS old_rows "
        "FOR EACH STATEMENT EXECUTE FUNCTION episode_counts_apply_statement()",
    ]


# The summary of each tagged episode on its tags rows, so that a tag's slice is read from one index alone
# (`SELECT episode_id, task, num_steps FROM tags WHERE tag = ?`) instead of a join that looks every row up
# in episodes_id_summary (at 1M episodes 10 000 lookups, about half of the join's time; docs/NES.md,
# "Measured query latency"). The columns are episodes' own, kept equal to them by the writing code and by
# triggers in the writing transaction: a tags row inserted without them (raw SQL, a process still running
# older code) is filled from its episode, and a change to an episode's summary (a start-only row replaced
# by the whole episode, an operator's UPDATE) is copied to its tags rows; deleting an episode deletes its
# tags (the foreign key). The migration fills the rows already there. `tags_tag` becomes covering under its
# old name (the summary after (tag, episode_id)), and `episodes_task_type_success_files` holds the id and
# file after (task, episode_type, env_success), so "a task's successes of a type, with their files" reads
# no table rows either; PostgreSQL keeps the extra columns as INCLUDE (not sorted on). The narrow
# `episodes_task_type_success` stays: whole-store aggregates by task scan it (on PostgreSQL it is 7 MB at
# 1M episodes, its repeated keys deduplicated, against the covering one's 129 MB).
TAG_SUMMARY = ("task", "episode_type", "start_time_ns", "num_steps", "env_success", "complete")
_TAG_SUMMARY_TYPES = ("TEXT", "TEXT", "BIGINT", "BIGINT", "BOOLEAN", "BOOLEAN")
TAG_SUMMARY_VERSION = 10
_SUMMARY = ", ".join(TAG_SUMMARY)


def _summary_changed(d: Dialect) -> str:
    """SQL over OLD and NEW: true where an episode's summary changed (NULLs compare as values)."""
    differs = "IS NOT" if d.name == "sqlite" else "IS DISTINCT FROM"  # SQLite has the latter only since 3.39
    return " OR ".join(f"OLD.{c} {differs} NEW.{c}" for c in TAG_SUMMARY)


def _v10_statements(d: Dialect) -> list[str]:
    added = [f"ALTER TABLE tags ADD COLUMN {c} {t}" for c, t in zip(TAG_SUMMARY, _TAG_SUMMARY_TYPES)]
    fill = (f"UPDATE tags SET ({_SUMMARY}) = (SELECT {_SUMMARY} FROM episodes e WHERE e.episode_id = tags.episode_id)")
    if d.name == "sqlite":
        indexes = [f"CREATE INDEX tags_tag ON tags (tag, episode_id, {_SUMMARY})",
                   "CREATE INDEX episodes_task_type_success_files ON episodes "
                   "(task, episode_type, env_success, episode_id, file_path)"]
        triggers = [
            f"CREATE TRIGGER tags_summary_insert AFTER INSERT ON tags WHEN NEW.task IS NULL BEGIN "
            f"UPDATE tags SET ({_SUMMARY}) = (SELECT {_SUMMARY} FROM episodes e WHERE e.episode_id = NEW.episode_id) "
            "WHERE episode_id = NEW.episode_id AND tag = NEW.tag; END",
            f"CREATE TRIGGER tags_summary_update AFTER UPDATE OF {_SUMMARY} ON episodes WHEN {_summary_changed(d)} BEGIN "
            f"UPDATE tags SET {', '.join(f'{c} = NEW.{c}' for c in TAG_SUMMARY)} WHERE episode_id = NEW.episode_id; END",
        ]
    else:
        indexes = [f"CREATE INDEX tags_tag ON tags (tag, episode_id) INCLUDE ({_SUMMARY})",
                   "CREATE INDEX episodes_task_type_success_files ON episodes (task, episode_type, env_success) "
                   "INCLUDE (episode_id, file_path)"]
        # Row triggers, but neither fires on an INSERT into episodes (a bulk load stays one COPY, as in v9):
        # the fill is per tags row before it is written, the copy only for an UPDATE that changes a summary.
        triggers = [
            "CREATE FUNCTION tags_summary_fill() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
            f"SELECT {_SUMMARY} INTO {', '.join(f'NEW.{c}' for c in TAG_SUMMARY)} FROM episodes e "
            "WHERE e.episode_id = NEW.episode_id FOR SHARE; RETURN NEW; END $$",  # see MetadataStore._tag_insert_sql
            "CREATE TRIGGER tags_summary_insert BEFORE INSERT ON tags FOR EACH ROW WHEN (NEW.task IS NULL) "
            "EXECUTE FUNCTION tags_summary_fill()",
            "CREATE FUNCTION tags_summary_follow() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
            f"UPDATE tags SET {', '.join(f'{c} = NEW.{c}' for c in TAG_SUMMARY)} WHERE episode_id = NEW.episode_id; "
            "RETURN NULL; END $$",
            f"CREATE TRIGGER tags_summary_update AFTER UPDATE OF {_SUMMARY} ON episodes FOR EACH ROW "
            f"WHEN ({_summary_changed(d)}) EXECUTE FUNCTION tags_summary_follow()",
        ]
    # filled before the indexes are built (once, not entry by entry); the replaced one dropped first
    return [*added, fill, "DROP INDEX tags_tag", *indexes, *triggers]


def _statements(script: str) -> Callable[[Dialect], list[str]]:
    return lambda d: [s.strip().format(blob=d.blob, autoid=d.autoid) for s in script.split(";") if s.strip()]


def unpack_values(blob: bytes) -> np.ndarray:
    """A `step_values` blob (little-endian float32) as a float32 array."""
    return np.frombuffer(bytes(blob), dtype="<f4").copy()


def value_summary(blob: bytes) -> tuple[float, float, float]:
    """(max, final, mean) of a `step_values` blob, as the summary columns store them."""
    values = unpack_values(blob).astype(np.float64)
    return float(values.max()), float(values[-1]), float(values.mean())


def fill_summaries(ex: Execute) -> None:
    """Compute the summary columns of every annotation that lacks them: the rows stored before migration 3,
    and later any that a process still running older code inserted (they leave the columns NULL)."""
    rows = ex("SELECT episode_id, task, version, step_values FROM reward_annotations WHERE max_value IS NULL").fetchall()
    for episode_id, task, version, blob in rows:
        ex("UPDATE reward_annotations SET max_value = ?, final_value = ?, mean_value = ? "
           "WHERE episode_id = ? AND task = ? AND version = ?", (*value_summary(blob), episode_id, task, version))


@dataclass(frozen=True)
class Migration:
    version: int
    description: str
    statements: Callable[[Dialect], list[str]]
    # Python run after the statements, in their transaction, and again at every later open (so it must be
    # idempotent): it fills in what rows written by code older than this migration lack.
    backfill: Callable[[Execute], None] | None = None


MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "episodes, tags, reward sketches, reward models, reward annotations, policies", _statements(_V1_TABLES)),
    Migration(2, "indexes for slicing episodes by task, type, time, success, completeness and tag", _statements(_V2_INDEXES)),
    Migration(3, "annotation summaries (max, final, mean reward) as columns and the reward_latest view",
              _statements(_V3_SUMMARIES), fill_summaries),
    Migration(4, "the acting policy's settings on every episode (policy_config_json)", _statements(_V4_POLICY_CONFIG)),
    Migration(5, "the digest of the messages each episode was stored from (content_sha256)", _statements(_V5_CONTENT)),
    Migration(6, "the writer's role on episodes, sketches, reward models, annotations and policies (writer_role)",
              _statements(_V6_WRITER)),
    Migration(7, "indexes for a million episodes and more (joins by id, what samplers and learners draw) and "
                 "episode_counts kept by triggers", _v7_statements),
    Migration(8, "the storage holding each episode's file (storage_id) and the storages' registrations (storages)",
              _statements(_V8_STORAGES)),
    Migration(9, "PostgreSQL: episode_counts kept per statement (transition tables), so bulk loads stay fast",
              _v9_statements),
    Migration(10, "each tagged episode's summary on its tags rows (kept by triggers), a covering tags_tag and "
                  "episodes_task_type_success_files (ids and files by task, type, success)", _v10_statements),
)
assert MIGRATIONS[TAG_SUMMARY_VERSION - 1].statements is _v10_statements
assert [m.version for m in MIGRATIONS] == list(range(1, len(MIGRATIONS) + 1)), "migrations must be numbered 1..N"
SCHEMA_VERSION = MIGRATIONS[-1].version


# ---------------------------------------------------------------------------------------------
# applying them


class Execute(Protocol):
    """Run one `?`-marked statement inside the current transaction; returns a DB-API cursor."""

    def __call__(self, sql: str, params: tuple = ()) -> Any: ...


class Transactional(Protocol):
    dialect: Dialect

    def transaction(self, exclusive: bool = False) -> AbstractContextManager[Execute]:
        """A write transaction; `exclusive` also serialises it against every other opener's migrations."""
        ...


def current_version(ex: Execute) -> int:
    row = ex("SELECT MAX(version) FROM schema_version").fetchone()
    return int(row[0]) if row and row[0] is not None else 0


def _refuse_newer(version: int, known: int) -> None:
    if version > known:
        raise SchemaTooNewError(
            f"metadata database is at schema version {version}, this code knows up to {known}; "
            "upgrade flywheel before opening it"
        )


def migrate(db: Transactional, migrations: tuple[Migration, ...] = MIGRATIONS) -> int:
    """Bring the database up to the last of `migrations`; return the version it is at.

    Idempotent: on a database already there it only re-runs the applied migrations' backfills, which
    change nothing unless older code wrote rows since. Safe against a concurrent opener, because every
    step re-reads the version inside its own serialised transaction.
    """
    known = migrations[-1].version if migrations else 0
    with db.transaction(exclusive=True) as ex:
        ex("CREATE TABLE IF NOT EXISTS schema_version ("
           "version BIGINT PRIMARY KEY, description TEXT NOT NULL, applied_time_ns BIGINT NOT NULL)")
        version = current_version(ex)
    _refuse_newer(version, known)
    for m in migrations:
        if m.version <= version:
            if m.backfill is not None:  # rows a process still running older code wrote since
                with db.transaction() as ex:
                    m.backfill(ex)
            continue
        with db.transaction(exclusive=True) as ex:
            version = current_version(ex)
            _refuse_newer(version, known)
            if version >= m.version:
                continue  # another process applied it meanwhile
            for statement in m.statements(db.dialect):
                ex(statement)
            if m.backfill is not None:
                m.backfill(ex)
            ex("INSERT INTO schema_version (version, description, applied_time_ns) VALUES (?, ?, ?)",
               (m.version, m.description, time.time_ns()))
            version = m.version
    return version
