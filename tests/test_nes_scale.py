"""NES at scale (schema v7, v10): the migrations add their indexes, counts and tag summaries to an existing
store on both backends, every benchmarked query returns the same rows before and after them, the counts
and the tags' copies of their episodes' summaries follow every write, and the planners use the index
meant for each typical query. No timings here: those are `flywheel bench query`'s (docs/BENCHMARKS.md)."""

from __future__ import annotations

import numpy as np
import pytest

from storage_service import bench_query
from storage_service.metadata import MIGRATIONS, SCHEMA_VERSION, open_metadata
from storage_service.schema import TAG_SUMMARY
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
    # count_per_task reads the v7 table, the tag queries v10's columns (tested below against the old join)
    names = [n for n in bench_query.ALL_QUERIES if n not in ("count_per_task", "by_tag", "by_tag_page")]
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
    # schema v10: the tag's index entries alone, no lookup in episodes (NOT_IN_PLANS)
    "by_tag": ["COVERING INDEX tags_tag (tag=?)"],
    # a page: read from the key on, in the index's order, not sorted
    "by_tag_page": ["COVERING INDEX tags_tag (tag=? AND episode_id>?)"],
    "task_type_success": ["COVERING INDEX episodes_task_type_success_files (task=? AND episode_type=? AND env_success=?)"],
    "count_per_task": ["SCAN episode_counts"],
    "count_per_task_scan": ["SCAN episodes USING COVERING INDEX episodes_task_type_success"],  # the narrow one
    "by_id": ["INDEX sqlite_autoindex_episodes_1 (episode_id=?)"],
    "sampler_task": ["INDEX episodes_ready_task (task=?)"],
    "learner_new": ["INDEX episodes_ready_task_stored (task=? AND stored_time_ns>?)"],
    "reward_unsketched": ["COVERING INDEX reward_sketches_episode_task (episode_id=? AND task=?)"],
}

NOT_IN_PLANS = {"by_tag": ["episodes"], "by_tag_page": ["episodes", "TEMP B-TREE"],
                "count_per_task_scan": ["episodes_task_type_success_files"]}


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
    for unexpected in NOT_IN_PLANS.get(name, ()):
        assert unexpected not in plan, plan
    if name not in bench_query.SCANS:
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
    """Schema v9: no per-row trigger on episodes fires on an INSERT (a bulk load updated each counts row once
    per episode); v10's tags_summary_update is per row, but only for an UPDATE (pg_trigger.tgtype: 1 row,
    4 insert, 8 delete, 16 update)."""
    with open_metadata(pg_schema_url(), tmp_path) as store:
        rows = store.query("SELECT t.tgname, (t.tgtype & 1) = 1 AS per_row, t.tgtype & 28 AS events FROM pg_trigger t "
                           "JOIN pg_class c ON c.oid = t.tgrelid JOIN pg_namespace n ON n.oid = c.relnamespace "
                           "WHERE c.relname = 'episodes' AND n.nspname = current_schema() AND NOT t.tgisinternal "
                           "ORDER BY 1").rows
        assert rows == [("episode_counts_delete", False, 8), ("episode_counts_insert", False, 4),
                        ("episode_counts_update", False, 16), ("tags_summary_update", True, 16)]


# ---------------------------------------------------------------------------------------------
# schema v10: each tagged episode's summary on its tags rows

SUMMARY = ", ".join(TAG_SUMMARY)
# tags rows whose copy differs from their episode's row, or whose episode is gone: always none
TAGS_OFF_SQL = ("SELECT count(*) FROM tags t LEFT JOIN episodes e ON e.episode_id = t.episode_id WHERE e.episode_id IS NULL "
                + "".join(f" OR t.{c} IS DISTINCT FROM e.{c}" for c in SUMMARY.split(", ")))
# by_tag as it was written before v10: a join for the summary
BY_TAG_JOIN = ("SELECT e.episode_id, e.task, e.num_steps FROM tags t JOIN episodes e ON e.episode_id = t.episode_id "
               "WHERE t.tag = ?")


def _tag_summaries(store) -> list[tuple]:
    return store.query(f"SELECT episode_id, tag, {SUMMARY} FROM tags ORDER BY episode_id, tag", max_rows=100_000).rows


def test_migration_10_fills_the_tags_of_an_old_store_and_changes_no_tag_slice(db_url, tmp_path):  # noqa: F811
    with open_metadata(db_url, tmp_path, migrations=MIGRATIONS[:9]) as old:
        bench_query.load(old, EPISODES, seed=3)
        # a tagged start recorded alone: its summary is incomplete (no steps, no outcome)
        old.record_episode(row(0, complete=False, ended=False, file_path="", file_bytes=0))
        old.add_tag(row(0).episode_id, "reviewed")
        before = {tag: sorted(old.query(BY_TAG_JOIN, (tag,)).rows) for tag in bench_query.TAGS}
        assert sum(map(len, before.values())) > 400
    with open_metadata(db_url, tmp_path) as new:
        assert new.schema_version == SCHEMA_VERSION >= 10
        assert new.query(TAGS_OFF_SQL).rows == [(0,)]
        assert new.query("SELECT count(*) FROM tags WHERE task IS NULL").rows == [(0,)]
        assert new.query(f"SELECT {SUMMARY} FROM tags WHERE episode_id = ?", (row(0).episode_id,)).rows == [
            (row(0).task, row(0).episode_type, row(0).start_time_ns, None, None, False)]
        for tag, rows in before.items():
            assert sorted(new.query(bench_query.QUERIES["by_tag"], (tag,)).rows) == rows
            assert sorted(new.query(BY_TAG_JOIN, (tag,)).rows) == rows
        filled = _tag_summaries(new)
    with open_metadata(db_url, tmp_path) as again:  # reopening changes nothing
        assert _tag_summaries(again) == filled


def test_tag_summaries_follow_inserts_replacements_updates_and_deletes(db_url, tmp_path):  # noqa: F811
    with open_metadata(db_url, tmp_path) as store:
        def summary(episode_id: str, tag: str) -> tuple:
            rows = store.query(f"SELECT {SUMMARY} FROM tags WHERE episode_id = ? AND tag = ?", (episode_id, tag)).rows
            return rows[0] if rows else None

        def assert_consistent():
            assert store.query(TAGS_OFF_SQL).rows == [(0,)]

        eid = row(0).episode_id
        # tagged while only its start is recorded, then the whole episode replaces the row: the tag follows
        assert store.record_episode(row(0, complete=False, ended=False, file_path="", file_bytes=0))
        assert store.add_tag(eid, "hard")
        assert summary(eid, "hard") == (row(0).task, row(0).episode_type, row(0).start_time_ns, None, None, False)
        assert store.record_episode(row(0))
        assert summary(eid, "hard") == (row(0).task, row(0).episode_type, row(0).start_time_ns, row(0).num_steps,
                                        row(0).env_success, True)
        assert row(0).num_steps is not None
        assert_consistent()
        store.record_episodes([row(i, start={"task": "stack_green_on_red"}) for i in range(1, 6)])
        store.tag_episodes([row(i).episode_id for i in range(0, 6)], "reviewed")
        assert summary(row(3).episode_id, "reviewed")[0] == "stack_green_on_red"
        assert_consistent()
        with store._db.transaction() as ex:
            # a tags row written without the summary (raw SQL, or a process still running v9 code) is filled
            ex("INSERT INTO tags (episode_id, tag, created_time_ns) VALUES (?, 'raw', 0)", (row(4).episode_id,))
            # an operator's UPDATEs: of summary columns (copied), of others (nothing to copy)
            ex("UPDATE episodes SET task = 'lift_red', env_success = NOT env_success, num_steps = 7 WHERE episode_id = ?",
               (row(3).episode_id,))
            ex("UPDATE episodes SET file_bytes = file_bytes + 1, num_steps = num_steps WHERE episode_type = 'agent'")
            ex("DELETE FROM episodes WHERE episode_id = ?", (row(2).episode_id,))
        assert summary(row(4).episode_id, "raw") == summary(row(4).episode_id, "reviewed") != (None,) * 6
        assert summary(row(3).episode_id, "reviewed")[0::3] == ("lift_red", 7)
        assert store.query("SELECT count(*) FROM tags WHERE episode_id = ?", (row(2).episode_id,)).rows == [(0,)]
        assert_consistent()
        assert store.remove_tag(eid, "reviewed") and store.tags(eid) == ["hard"]
        assert sorted(store.query(bench_query.QUERIES["by_tag"], ("reviewed",)).rows) == sorted(
            store.query(BY_TAG_JOIN, ("reviewed",)).rows)


def test_postgres_a_tag_added_while_its_episode_is_replaced_copies_the_replacement(pg_schema_url, tmp_path):  # noqa: F811
    """READ COMMITTED: a tag added while another transaction replaces its episode's row must not copy the old
    summary (that transaction's trigger cannot see the uncommitted tags row, so nothing would mend it). The
    episode's row is read FOR SHARE: the tag waits for the replacement's commit, then copies it."""
    import threading

    import psycopg

    url = pg_schema_url()
    with open_metadata(url, tmp_path) as store:
        eid = row(0).episode_id
        assert store.record_episode(row(0, complete=False, ended=False, file_path="", file_bytes=0))  # the start only
        for tag_it in (lambda: store.add_tag(eid, "one"), lambda: store.tag_episodes([eid], "many")):
            with psycopg.connect(url) as other:  # an operator's (or a storage's) replacement, not committed yet
                other.execute("UPDATE episodes SET num_steps = coalesce(num_steps, 0) + 42, complete = true "
                              "WHERE episode_id = %s", (eid,))
                done = threading.Event()
                worker = threading.Thread(target=lambda: (tag_it(), done.set()))
                worker.start()
                waited = not done.wait(0.5)
                other.commit()
            worker.join(10)
            assert waited, "the tag did not wait for the episode's replacement to commit"
        steps = store.query("SELECT num_steps FROM episodes WHERE episode_id = ?", (eid,)).rows[0][0]
        assert store.query("SELECT tag, num_steps, complete FROM tags ORDER BY tag").rows == [
            ("many", steps, True), ("one", steps, True)]
        assert store.query(TAGS_OFF_SQL).rows == [(0,)]


@pytest.mark.parametrize("name, index", [("by_tag", "tags_tag"), ("by_tag_page", "tags_tag"),
                                         ("task_type_success", "episodes_task_type_success_files")])
def test_postgres_reads_the_tag_and_success_slices_from_their_index_alone(pg_schema_url, tmp_path, name, index):  # noqa: F811
    """The indexes hold every column these queries read (INCLUDE): PostgreSQL can plan an index-only scan
    (here forced over the small store's sequential and bitmap scans; at 1M it is the plan it picks)."""
    with open_metadata(pg_schema_url(), tmp_path) as store:
        bench_query.load(store, 1000, seed=4)  # its optimize() vacuums: the visibility map is set
        params = bench_query._params(name, np.random.default_rng(0), [])
        with store._db.transaction() as ex:
            ex("SET LOCAL enable_seqscan = off")
            ex("SET LOCAL enable_bitmapscan = off")
            plan = " / ".join(r[0] for r in ex("EXPLAIN " + bench_query.QUERIES[name], params).fetchall())
        assert f"Index Only Scan using {index} " in plan, plan
        assert name == "task_type_success" or "episodes" not in plan, plan  # the tag's slice: no join
