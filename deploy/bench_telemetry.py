"""`flywheel bench telemetry`: what live Rerun logging costs an actor, as a ratio of its step rate.

The loop is the actor's episode loop (`run_episode` over the cage with all three cameras rendered and
a random_watcher choosing actions), consuming every message; "with" also hands each message to
`Telemetry.actor_message`, which streams frames (JPEG, every k-th step), actions and rewards over
gRPC to a real `rerun` hub on loopback (deploy/rerun_hub.py) saving to an .rrd. Rounds alternate
with / without on the same env so machine noise hits both alike; each "with" round includes the
flush that waits until its data has left the process. On a shared 2-core machine that wall-clock
ratio swings by ~10% either way between runs, more than logging costs, so a cost model is measured
too: logging alone, replayed on one recorded episode's messages (CPU time of every thread of the
process, so the SDK's batcher and gRPC threads count, plus the hub's CPU time), per step, against
an actor step's CPU time: cost_ratio = step / (step + logging + hub). The baseline leaves out the
actor's spool and bus, so the overhead is measured against less work than a real actor does (the
figure errs high).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import psutil

from actors.bench import ALL_CAMERAS
from actors.cage import CageEnv
from actors.policies import make_policy
from actors.runner import run_episode
from deploy.rerun_hub import start_hub
from wire.messages import StepBatch
from wire.telemetry import DEFAULT_FRAME_EVERY, Telemetry


def _cpu_s(proc: psutil.Process) -> float:
    times = proc.cpu_times()
    return times.user + times.system


def _round(env: CageEnv, telemetry: Telemetry | None, seed: int, actor_id: str, keep: list | None = None):
    """One episode; (steps, seconds, CPU seconds of this process's threads), including the telemetry flush."""
    policy = make_policy("random_watcher", env.task_name, seed)
    steps = 0
    began, cpu_began = time.perf_counter(), time.process_time()
    for msg in run_episode(env, policy, actor_id=actor_id, seed=seed):
        if isinstance(msg, StepBatch):
            steps += msg.num_steps
        if telemetry is not None:
            telemetry.actor_message(actor_id, msg)
        if keep is not None:
            keep.append(msg)
    if telemetry is not None:
        telemetry.flush()
    return steps, time.perf_counter() - began, time.process_time() - cpu_began


def _replay(messages: list, telemetry: Telemetry, hub: psutil.Process, repeats: int) -> tuple[float, float, float]:
    """Logging alone, on recorded episode messages: (wall s, this process's CPU s, the hub's CPU s)."""
    began, cpu_began, hub_began = time.perf_counter(), time.process_time(), _cpu_s(hub)
    for _ in range(repeats):
        for msg in messages:
            telemetry.actor_message("replay", msg)
        telemetry.flush()
    return time.perf_counter() - began, time.process_time() - cpu_began, _cpu_s(hub) - hub_began


def measure(task: str, rounds: int, frame_every: int, seed: int = 0) -> dict:
    """Interleaved episodes with / without logging, then logging alone replayed on one episode's messages."""
    env = CageEnv(task=task, cameras=ALL_CAMERAS)
    with tempfile.TemporaryDirectory(prefix="flywheel-bench-telemetry-") as tmp:
        hub = start_hub(tmp, actor_ids=["bench"], cameras=ALL_CAMERAS)
        telemetry = Telemetry.connect("bench", hub.url, hub.recording_id, frame_every=frame_every)
        hub_proc = psutil.Process(hub.procs[0].pid)
        bare = [0, 0.0, 0.0]  # steps, wall s, CPU s
        logged = [0, 0.0, 0.0]
        recorded: list = []
        try:
            _round(env, None, seed, "bench")  # warm-up: GL context, caches, the gRPC connection
            _round(env, telemetry, seed, "bench")
            for r in range(rounds):
                for totals, t in ((bare, None), (logged, telemetry)):
                    n, wall_s, cpu_s = _round(env, t, seed + r, "bench", keep=recorded if r == 0 and t is None else None)
                    totals[0], totals[1], totals[2] = totals[0] + n, totals[1] + wall_s, totals[2] + cpu_s
            replay_steps = rounds * sum(m.num_steps for m in recorded if isinstance(m, StepBatch))
            replay_s, replay_cpu_s, replay_hub_s = _replay(recorded, telemetry, hub_proc, rounds)
        finally:
            telemetry.close()
            rrd = hub.stop()
            env.close()
        rrd_kb_per_step = rrd.stat().st_size / 1e3 / (bare[0] + replay_steps + logged[0])
    rate, bare_rate = logged[0] / logged[1], bare[0] / bare[1]
    bare_cpu_ms = 1000 * bare[2] / bare[0]
    log_cpu_ms, hub_cpu_ms = 1000 * replay_cpu_s / replay_steps, 1000 * replay_hub_s / replay_steps
    return {
        "task": task,
        "frame_every": frame_every,
        "steps": logged[0],
        # wall clock, interleaved: what the issue asks, but on a shared 2-core machine noise is ~10%
        "steps_per_s": round(rate, 1),
        "bare_steps_per_s": round(bare_rate, 1),
        "ratio": round(rate / bare_rate, 3),
        # cost model: logging alone (all of this process's threads, the SDK's included) and the hub's
        # work, per step, against an actor step's CPU time
        "bare_cpu_ms_per_step": round(bare_cpu_ms, 2),
        "logging_ms_per_step": round(1000 * replay_s / replay_steps, 3),
        "logging_cpu_ms_per_step": round(log_cpu_ms, 3),
        "hub_cpu_ms_per_step": round(hub_cpu_ms, 3),
        "cost_ratio": round(bare_cpu_ms / (bare_cpu_ms + log_cpu_ms + hub_cpu_ms), 3),
        "rrd_kb_per_step": round(rrd_kb_per_step, 2),
    }


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("telemetry", help="actor steps/s with live Rerun logging vs without (same run)")
    p.add_argument("--task", default="lift_green")
    p.add_argument("--rounds", type=int, default=5, help="episodes with and without, interleaved (default 5)")
    p.add_argument("--frame-every", type=int, default=DEFAULT_FRAME_EVERY,
                   help=f"log camera frames every k-th step (default {DEFAULT_FRAME_EVERY}, as the actors do)")
    p.add_argument("--also-every-frame", action="store_true", help="also measure logging every frame (k = 1)")
    p.set_defaults(func=bench_telemetry)


def bench_telemetry(args: argparse.Namespace) -> int:
    result = {"name": "telemetry", **measure(args.task, args.rounds, args.frame_every)}
    print(f"actor loop, 3 cameras, frames logged every {args.frame_every} steps: {result['steps_per_s']} steps/s "
          f"logging vs {result['bare_steps_per_s']} without (interleaved): ratio {result['ratio']}")
    print(f"cost per step: actor {result['bare_cpu_ms_per_step']} ms CPU; logging {result['logging_cpu_ms_per_step']} ms "
          f"CPU (all threads), the hub {result['hub_cpu_ms_per_step']} ms: cost ratio {result['cost_ratio']}")
    if args.also_every_frame:
        every = measure(args.task, args.rounds, 1)
        print(f"every frame: {every['steps_per_s']} vs {every['bare_steps_per_s']} steps/s, ratio {every['ratio']}; "
              f"logging {every['logging_cpu_ms_per_step']} + hub {every['hub_cpu_ms_per_step']} ms CPU a step, "
              f"cost ratio {every['cost_ratio']}")
        result["every_frame"] = {k: every[k] for k in ("ratio", "logging_cpu_ms_per_step", "hub_cpu_ms_per_step",
                                                       "cost_ratio")}
    print(json.dumps(result))
    return 0
