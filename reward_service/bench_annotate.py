"""`flywheel bench annotate`: frames/s the reward service annotates, against a bare forward pass.

A real `flywheel storage` process is filled by a real `flywheel actor` process (lift_green; cameras
for the pixel model, state only for the state model). Then, interleaved in rounds on the same model:
  - bare: `predict_rewards` over every frame of the episodes, already decoded in memory (batches of 256);
  - service: `RewardService.annotate` — ask NES which episodes lack this model version's rewards,
    fetch each episode's file over the bus, decode it, predict, store the annotation over the bus.
Each service round uses a fresh model version (same weights), since a version annotates an episode
once. ratio = service frames/s / bare frames/s.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from reward_service.config import VARIANTS, RewardServiceConfig
from wire.bus import BusConfig, open_session
from wire.keys import Keys
from wire.messages import RewardModelRecord
from wire.nes import NesClient, NesError

from wire.bus import free_port

FLYWHEEL = [sys.executable, "-m", "deploy.cli"]
TASK = "lift_green"



def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("annotate", help="reward service frames/s vs a bare batched forward pass")
    p.add_argument("--variant", choices=VARIANTS, default="pixel")
    p.add_argument("--episodes", type=int, default=4, help="stored episodes (201 frames each; default 4)")
    p.add_argument("--rounds", type=int, default=2)
    p.set_defaults(func=bench_annotate)


def bench_annotate(args: argparse.Namespace) -> int:
    from reward_service.networks import RewardModelConfig

    model_config = RewardModelConfig(variant=args.variant)
    cameras = ",".join(model_config.cameras) if args.variant == "pixel" else "none"
    with tempfile.TemporaryDirectory(prefix="flywheel-bench-annotate-") as tmp:
        work = Path(tmp)
        endpoint, namespace = f"tcp/127.0.0.1:{free_port()}", "bench-annotate"
        bus = ["--namespace", namespace]
        storage = subprocess.Popen([*FLYWHEEL, "storage", "--data-dir", str(work / "nes"), "--listen", endpoint, *bus],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            actor = subprocess.run([*FLYWHEEL, "actor", "--episodes", str(args.episodes), "--task", TASK, "--policy",
                                    "expert", "--cameras", cameras, "--spool-dir", str(work / "spool"),
                                    "--connect", endpoint, *bus], capture_output=True, text=True, timeout=600)
            if actor.returncode != 0:
                raise RuntimeError(f"could not fill the store: {actor.stdout[-500:]} {actor.stderr[-2000:]}")
            result = _measure(work, endpoint, namespace, model_config, args.rounds)
        finally:
            storage.terminate()
            storage.wait(timeout=30)
    result.update(name="annotate", variant=args.variant, episodes=args.episodes)
    print(f"{args.variant} model: bare forward {result['bare_frames_per_s']} frames/s, service "
          f"{result['frames_per_s']} frames/s (fetch + decode + predict + store), ratio {result['ratio']}")
    print(json.dumps(result))
    return 0


def _measure(work: Path, endpoint: str, namespace: str, model_config, rounds: int) -> dict:
    from reward_service.networks import build_reward_model, predict_rewards
    from reward_service.service import RewardService
    from reward_service.training import save_reward_model

    bus = BusConfig(namespace=namespace, connect=(endpoint,))
    model = build_reward_model(model_config).eval()
    config = RewardServiceConfig(bus=bus, tasks=(TASK,), model_dir=work / "models", variant=model_config.variant,
                                 annotate_batch=10_000)
    with open_session(bus) as session:
        nes = NesClient(session, Keys(namespace))
        deadline = time.monotonic() + 30
        while True:
            try:
                ids = [r[0] for r in nes.query("SELECT episode_id FROM episodes WHERE complete").rows]
                break
            except NesError:
                if time.monotonic() > deadline:
                    raise
        observations = [{k: nes.fetch_episode(i).steps.observations[k] for k in model_config.input_keys} for i in ids]
        frames = sum(len(o[model_config.input_keys[0]]) for o in observations)
        service = RewardService(config, session)
        bare_s = service_s = 0.0
        try:
            for version in range(1, rounds + 1):
                began = time.perf_counter()
                for obs in observations:
                    predict_rewards(model, obs)
                bare_s += time.perf_counter() - began
                save_reward_model(model, config.model_dir / TASK / f"v{version}")
                nes.record(RewardModelRecord(TASK, version, 0, json.dumps({"benchmark": True})))
                began = time.perf_counter()
                annotated = service.annotate(TASK, version)
                service_s += time.perf_counter() - began
                if annotated != len(ids):
                    raise RuntimeError(f"service annotated {annotated} of {len(ids)} episodes")
        finally:
            service.close()
    return {"frames": frames * rounds, "bare_frames_per_s": round(frames * rounds / bare_s, 1),
            "frames_per_s": round(frames * rounds / service_s, 1), "ratio": round(bare_s / service_s, 3)}
