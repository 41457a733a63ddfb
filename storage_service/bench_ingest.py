"""`flywheel bench ingest`: what the storage service makes durable, against the bare writers.

One real cage episode (lift_green, random_watcher, all three cameras, 201 steps) is rendered once
and becomes the template of every published episode (fresh ids, same data). Then, in one run:
  - raw fsync: the episodes' raw step bytes written to one file in 1 MiB chunks, then fsynced;
  - bare MCAP: `write_episode_file` of each episode (what storage itself calls), no bus, no SQL;
  - service: a real `flywheel storage` process; 1, 2, 4 and 8 publisher processes each put their
    share of the episodes over Zenoh (BLOCK) and wait for every Ack.
MB are the episodes' raw step bytes (images included); ratio = service MB/s at 4 actors / bare MCAP
MB/s; lost = episodes published but not durable (no complete row) at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from wire.bus import free_port
from wire.nes import storage_status

PUBLISHER_COUNTS = (1, 2, 4, 8)


def _template(path: Path) -> None:
    from actors.cage import CageEnv
    from actors.policies import make_policy
    from actors.runner import run_episode
    from wire.episode_file import write_episode_file

    env = CageEnv(task="lift_green")
    try:
        start, *batches, end = run_episode(env, make_policy("random_watcher", "lift_green", 0), actor_id="bench", seed=0)
    finally:
        env.close()
    write_episode_file(path, start, batches, end)


def _episode_messages(template: Path, actor_id: str, count: int, batch_steps: int = 10):
    """`count` copies of the template episode under fresh ids: lists of (message, encoded bytes)."""
    import uuid

    from wire import codec
    from wire.episode_file import read_episode_file
    from wire.messages import StepBatch

    data = read_episode_file(template)
    steps = data.steps
    n = steps.num_steps
    out = []
    for _ in range(count):
        eid = uuid.uuid4().hex
        msgs = [dataclasses.replace(data.start, episode_id=eid, actor_id=actor_id)]
        for i, first in enumerate(range(0, n, batch_steps)):
            rows = slice(first, min(first + batch_steps, n))
            msgs.append(StepBatch(
                episode_id=eid, batch_index=i, first_step=first,
                observations={k: v[rows] for k, v in steps.observations.items()},
                **{f: getattr(steps, f)[rows] for f in ("step_type", "reward", "discount", "action", "acted_by",
                                                          "progress", "env_success")},
            ))
        msgs.append(dataclasses.replace(data.end, episode_id=eid, num_batches=len(msgs) - 1))
        out.append([(m, codec.encode(m)) for m in msgs])
    return out


def raw_step_bytes(template: Path) -> int:
    from wire.episode_file import read_episode_file

    steps = read_episode_file(template).steps
    arrays = [*steps.observations.values()] + [getattr(steps, f) for f in ("step_type", "reward", "discount", "action",
                                                                           "acted_by", "progress", "env_success")]
    return sum(a.nbytes for a in arrays)


def _publisher(template: str, endpoint: str, namespace: str, actor_id: str, count: int, ready, go, results) -> None:
    import queue

    from wire import codec
    from wire.bus import BusConfig, open_session, put_data
    from wire.keys import Keys
    from wire.messages import EpisodeStart, StepBatch

    episodes = _episode_messages(Path(template), actor_id, count)
    keys = Keys(namespace)
    acks: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(BusConfig(namespace=namespace, connect=(endpoint,))) as session:
        sub = session.declare_subscriber(keys.acks_for(actor_id), lambda s: acks.put(codec.decode(s.payload.to_bytes())))
        ready.put(actor_id)
        go.wait(timeout=120)  # every publisher starts at once, after all are prepared
        began = time.time()
        for messages in episodes:
            for msg, payload in messages:
                if isinstance(msg, EpisodeStart):
                    key = keys.episode_start(actor_id, msg.episode_id)
                elif isinstance(msg, StepBatch):
                    key = keys.episode_steps(actor_id, msg.episode_id, msg.batch_index)
                else:
                    key = keys.episode_end(actor_id, msg.episode_id)
                put_data(session, key, payload)
        acked = set()
        deadline = time.monotonic() + 120
        while len(acked) < count and time.monotonic() < deadline:
            try:
                acked.add(acks.get(timeout=1.0).episode_id)
            except queue.Empty:
                pass
        finished = time.time()
        sub.undeclare()
    results.put({"actor_id": actor_id, "began": began, "finished": finished, "acked": len(acked),
                 "episode_ids": [m[0][0].episode_id for m in episodes]})


def measure_service(template: Path, publishers: int, episodes: int, work: Path) -> dict:
    data_dir = work / f"nes-{publishers}"
    endpoint, namespace = f"tcp/127.0.0.1:{free_port()}", f"bench{publishers}"
    storage = subprocess.Popen([sys.executable, "-m", "deploy.cli", "storage", "--data-dir", str(data_dir),
                                "--namespace", namespace, "--listen", endpoint],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while storage_status(endpoint, namespace) is None:
            if time.monotonic() > deadline or storage.poll() is not None:
                raise RuntimeError("storage did not start")
        ctx = mp.get_context("spawn")
        results, ready, go = ctx.Queue(), ctx.Queue(), ctx.Event()
        shares = [episodes // publishers + (1 if i < episodes % publishers else 0) for i in range(publishers)]
        procs = [ctx.Process(target=_publisher, args=(str(template), endpoint, namespace, f"p{i}", n, ready, go, results))
                 for i, n in enumerate(shares) if n]
        for p in procs:
            p.start()
        for _ in procs:
            ready.get(timeout=120)
        go.set()
        reports = [results.get(timeout=300) for _ in procs]
        for p in procs:
            p.join(timeout=30)
    finally:
        storage.terminate()
        storage.wait(timeout=30)
    published = [eid for r in reports for eid in r["episode_ids"]]
    conn = sqlite3.connect(data_dir / "nes.sqlite3")
    durable = {row[0] for row in conn.execute("SELECT episode_id FROM episodes WHERE complete")}
    conn.close()
    seconds = max(r["finished"] for r in reports) - min(r["began"] for r in reports)
    return {"publishers": len(procs), "episodes": len(published), "seconds": round(seconds, 3),
            "lost": len(set(published) - durable), "acked": sum(r["acked"] for r in reports)}


def measure_bare(template: Path, episodes: int, work: Path) -> tuple[float, float]:
    """Seconds for the bare MCAP writer and for a raw fsynced write of the same raw bytes."""
    from wire.episode_file import write_episode_file

    copies = _episode_messages(template, "bare", episodes)
    began = time.perf_counter()
    for i, messages in enumerate(copies):
        start, *batches, end = (m for m, _ in messages)
        write_episode_file(work / f"bare-{i}.mcap", start, batches, end)
    mcap_s = time.perf_counter() - began
    nbytes = raw_step_bytes(template) * episodes
    chunk = np.random.default_rng(0).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
    began = time.perf_counter()
    with open(work / "raw.bin", "wb") as f:
        for _ in range(max(1, nbytes // len(chunk))):
            f.write(chunk)
        f.flush()
        os.fsync(f.fileno())
    raw_s = time.perf_counter() - began
    return mcap_s, raw_s


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("ingest", help="storage ingest MB/s with 1-8 publishers vs bare MCAP and raw fsync")
    p.add_argument("--episodes", type=int, default=16, help="episodes per configuration (default 16, ~20 MB each)")
    p.add_argument("--publishers", default=",".join(map(str, PUBLISHER_COUNTS)), help="publisher counts (default 1,2,4,8)")
    p.set_defaults(func=bench_ingest)


def bench_ingest(args: argparse.Namespace) -> int:
    counts = [int(x) for x in args.publishers.split(",")]
    with tempfile.TemporaryDirectory(prefix="flywheel-bench-ingest-") as tmp:
        work = Path(tmp)
        template = work / "template.mcap"
        _template(template)
        episode_mb = raw_step_bytes(template) / 1e6
        total_mb = episode_mb * args.episodes
        mcap_s, raw_s = measure_bare(template, args.episodes, work)
        result = {"name": "ingest", "episode_mb": round(episode_mb, 2), "episodes_per_config": args.episodes,
                  "bare_mcap_mb_per_s": round(total_mb / mcap_s, 1), "raw_fsync_mb_per_s": round(total_mb / raw_s, 1),
                  "by_publishers": {}}
        print(f"episode: {episode_mb:.1f} MB raw, 201 steps; bare MCAP writer {result['bare_mcap_mb_per_s']} MB/s, "
              f"raw fsynced write {result['raw_fsync_mb_per_s']} MB/s")
        for n in counts:
            r = measure_service(template, n, args.episodes, work)
            r["mb_per_s"] = round(r["episodes"] * episode_mb / r["seconds"], 1)
            r["steps_per_s"] = round(r["episodes"] * 201 / r["seconds"], 1)
            result["by_publishers"][str(n)] = r
            print(f"{n} publishers: {r['episodes']} episodes in {r['seconds']} s = {r['mb_per_s']} MB/s, "
                  f"{r['steps_per_s']} steps/s durable; lost {r['lost']}")
        ref = result["by_publishers"].get("4") or result["by_publishers"][str(counts[-1])]
        result["mb_per_s"] = ref["mb_per_s"]
        result["ratio"] = round(ref["mb_per_s"] / result["bare_mcap_mb_per_s"], 3)
        result["lost"] = sum(r["lost"] for r in result["by_publishers"].values())
    print(json.dumps(result))
    return 0
