"""`flywheel bench learner`: updates/s with batches streamed from a storage process, vs a preloaded batch,
vs the networks' bare passes.

A real `flywheel storage` is filled by real `flywheel actor` processes (state-only lift_green: scripted
expert and random_watcher episodes). Then, interleaved in rounds with the same D4PG learner:
  - preloaded: `learner.step` on one batch already in memory, over and over (the whole update);
  - streamed: `learner.step` on batches from a `BatchStream` (fixed-ratio sampling in storage, Zenoh,
    decode, the TrainingBatch -> learner adapter), prefetching 4;
  - baseline: a second copy of the same networks and optimisers doing only the passes of an update on
    the preloaded batch's tensors (`_bare_update`): the compute floor of `learner.step`.
ratio = streamed / preloaded updates/s: 1.0 means the learner never waits on data.
compute_ratio = preloaded / baseline updates/s: 1.0 means the update spends nothing beyond the passes.
Every mode runs at the torch thread count that makes the baseline fastest, found by trying 1 .. cores
at the start of each round: on a shared machine the best count changes with the neighbours' load (two
threads on two cores run 1.5x faster on an idle machine, and 5-10x slower once another job takes a core).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from wire.bus import free_port

FLYWHEEL = [sys.executable, "-m", "deploy.cli"]
TRIAL_UPDATES = 4
"""Baseline updates per timed trial of a thread count, at the start of every round ..."""
TRIAL_S = 1.0
"""... or fewer, when that many take longer than this: a count that oversubscribes a loaded machine
(often 5x slower) need not cost the run minutes to be ruled out."""
MORE_THREADS_MARGIN = 1.25
"""A larger thread count is taken only if its trial is this much faster than the best smaller one's: a
count that merely ties gains nothing, and takes the core that storage and the batch decoding use in the
streamed mode."""


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("learner", help="learner updates/s, batches streamed from storage vs preloaded vs "
                                                      "the networks' bare passes")
    p.add_argument("--updates", type=int, default=20, help="updates per round and mode (default 20)")
    p.add_argument("--rounds", type=int, default=6, help="rounds, each mode once per round, the order rotating (default 6)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--sequence-length", type=int, default=20)
    p.add_argument("--recurrent", action="store_true", help="the LSTM agent (default: feed-forward)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads for every mode (default: whichever of 1 .. cores makes the baseline fastest)")
    p.set_defaults(func=bench_learner)


def bench_learner(args: argparse.Namespace) -> int:
    if args.threads is not None and args.threads < 1:
        print(f"flywheel bench learner: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    began = time.perf_counter()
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
            fill_s, load = time.perf_counter() - began, _load()
            result = _measure_in_child(args, endpoint, namespace)
            # the machine's 1-minute load average before and after measuring: these machines are shared
            result |= {"fill_s": round(fill_s, 1), "total_s": round(time.perf_counter() - began, 1),
                       "load_1min": [load, _load()]}
        finally:
            storage.terminate()
            storage.wait(timeout=30)
    print(f"learner ({'recurrent' if args.recurrent else 'feed-forward'}, batch {args.batch_size} x "
          f"{args.sequence_length}): preloaded {result['bare_updates_per_s']} updates/s, streamed from storage "
          f"{result['updates_per_s']} updates/s, ratio {result['ratio']}; bare passes "
          f"{result['baseline_updates_per_s']} updates/s, compute_ratio {result['compute_ratio']} (CPU time "
          f"{result['cpu_compute_ratio']}); "
          f"torch threads by round {result['round_threads']} (the best trial's baseline updates/s by thread count: "
          f"{result['thread_trials']})")
    print(json.dumps(result))
    return 0


def _measure_in_child(args: argparse.Namespace, endpoint: str, namespace: str) -> dict:
    """`_measure` in a fresh process whose idle OpenMP threads sleep (OMP_WAIT_POLICY=PASSIVE, read once
    when torch loads, which building the CLI has already done here). Spinning, two torch threads on two
    cores turn a neighbour's job into 5-10x slower updates (1-2 instead of 10 updates/s, 0.5-1.5 s of CPU
    per update, measured); sleeping, about one thread's speed. One thread never waits, so this changes
    nothing at one thread."""
    settings = {k: getattr(args, k) for k in ("updates", "rounds", "batch_size", "sequence_length", "recurrent", "threads")}
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    child = subprocess.run([sys.executable, "-m", "learner.d4pg.bench", endpoint, namespace, json.dumps(settings)],
                           env=env, stdout=subprocess.PIPE, check=True, timeout=600)
    return {**json.loads(child.stdout.decode().splitlines()[-1]), "omp_wait_policy": env["OMP_WAIT_POLICY"]}


def _measure(args: argparse.Namespace, endpoint: str, namespace: str) -> dict:
    import torch

    from learner.d4pg.config import AgentConfig
    from learner.d4pg.data import to_learner_batch
    from learner.d4pg.learning import D4PGLearner
    from wire.batches import BatchStream
    from wire.bus import BusConfig, open_session
    from wire.keys import Keys

    config = AgentConfig(recurrent=args.recurrent, batch_size=args.batch_size, sequence_length=args.sequence_length)
    learner = D4PGLearner(config, seed=0)
    nets = D4PGLearner(config, seed=0)  # the baseline's own networks and optimisers, so as not to move the learner's
    sampler = {"task_filter": "task = 'lift_green' AND complete", "batch_size": args.batch_size,
               "sequence_length": args.sequence_length, "streams": list(config.input_keys), "seed": 0}
    with open_session(BusConfig(namespace=namespace, connect=(endpoint,))) as session:
        with BatchStream(session, Keys(namespace), sampler, prefetch=4, timeout_s=30) as stream:
            preloaded = to_learner_batch(stream.next())
            bare = _bare_inputs(preloaded, config.n_step)
            learner.step(preloaded)  # warm-up
            _bare_update(nets, *bare)
            counts = [args.threads] if args.threads else _thread_counts()
            stream.wait_ready(timeout_s=30)
            modes = {"preloaded": lambda: learner.step(preloaded), "baseline": lambda: _bare_update(nets, *bare),
                     "streamed": lambda: learner.step(to_learner_batch(stream.next()))}
            rounds, cpu = [], dict.fromkeys(modes, 0.0)  # per round: wall seconds of each mode; CPU seconds
            for r in range(args.rounds):  # short rounds, rotating: a neighbour's burst of load hits every mode
                trials = _thread_trials(nets, bare, counts[r % len(counts):] + counts[: r % len(counts)])
                torch.set_num_threads(_best_count(trials))
                rounds.append({"threads": torch.get_num_threads(), "trials": trials})
                for name in [*modes][r % 3:] + [*modes][: r % 3]:
                    began = time.process_time()
                    rounds[-1][name] = _timed(args.updates, modes[name])
                    cpu[name] += time.process_time() - began
    return _result(args, rounds, cpu)


def _result(args: argparse.Namespace, rounds: list[dict], cpu: dict[str, float]) -> dict:
    """The JSON line's figures from each round's wall seconds per mode, thread count and trials, and each
    mode's CPU seconds (this process's, all threads: storage's are another process's). The keys before
    the baseline's are those of the bench before it had one."""
    seconds = {name: sum(r[name] for r in rounds) for name in cpu}
    threads = [r["threads"] for r in rounds]
    trials = {n: max(r["trials"].get(n, 0.0) for r in rounds) for n in rounds[0]["trials"]}
    n = args.updates * args.rounds
    return {"name": "learner", "updates": n, "batch_size": args.batch_size, "sequence_length": args.sequence_length,
            "recurrent": args.recurrent, "bare_updates_per_s": round(n / seconds["preloaded"], 2),
            "updates_per_s": round(n / seconds["streamed"], 2), "ratio": round(seconds["preloaded"] / seconds["streamed"], 3),
            "baseline_updates_per_s": round(n / seconds["baseline"], 2),
            "compute_ratio": round(seconds["baseline"] / seconds["preloaded"], 3),
            # by CPU time: steadier than the wall clock where other jobs share the cores
            "cpu_compute_ratio": round(cpu["baseline"] / cpu["preloaded"], 3),
            "cpu_ms_per_update": {name: round(1e3 * c / n, 1) for name, c in cpu.items()},
            "threads": max(set(threads), key=threads.count), "round_threads": threads,
            "thread_trials": {str(k): round(v, 2) for k, v in trials.items()},  # the best round's baseline rate
            # each round's ratios: the spread that a shared machine's load gives the totals above
            "round_ratios": [round(r["preloaded"] / r["streamed"], 2) for r in rounds],
            "round_compute_ratios": [round(r["baseline"] / r["preloaded"], 2) for r in rounds]}


def _load() -> float | None:
    return round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None


def _timed(count: int, update) -> float:
    """Seconds that `count` calls of update() take."""
    began = time.perf_counter()
    for _ in range(count):
        update()
    return time.perf_counter() - began


def _thread_counts() -> list[int]:
    """The torch thread counts to try: 1 .. the cores this process may use (at most 8)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return list(range(1, min(max(cores, 1), 8) + 1))


def _best_count(rates: dict[int, float]) -> int:
    """The thread count to run at: the smallest, unless a larger one's rate beats it by MORE_THREADS_MARGIN."""
    best = min(rates)
    for n in sorted(rates):
        if rates[n] > MORE_THREADS_MARGIN * rates[best]:
            best = n
    return best


def _thread_trials(nets, bare: tuple, counts: list[int]) -> dict[int, float]:
    """Baseline updates/s at each torch thread count, tried in the given order."""
    import torch

    rates = {}
    for n in counts:
        torch.set_num_threads(n)
        _bare_update(nets, *bare)  # the new count's thread pool up before timing
        began, done = time.perf_counter(), 0
        while done < TRIAL_UPDATES and (done == 0 or time.perf_counter() - began < TRIAL_S):
            _bare_update(nets, *bare)
            done += 1
        rates[n] = done / (time.perf_counter() - began)
    return dict(sorted(rates.items()))


def _bare_inputs(batch: dict, n_step: int) -> tuple:
    """The batch's tensors for `_bare_update`: obs (B, T, ...), action (B, T, A), and the critic's width T - n."""
    import torch

    obs = {k: torch.as_tensor(v) for k, v in batch["observation"].items()}
    action = torch.as_tensor(batch["action"], dtype=torch.float32)
    return obs, action, action.shape[1] - n_step


def _bare_update(nets, obs: dict, action, width: int) -> None:
    """The passes of one `D4PGLearner.step` and nothing else, on the same shapes: the target policy and
    critic forwards; the critic's forward on the T - n steps with a target, backward, Adam step; the
    policy's forward, the critic's at its actions, backward into the policy's parameters, Adam step.
    The losses are plain means (no projection, masks, clipping or metrics)."""
    import torch

    with torch.no_grad():
        nets.target_critic(obs, action, eval_actions=nets.target_policy(obs))  # (B, T, K)
    out = nets.critic({k: v[:, :width] for k, v in obs.items()}, action[:, :width])  # (B, T - n, K)
    nets.critic_optimizer.zero_grad(set_to_none=True)
    out.mean().backward()
    nets.critic_optimizer.step()
    q = nets.critic(obs, action, eval_actions=nets.policy(obs))  # (B, T, K)
    nets.policy_optimizer.zero_grad(set_to_none=True)
    q.mean().backward(inputs=nets.policy_params)
    nets.policy_optimizer.step()


if __name__ == "__main__":  # the measuring child of `_measure_in_child`: endpoint, namespace, settings JSON
    print(json.dumps(_measure(argparse.Namespace(**json.loads(sys.argv[3])), sys.argv[1], sys.argv[2])))
