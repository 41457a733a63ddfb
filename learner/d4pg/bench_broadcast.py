"""`flywheel bench broadcast`: publish -> every one of N actors holding the new policy version.

A Zenoh router (the hub, as storage is) and N actor processes, each subscribed to the policy key
through the same code agent actors run (`actors.policies.agent.policy_from_weights`: decode, check
the sha256 and the safetensors header against the config's Policy, load). The learner side publishes
versions of a pixel-variant policy (the paper's size: per-camera ResNet + 64 keypoints, LSTM core);
each actor reports when it holds each version. The baseline, in the same run, is that same
decode + validate + load done in one process with no bus (`bare_s`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time

from wire.bus import free_port

POLICY = "bench"
NAMESPACE = "bench-broadcast"



def _actor(endpoint: str, versions: int, ready, results) -> None:
    import threading

    import torch

    from actors.policies.agent import policy_from_weights
    from wire import codec
    from wire.bus import BusConfig, open_session
    from wire.keys import Keys

    torch.set_num_threads(1)
    held: dict[int, float] = {}
    done = threading.Event()

    def on_sample(sample) -> None:
        weights = codec.decode(sample.payload.to_bytes(), max_bytes=128 << 20)
        policy_from_weights(weights)
        held[weights.version] = time.time()
        if len(held) == versions:
            done.set()

    with open_session(BusConfig(mode="client", namespace=NAMESPACE, connect=(endpoint,))) as session:
        sub = session.declare_subscriber(Keys(NAMESPACE).policy(POLICY), on_sample)
        ready.put(1)
        done.wait(timeout=120)
        sub.undeclare()
    results.put(held)


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("broadcast", help="time from a weights publish to all N actors holding it")
    p.add_argument("--actors", type=int, default=8)
    p.add_argument("--versions", type=int, default=5, help="versions published, 2 s apart (default 5)")
    p.set_defaults(func=bench_broadcast)


def bench_broadcast(args: argparse.Namespace) -> int:
    import torch

    from actors.policies.agent import policy_from_weights
    from learner.d4pg.learning import D4PGLearner
    from learner.d4pg.weights import policy_to_safetensors
    from wire import codec
    from learner.d4pg.config import AgentConfig
    from wire.bus import BusConfig, declare_data_publisher, open_session, wait_until_matched
    from wire.keys import Keys
    from wire.messages import PolicyWeights

    torch.set_num_threads(1)
    learner = D4PGLearner(AgentConfig(variant="pixel", recurrent=True), seed=0)
    data = policy_to_safetensors(learner)
    payloads = [codec.encode(PolicyWeights.from_bytes(POLICY, v, v, data)) for v in range(1, args.versions + 1)]
    began = time.perf_counter()
    for payload in payloads:
        policy_from_weights(codec.decode(payload, max_bytes=128 << 20))
    bare_s = (time.perf_counter() - began) / len(payloads)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ctx = mp.get_context("spawn")
    ready, results = ctx.Queue(), ctx.Queue()
    with open_session(BusConfig(mode="router", namespace=NAMESPACE, listen=(endpoint,))) as hub:
        procs = [ctx.Process(target=_actor, args=(endpoint, args.versions, ready, results)) for _ in range(args.actors)]
        for p in procs:
            p.start()
        for _ in procs:
            ready.get(timeout=120)
        publisher = declare_data_publisher(hub, Keys(NAMESPACE).policy(POLICY))
        wait_until_matched(publisher, 30)
        sent = {}
        for version, payload in enumerate(payloads, start=1):
            sent[version] = time.time()
            publisher.put(payload)
            time.sleep(2.0)  # each version alone on the bus, as a learner publishing every few seconds
        held = [results.get(timeout=120) for _ in procs]
        for p in procs:
            p.join(timeout=30)
    lags = [max(h[v] for h in held) - sent[v] for v in sent if all(v in h for h in held)]
    missing = sum(1 for v in sent for h in held if v not in h)
    result = {"name": "broadcast", "actors": args.actors, "versions": args.versions, "payload_mb": round(len(payloads[0]) / 1e6, 2),
              "max_s": round(max(lags), 3) if lags else None, "median_s": round(statistics.median(lags), 3) if lags else None,
              "bare_s": round(bare_s, 3), "missing": missing}
    print(f"{args.actors} actors, {result['payload_mb']} MB pixel policy: slowest actor holds a new version after "
          f"{result['max_s']} s (median over versions {result['median_s']} s); decode+validate+load alone "
          f"{result['bare_s']} s; missing {missing}")
    print(json.dumps(result))
    return 0
