"""`flywheel bench learner`: updates/s with batches streamed from a storage process, vs a preloaded batch.

A real `flywheel storage` is filled by real `flywheel actor` processes (state-only lift_green: scripted
expert and random_watcher episodes). Then, interleaved in rounds with the same D4PG learner:
  - preloaded: `learner.step` on one batch already in memory, over and over (the bare update loop);
  - streamed: `learner.step` on batches from a `BatchStream` (fixed-ratio sampling in storage, Zenoh,
    decode, the TrainingBatch -> learner adapter), prefetching 4.
ratio = streamed updates/s / preloaded updates/s: 1.0 means the learner never waits on data.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from wire.bus import free_port

FLYWHEEL = [sys.executable, "-m", "deploy.cli"]



def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("learner", help="learner updates/s, batches streamed from storage vs preloaded")
    p.add_argument("--updates", type=int, default=40, help="updates per round and mode (default 40)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--sequence-length", type=int, default=20)
    p.add_argument("--recurrent", action="store_true", help="the LSTM agent (default: feed-forward)")
    p.set_defaults(func=bench_learner)


def bench_learner(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="flywheel-bench-learner-") as tmp:
        work = Path(tmp)
        endpoint, namespace = f"tcp/127.0.0.1:{free_port()}", "bench-learner"
        bus = ["--namespace", namespace, "--connect", endpoint]
        storage = subprocess.Popen([*FLYWHEEL, "storage", "--data-dir", str(work / "nes"), "--listen", endpoint,
                                    "--namespace", namespace], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            actors = [subprocess.Popen([*FLYWHEEL, "actor", "--actor-id", f"a{i}", "--episodes", "4", "--task", "lift_green",
                                        "--policy", policy, "--cameras", "none", "--seed", str(100 * i),
                                        "--spool-dir", str(work / "spool"), *bus],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                      for i, policy in enumerate(("expert", "random_watcher"))]
            if any(a.wait(timeout=600) != 0 for a in actors):
                raise RuntimeError("could not fill the store")
            result = _measure(args, endpoint, namespace)
        finally:
            storage.terminate()
            storage.wait(timeout=30)
    print(f"learner ({'recurrent' if args.recurrent else 'feed-forward'}, batch {args.batch_size} x "
          f"{args.sequence_length}): preloaded {result['bare_updates_per_s']} updates/s, streamed from storage "
          f"{result['updates_per_s']} updates/s, ratio {result['ratio']}")
    print(json.dumps(result))
    return 0


def _measure(args: argparse.Namespace, endpoint: str, namespace: str) -> dict:
    import torch

    from learner.d4pg.config import AgentConfig
    from learner.d4pg.data import to_learner_batch
    from learner.d4pg.learning import D4PGLearner
    from wire.batches import BatchStream
    from wire.bus import BusConfig, open_session
    from wire.keys import Keys

    torch.set_num_threads(1)
    config = AgentConfig(recurrent=args.recurrent, batch_size=args.batch_size, sequence_length=args.sequence_length)
    learner = D4PGLearner(config, seed=0)
    sampler = {"task_filter": "task = 'lift_green' AND complete", "batch_size": args.batch_size,
               "sequence_length": args.sequence_length, "streams": list(config.input_keys), "seed": 0}
    with open_session(BusConfig(namespace=namespace, connect=(endpoint,))) as session:
        with BatchStream(session, Keys(namespace), sampler, prefetch=4, timeout_s=30) as stream:
            preloaded = to_learner_batch(stream.next())
            learner.step(preloaded)  # warm-up
            stream.wait_ready(timeout_s=30)
            bare_s = streamed_s = 0.0
            for _ in range(args.rounds):
                began = time.perf_counter()
                for _ in range(args.updates):
                    learner.step(preloaded)
                bare_s += time.perf_counter() - began
                began = time.perf_counter()
                for _ in range(args.updates):
                    learner.step(to_learner_batch(stream.next()))
                streamed_s += time.perf_counter() - began
    n = args.updates * args.rounds
    return {"name": "learner", "updates": n, "batch_size": args.batch_size, "sequence_length": args.sequence_length,
            "recurrent": args.recurrent, "bare_updates_per_s": round(n / bare_s, 2),
            "updates_per_s": round(n / streamed_s, 2), "ratio": round(bare_s / streamed_s, 3)}
