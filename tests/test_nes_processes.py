"""NES as real processes: actors and storage on loopback, killed and restarted at chosen moments.

Invariants checked after every scenario:
  - every episode an actor finished is stored exactly once, complete, and its file reads back equal
    (start, end and every step, bit for bit) to the actor's own copy of what it produced;
  - no complete row without its file, no half-written file, SQLite's integrity check passes;
  - the actors' spools are empty.
"""

from __future__ import annotations

import os
import sqlite3
import time
import uuid

import numpy as np
import pytest
import zenoh

from tests import samples
from tests.cluster import Cluster, wait_for
from wire import codec
from wire.bus import BusConfig, open_session, put_data
from wire.episode_file import read_episode_file
from wire.keys import Keys

pytestmark = pytest.mark.slow


def wait_ready(c: Cluster, timeout_s: float = 30) -> dict:
    return wait_for(lambda: c.storage_status(timeout_s=1.0), timeout_s, "storage to answer its status query")


def wait_exit(proc, timeout_s: float, c: Cluster, name: str) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except Exception:
        raise AssertionError(f"{name} did not finish in {timeout_s} s; log:\n{c.log(name)[-3000:]}") from None


def check_store(c: Cluster, actor_ids: list[str]) -> dict[str, tuple]:
    """The invariants above; returns the rows by episode id."""
    rows = c.rows()
    ids = [r[0] for r in rows]
    assert len(ids) == len(set(ids)), "duplicate episode rows"
    by_id = {r[0]: r for r in rows}
    produced = {p.stem: p for a in actor_ids for p in c.produced(a)}
    assert produced, "actors produced nothing"
    complete = {eid for eid, r in by_id.items() if r[1]}
    assert set(produced) <= complete, f"finished but not stored complete: {sorted(set(produced) - complete)[:5]}"
    assert complete <= set(produced), "a complete row that no actor finished"
    for eid, path in produced.items():
        stored = read_episode_file(c.data_dir / by_id[eid][3])
        mine = read_episode_file(path)
        assert stored.start == mine.start and stored.end == mine.end, eid
        assert stored.steps == mine.steps, f"steps of {eid} differ"
    assert not list((c.data_dir / "episodes").glob("*/*.tmp"))
    files = {p.stem for p in c.stored_files()}
    assert complete <= files
    if c.db_url is None:
        conn = sqlite3.connect(c.data_dir / "nes.sqlite3")
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        conn.close()
    for a in actor_ids:
        assert c.spool_files(a) == [], f"{a} spool not drained"
    return by_id


def test_four_actors_every_episode_stored_once_bit_for_bit(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        actors = {f"a{i}": c.actor(f"a{i}", 3, seed=100 * i, cameras="front_left,wrist" if i == 0 else "none",
                                   policy="expert" if i % 2 else "random_watcher") for i in range(4)}
        for name, proc in actors.items():
            assert wait_exit(proc, 240, c, name) == 0, c.log(name)[-2000:]
        rows = check_store(c, list(actors))
        assert len(rows) == 12
        status = c.storage_status()
        assert status["stored"] == 12 and status.get("rejected", 0) == 0
    finally:
        c.stop_all()


def test_storage_sigkill_at_every_commit_stage_loses_nothing(tmp_path):
    c = Cluster(tmp_path)
    try:
        # started before storage: they wait for it longer than a command line's default
        actors = {f"a{i}": c.actor(f"a{i}", 5, "--wait-for-storage-s", "120", seed=10 * i) for i in range(3)}
        # Storage dies at each stage of the commit protocol in turn, then once at a moment of our choosing.
        for point in ("mid_write", "after_file", "after_row"):
            storage = c.storage(env={"FLYWHEEL_STORAGE_KILL_AT": f"{point}:2"})
            assert wait_exit(storage, 120, c, "storage") == -9, f"storage did not die at {point}"
        storage = c.storage()
        wait_ready(c)
        wait_for(lambda: len(c.rows()) >= 2, 60, "more episodes after the restarts")
        c.kill(storage)
        c.storage()
        for name, proc in actors.items():
            assert wait_exit(proc, 240, c, name) == 0, c.log(name)[-2000:]
        rows = check_store(c, list(actors))
        assert len([r for r in rows.values() if r[1]]) == 15
        assert "fault injection: SIGKILL at after_row" in c.log("storage")
    finally:
        c.stop_all()


@pytest.mark.skipif(os.environ.get("FLYWHEEL_KNOWN_DEFECTS") != "1",
                    reason="a known open defect (docs/PROTOCOL.md, section 1: after a transport dies under a blocked "
                           "put, Zenoh can leave the actor and storage unable to deliver); FLYWHEEL_KNOWN_DEFECTS=1 runs it")
def test_storage_frozen_for_20s_loses_nothing(tmp_path):
    """Storage stopped (SIGSTOP) for 20 s while actors with cameras put episodes; once it runs again
    (SIGCONT) every episode is to be stored exactly once, bit for bit, before the actors' drain ends.
    Fails today in about half the runs at the bus's 60 s block timeout and a quarter at 15 s."""
    import signal

    c = Cluster(tmp_path)
    try:
        storage = c.storage()
        wait_ready(c)
        block = os.environ.get("FLYWHEEL_TEST_BLOCK_TIMEOUT_MS")  # to try other timeouts by hand
        actors = {f"a{i}": c.actor(f"a{i}", 3, *(["--block-timeout-ms", block] if block else []), task="lift_green",
                                   seed=7 * i, cameras="front_left,wrist", policy="random_watcher")
                  for i in range(2)}
        wait_for(lambda: len(c.rows()) >= 1, 120, "a first episode stored")
        storage.send_signal(signal.SIGSTOP)
        try:
            time.sleep(20.0)  # the freeze's length is what is tested
        finally:
            storage.send_signal(signal.SIGCONT)
        for name, proc in actors.items():
            assert wait_exit(proc, 240, c, name) == 0, c.log(name)[-2000:]
        rows = check_store(c, list(actors))
        assert len([r for r in rows.values() if r[1]]) == 6
    finally:
        c.stop_all()


def test_actor_sigkill_mid_episode_is_never_complete(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        actor = c.actor("a0", "forever", task="lift_green")
        wait_for(lambda: len(c.rows()) >= 1, 120, "a first stored episode")
        part = wait_for(lambda: [p for p in c.spool_files("a0") if p.suffix == ".part"], 30, "an episode in progress")
        c.kill(actor)
        cut_off = part[0].stem
        restarted = c.actor("a0", 1, task="lift_green", seed=500)
        assert wait_exit(restarted, 120, c, "a0") == 0
        rows = check_store(c, ["a0"])
        assert cut_off in rows, "the cut-off episode was not recorded"
        _, complete, num_steps, _, end_reason = rows[cut_off]
        assert not complete and end_reason == "aborted" and num_steps < 201
        assert all(r[2] == 201 for r in rows.values() if r[1])  # complete lift episodes run to the time limit
    finally:
        c.stop_all()


def test_garbage_on_every_key_is_rejected_and_nothing_else_is_lost(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage("--max-message-bytes", str(1 << 20))
        wait_ready(c)
        first = c.actor("a0", 1)
        assert wait_exit(first, 120, c, "a0") == 0
        keys = Keys(c.namespace)
        eid = uuid.uuid4().hex
        good_start = codec.encode(samples.start(eid=eid, actor_id="x0"))
        wrong_version = bytearray(good_start)
        wrong_version[4] = 9
        attacks = [
            (keys.episode_start("x0", eid), b"\x00garbage\xff" * 10),
            (keys.episode_start("x0", eid), good_start[: len(good_start) // 2]),  # truncated
            (keys.episode_start("x0", eid), bytes(wrong_version)),
            (keys.episode_steps("x0", eid, 0), b"FLYW" + b"\x00" * (2 << 20)),  # oversized
            (keys.episode_end("x0", eid), codec.encode(samples.batch(eid=eid))),  # wrong kind for the key
            (keys.episode_start("x0", uuid.uuid4().hex), good_start),  # key and payload disagree
            (keys.episode_steps("x0", eid, 7), codec.encode(samples.batch(eid=eid))),  # wrong batch index
            (f"{keys.prefix}/episodes/x0/{eid}/steps/notanumber", codec.encode(samples.batch(eid=eid))),
            (f"{keys.prefix}/episodes/x0", b"{}"),
            (keys.episode_end("x0", eid), b""),
        ]
        with open_session(BusConfig(namespace=c.namespace, connect=(c.endpoint,))) as session:
            errors = session.declare_subscriber(keys.all_errors(), zenoh.handlers.FifoChannel(64))
            wait_for(lambda: c.storage_status() is not None, 10, "storage reachable")
            for key, payload in attacks:
                put_data(session, key, payload)
            status = wait_for(lambda: (s := c.storage_status()) and s.get("rejected", 0) >= len(attacks) and s, 30,
                              "every bad message to be counted")
            reports = [codec.decode(wait_for(errors.try_recv, 10, "an error report").payload.to_bytes())
                       for _ in attacks]
        assert status["rejected"] == len(attacks)
        assert {"header", "header.total_len", "header.version", "message", "header.kind", "episode_id",
                "batch_index", "key"} <= set(status["rejected_by_reason"])
        assert all(r.code == "validation" and r.message for r in reports)
        log = c.log("storage")
        assert "unknown codec version 9" in log and "exceeds the cap" in log
        second = c.actor("a1", 2)  # the service is still up and stores new episodes
        assert wait_exit(second, 120, c, "a1") == 0
        rows = check_store(c, ["a0", "a1"])
        assert len(rows) == 3 and eid not in rows
    finally:
        c.stop_all()


@pytest.fixture
def postgres_url():
    psycopg = pytest.importorskip("psycopg")
    admin = "postgresql://postgres@127.0.0.1:5432/test"
    name = f"flywheel_t_{uuid.uuid4().hex[:12]}"
    try:
        with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
    except psycopg.OperationalError as e:
        pytest.skip(f"PostgreSQL at 127.0.0.1:5432 unreachable: {e}")
    yield f"postgresql://postgres@127.0.0.1:5432/{name}"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_ingest_into_postgresql_with_a_storage_restart(tmp_path, postgres_url):
    c = Cluster(tmp_path, db_url=postgres_url)
    try:
        storage = c.storage()
        wait_ready(c)
        actors = {f"a{i}": c.actor(f"a{i}", 4, seed=7 * i) for i in range(2)}
        wait_for(lambda: len(c.rows()) >= 2, 60, "episodes in PostgreSQL")
        c.kill(storage)
        time.sleep(0.5)  # actors keep producing into their spools while storage is down
        c.storage()
        for name, proc in actors.items():
            assert wait_exit(proc, 180, c, name) == 0, c.log(name)[-2000:]
        rows = check_store(c, list(actors))
        assert len([r for r in rows.values() if r[1]]) == 8
    finally:
        c.stop_all()


def test_hostile_partial_episodes_hold_bounded_memory(tmp_path):
    """Three episodes of 30 x 8 MiB batches that never end: without bounds storage held them all
    (720 MB; its RSS 335 -> 1182 MiB) until the incomplete timeout; now it holds at most
    --max-partial-bytes, and an end for an episode over --max-episode-bytes is rejected."""
    import psutil

    c = Cluster(tmp_path)
    cap = 64 << 20
    try:
        proc = c.storage("--max-episode-bytes", str(cap), "--max-partial-bytes", str(2 * cap),
                         "--incomplete-after-s", "600")
        wait_ready(c)
        rss_before = psutil.Process(proc.pid).memory_info().rss
        keys = Keys(c.namespace)
        camera = samples.STREAMS[0]  # 8 x 12 x 3 bytes a step
        rows = (8 << 20) // (8 * 12 * 3)
        frames = np.random.default_rng(0).integers(0, 256, (rows, *camera.shape), dtype=np.uint8)
        with open_session(BusConfig(namespace=c.namespace, connect=(c.endpoint,))) as session:
            acks = session.declare_subscriber(keys.acks_for("actor-0"), zenoh.handlers.FifoChannel(64))
            wait_for(lambda: c.storage_status() is not None, 10, "storage reachable")
            ids = [uuid.uuid4().hex for _ in range(3)]
            for eid in ids:
                put_data(session, keys.episode_start("actor-0", eid),
                         codec.encode(samples.start(eid=eid, streams=(camera,), max_steps=1_000_000)))
                for i in range(30):
                    b = samples.batch(eid=eid, first_step=rows * i, n=rows, observations={camera.name: frames})
                    put_data(session, keys.episode_steps("actor-0", eid, i), codec.encode(b))
            status = wait_for(lambda: (s := c.storage_status()) and s["received"] >= 93 and s, 120, "every batch handled")
            rss_after = psutil.Process(proc.pid).memory_info().rss
            put_data(session, keys.episode_end("actor-0", ids[-1]),
                     codec.encode(samples.end(eid=ids[-1], num_steps=30 * rows, num_batches=30)))
            ack = codec.decode(wait_for(acks.try_recv, 10, "an ack for the over-cap episode").payload.to_bytes())
        held_mb, grew_mb = status["partial_bytes"] / 2**20, (rss_after - rss_before) / 2**20
        print(f"partial bytes held {held_mb:.0f} MiB, storage RSS grew {grew_mb:.0f} MiB")
        assert status["partial_bytes"] <= 2 * cap and status["evicted_partials"] >= 1
        # Zenoh's buffers and the allocator add ~250 MiB under this load whatever is held (measured:
        # +376 MiB here, and flat with 8 such episodes); without the bounds it grew +850 MiB.
        assert grew_mb < 2 * cap / 2**20 + 320, f"storage RSS grew {grew_mb:.0f} MiB"
        assert ack.episode_id == ids[-1] and ack.status == "rejected" and "max_episode_bytes" in ack.detail
        actor = c.actor("a0", 1)  # the service still stores honest episodes
        assert wait_exit(actor, 120, c, "a0") == 0
    finally:
        c.stop_all()
