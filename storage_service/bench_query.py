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
import tempfile
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from storage_service.metadata import EpisodeRow, MetadataStore, open_metadata, with_search_path
from wire.messages import EndReason, EpisodeType

TASKS = ("lift_green", "lift_red", "lift_blue", "stack_green_on_red", "stack_blue_on_green", "stack_red_on_blue",
         "lift_cloth", "insert_peg", "open_drawer", "push_box")
# Most data is autonomous: agents and the random watcher dominate; human data is rare.
EPISODE_TYPES = tuple(str(t) for t in EpisodeType)
TYPE_WEIGHTS = {"teleoperation": 0.03, "scripted": 0.12, "random_watcher": 0.25, "agent": 0.45, "intervention": 0.05,
                "evaluation": 0.10}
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
    "by_tag": ("SELECT e.episode_id, e.task, e.num_steps FROM tags t JOIN episodes e ON e.episode_id = t.episode_id "
               "WHERE t.tag = ?"),
    "task_type_success": "SELECT episode_id, file_path FROM episodes WHERE task = ? AND episode_type = ? AND env_success = ?",
    "count_per_task": ("SELECT task, count(*) AS episodes, sum(CASE WHEN env_success THEN 1 ELSE 0 END) AS successes "
                       "FROM episodes GROUP BY task ORDER BY task"),
    "by_id": "SELECT * FROM episodes WHERE episode_id = ?",
}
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
    if name == "task_type_success":
        return (TASKS[rng.integers(len(TASKS))], EPISODE_TYPES[rng.integers(len(EPISODE_TYPES))], True)
    if name == "by_id":
        return (ids[rng.integers(len(ids))],)
    return ()


def measure(store: MetadataStore, reps: int, ids: list[str], seed: int = 0) -> dict[str, dict]:
    """Per query: p50/p99 latency in ms and mean rows; interleaved so noise hits every query alike."""
    rng = np.random.default_rng(seed)
    names = ["baseline", *QUERIES]
    times: dict[str, list[float]] = {k: [] for k in names}
    rows: dict[str, list[int]] = {k: [] for k in names}
    for name in names:  # warm-up: page cache, prepared statements
        store.query(QUERIES.get(name, BASELINE_SQL), _params(name, rng, ids))
    for _ in range(reps):
        for name in names:
            sql, params = QUERIES.get(name, BASELINE_SQL), _params(name, rng, ids)
            began = time.perf_counter()
            result = store.query(sql, params)
            times[name].append((time.perf_counter() - began) * 1e3)
            rows[name].append(len(result.rows))
    return {
        name: {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)), "rows": float(np.mean(rows[name])),
               "samples": t}
        for name, t in times.items()
    }


@contextmanager
def _scratch_store(db: str | None):
    """A fresh, empty store that is deleted afterwards: SQLite in a temp dir, or a temp PostgreSQL schema."""
    if db is None:
        with tempfile.TemporaryDirectory(prefix="nes-bench-") as tmp:
            with open_metadata(None, Path(tmp)) as store:
                yield store
        return
    import psycopg

    schema = f"nes_bench_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(db, autocommit=True) as admin:
        admin.execute(f"CREATE SCHEMA {schema}")
    try:
        with open_metadata(with_search_path(db, schema), Path(tempfile.gettempdir())) as store:
            yield store
    finally:
        with psycopg.connect(db, autocommit=True) as admin:
            admin.execute(f"DROP SCHEMA {schema} CASCADE")


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("query", help="NES slicing-query latency over N synthetic episodes vs a SELECT 1 baseline")
    p.add_argument("--episodes", type=int, default=100_000, help="synthetic episode rows (default 100000)")
    p.add_argument("--db", default=None, help="postgresql://... to measure PostgreSQL (a temp schema); default SQLite")
    p.add_argument("--reps", type=int, default=200, help="repetitions of each query (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=bench_query)


def bench_query(args: argparse.Namespace) -> int:
    with _scratch_store(args.db) as store:
        backend = store.dialect.name
        load_s = load(store, args.episodes, args.seed)
        ids = [r[0] for r in store.query("SELECT episode_id FROM episodes", max_rows=5000).rows]
        stats = measure(store, args.reps, ids, args.seed)
    print(f"{backend}: {args.episodes} episodes loaded in {sum(load_s.values()):.1f} s "
          f"(insert {load_s['insert_s']:.1f} s, tags {load_s['tag_s']:.1f} s, analyze {load_s['analyze_s']:.1f} s)")
    print(f"{'query':<20}{'p50 ms':>10}{'p99 ms':>10}{'rows':>10}")
    for name, s in stats.items():
        print(f"{name:<20}{s['p50_ms']:>10.2f}{s['p99_ms']:>10.2f}{s['rows']:>10.0f}")
    slicing = np.concatenate([s["samples"] for name, s in stats.items() if name != "baseline"])
    p50, p99 = float(np.percentile(slicing, 50)), float(np.percentile(slicing, 99))
    base_p99 = stats["baseline"]["p99_ms"]
    print(f"all slicing queries: p50 {p50:.2f} ms, p99 {p99:.2f} ms; SELECT 1 p99 {base_p99:.3f} ms")
    result = {
        "name": "query",
        "backend": backend,
        "episodes": args.episodes,
        "reps": args.reps,
        "p50_ms": round(p50, 3),
        "p99_ms": round(p99, 3),
        "queries": {n: {k: round(s[k], 3) for k in ("p50_ms", "p99_ms", "rows")} for n, s in stats.items() if n != "baseline"},
        "baseline": {"sql": BASELINE_SQL, "p50_ms": round(stats["baseline"]["p50_ms"], 4), "p99_ms": round(base_p99, 4)},
        "ratio": round(p99 / base_p99, 1),
        "load_s": {k: round(v, 2) for k, v in load_s.items()},
    }
    print(json.dumps(result))
    return 0
