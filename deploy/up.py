"""`flywheel up`: start a local cluster as separate OS processes and wait for it to finish.

For now the cluster is N actor processes running the cage, each recording its episodes as MCAP
files under `<data-dir>/episodes/`; storage, reward service and learner join as they are built.
Ctrl-C (SIGINT) or SIGTERM stops every child within a few seconds.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_ACTORS = ("expert", "random_watcher")
STOP_GRACE_S = 5.0


@dataclass(frozen=True)
class ActorPlan:
    actor_id: str
    policy: str
    task: str
    episodes: int
    seed: int

    def command(self, record_dir: Path, cameras: str) -> list[str]:
        return [
            sys.executable, "-m", "deploy.cli", "run-episodes", "--json",
            "--actor-id", self.actor_id, "--policy", self.policy, "--task", self.task,
            "--episodes", str(self.episodes), "--seed", str(self.seed), "--cameras", cameras,
            "--record", str(record_dir),
        ]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("up", help="run the local cluster on embedded defaults (now: actor processes in the cage)")
    p.add_argument("--data-dir", default="data", help="where everything the run writes goes (default ./data)")
    p.add_argument("--task", default="lift_green")
    p.add_argument("--actors", default=",".join(DEFAULT_ACTORS),
                   help="comma-separated policy of each actor process (default: expert,random_watcher)")
    p.add_argument("--episodes", type=int, default=2, help="episodes per actor (default 2)")
    p.add_argument("--cameras", default="all", help="all | none | comma-separated cameras")
    p.set_defaults(func=main)


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for proc in procs.values():
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(args: argparse.Namespace) -> int:
    data_dir = Path(args.data_dir)
    record_dir = data_dir / "episodes"
    record_dir.mkdir(parents=True, exist_ok=True)
    plans = [ActorPlan(f"actor-{i}", policy, args.task, args.episodes, seed=1000 * i)
             for i, policy in enumerate(p for p in args.actors.split(",") if p)]
    print(f"flywheel up: {len(plans)} actor processes, {args.episodes} episodes each, task {args.task}, "
          f"recording to {record_dir}")
    began = time.monotonic()
    procs = {p.actor_id: subprocess.Popen(p.command(record_dir, args.cameras), stdout=subprocess.PIPE, text=True)
             for p in plans}
    previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops the cluster like Ctrl-C
    results, failed = {}, []
    try:
        for plan in plans:
            out, _ = procs[plan.actor_id].communicate()
            lines = [line for line in out.splitlines() if line.startswith("{")]
            if procs[plan.actor_id].returncode != 0 or not lines:
                failed.append(plan.actor_id)
                continue
            results[plan.actor_id] = json.loads(lines[-1])
            print(f"  {plan.actor_id} ({plan.policy}): {results[plan.actor_id]['successes']}/{plan.episodes} succeeded, "
                  f"{results[plan.actor_id]['steps_per_s']} steps/s")
    except KeyboardInterrupt:
        print("stopping: interrupted")
        _stop(procs)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    files = sorted(record_dir.glob("*.mcap"))
    print(f"done in {time.monotonic() - began:.1f} s: {len(files)} episode files in {record_dir}"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
