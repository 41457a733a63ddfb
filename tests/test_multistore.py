"""Several storage services on one PostgreSQL (docs/CLUSTER.md, "Several storage services sharing one
PostgreSQL"): each owns its share of the actors' episodes and their files; one answers metadata queries,
records and batches; a fetch reaches the owner; overlapping shares and a second process of one id are
refused at start. `pytest -k multistore` selects these tests; the process-level one is slow."""

from __future__ import annotations

import json
import re
import subprocess
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from storage_service import bench_query
from storage_service.config import StorageConfig
from storage_service.metadata import (MIGRATIONS, SCHEMA_VERSION, StorageConflict, StorageRow, open_metadata,
                                      with_search_path)
from storage_service.service import share_conflict
from tests.cluster import Cluster, wait_for
from wire import codec
from wire.bus import BusConfig, open_session
from wire.episode_file import read_episode_file
from wire.keys import Keys
from wire.messages import TrainingBatch
from wire.nes import NesClient, NesError

ADMIN = "postgresql://postgres@127.0.0.1:5432/test"


@pytest.fixture
def pg_url():
    """A fresh PostgreSQL schema in database `test`, dropped after the test."""
    psycopg = pytest.importorskip("psycopg")
    schema = f"flywheel_ms_{uuid.uuid4().hex[:12]}"
    try:
        with psycopg.connect(ADMIN, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'CREATE SCHEMA "{schema}"')
    except psycopg.OperationalError as e:
        pytest.skip(f"PostgreSQL at 127.0.0.1:5432 unreachable: {e}")
    yield with_search_path(ADMIN, schema)
    with psycopg.connect(ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')


def registration(storage_id: str, actors: tuple[str, ...], namespace: str = "t") -> StorageRow:
    return StorageRow(storage_id, namespace, actors, "host", f"/srv/{storage_id}", time.time_ns())


# --- fast: the schema step, the registry and its refusals ----------------------------------------------

@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_multistore_migration_8_keeps_old_rows_as_the_store_that_opens_them(backend, tmp_path, request):
    url = None if backend == "sqlite" else request.getfixturevalue("pg_url")
    with open_metadata(url, tmp_path, migrations=MIGRATIONS[:7]) as old:
        bench_query.load(old, 50, seed=1)
    with open_metadata(url, tmp_path) as new:
        assert new.schema_version == SCHEMA_VERSION >= 8
        assert new.query("SELECT storage_id, count(*) FROM episodes GROUP BY storage_id").rows == [("", 50)]
        assert new.query("SELECT count(*) FROM storages").rows == [(0,)]


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_multistore_registry_refuses_overlapping_shares_and_other_namespaces(backend, tmp_path, request):
    url = None if backend == "sqlite" else request.getfixturevalue("pg_url")
    with open_metadata(url, tmp_path) as store:
        assert store.register_storage(registration("storage-0", ("a$*",)), share_conflict) == []
        assert [o.storage_id for o in store.register_storage(registration("storage-1", ("b$*", "c0")),
                                                             share_conflict)] == ["storage-0"]
        # re-registering one's own share (a restart, or a changed share that still fits) is fine
        store.register_storage(registration("storage-1", ("b$*", "c0", "c1")), share_conflict)
        for actors, other in ((("a7",), "storage-0"), (("*",), "storage-0"), (("b1",), "storage-1"),
                              (("$*0",), "storage-0"), (("c$*",), "storage-1")):
            with pytest.raises(StorageConflict, match=f"overlaps storage {other}'s"):
                store.register_storage(registration("storage-2", actors), share_conflict)
        with pytest.raises(StorageConflict, match="serves namespace 't', not 'other'"):
            store.register_storage(registration("storage-2", ("z$*",), namespace="other"), share_conflict)
        store.register_storage(registration("storage-2", ("z$*", "c2")), share_conflict)
        rows = store.query("SELECT storage_id, actors FROM storages ORDER BY storage_id").rows
        assert [(r[0], json.loads(r[1])) for r in rows] == [("storage-0", ["a$*"]), ("storage-1", ["b$*", "c0", "c1"]),
                                                           ("storage-2", ["z$*", "c2"])]


def test_multistore_a_storage_renamed_in_its_own_data_dir_takes_over_its_rows(tmp_path):
    with open_metadata(None, tmp_path) as store:
        bench_query.load(store, 5, seed=2)
        store.register_storage(registration("storage-0", ("*",)), share_conflict)
        with store._db.transaction() as ex:  # as storage-0 stored them
            ex("UPDATE episodes SET storage_id = 'storage-0'")
        renamed = StorageRow("nes1", "t", ("*",), "host", "/srv/storage-0", time.time_ns())  # same place, new id
        store.register_storage(renamed, share_conflict,
                               lambda other: (other.host, other.data_dir) == (renamed.host, renamed.data_dir))
        assert store.query("SELECT storage_id, count(*) FROM episodes GROUP BY storage_id").rows == [("nes1", 5)]
        assert store.query("SELECT storage_id FROM storages").rows == [("nes1",)]
        with pytest.raises(StorageConflict, match="overlaps storage nes1's"):  # elsewhere: another storage
            store.register_storage(registration("storage-0", ("*",)), share_conflict, lambda other: False)


def test_multistore_sampler_fetches_other_storages_episodes_and_leaves_out_an_absent_owners_until_refresh(tmp_path):
    from storage_service.sampler import EpisodeUnavailable, FixedRatioSampler, SamplerConfig
    from tests.test_sampler import add_episode

    here, there = tmp_path / "nes0", tmp_path / "nes1"
    now = [0.0]
    with open_metadata(None, here) as metadata:
        ids = [add_episode(metadata, here, 6 + i, seed=i, task="reach") for i in range(8)]
        theirs = set(ids[4:])
        for eid in theirs:  # stored by storage-1: its file in its data dir, its id on the row
            row = metadata.get_episode(eid)
            (there / row.file_path).parent.mkdir(parents=True, exist_ok=True)
            (here / row.file_path).rename(there / row.file_path)
        with metadata._db.transaction() as ex:
            ex(f"UPDATE episodes SET storage_id = 'storage-1' WHERE episode_id IN ({','.join('?' * 4)})", tuple(theirs))
            ex("UPDATE episodes SET storage_id = 'storage-0' WHERE storage_id = ''")
        up = [False]

        def fetch(row):  # what the storage's fetch over the bus hands back: the owner's file, when it runs
            if not up[0]:
                raise EpisodeUnavailable("storage-1 is not running")
            return read_episode_file(there / row.file_path)

        sampler = FixedRatioSampler(metadata, here, SamplerConfig(task_filter="task = 'reach'", batch_size=16,
                                                                   sequence_length=3, refresh_every_s=30.0),
                                    clock=lambda: now[0], storage_id="storage-0", fetch=fetch)
        drawn = {e for _ in range(5) for e in sampler.sample().episode_ids}
        assert drawn and not drawn & theirs and sampler.stats["episodes_unavailable"] >= 1
        up[0], now[0] = True, 31.0  # storage-1 is back; at the next refresh its episodes rejoin
        drawn = {e for _ in range(5) for e in sampler.sample().episode_ids}
        assert drawn & theirs and drawn - theirs and sampler.stats["episodes_fetched"] >= 1


def test_multistore_actor_shares_are_checked_and_keyed():
    bus = BusConfig(namespace="t", listen=("tcp/127.0.0.1:7447",))
    assert StorageConfig(bus=bus).actors == ("*",)
    assert Keys("t").episodes_of("*") == Keys("t").all_episodes() == "flywheel/t/episodes/**"
    assert Keys("t").episodes_of("robot1-$*") == "flywheel/t/episodes/robot1-$*/**"
    for bad in [("a/b",), ("**",), ("a*",), ("$*",), ("$*$*",), (), ("*", "a0"), ("a0", "a0")]:
        with pytest.raises(ValueError):
            StorageConfig(bus=bus, actors=bad)


def test_multistore_cluster_toml_gives_the_hub_storage_its_share(tmp_path):
    from deploy.up import config_from_toml, plan

    storage = lambda text: next(s for s in plan(config_from_toml(text), tmp_path) if s.name == "storage")  # noqa: E731
    assert "--actors" not in storage('task = "reach"\n').argv  # by default every actor, as before
    argv = storage('task = "reach"\nstorage_actors = ["actor-0", "robot1-$*"]\n').argv
    assert argv[argv.index("--actors") + 1] == "actor-0,robot1-$*"
    with pytest.raises(ValueError, match="storage_actors"):
        config_from_toml('storage_actors = ["a/b"]\n')


# --- slow: two storage processes, three actor processes, one PostgreSQL ----------------------------------

def storage_rows(c: Cluster) -> dict[str, tuple]:
    """{episode_id: (storage_id, complete, file_path, actor_id)}."""
    return {r[0]: r[1:] for r in c.rows("SELECT episode_id, storage_id, complete, file_path, actor_id FROM episodes")}


def acknowledged(c: Cluster, actor_id: str) -> int:
    m = re.search(r"(\d+) episodes, (\d+) acknowledged", c.log(actor_id))
    assert m, f"{actor_id} logged no summary:\n{c.log(actor_id)[-2000:]}"
    return int(m.group(2))


def replies(session, key: str, payload: bytes, timeout_s: float = 20.0) -> tuple[list[bytes], list[str]]:
    """Every reply to one get, none consolidated away (two answers on one key would otherwise look like
    one): (ok payloads, error texts)."""
    ok, err = [], []
    for reply in session.get(key, payload=payload, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s):
        if reply.ok is not None:
            ok.append(reply.ok.payload.to_bytes())
        else:
            err.append(reply.err.payload.to_string())
    return ok, err


def check_serving(c: Cluster, session, data_dirs: dict[str, Path], expect_owners: set[str], seed: int = 0) -> None:
    """One query reply with every row once; a fetch of each owner's episode answered by the owner alone with
    its file's bytes; one set of batches that draws from every owner in `expect_owners`."""
    keys = Keys(c.namespace)
    rows = storage_rows(c)
    ok, err = replies(session, keys.nes_query(), json.dumps(
        {"sql": "SELECT episode_id, storage_id FROM episodes", "params": [], "max_rows": 10_000}).encode())
    assert len(ok) == 1 and not err, (len(ok), err)  # answered once, not once per storage
    answered = [r[0] for r in json.loads(ok[0])["rows"]]
    assert len(answered) == len(set(answered)), "a row came back twice"
    assert set(rows) <= set(answered) <= set(storage_rows(c)), "every row (episodes go on arriving meanwhile)"
    for owner, data_dir in data_dirs.items():
        eid = next(e for e, r in rows.items() if r[0] == owner and r[1])
        ok, err = replies(session, keys.nes_episode(), eid.encode())
        assert len(ok) == 1 and not err, (owner, len(ok), err)
        assert ok[0] == (data_dir / rows[eid][2]).read_bytes()  # the owner's file, byte for byte
        mine = read_episode_file(next(p for p in c.produced(rows[eid][3]) if p.stem == eid))
        assert read_episode_file(ok[0]).start == mine.start
    request = {"sampler": {"task_filter": "task = 'reach' AND complete", "batch_size": 32, "sequence_length": 4,
                           "streams": ["proprio"], "seed": seed}, "count": 4}
    ok, err = replies(session, keys.nes_batches(), json.dumps(request).encode(), timeout_s=60)
    assert len(ok) == 4 and not err, (len(ok), err)  # one storage answered, with the count asked for
    rows = storage_rows(c)  # with the episodes stored meanwhile
    drawn = {rows[e][0] for b in ok for e in codec.decode(b).episode_ids}
    assert all(isinstance(codec.decode(b), TrainingBatch) for b in ok)
    assert expect_owners <= drawn, f"batches drew from {drawn}, expected {expect_owners}"


@pytest.mark.slow
def test_multistore_two_storages_one_postgresql_own_their_shares_and_survive_a_sigkill(tmp_path, pg_url):
    c = Cluster(tmp_path, db_url=pg_url)
    dirs = {"storage-0": c.data_dir, "storage-1": tmp_path / "nes1"}

    def second_storage(storage_id: str = "storage-1", actors: str = "b$*") -> subprocess.Popen:
        return c._spawn(["storage", "--data-dir", str(dirs.get(storage_id, tmp_path / storage_id)), "--namespace",
                         c.namespace, "--connect", c.endpoint, "--db", pg_url, "--storage-id", storage_id,
                         "--actors", actors, "--incomplete-after-s", "5"], storage_id)

    try:
        c.storage("--storage-id", "storage-0", "--actors", "a$*")  # the hub, and a0's storage
        wait_for(lambda: c.storage_status("storage-0", timeout_s=1.0), 60, "storage-0 to answer")
        s1 = second_storage()
        wait_for(lambda: c.storage_status("storage-1", timeout_s=1.0), 60, "storage-1 to answer")
        # refused at start: a share overlapping storage-0's, a second process with storage-1's id, and a share
        # overlapping storage-1's from a storage given another database (its own SQLite) by mistake
        overlap, same_id = second_storage("storage-2", "a1"), second_storage("storage-1", "c$*")
        elsewhere = c._spawn(["storage", "--data-dir", str(tmp_path / "nes3"), "--namespace", c.namespace,
                              "--connect", c.endpoint, "--storage-id", "storage-3", "--actors", "b0"], "storage-3")
        assert overlap.wait(timeout=90) == 2 and same_id.wait(timeout=90) == 2 and elsewhere.wait(timeout=90) == 2
        assert "overlaps storage storage-0's --actors a$*" in c.log("storage-2"), c.log("storage-2")[-2000:]
        assert "a storage with id 'storage-1' is already running" in c.log("storage-1")
        assert "overlaps storage storage-1's --actors b$* (running in this namespace" in c.log("storage-3")
        assert c.rows("SELECT storage_id FROM storages ORDER BY 1") == [("storage-0",), ("storage-1",)]

        actors = {"a0": c.actor("a0", 4, seed=1), "b1": c.actor("b1", 3, seed=3)}
        wait_for(lambda: {"storage-0", "storage-1"} <= {r[0] for r in storage_rows(c).values() if r[1]}, 120,
                 "complete episodes stored by both storages")
        with open_session(BusConfig(namespace=c.namespace, connect=(c.endpoint,))) as session:
            check_serving(c, session, dirs, {"storage-0", "storage-1"})

            c.kill(s1)  # SIGKILL: b0's (and b1's) episodes wait in their spools meanwhile
            actors["b0"] = c.actor("b0", 6, seed=2)  # all its episodes begin while storage-1 is down
            waiting = wait_for(lambda: [p.stem for p in c.produced("b0") if p.stem not in storage_rows(c)], 120,
                               "b0 to finish an episode that storage-1, down, cannot store")
            assert any(waiting[0] in p.name for p in c.spool_files("b0")), (waiting, c.spool_files("b0"))
            # the other storage keeps serving: queries, its own episodes, batches; storage-1's files are away
            check_serving(c, session, {"storage-0": dirs["storage-0"]}, {"storage-0"}, seed=1)
            rows = storage_rows(c)
            held = next(e for e, r in rows.items() if r[0] == "storage-1" and r[1])
            with pytest.raises(NesError, match="held by storage storage-1, which is not running"):
                NesClient(session, Keys(c.namespace)).fetch_episode(held)
            assert waiting[0] not in storage_rows(c), "storage-0 stored an episode of storage-1's share"

            second_storage()  # restarted: the actors see its token and resend what it never acknowledged
            for name, proc in actors.items():
                assert proc.wait(timeout=240) == 0, c.log(name)[-3000:]
            check_serving(c, session, dirs, {"storage-0", "storage-1"}, seed=2)

        rows = storage_rows(c)
        produced = {p.stem: a for a in actors for p in c.produced(a)}
        assert len(produced) == 4 + 6 + 3
        assert sum(acknowledged(c, a) for a in actors) == len(rows) == len(produced)  # each stored once, none lost
        assert set(rows) == set(produced) and all(r[1] for r in rows.values())
        for eid, (owner, _, file_path, actor_id) in rows.items():
            assert owner == ("storage-0" if actor_id.startswith("a") else "storage-1"), (eid, owner, actor_id)
            assert (dirs[owner] / file_path).is_file()
            other = dirs["storage-1" if owner == "storage-0" else "storage-0"]
            assert not (other / file_path).exists(), f"{eid}'s file is in both storages' data dirs"
    finally:
        c.stop_all()
