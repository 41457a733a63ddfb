"""NES metadata store: every method on SQLite and PostgreSQL, migrations, dedupe, durability, read-only queries.

PostgreSQL tests run against $FLYWHEEL_TEST_PG_URL (default postgresql://postgres@127.0.0.1:5432/test),
each in a fresh uniquely named schema that is dropped afterwards; they skip, saying why, when no
server answers.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from storage_service.metadata import (
    EPISODE_COLUMNS,
    MIGRATIONS,
    SCHEMA_VERSION,
    EpisodeRow,
    MetadataError,
    QueryError,
    QueryTimeout,
    ReadOnlyViolation,
    SchemaTooNewError,
    UnknownEpisodeError,
    open_metadata,
    with_search_path,
)
from storage_service.readonly import FetchTurns, PostgresReader, SqliteReader, check_query
from tests import samples

PG_URL = os.environ.get("FLYWHEEL_TEST_PG_URL", "postgresql://postgres@127.0.0.1:5432/test")
REPO = Path(__file__).resolve().parents[1]


def _pg_unreachable_reason() -> str | None:
    try:
        import psycopg

        with psycopg.connect(PG_URL, connect_timeout=2):
            return None
    except Exception as e:  # noqa: BLE001 - any failure means: skip, and say why
        return f"PostgreSQL unreachable at {PG_URL}: {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}"


_PG_SKIP = _pg_unreachable_reason()


@pytest.fixture
def pg_schema_url():
    """A function making fresh PostgreSQL schemas; yields their URLs; drops them all afterwards."""
    if _PG_SKIP:
        pytest.skip(_PG_SKIP)
    import psycopg

    made: list[str] = []

    def make() -> str:
        schema = f"nes_test_{uuid.uuid4().hex[:16]}"
        with psycopg.connect(PG_URL, autocommit=True) as admin:
            admin.execute(f"CREATE SCHEMA {schema}")
        made.append(schema)
        return with_search_path(PG_URL, schema)

    yield make
    with psycopg.connect(PG_URL, autocommit=True) as admin:
        for schema in made:
            admin.execute(f"DROP SCHEMA IF EXISTS {schema} CASCADE")


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """The metadata URL of an empty database: None (SQLite default under tmp_path) or a fresh PG schema."""
    if request.param == "sqlite":
        return None
    return request.getfixturevalue("pg_schema_url")()


@pytest.fixture
def store(db_url, tmp_path):
    with open_metadata(db_url, tmp_path) as s:
        yield s


def row(seed: int = 0, *, complete: bool = True, ended: bool = True, **changes) -> EpisodeRow:
    eid = samples.episode_id(seed)
    start = samples.start(eid, **changes.pop("start", {}))
    end = samples.end(eid) if ended else None
    values = dict(file_path=f"episodes/{eid}.mcap", file_bytes=1000 + seed, complete=complete, stored_time_ns=10 + seed)
    values.update(changes)
    return EpisodeRow.from_messages(start, end, **values)


def record_as_before_v4(store, rows) -> None:
    """Insert episode rows as code older than migration 4 did: without the policy_config_json column."""
    later = ("policy_config_json", "content_sha256", "writer_role", "storage_id")  # columns of migration 4 on
    columns = [c for c in EPISODE_COLUMNS if c not in later]
    with store._db.transaction() as ex:
        for r in rows:
            ex(f"INSERT INTO episodes ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})",
               tuple(getattr(r, c) for c in columns))


def count_rows(store, table: str) -> int:
    return store.query(f"SELECT count(*) FROM {table}").rows[0][0]


# ---------------------------------------------------------------------------------------------
# episodes


def test_episode_round_trip(store):
    r = row(1)
    assert store.record_episode(r)
    assert store.get_episode(r.episode_id) == r
    assert store.has_complete_episode(r.episode_id)
    assert store.get_episode(samples.episode_id(99)) is None
    assert not store.has_complete_episode(samples.episode_id(99))


def test_from_messages_without_end_leaves_outcome_empty(store):
    r = row(2, complete=False, ended=False, num_steps=5)
    assert (r.end_time_ns, r.env_success, r.total_reward, r.end_reason, r.num_steps) == (None, None, None, None, 5)
    assert store.record_episode(r)
    assert store.get_episode(r.episode_id) == r
    assert not store.has_complete_episode(r.episode_id)


def test_row_rejects_bad_fields():
    with pytest.raises(ValueError, match="relative"):
        row(0, file_path="/abs/x.mcap")
    with pytest.raises(ValueError, match="relative"):
        row(0, file_path="../x.mcap")
    with pytest.raises(ValueError, match="end of"):
        EpisodeRow.from_messages(samples.start(samples.episode_id(0)), samples.end(samples.episode_id(1)),
                                 file_path="a", file_bytes=1, complete=True, stored_time_ns=1)


def test_incomplete_row_is_replaced_by_complete_one_keeping_tags(store):
    partial = row(3, complete=False, ended=False, file_path="", file_bytes=0)  # a start recorded when it went quiet
    assert store.record_episode(partial)
    store.add_tag(partial.episode_id, "hard")
    assert store.record_episode(partial)  # a resent incomplete episode may replace the incomplete row
    full = row(3, complete=True, file_bytes=20)
    assert store.record_episode(full)
    assert store.get_episode(full.episode_id) == full
    assert store.tags(full.episode_id) == ["hard"]
    assert store.count_episodes() == 1


def test_a_row_with_a_file_is_never_replaced_even_when_incomplete(store):
    aborted = row(5, complete=False, file_bytes=10, content_sha256="ab" * 32)  # an actor's aborted end, stored
    assert store.record_episode(aborted)
    assert not store.record_episode(row(5, complete=True, file_bytes=20, content_sha256="cd" * 32))
    assert not store.record_episode(row(5, complete=False, ended=False, file_path="", file_bytes=0))
    assert store.get_episode(aborted.episode_id) == aborted


def test_complete_row_is_never_replaced(store):
    full = row(4)
    assert store.record_episode(full)
    assert not store.record_episode(row(4, file_bytes=999_999))
    assert not store.record_episode(row(4, complete=False, ended=False))
    assert store.get_episode(full.episode_id) == full


def test_count_episodes(store):
    store.record_episodes([row(i, start={"task": "lift_red" if i % 2 else "lift_green"}) for i in range(10)])
    assert store.count_episodes() == 10
    assert store.count_episodes("task = ?", ("lift_red",)) == 5
    assert store.count_episodes("task = ? AND complete AND env_success", ("lift_green",)) == 5
    with pytest.raises(ReadOnlyViolation):
        store.count_episodes("1 = 1; DELETE FROM episodes")
    assert store.count_episodes() == 10


# ---------------------------------------------------------------------------------------------
# tags, sketches, reward models, annotations, policies


def test_tags(store):
    eid = row(5).episode_id
    store.record_episode(row(5))
    assert store.add_tag(eid, "hard") and store.add_tag(eid, "demo")
    assert not store.add_tag(eid, "hard")
    assert store.tags(eid) == ["demo", "hard"]
    assert store.remove_tag(eid, "hard") and not store.remove_tag(eid, "hard")
    assert store.tags(eid) == ["demo"]
    unknown = samples.episode_id(77)
    for call in (lambda: store.add_tag(unknown, "x"), lambda: store.remove_tag(unknown, "x"), lambda: store.tags(unknown)):
        with pytest.raises(UnknownEpisodeError, match="no episode"):
            call()
    with pytest.raises(ValueError):
        store.add_tag(eid, " padded ")


def test_tag_episodes_in_bulk_skips_unknown_ids(store):
    store.record_episodes([row(i) for i in range(4)])
    store.tag_episodes([samples.episode_id(i) for i in (0, 2)] + [samples.episode_id(50)], "reviewed")
    store.tag_episodes([samples.episode_id(0)], "reviewed")  # again: no duplicate
    assert store.query("SELECT episode_id FROM tags WHERE tag = ? ORDER BY episode_id", ("reviewed",)).rows == [
        (samples.episode_id(0),), (samples.episode_id(2),)]


def test_sketches(store):
    eid = row(6).episode_id
    store.record_episode(row(6))
    a = np.linspace(0, 1, 12)
    b = np.full(12, 0.25, np.float32)
    id_a = store.add_sketch(eid, "alice", "lift_green", a)
    id_b = store.add_sketch(eid, "bob", "lift_green", b)
    assert id_a != id_b
    got = store.sketches(eid)
    assert [(s.id, s.annotator, s.task) for s in got] == [(id_a, "alice", "lift_green"), (id_b, "bob", "lift_green")]
    np.testing.assert_array_equal(got[0].values, a.astype(np.float32))
    assert got[1].values.dtype == np.float32
    for bad in (np.array([0.5, 1.5]), np.array([np.nan]), np.zeros((2, 2)), np.array([])):
        with pytest.raises(ValueError):
            store.add_sketch(eid, "alice", "lift_green", bad)
    with pytest.raises(UnknownEpisodeError):
        store.add_sketch(samples.episode_id(78), "alice", "lift_green", a)
    assert store.sketches(samples.episode_id(78)) == []


def test_reward_models(store):
    assert store.latest_reward_model("lift_green") is None
    assert store.add_reward_model("lift_green", 1, 10, {"val_mse": 0.2})
    assert store.add_reward_model("lift_green", 2, 25, {"val_mse": 0.1})
    assert not store.add_reward_model("lift_green", 2, 99, {})
    latest = store.latest_reward_model("lift_green")
    assert (latest.version, latest.num_sketches, latest.metrics) == (2, 25, {"val_mse": 0.1})
    assert store.latest_reward_model("lift_red") is None


def test_annotations_once_per_model_version(store):
    store.record_episodes([row(i) for i in range(3)])
    store.add_reward_model("lift_green", 1, 10, {})
    store.add_reward_model("lift_green", 2, 20, {})
    eid = samples.episode_id(0)
    values = np.linspace(-1, 2, 12)
    assert store.add_annotation(eid, "lift_green", 1, values)
    assert not store.add_annotation(eid, "lift_green", 1, values * 0)
    assert store.add_annotation(eid, "lift_green", 2, values)
    np.testing.assert_allclose(store.annotation(eid, "lift_green", 1), values, rtol=1e-6)
    assert store.annotation(eid, "lift_green", 3) is None
    assert store.unannotated_episodes("lift_green", 1) == sorted(samples.episode_id(i) for i in (1, 2))
    with pytest.raises(MetadataError, match="no reward model"):
        store.add_annotation(eid, "lift_green", 7, values)
    with pytest.raises(UnknownEpisodeError):
        store.add_annotation(samples.episode_id(79), "lift_green", 1, values)


def test_annotation_summaries_slice_episodes_by_reward(db_url, tmp_path):
    """Annotations stored before migration 3 get their summary columns filled; new ones get them on insert;
    `reward_latest` holds each task's newest model's annotations; read-only queries can filter on them."""
    early, late = np.array([0.1, 0.7, 0.4]), np.array([0.0, 0.2, 0.95, 0.9])
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:2]) as s:
        record_as_before_v4(s, [row(i) for i in range(3)])
        with s._db.transaction() as ex:  # as the code before migration 3 stored them: no summary columns
            ex("INSERT INTO reward_models (task, version, num_sketches, metrics_json, created_time_ns) "
               "VALUES (?, ?, ?, ?, ?)", ("lift_green", 1, 10, "{}", 1))
            for seed, values in ((0, early), (1, late)):
                ex("INSERT INTO reward_annotations (episode_id, task, version, step_values, created_time_ns) "
                   "VALUES (?, ?, ?, ?, ?)", (samples.episode_id(seed), "lift_green", 1, values.astype("<f4").tobytes(), 1))
    with open_metadata(db_url, tmp_path) as s:
        assert s.schema_version == SCHEMA_VERSION >= 3
        rows = s.query("SELECT episode_id, max_value, final_value, mean_value FROM reward_annotations "
                       "ORDER BY episode_id").rows
        expected = [(samples.episode_id(0), 0.7, 0.4, 0.4), (samples.episode_id(1), 0.95, 0.9, 0.5125)]
        assert [r[0] for r in rows] == [e[0] for e in expected]
        np.testing.assert_allclose([r[1:] for r in rows], [e[1:] for e in expected], rtol=1e-6)  # float32 blobs
        s.add_reward_model("lift_green", 2, 20, {})
        s.add_annotation(samples.episode_id(2), "lift_green", 2, late[::-1])
        s.add_annotation(samples.episode_id(0), "lift_green", 2, early * 0)
        assert s.query("SELECT max_value, final_value, mean_value FROM reward_annotations WHERE version = 2 "
                       "AND episode_id = ?", (samples.episode_id(2),)).rows == [
            (pytest.approx(0.95), 0.0, pytest.approx(0.5125))]
        assert s.query("SELECT episode_id, version FROM reward_latest ORDER BY episode_id").rows == [
            (samples.episode_id(0), 2), (samples.episode_id(2), 2)]
        rated = s.query("SELECT episode_id FROM episodes WHERE EXISTS (SELECT 1 FROM reward_latest r WHERE "
                        "r.episode_id = episodes.episode_id AND r.task = 'lift_green' AND r.max_value >= 0.9)").rows
        assert rated == [(samples.episode_id(2),)]
        with s._db.transaction() as ex:  # a process still running the older code, after the migration
            ex("INSERT INTO reward_annotations (episode_id, task, version, step_values, created_time_ns) "
               "VALUES (?, ?, ?, ?, ?)", (samples.episode_id(1), "lift_green", 2, late.astype("<f4").tobytes(), 1))
    with open_metadata(db_url, tmp_path) as s:  # the next writer to open fills its summaries in
        assert s.query("SELECT max_value, final_value, mean_value FROM reward_latest WHERE episode_id = ?",
                       (samples.episode_id(1),)).rows == [(pytest.approx(0.95), pytest.approx(0.9), pytest.approx(0.5125))]
        assert s.query("SELECT count(*) FROM reward_annotations WHERE max_value IS NULL").rows == [(0,)]


def test_policies(store):
    assert store.latest_policy("sac") is None
    assert store.add_policy("sac", 1, 1000, "a" * 64)
    assert store.add_policy("sac", 2, 2000, "b" * 64)
    assert not store.add_policy("sac", 2, 2000, "b" * 64)
    with pytest.raises(MetadataError, match="another sha256"):
        store.add_policy("sac", 2, 2000, "c" * 64)
    p = store.latest_policy("sac")
    assert (p.version, p.learner_step, p.sha256) == (2, 2000, "b" * 64)


# ---------------------------------------------------------------------------------------------
# queries


def test_query_returns_columns_rows_and_truncates(store):
    store.record_episodes([row(i) for i in range(5)])
    result = store.query("SELECT episode_id, num_steps FROM episodes WHERE num_steps = ? ORDER BY episode_id", (12,))
    assert result.columns == ["episode_id", "num_steps"]
    assert result.rows == [(samples.episode_id(i), 12) for i in range(5)] and not result.truncated
    cut = store.query("SELECT episode_id FROM episodes", max_rows=2)
    assert len(cut.rows) == 2 and cut.truncated
    assert store.query("SELECT count(*) FROM episodes WHERE file_path LIKE 'episodes/%' AND task = ?", ("lift_green",)).rows == [(5,)]
    assert store.query("SELECT 1;").rows == [(1,)]
    with pytest.raises(QueryError, match="nope"):
        store.query("SELECT nope FROM episodes")
    with pytest.raises(QueryError):
        store.query("SELEC 1")


WRITES = [
    "INSERT INTO tags (episode_id, tag, created_time_ns) VALUES ('00000000000000000000000000000001', 'x', 0)",
    "UPDATE episodes SET task = 'x'",
    "DELETE FROM episodes",
    "DROP TABLE episodes",
    "ATTACH DATABASE '/tmp/nes-attack.sqlite3' AS other",
    "PRAGMA query_only = OFF",
    "CREATE TEMP TABLE t AS SELECT * FROM episodes",
    "SELECT 1; DROP TABLE episodes",
    "SELECT 1; DELETE FROM episodes",
    "WITH x AS (DELETE FROM episodes RETURNING *) SELECT * FROM x",
    "SELECT set_config('default_transaction_read_only', 'off', false)",
    "SELECT * INTO stolen FROM episodes",
    "VACUUM",
    "-- a comment first\nDELETE FROM episodes",
    "/* */ SELECT 1 /* ; */ ; DELETE FROM episodes",
]


@pytest.mark.parametrize("sql", WRITES)
def test_query_refuses_every_write(store, sql):
    store.record_episode(row(0))
    store.add_tag(row(0).episode_id, "keep")
    with pytest.raises(ReadOnlyViolation, match="read-only"):
        store.query(sql)
    assert count_rows(store, "episodes") == 1 and store.tags(row(0).episode_id) == ["keep"]
    assert store.get_episode(row(0).episode_id).task == "lift_green"
    assert store.query("SELECT count(*) FROM schema_version").rows == [(SCHEMA_VERSION,)]
    assert store.integrity_check()


def test_check_query_ignores_keywords_inside_literals_and_names():
    assert check_query("SELECT 'drop; delete' AS \"update\" FROM episodes -- ; drop") == "SELECT 'drop; delete' AS \"update\" FROM episodes"
    assert check_query("SELECT/**/1") == "SELECT 1"
    assert check_query("SELECT update_time_ns, created FROM x;  ") == "SELECT update_time_ns, created FROM x"
    with pytest.raises(QueryError, match="empty"):
        check_query("  ")


SQLITE_LAYER_WRITES = ["INSERT INTO episodes (episode_id) VALUES ('x')", "DELETE FROM episodes", "DROP TABLE episodes",
                       "ATTACH DATABASE ':memory:' AS m", "PRAGMA query_only = OFF", "PRAGMA journal_mode = DELETE",
                       "CREATE TEMP TABLE t (a)", "SELECT 1; DROP TABLE episodes", "BEGIN IMMEDIATE"]


@pytest.mark.parametrize("sql", SQLITE_LAYER_WRITES)
def test_sqlite_reader_alone_cannot_write(tmp_path, sql):
    """The connection layer on its own, without the lexical check in front of it."""
    with open_metadata(None, tmp_path) as s:
        s.record_episode(row(0))
        reader = SqliteReader(tmp_path / "nes.sqlite3", timeout_s=5)
        try:
            with pytest.raises(ReadOnlyViolation):
                reader.execute(sql, (), 10)
            assert reader.execute("SELECT count(*) FROM episodes", (), 10).rows == [(1,)]
        finally:
            reader.close()
        assert s.integrity_check() and s.count_episodes() == 1


PG_LAYER_WRITES = ["INSERT INTO tags (episode_id, tag, created_time_ns) VALUES ('x', 'y', 0)", "DELETE FROM episodes",
                   "DROP TABLE episodes", "CREATE TEMP TABLE t (a int)", "SELECT 1; DROP TABLE episodes",
                   "WITH x AS (DELETE FROM episodes RETURNING *) SELECT * FROM x", "SELECT * INTO stolen FROM episodes",
                   "SELECT nextval(pg_get_serial_sequence('reward_sketches', 'id'))"]


def test_postgres_reader_alone_cannot_write(pg_schema_url):
    """The connection layer on its own: read-only transactions, one statement, settings rolled back."""
    url = pg_schema_url()
    with open_metadata(url, Path("/nonexistent")) as s:
        s.record_episode(row(0))
        reader = PostgresReader(url, timeout_s=5)
        try:
            for sql in PG_LAYER_WRITES:
                with pytest.raises(QueryError):  # ReadOnlyViolation, or the server's refusal of 2 statements
                    reader.execute(sql, (), 10)
            # set_config succeeds inside the READ ONLY transaction, but the rollback undoes it ...
            assert reader.execute("SELECT set_config('default_transaction_read_only', 'off', false)", (), 1).rows == [("off",)]
            assert reader.execute("SHOW default_transaction_read_only", (), 1).rows == [("on",)]
            with pytest.raises(ReadOnlyViolation):  # ... and even in the same transaction, this one stays read only
                reader.execute("WITH c AS (SELECT set_config('default_transaction_read_only', 'off', false)) "
                               "DELETE FROM episodes WHERE EXISTS (SELECT 1 FROM c)", (), 1)
            with pytest.raises(ReadOnlyViolation):
                reader.execute("SELECT set_config('transaction_read_only', 'off', false)", (), 1)
            assert reader.execute("SELECT count(*) FROM episodes", (), 1).rows == [(1,)]
        finally:
            reader.close()
        assert s.count_episodes() == 1 and s.integrity_check()


def test_query_timeout(db_url, tmp_path):
    slow = ("WITH RECURSIVE r(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM r) SELECT count(*) FROM r"
            if db_url is None else "SELECT pg_sleep(5)")
    with open_metadata(db_url, tmp_path, query_timeout_s=0.2) as s:
        with pytest.raises(QueryTimeout, match="0.2 s"):
            s.query(slow)
        assert s.query("SELECT 1").rows == [(1,)]  # the session is usable afterwards


SLOW_SQLITE = "WITH RECURSIVE r(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM r) SELECT count(*) FROM r"


def test_concurrent_queries_do_not_wait_behind_a_slow_one(db_url, tmp_path):
    slow = SLOW_SQLITE if db_url is None else "SELECT pg_sleep(10)"
    with open_metadata(db_url, tmp_path, query_timeout_s=3.0, query_readers=3) as s:
        s.query("SELECT 1")  # the first reader is open
        outcome: list[BaseException] = []
        started = threading.Event()

        def run_slow():
            started.set()
            try:
                s.query(slow)
            except QueryTimeout as e:
                outcome.append(e)

        slow_threads = [threading.Thread(target=run_slow) for _ in range(2)]
        for t in slow_threads:
            t.start()
        started.wait(5)
        time.sleep(0.3)  # let both slow queries get going: what is measured is a query behind them
        began = time.perf_counter()
        assert s.query("SELECT 1").rows == [(1,)]
        latency_s = time.perf_counter() - began
        for t in slow_threads:
            t.join(10)
        assert latency_s < 0.5, f"SELECT 1 waited {latency_s:.2f} s behind slow queries"
        assert len(outcome) == 2  # each slow one still ran into its own time limit


def test_queries_beyond_the_readers_wait_their_turn_then_fail_clearly(tmp_path):
    with open_metadata(None, tmp_path, query_timeout_s=1.0, query_readers=1, reader_wait_s=0.2) as s:
        errors: list[BaseException] = []
        t = threading.Thread(target=lambda: errors.append(pytest.raises(QueryTimeout, s.query, SLOW_SQLITE)))
        t.start()
        time.sleep(0.1)
        with pytest.raises(QueryError, match="busy"):  # waited reader_wait_s for the one reader
            s.query("SELECT 1")
        t.join(5)
        assert s.query("SELECT 1").rows == [(1,)]


def test_a_result_cut_at_max_rows_is_only_that_many_rows_of_work(db_url, tmp_path):
    """The server is asked for max_rows + 1 rows (PostgreSQL's driver would otherwise take the whole
    result): a query with no end of rows answers at once, cut, instead of running into its time limit."""
    endless = "WITH RECURSIVE r(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM r) SELECT n FROM r"
    with open_metadata(db_url, tmp_path, query_timeout_s=5.0) as s:
        began = time.perf_counter()
        result = s.query(endless, max_rows=100)
        assert time.perf_counter() - began < 2.5
        assert result.truncated and [r[0] for r in result.rows] == list(range(1, 101))
        ordered = s.query("SELECT n FROM (SELECT 3 AS n UNION ALL SELECT 1 UNION ALL SELECT 2) AS v ORDER BY n DESC -- last", max_rows=2)
        assert ordered.rows == [(3,), (2,)] and ordered.truncated and ordered.columns == ["n"]


# a row every 100k steps of the recursion (about 0.05-0.2 s): a fetch that SQLite answers slowly, row by row
SLOW_ROWS_SQLITE = "WITH RECURSIVE r(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM r) SELECT n FROM r WHERE n % 100000 = 0"


def test_a_slow_fetch_does_not_hold_up_another_readers_rows(tmp_path):
    """Readers take turns fetching rows (FetchTurns), but a turn held by a fetch whose rows come slowly
    lets the next reader through after wait_s, not after the slow one's time limit."""
    with open_metadata(None, tmp_path, query_timeout_s=3.0, query_readers=2) as s:
        s.record_episodes([row(i) for i in range(2000)])
        s.query("SELECT 1")
        outcome: list[BaseException] = []
        t = threading.Thread(target=lambda: outcome.append(pytest.raises(QueryTimeout, s.query, SLOW_ROWS_SQLITE)))
        t.start()
        time.sleep(0.8)  # past its first row: fetching the next ones, in its turn
        began = time.perf_counter()
        assert len(s.query("SELECT episode_id, task FROM episodes").rows) == 2000
        latency_s = time.perf_counter() - began
        t.join(10)
        assert latency_s < 1.0, f"2000 rows took {latency_s:.2f} s beside a slow fetch"  # 3 s if it waited
        assert len(outcome) == 1


def test_fetch_turns_go_in_arrival_order_and_never_wait_past_wait_s():
    turns, order = FetchTurns(wait_s=5.0), []
    holding = threading.Event()

    def hold(name: str, seconds: float) -> None:
        with turns.turn():
            order.append(name)
            holding.set()
            time.sleep(seconds)

    first = threading.Thread(target=hold, args=("first", 0.3))
    first.start()
    holding.wait(5)
    waiters = []
    for name in ("second", "third"):  # queue up in this order behind the first
        waiters.append(threading.Thread(target=hold, args=(name, 0.0)))
        waiters[-1].start()
        time.sleep(0.05)
    began = time.perf_counter()
    for w in (first, *waiters):
        w.join(10)
    assert order == ["first", "second", "third"]
    assert time.perf_counter() - began < 3.0  # handed over on release, not at wait_s

    impatient, done = FetchTurns(wait_s=0.05), []
    blocker = threading.Thread(target=lambda: (impatient.turn().__enter__(), time.sleep(2.0)))  # never released
    blocker.start()
    time.sleep(0.1)
    began = time.perf_counter()
    with impatient.turn():
        done.append(time.perf_counter() - began)
    assert done[0] < 1.0  # went ahead after wait_s; the holder's 2 s did not hold it
    blocker.join(5)


def test_sqlite_time_limit_interrupts_only_the_query_past_it(tmp_path):
    """The watchdog thread interrupts a query at its deadline; the many queries that finished before
    theirs leave nothing behind that could interrupt a later one."""
    with open_metadata(None, tmp_path, query_timeout_s=1.0, query_readers=1) as s:
        s.record_episodes([row(i) for i in range(100)])
        for _ in range(300):
            s.query("SELECT count(*) FROM episodes")
        took = "WITH RECURSIVE r(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM r LIMIT 300000) SELECT count(*) FROM r"
        began = time.perf_counter()
        assert s.query(took).rows == [(300000,)]  # well inside its own second
        assert time.perf_counter() - began < 1.0
        began = time.perf_counter()
        with pytest.raises(QueryTimeout, match="1 s"):
            s.query(SLOW_SQLITE)
        assert 0.9 < time.perf_counter() - began < 5.0
        assert s.query("SELECT count(*) FROM episodes").rows == [(100,)]


# ---------------------------------------------------------------------------------------------
# migrations, opening, durability


def index_names(store) -> set[str]:
    sql = ("SELECT name FROM sqlite_master WHERE type = 'index'" if store.dialect.name == "sqlite"
           else "SELECT indexname FROM pg_indexes WHERE schemaname = current_schema()")
    return {r[0] for r in store.query(sql).rows}


def test_migrations_are_idempotent_and_upgrade_step_by_step(db_url, tmp_path):
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:1]) as s:
        assert s.schema_version == 1
        record_as_before_v4(s, [row(0)])
        assert "episodes_task_time" not in index_names(s)
    for _ in range(2):
        with open_metadata(db_url, tmp_path) as s:
            assert s.schema_version == SCHEMA_VERSION
            assert s.query("SELECT version FROM schema_version ORDER BY version").rows == [(v,) for v in range(1, SCHEMA_VERSION + 1)]
            assert {"episodes_task_time", "tags_tag", "episodes_incomplete"} <= index_names(s)
            assert s.count_episodes() == 1
    with pytest.raises(SchemaTooNewError, match=f"version {SCHEMA_VERSION}, this code knows up to 1"):
        open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:1])  # the previous release's code


def test_older_code_refuses_newer_database(db_url, tmp_path):
    with open_metadata(db_url, tmp_path):
        pass
    if db_url is None:
        with sqlite3.connect(tmp_path / "nes.sqlite3") as raw:
            raw.execute("INSERT INTO schema_version VALUES (99, 'from the future', 0)")
    else:
        import psycopg

        with psycopg.connect(db_url, autocommit=True) as raw:
            raw.execute("INSERT INTO schema_version VALUES (99, 'from the future', 0)")
    with pytest.raises(SchemaTooNewError, match="version 99.*upgrade flywheel"):
        open_metadata(db_url, tmp_path)


def test_open_metadata_urls(tmp_path):
    path = tmp_path / "elsewhere" / "meta.sqlite3"
    with open_metadata(f"sqlite:///{path}", tmp_path) as s:
        s.record_episode(row(0))
        assert s.integrity_check()
    assert path.exists() and not (tmp_path / "nes.sqlite3").exists()
    with pytest.raises(MetadataError, match="unsupported"):
        open_metadata("mysql://x", tmp_path)


def test_sqlite_is_durable_by_configuration(tmp_path):
    with open_metadata(None, tmp_path) as s:
        conn = s._db.conn
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)
        assert conn.execute("PRAGMA synchronous").fetchone() == (2,)  # FULL
        assert conn.execute("PRAGMA busy_timeout").fetchone()[0] > 0
        assert conn.execute("PRAGMA foreign_keys").fetchone() == (1,)


_WRITER = """
import sys
from pathlib import Path
from storage_service.metadata import EpisodeRow, open_metadata
from tests import samples
url = sys.argv[1] if sys.argv[1] != "-" else None
store = open_metadata(url, Path(sys.argv[2]))
eid = samples.episode_id(42)
row = EpisodeRow.from_messages(samples.start(eid), samples.end(eid), file_path="episodes/x.mcap", file_bytes=1,
                               complete=True, stored_time_ns=1)
assert store.record_episode(row)
print("committed", flush=True)
sys.stdin.read()  # hold the connection open until killed
"""


def test_committed_row_survives_sigkill(db_url, tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, db_url or "-", str(tmp_path)], cwd=REPO,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "committed"  # returns once the writer reports, or at its exit
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    with open_metadata(db_url, tmp_path) as s:
        assert s.has_complete_episode(samples.episode_id(42))
        assert s.integrity_check()


def test_policy_settings_are_recorded_and_slice_episodes(db_url, tmp_path):
    """Migration 4: episodes stored before it read '{}'; new ones carry the acting policy's settings, and SQL
    slices by them (SQLite's ->> on the text; PostgreSQL's on a jsonb cast)."""
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:3]) as s:
        record_as_before_v4(s, [row(0)])
    noisy = json.dumps({"profile": "counterfactual", "gripper": {"spurious_toggle": 0.02}}, sort_keys=True)
    with open_metadata(db_url, tmp_path) as s:
        assert s.schema_version == SCHEMA_VERSION >= 4
        s.record_episodes([row(1, start={"policy_config_json": noisy})])
        assert s.get_episode(samples.episode_id(0)).policy_config_json == "{}"
        assert s.get_episode(samples.episode_id(1)).policy_config_json == noisy
        field = "policy_config_json ->> 'profile'" if s.dialect.name == "sqlite" else \
            "policy_config_json::jsonb ->> 'profile'"
        assert s.query(f"SELECT episode_id FROM episodes WHERE {field} = 'counterfactual'").rows == [
            (samples.episode_id(1),)]
