"""`flywheel bench encoder`: the vision encoder's forward passes per second on this CPU, at the actor's
batch size 1 (one frame per control step: every camera's image resized and encoded to the agent's image
state) and at a learner's batch; then the actor's env steps per second with the encoder in the loop
against the same loop without it, in the same run. Untrained weights: the cost does not depend on their
values.

The actor loops (issue 17, item 6) are an `online:` actor's step on the cage's reach: the env steps with
the encoder's cameras rendered, then either the SAC-PVE actor (`OnlineActorNet` with `PixelFeatures`: the
encoder on every camera's frame, the robot's proprio, the policy MLP) or the state actor (the same MLP on
the 21 privileged state features, the frames rendered and not read) picks the action. The two alternate in
short rounds, so a change in the machine's load falls on both; a third loop without cameras says what the
rendering costs.

    flywheel bench encoder                       # 64 x 64, front_left + wrist, 1 torch thread
    flywheel bench encoder --image-size 96 --threads 2
    flywheel bench encoder --actor-seconds 0     # the forward passes only
"""

from __future__ import annotations

import argparse
import json
import time


def add_parser(bench_subparsers) -> None:
    from learner.pve.config import EncoderConfig

    d = EncoderConfig()
    p = bench_subparsers.add_parser("encoder", help="pre-trained vision encoder: frames/s of its forward pass at batch 1 "
                                                    "(an actor's step) and at a learner's batch")
    p.add_argument("--image-size", type=int, default=d.image_size)
    p.add_argument("--channels", default=",".join(map(str, d.channels)))
    p.add_argument("--feature-dim", type=int, default=d.feature_dim)
    p.add_argument("--cameras", default=",".join(d.cameras))
    p.add_argument("--batch", type=int, default=64, help="the learner-side batch measured too (default 64)")
    p.add_argument("--seconds", type=float, default=3.0, help="time per measurement (default 3)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as an actor runs)")
    p.add_argument("--actor-seconds", type=float, default=10.0,
                   help="time per actor loop (with the encoder, without, without cameras; default 10; 0 skips them)")
    p.add_argument("--hidden", default="256,256", help="the actor MLP's hidden widths (default 256,256, the online learner's)")
    p.set_defaults(func=bench_encoder)


def _rate(fn, seconds: float) -> tuple[float, int]:
    """(calls per second, calls) of `fn` over about `seconds`, after a warm-up call."""
    fn()
    calls, began = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - began) < seconds or calls < 3:
        fn()
        calls += 1
    return calls / elapsed, calls


def bench_encoder(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from actors.cage import CAMERA_SHAPES
    from learner.pve.config import EncoderConfig
    from learner.pve.networks import PveModel

    torch.set_num_threads(args.threads)
    config = EncoderConfig(cameras=tuple(args.cameras.split(",")), image_size=args.image_size,
                           channels=tuple(int(c) for c in args.channels.split(",")), feature_dim=args.feature_dim)
    model = PveModel(config).eval()
    rng = np.random.default_rng(0)
    frames = {c: torch.as_tensor(rng.integers(0, 256, (args.batch, *CAMERA_SHAPES[c]), dtype=np.uint8)) for c in config.cameras}
    one = {c: v[:1] for c, v in frames.items()}
    with torch.inference_mode():
        per_frame_1, calls_1 = _rate(lambda: model.image_state(one), args.seconds)
        per_batch, calls_b = _rate(lambda: model.image_state(frames), args.seconds)
    params = sum(p.numel() for p in model.encoder.parameters())
    result = {"bench": "encoder", "image_size": config.image_size, "channels": list(config.channels),
              "feature_dim": config.feature_dim, "cameras": list(config.cameras), "threads": args.threads,
              "encoder_parameters": params, "batch1_frames_per_s": round(per_frame_1, 1),
              "batch1_ms_per_frame": round(1000 / per_frame_1, 2), "batch": args.batch,
              "batch_frames_per_s": round(per_batch * args.batch, 1), "calls": [calls_1, calls_b]}
    print(f"encoder {config.image_size}x{config.image_size} {','.join(config.cameras)} ({params} parameters), "
          f"{args.threads} thread(s): batch 1 {per_frame_1:.1f} frames/s ({1000 / per_frame_1:.2f} ms each, every camera); "
          f"batch {args.batch} {per_batch * args.batch:.1f} frames/s")
    if args.actor_seconds > 0:
        actor = actor_loop_rates(model, tuple(int(h) for h in args.hidden.split(",")), args.actor_seconds)
        result["actor"] = actor
        print(f"actor on reach, {','.join(config.cameras)} rendered: {actor['encoder_steps_per_s']:.1f} env steps/s with "
              f"the encoder (render + encode + policy) against {actor['state_steps_per_s']:.1f} without it (render + a "
              f"state policy): ratio {actor['ratio']:.2f}; {actor['no_render_steps_per_s']:.1f} steps/s without cameras")
    print(json.dumps(result))
    return 0


ROUNDS = 4
"""Rounds the actor loops alternate in (each gets actor_seconds / ROUNDS per round)."""


def actor_loop_rates(model, hidden: tuple[int, ...], seconds: float, task: str = "reach") -> dict:
    """Env steps per second of an actor's loop on `task`: with `model`'s encoder and the SAC-PVE policy, with the
    state policy (the same cameras rendered), and with the state policy and no cameras; the first two alternate
    in `ROUNDS` rounds of seconds / ROUNDS each, the third runs once for `seconds`."""
    import numpy as np

    from actors.cage import CageEnv
    from actors.runner import observation_streams
    from learner.online.cage import robot_features, state_features
    from learner.online.networks import OnlineActorConfig, OnlineActorNet, PixelFeatures

    cameras = model.config.cameras
    pixels = PixelFeatures(model.config, cameras, robot_features, "0" * 64)  # the sha256 names a file; here none
    encoded = OnlineActorNet(OnlineActorConfig("sac", 7, hidden, pixels)).eval()
    encoded.encoder.load_state_dict(model.encoder.state_dict())
    state = OnlineActorNet(OnlineActorConfig("sac", 7, hidden, state_features)).eval()
    rng = np.random.default_rng(0)

    def loop(env, net):
        obs = {"episode": 0, "obs": env.reset(seed=0)[0]}

        def step() -> None:
            features = net.features(observation_streams(obs["obs"]))  # the encoder runs here, if the net has one
            obs["obs"], _, terminated, truncated, _ = env.step(net.act(features, explore=True, rng=rng))
            if terminated or truncated:
                obs["episode"] += 1
                obs["obs"] = env.reset(seed=obs["episode"])[0]
        return step

    rendered, blind = CageEnv(task, cameras=cameras), CageEnv(task, cameras=())
    try:
        with_encoder, without = loop(rendered, encoded), loop(rendered, state)
        counts, elapsed = {"encoder": 0, "state": 0}, {"encoder": 0.0, "state": 0.0}
        for _ in range(ROUNDS):
            for name, fn in (("encoder", with_encoder), ("state", without)):
                rate, calls = _rate(fn, seconds / ROUNDS)
                counts[name] += calls
                elapsed[name] += calls / rate
        no_render, no_render_calls = _rate(loop(blind, state), seconds)
    finally:
        rendered.close()
        blind.close()
    encoder_rate, state_rate = counts["encoder"] / elapsed["encoder"], counts["state"] / elapsed["state"]
    return {"task": task, "cameras": list(cameras), "hidden": list(hidden), "seconds": seconds, "rounds": ROUNDS,
            "encoder_steps_per_s": round(encoder_rate, 1), "state_steps_per_s": round(state_rate, 1),
            "ratio": round(encoder_rate / state_rate, 3), "encoder_ms_per_step": round(1000 / encoder_rate, 2),
            "state_ms_per_step": round(1000 / state_rate, 2), "no_render_steps_per_s": round(no_render, 1),
            "steps": [counts["encoder"], counts["state"], no_render_calls]}
