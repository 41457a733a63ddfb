"""`flywheel bench query`: latency of typical NES slicing queries over N synthetic episodes.

Builds a throwaway store (SQLite in a temp dir, or a temp schema in the PostgreSQL database given
by --db, dropped afterwards), bulk-loads N episode rows with a realistic mix of tasks, types,
times, outcomes and tags, then runs each slicing query many times with fresh random parameters,
interleaved round-robin with a `SELECT 1` baseline through the same read-only query path. The
figures are latencies including fetching every row into Python; `ratio` is slicing p99 over
baseline p99, because the machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from storage_service.metadata import EpisodeRow, MetadataStore, open_metadata, with_search_path
from storage_service.sampler import _candidates_sql
from wire.messages import EndReason, EpisodeType

TASKS = ("lift_green", "lift_red", "lift_blue", "stack_green_on_red", "stack_blue_on_green", "stack_red_on_blue",
         "lift_cloth", "insert_peg", "open_drawer", "push_box")
# Most data is autonomous: agents and the random watcher dominate; human data is rare.
EPISODE_TYPES = tuple(str(t) for t in EpisodeType)
TYPE_WEIGHTS = {"teleoperation": 0.03, "scripted": 0.12, "random_watcher": 0.25, "agent": 0.45, "intervention": 0.05,
                "evaluation": 0.10, "import": 0.0}
TAGS = {"reviewed": 0.08, "hard": 0.05, "demo": 0.03, "delusion": 0.01, "bad_camera": 0.005}
SPAN_NS = 90 * 86_400 * 10**9  # episodes spread over 90 days
T0_NS = 1_700_000_000 * 10**9
DAY_NS = 86_400 * 10**9

QUERIES = {
    "by_task": ("SELECT episode_id, file_path, num_steps FROM episodes WHERE task = ? AND complete "
                "ORDER BY start_time_ns DESC LIMIT 1000"),
    "by_type": ("SELECT episode_id, task, start_time_ns FROM episodes WHERE episode_type = ? AND start_time_ns >= ? "
                "ORDER BY start_time_ns LIMIT 1000"),
    "by_time_range": "SELECT episode_id, task, episode_type, env_success FROM episodes WHERE start_time_ns BETWEEN ? AND ?",
    # The tagged episodes' summary columns are on their tags rows (schema v10): no join with episodes.
    "by_tag": "SELECT episode_id, task, num_steps FROM tags WHERE tag = ?",
    # The same slice a page at a time (MetadataStore.query_pages): the 1000 rows after a random id.
    "by_tag_page": ("SELECT episode_id, task, num_steps FROM tags WHERE tag = ? AND episode_id > ? "
                    "ORDER BY episode_id LIMIT 1000"),
    "task_type_success": "SELECT episode_id, file_path FROM episodes WHERE task = ? AND episode_type = ? AND env_success = ?",
    # From the counts the store keeps (schema v7), not a scan: see SCANS for the GROUP BY over episodes.
    "count_per_task": ("SELECT task, sum(episodes) AS episodes, sum(successes) AS successes FROM episode_counts "
                       "GROUP BY task HAVING sum(episodes) > 0 ORDER BY task"),
    "by_id": "SELECT * FROM episodes WHERE episode_id = ?",
}
# The shapes the project's services issue (not in the headline p99: timed and reported on their own).
SERVICE_QUERIES = {
    # storage_service.sampler._candidates_sql for task_filter "task = ? AND complete", reward env: the sampler
    # reads every candidate (up to 1M) once per refresh; timed here are the first 10,000 (query()'s max_rows).
    "sampler_task": _candidates_sql("task = ? AND complete", "env", None)[0],
    # learner.online.service.NEW_EPISODES_SQL: what arrived since the learner's watermark (the last hour here)
    "learner_new": ("SELECT episode_id, episode_type, policy_version, stored_time_ns FROM episodes "
                    "WHERE task = ? AND complete AND file_path <> '' AND stored_time_ns >= ? "
                    "AND (episode_type = 'scripted' OR (episode_type = 'agent' AND policy_name = ?)) "
                    "ORDER BY stored_time_ns, episode_id"),
    # reward_service.main.UNSKETCHED_SQL: the next episodes to sketch for a task
    "reward_unsketched": ("SELECT e.episode_id FROM episodes e WHERE e.task = ? AND e.complete AND e.file_path <> '' "
                          "AND NOT EXISTS (SELECT 1 FROM reward_sketches s WHERE s.episode_id = e.episode_id "
                          "AND s.task = ?) AND (? = '' OR e.episode_type = ?) AND (? = '' OR e.policy_name = ?) "
                          "ORDER BY e.start_time_ns LIMIT ?"),
}
# Whole-store aggregates: they read every row however it is indexed, so they grow with the store; run
# reps // 10 times and reported apart.
SCANS = {
    "count_per_task_scan": ("SELECT task, count(*) AS episodes, sum(CASE WHEN env_success THEN 1 ELSE 0 END) AS successes "
                            "FROM episodes GROUP BY task ORDER BY task"),
}
ALL_QUERIES = {**QUERIES, **SERVICE_QUERIES, **SCANS}
BASELINE_SQL = "SELECT 1"


def synthetic_rows(n: int, seed: int = 0) -> list[EpisodeRow]:
    rng = np.random.default_rng(seed)
    tasks = rng.integers(0, len(TASKS), n)
    types = rng.choice(len(EPISODE_TYPES), n, p=[TYPE_WEIGHTS[t] for t in EPISODE_TYPES])
    starts = T0_NS + np.sort(rng.integers(0, SPAN_NS, n))
    steps = rng.integers(20, 401, n)
    success = rng.random(n) < 0.4
    complete = rng.random(n) > 0.01
    reasons = (str(EndReason.TIME_LIMIT), str(EndReason.TERMINAL), str(EndReason.SAFETY))
    rows = []
    for i in range(n):
        eid = uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | i).hex
        start_ns = int(starts[i])
        rows.append(EpisodeRow(
            episode_id=eid, task=TASKS[tasks[i]], episode_type=EPISODE_TYPES[types[i]],
            policy_name=f"{TASKS[tasks[i]]}_sac", policy_version=int(i // 500), actor_id=f"actor-{i % 32}",
            seed=int(i), env_name="cage", env_config_hash=f"{i % 4096:064x}", condition="train" if i % 10 else "normal",
            start_time_ns=start_ns, end_time_ns=start_ns + int(steps[i]) * 10**8, num_steps=int(steps[i]),
            env_success=bool(success[i]), total_reward=float(steps[i]) * 0.01, end_reason=reasons[i % 3],
            complete=bool(complete[i]), file_path=f"episodes/{start_ns // DAY_NS}/{eid}.mcap",
            file_bytes=int(steps[i]) * 120_000, stored_time_ns=start_ns + int(steps[i]) * 10**8 + 10**9,
        ))
    return rows


def load(store: MetadataStore, n: int, seed: int = 0) -> dict[str, float]:
    """Bulk-load n synthetic episodes and their tags; seconds taken by each part."""
    began = time.perf_counter()
    rows = synthetic_rows(n, seed)
    made = time.perf_counter()
    store.record_episodes(rows)
    inserted = time.perf_counter()
    rng = np.random.default_rng(seed + 1)
    for tag, fraction in TAGS.items():
        store.tag_episodes([r.episode_id for r in rows if rng.random() < fraction], tag)
    tagged = time.perf_counter()
    store.optimize()
    return {"generate_s": made - began, "insert_s": inserted - made, "tag_s": tagged - inserted,
            "analyze_s": time.perf_counter() - tagged}


def _params(name: str, rng: np.random.Generator, ids: list[str]) -> tuple:
    if name == "by_task":
        return (TASKS[rng.integers(len(TASKS))],)
    if name == "by_type":
        return (EPISODE_TYPES[rng.integers(len(EPISODE_TYPES))], T0_NS + int(rng.integers(0, SPAN_NS)))
    if name == "by_time_range":
        lo = T0_NS + int(rng.integers(0, SPAN_NS - DAY_NS))
        return (lo, lo + DAY_NS)
    if name == "by_tag":
        return (list(TAGS)[rng.integers(len(TAGS))],)
    if name == "by_tag_page":  # after a random id in the first 7/8 of theirs (below 8 in the first hex digit)
        return (list(TAGS)[rng.integers(len(TAGS))], f"{int(rng.integers(0, 7 * 2**28)):08x}")
    if name == "task_type_success":
        return (TASKS[rng.integers(len(TASKS))], EPISODE_TYPES[rng.integers(len(EPISODE_TYPES))], True)
    if name == "by_id":
        return (ids[rng.integers(len(ids))],)
    if name == "sampler_task":
        return (TASKS[rng.integers(len(TASKS))],)
    if name == "learner_new":
        task = TASKS[rng.integers(len(TASKS))]
        return (task, T0_NS + SPAN_NS - int(rng.integers(0, 3600)) * 10**9, f"{task}_sac")
    if name == "reward_unsketched":
        task = TASKS[rng.integers(len(TASKS))]
        return (task, task, "", "", "", "", 100)
    return ()


def _stats(times: list[float], rows: list[int]) -> dict:
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99)),
            "rows": float(np.mean(rows)), "samples": times}


def measure(store: MetadataStore, reps: int, ids: list[str], seed: int = 0, names: tuple[str, ...] | None = None,
            scan_reps: int = 0) -> dict[str, dict]:
    """Per query: p50/p99 latency in ms and mean rows; interleaved so noise hits every query alike.

    Each round runs the baseline and every query of `names` (default: the slicing and service queries);
    every `reps // scan_reps`-th round also runs the whole-store SCANS.
    """
    rng = np.random.default_rng(seed)
    names = ("baseline", *(names or (*QUERIES, *SERVICE_QUERIES)))
    scans = tuple(SCANS) if scan_reps else ()
    times: dict[str, list[float]] = {k: [] for k in (*names, *scans)}
    rows: dict[str, list[int]] = {k: [] for k in times}
    for name in times:  # warm-up: page cache, prepared statements
        store.query(ALL_QUERIES.get(name, BASELINE_SQL), _params(name, rng, ids))
    for i in range(reps):
        for name in names + (scans if scans and i % max(1, reps // scan_reps) == 0 else ()):
            sql, params = ALL_QUERIES.get(name, BASELINE_SQL), _params(name, rng, ids)
            began = time.perf_counter()
            result = store.query(sql, params)
            times[name].append((time.perf_counter() - began) * 1e3)
            rows[name].append(len(result.rows))
    return {name: _stats(t, rows[name]) for name, t in times.items()}


def measure_concurrent(store: MetadataStore, readers: int, reps: int, ids: list[str], seed: int = 0) -> dict:
    """`readers` threads at once, each running the slicing queries round-robin `reps` times: p50/p99 over all."""
    times: list[list[float]] = [[] for _ in range(readers)]
    start = threading.Barrier(readers)

    def reader(k: int) -> None:
        rng = np.random.default_rng(seed + 100 + k)
        start.wait(timeout=60)
        for _ in range(reps):
            for name, sql in QUERIES.items():
                params = _params(name, rng, ids)
                began = time.perf_counter()
                store.query(sql, params)
                times[k].append((time.perf_counter() - began) * 1e3)

    threads = [threading.Thread(target=reader, args=(k,), name=f"bench-reader-{k}") for k in range(readers)]
    began = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall_s = time.perf_counter() - began
    every = np.concatenate(times)
    return {"readers": readers, "p50_ms": float(np.percentile(every, 50)), "p99_ms": float(np.percentile(every, 99)),
            "queries_per_s": len(every) / wall_s}


@contextmanager
def _scratch_store(db: str | None, readers: int = 4):
    """A fresh, empty store that is deleted afterwards: SQLite in a temp dir, or a temp PostgreSQL schema."""
    if db is None:
        with tempfile.TemporaryDirectory(prefix="nes-bench-") as tmp:
            with open_metadata(None, Path(tmp), query_readers=readers) as store:
                yield store
        return
    import psycopg

    schema = f"nes_bench_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(db, autocommit=True) as admin:
        admin.execute(f"CREATE SCHEMA {schema}")
    try:
        with open_metadata(with_search_path(db, schema), Path(tempfile.gettempdir()), query_readers=readers) as store:
            yield store
    finally:
        with psycopg.connect(db, autocommit=True) as admin:
            admin.execute(f"DROP SCHEMA {schema} CASCADE")


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("query", help="NES slicing-query latency over N synthetic episodes vs a SELECT 1 baseline")
    p.add_argument("--episodes", type=int, default=100_000,
                   help="synthetic episode rows (default 100000, about a minute; 1000000 takes 5-10 minutes, "
                        "most of it loading)")
    p.add_argument("--db", default=None, help="postgresql://... to measure PostgreSQL (a temp schema); default SQLite")
    p.add_argument("--reps", type=int, default=200, help="repetitions of each query (default 200)")
    p.add_argument("--readers", type=int, default=4, help="concurrent readers in the concurrency round (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=bench_query)


def _figures(s: dict) -> dict:
    return {k: round(s[k], 3) for k in ("p50_ms", "p99_ms", "rows")}


def _row(name: str, s: dict, base_p99: float) -> str:
    return f"{name:<22}{s['p50_ms']:>9.2f}{s['p99_ms']:>9.2f}{s['p99_ms'] / base_p99:>9.0f}{s['rows']:>9.0f}"


def bench_query(args: argparse.Namespace) -> int:
    if args.episodes >= 500_000:
        print(f"loading {args.episodes} episodes: this takes several minutes", flush=True)
    with _scratch_store(args.db, max(4, args.readers)) as store:
        backend = store.dialect.name
        load_s = load(store, args.episodes, args.seed)
        ids = [r[0] for r in store.query("SELECT episode_id FROM episodes", max_rows=5000).rows]
        stats = measure(store, args.reps, ids, args.seed, scan_reps=max(1, args.reps // 10))
        one = measure_concurrent(store, 1, max(1, args.reps // 4), ids, args.seed)
        many = measure_concurrent(store, args.readers, max(1, args.reps // 4), ids, args.seed)
    base_p99 = stats["baseline"]["p99_ms"]
    print(f"{backend}: {args.episodes} episodes loaded in {sum(load_s.values()):.1f} s "
          f"(generate {load_s['generate_s']:.1f} s, insert {load_s['insert_s']:.1f} s, tags {load_s['tag_s']:.1f} s, "
          f"analyze {load_s['analyze_s']:.1f} s)")
    print(f"{'query':<22}{'p50 ms':>9}{'p99 ms':>9}{'p99/base':>9}{'rows':>9}")
    groups = {"slicing": QUERIES, "service": SERVICE_QUERIES, "scan": SCANS}
    for group, names in groups.items():
        print(f"-- {group}")
        for name in names:
            print(_row(name, stats[name], base_p99))
    print(_row("baseline (SELECT 1)", stats["baseline"], base_p99))
    summary = {}
    for group, names in groups.items():
        samples = np.concatenate([stats[n]["samples"] for n in names])
        summary[group] = {"p50_ms": float(np.percentile(samples, 50)), "p99_ms": float(np.percentile(samples, 99))}
    p50, p99 = summary["slicing"]["p50_ms"], summary["slicing"]["p99_ms"]
    print(f"slicing queries: p50 {p50:.2f} ms, p99 {p99:.2f} ms = {p99 / base_p99:.0f} x SELECT 1 p99 {base_p99:.3f} ms; "
          f"service queries p99 {summary['service']['p99_ms']:.2f} ms")
    print(f"concurrent: 1 reader p99 {one['p99_ms']:.2f} ms ({one['queries_per_s']:.0f} queries/s), "
          f"{many['readers']} readers p99 {many['p99_ms']:.2f} ms ({many['queries_per_s']:.0f} queries/s), "
          f"ratio {many['p99_ms'] / one['p99_ms']:.2f}")
    result = {
        "name": "query",
        "backend": backend,
        "episodes": args.episodes,
        "reps": args.reps,
        "p50_ms": round(p50, 3),
        "p99_ms": round(p99, 3),
        "queries": {n: _figures(stats[n]) for n in QUERIES},
        "service": {**{k: round(v, 3) for k, v in summary["service"].items()},
                    "queries": {n: _figures(stats[n]) for n in SERVICE_QUERIES}},
        "scans": {n: _figures(stats[n]) for n in SCANS},
        "baseline": {"sql": BASELINE_SQL, "p50_ms": round(stats["baseline"]["p50_ms"], 4), "p99_ms": round(base_p99, 4)},
        "ratio": round(p99 / base_p99, 1),
        "concurrent": {"readers": many["readers"], "p99_ms": round(many["p99_ms"], 3), "one_reader_p99_ms": round(one["p99_ms"], 3),
                       "ratio": round(many["p99_ms"] / one["p99_ms"], 2),
                       "queries_per_s": round(many["queries_per_s"], 1), "one_reader_queries_per_s": round(one["queries_per_s"], 1)},
        "load_s": {k: round(v, 2) for k, v in load_s.items()},
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(result))
    return 0
