"""NES at scale (schema v7): the migration adds its indexes and counts to an existing store on both
backends, every benchmarked query returns the same rows before and after it, the counts follow every
write, and SQLite's planner uses the index meant for each typical query. No timings here: those are
`flywheel bench query`'s (docs/BENCHMARKS.md)."""

from __future__ import annotations

import numpy as np
import pytest

from storage_service import bench_query
from storage_service.metadata import MIGRATIONS, SCHEMA_VERSION, open_metadata
from tests.test_metadata import db_url, pg_schema_url, row  # noqa: F401 - fixtures

EPISODES = 4000
V7_INDEXES = {"episodes_id_summary", "episodes_ready_task", "episodes_ready_task_stored", "reward_sketches_episode_task"}
COUNTS_SQL = "SELECT task, episode_type, episodes, complete_episodes, successes FROM episode_counts WHERE episodes > 0 ORDER BY 1, 2"
SCAN_COUNTS_SQL = ("SELECT task, episode_type, count(*), sum(CASE WHEN complete THEN 1 ELSE 0 END), "
                   "sum(CASE WHEN env_success THEN 1 ELSE 0 END) FROM episodes GROUP BY 1, 2 ORDER BY 1, 2")


def _results(store, names, ids) -> dict[str, list]:
    """Every query of `names`, five parameter sets each (the same sets on every call), rows sorted."""
    rng = np.random.default_rng(7)
    out = {}
    for name in names:
        for k in range(5):
            result = store.query(bench_query.ALL_QUERIES[name], bench_query._params(name, rng, ids))
            assert not result.truncated
            out[f"{name}/{k}"] = sorted(result.rows, key=repr)
    return out


def _indexes(store) -> set[str]:
    if store.dialect.name == "sqlite":
        sql = "SELECT name FROM sqlite_master WHERE type = 'index'"
    else:
        sql = "SELECT indexname FROM pg_indexes WHERE schemaname = current_schema()"
    return {r[0] for r in store.query(sql).rows}


def test_migration_7_adds_indexes_and_counts_to_an_old_store_and_changes_no_result(db_url, tmp_path):  # noqa: F811
    names = [n for n in bench_query.ALL_QUERIES if n != "count_per_task"]  # that one reads the v7 table
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:6]) as old:
        assert old.schema_version == 6
        bench_query.load(old, EPISODES, seed=3)
        ids = [r[0] for r in old.query("SELECT episode_id FROM episodes ORDER BY episode_id", max_rows=50).rows]
        assert not V7_INDEXES & _indexes(old)
        before = _results(old, names, ids)
        scan_counts = old.query(SCAN_COUNTS_SQL).rows
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:7]) as new:  # v8 adds a column to SELECT *
        assert new.schema_version == 7 <= SCHEMA_VERSION
        assert V7_INDEXES <= _indexes(new)
        assert _results(new, names, ids) == before
        assert new.query(COUNTS_SQL).rows == scan_counts
        per_task = {}
        for task, _, episodes, _, successes in scan_counts:
            per_task.setdefault(task, [0, 0])
            per_task[task] = [per_task[task][0] + episodes, per_task[task][1] + successes]
        assert new.query(bench_query.QUERIES["count_per_task"]).rows == [(t, *v) for t, v in sorted(per_task.items())]
        assert sorted(new.query(bench_query.SCANS["count_per_task_scan"]).rows) == sorted(
            new.query(bench_query.QUERIES["count_per_task"]).rows)
    with open_metadata(db_url, tmp_path) as again:  # reopening changes nothing
        assert again.query(COUNTS_SQL).rows == scan_counts


def test_episode_counts_follow_inserts_replacements_and_deletes(db_url, tmp_path):  # noqa: F811
    with open_metadata(db_url, tmp_path) as store:
        def assert_counts_match():
            assert store.query(COUNTS_SQL).rows == store.query(SCAN_COUNTS_SQL).rows

        # a start recorded alone (incomplete, no file, no outcome), then the whole episode replaces it
        assert store.record_episode(row(0, complete=False, ended=False, file_path="", file_bytes=0))
        assert_counts_match()
        assert store.query(COUNTS_SQL).rows[0][2:] == (1, 0, 0)
        assert store.record_episode(row(0))
        assert_counts_match()
        assert not store.record_episode(row(0))  # a complete row stands: nothing moves
        store.record_episodes([row(i, start={"task": "stack_green_on_red"}) for i in range(1, 6)])
        assert_counts_match()
        with store._db.transaction() as ex:  # no API deletes episodes; an operator's SQL may
            ex("DELETE FROM episodes WHERE episode_id = ?", (row(2).episode_id,))
            ex("UPDATE episodes SET task = 'lift_red', env_success = NOT env_success WHERE episode_id = ?",
               (row(3).episode_id,))
        assert_counts_match()
        assert sum(r[2] for r in store.query(COUNTS_SQL).rows) == 5


# The index each typical query must use (a substring of SQLite's EXPLAIN QUERY PLAN), per bench query.
PLANS = {
    "by_task": ["INDEX episodes_task_time (task=?)"],
    "by_type": ["INDEX episodes_type_time (episode_type=? AND start_time_ns>?)"],
    "by_time_range": ["INDEX episodes_time (start_time_ns>? AND start_time_ns<?)"],
    "by_tag": ["COVERING INDEX tags_tag (tag=?)", "COVERING INDEX episodes_id_summary (episode_id=?)"],
    # a page: read from the key on, in the index's order; only the page's rows are joined (and sorted)
    "by_tag_page": ["MATERIALIZE t", "COVERING INDEX tags_tag (tag=? AND episode_id>?)",
                    "COVERING INDEX episodes_id_summary (episode_id=?)"],
    "task_type_success": ["INDEX episodes_task_type_success (task=? AND episode_type=? AND env_success=?)"],
    "count_per_task": ["SCAN episode_counts"],
    "by_id": ["INDEX sqlite_autoindex_episodes_1 (episode_id=?)"],
    "sampler_task": ["INDEX episodes_ready_task (task=?)"],
    "learner_new": ["INDEX episodes_ready_task_stored (task=? AND stored_time_ns>?)"],
    "reward_unsketched": ["COVERING INDEX reward_sketches_episode_task (episode_id=? AND task=?)"],
}


@pytest.fixture(scope="module")
def bench_store(tmp_path_factory):
    """A SQLite store of the bench's synthetic episodes, analysed, shared by the plan tests."""
    with open_metadata(None, tmp_path_factory.mktemp("plans")) as store:
        bench_query.load(store, EPISODES, seed=3)
        yield store


@pytest.mark.parametrize("name", list(PLANS))
def test_sqlite_planner_uses_the_index_of_each_typical_query(bench_store, name):
    ids = [r[0] for r in bench_store.query("SELECT episode_id FROM episodes", max_rows=10).rows]
    params = bench_query._params(name, np.random.default_rng(0), ids)
    plan = " / ".join(r[3] for r in bench_store.query("EXPLAIN QUERY PLAN " + bench_query.ALL_QUERIES[name], params).rows)
    for expected in PLANS[name]:
        assert expected in plan, plan
    assert "SCAN episodes" not in plan and "SCAN e " not in plan + " ", plan
    if name in ("by_task", "by_type"):
        assert "TEMP B-TREE" not in plan, plan  # the first rows come without sorting the whole slice


def test_query_pages_return_the_whole_slice_once_in_key_order(bench_store):
    whole = bench_store.query(bench_query.QUERIES["by_tag"], ("reviewed",))
    assert not whole.truncated and len(whole.rows) > 250
    pages = list(bench_store.query_pages(bench_query.QUERIES["by_tag_page"], ("reviewed",), after=""))
    assert len(pages) == -(-len(whole.rows) // 1000) and all(len(p.rows) == 1000 for p in pages[:-1])
    paged = [r for p in pages for r in p.rows]
    assert paged == sorted(whole.rows)  # every row once, in id order
    # a page cut short by bytes loses nothing: the next one starts after its last row
    small = list(bench_store.query_pages(bench_query.QUERIES["by_tag_page"], ("reviewed",), after="", max_bytes=4000))
    assert len(small) > len(pages) and any(p.truncated for p in small)
    assert [r for p in small for r in p.rows] == paged


def _assert_counts_exact(store) -> None:
    assert store.query(COUNTS_SQL).rows == store.query(SCAN_COUNTS_SQL).rows


def test_episode_counts_exact_after_bulk_loads_and_per_episode_writes(db_url, tmp_path):  # noqa: F811
    """Bulk loads (record_episodes: one COPY on PostgreSQL, counted once per statement since schema v9)
    and storage's one-episode writes, on a store migrated from v7 with counts already in it."""
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:7]) as old:
        bench_query.load(old, 1500, seed=5)
        _assert_counts_exact(old)
    with open_metadata(db_url, tmp_path) as store:
        _assert_counts_exact(store)  # the migration keeps them
        bench_query.load(store, 2500, seed=6)
        _assert_counts_exact(store)
        assert sum(r[2] for r in store.query(COUNTS_SQL).rows) == 4000
        for i in range(20):  # as storage writes: a start alone, then the whole episode replaces it
            assert store.record_episode(row(100 + i, complete=False, ended=False, file_path="", file_bytes=0,
                                            start={"task": "lift_red"}))
            assert store.record_episode(row(100 + i, start={"task": "lift_red"}))
            assert not store.record_episode(row(100 + i))  # a duplicate moves nothing
        _assert_counts_exact(store)
        with store._db.transaction() as ex:  # an operator's SQL over many rows at once
            ex("UPDATE episodes SET env_success = NOT env_success, task = 'lift_blue' WHERE task = 'lift_red'")
            ex("UPDATE episodes SET num_steps = num_steps + 1 WHERE episode_type = 'agent'")  # no counted column
            ex("DELETE FROM episodes WHERE episode_type = 'scripted'")
        _assert_counts_exact(store)
        assert sum(r[2] for r in store.query(COUNTS_SQL).rows) == store.count_episodes()


def test_postgres_keeps_counts_with_statement_triggers(pg_schema_url, tmp_path):  # noqa: F811
    """Schema v9: no per-row trigger on episodes (a bulk load updated each counts row once per episode)."""
    with open_metadata(pg_schema_url(), tmp_path) as store:
        rows = store.query("SELECT t.tgname, (t.tgtype & 1) = 1 AS per_row FROM pg_trigger t "
                           "JOIN pg_class c ON c.oid = t.tgrelid JOIN pg_namespace n ON n.oid = c.relnamespace "
                           "WHERE c.relname = 'episodes' AND n.nspname = current_schema() AND NOT t.tgisinternal "
                           "ORDER BY 1").rows
        assert rows == [("episode_counts_delete", False), ("episode_counts_insert", False),
                        ("episode_counts_update", False)]
