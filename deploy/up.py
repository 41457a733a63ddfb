"""`flywheel up`: the local cluster as separate OS processes, on embedded defaults.

Now: one storage service (SQLite and MCAP files under `<data-dir>`) listening on loopback, and N
actor processes streaming their episodes to it; the run ends when every actor has produced its
episodes and storage has acknowledged them all. The reward service and learner join as they are
built. Ctrl-C (SIGINT) or SIGTERM stops every process within a few seconds, losing nothing
acknowledged: unacknowledged episodes stay in the actors' spools for the next run.
"""

from __future__ import annotations

import argparse
import logging
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from deploy.common import storage_status

log = logging.getLogger(__name__)

DEFAULT_ACTORS = ("expert", "random_watcher")
STOP_GRACE_S = 5.0
FLYWHEEL = [sys.executable, "-m", "deploy.cli"]


@dataclass(frozen=True)
class ActorPlan:
    actor_id: str
    policy: str
    task: str
    episodes: int
    seed: int


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("up", help="run the local cluster on embedded defaults (storage + actor processes)")
    p.add_argument("--data-dir", default="data", help="where everything the run writes goes (default ./data)")
    p.add_argument("--task", default="lift_green")
    p.add_argument("--actors", default=",".join(DEFAULT_ACTORS),
                   help="comma-separated policy of each actor process (default: expert,random_watcher)")
    p.add_argument("--episodes", type=int, default=2, help="episodes per actor (default 2)")
    p.add_argument("--cameras", default="all", help="all | none | comma-separated cameras")
    p.add_argument("--port", type=int, default=7447, help="storage's loopback port (default 7447)")
    p.add_argument("--namespace", default="local")
    p.set_defaults(func=main)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for proc in procs:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main(args: argparse.Namespace) -> int:
    data_dir = Path(args.data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    logs = data_dir / "logs"
    logs.mkdir(exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{args.port}"
    bus = ["--namespace", args.namespace]
    plans = [ActorPlan(f"actor-{i}", policy, args.task, args.episodes, seed=1000 * i)
             for i, policy in enumerate(p for p in args.actors.split(",") if p)]
    print(f"flywheel up: storage + {len(plans)} actors ({', '.join(p.policy for p in plans)}), "
          f"{args.episodes} episodes each of {args.task}; data in {data_dir}", flush=True)
    previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops the cluster like Ctrl-C
    procs: list[subprocess.Popen] = []
    began = time.monotonic()
    try:
        storage = subprocess.Popen([*FLYWHEEL, "--log-level", "INFO", "storage", "--data-dir", str(data_dir),
                                    "--listen", endpoint, *bus],
                                   stdout=open(logs / "storage.log", "ab"), stderr=subprocess.STDOUT)
        procs.append(storage)
        deadline = time.monotonic() + 30
        while storage_status(endpoint, args.namespace) is None:
            if storage.poll() is not None or time.monotonic() > deadline:
                print(f"storage did not start; see {logs / 'storage.log'}")
                return 1
        actors = {}
        for plan in plans:
            actors[plan.actor_id] = subprocess.Popen(
                [*FLYWHEEL, "--log-level", "INFO", "actor", "--actor-id", plan.actor_id, "--policy", plan.policy,
                 "--task", plan.task, "--episodes", str(plan.episodes), "--seed", str(plan.seed),
                 "--cameras", args.cameras, "--spool-dir", str(data_dir / "spool"), "--connect", endpoint, *bus],
                stdout=open(logs / f"{plan.actor_id}.log", "ab"), stderr=subprocess.STDOUT)
            procs.append(actors[plan.actor_id])
        failed = [name for name, proc in actors.items() if proc.wait() != 0]
        status = storage_status(endpoint, args.namespace) or {}
    except KeyboardInterrupt:
        print("stopping: interrupted", flush=True)
        _stop(procs)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    _stop(procs)
    print(f"done in {time.monotonic() - began:.1f} s: storage made {status.get('stored', 0)} episodes durable "
          f"({status.get('steps_stored', 0)} steps, {status.get('bytes_stored', 0) / 1e6:.1f} MB) in {data_dir}"
          + (f"; failed actors: {', '.join(failed)} (see {logs})" if failed else ""), flush=True)
    print(f"try: flywheel query --data-dir {data_dir} "
          "\"SELECT task, episode_type, count(*), avg(env_success) FROM episodes GROUP BY 1, 2\"")
    return 1 if failed else 0
