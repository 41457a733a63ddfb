"""`flywheel bench encoder`: the vision encoder's forward passes per second on this CPU, at the actor's
batch size 1 (one frame per control step: every camera's image resized and encoded to the agent's image
state) and at a learner's batch. Untrained weights: the cost does not depend on their values.

    flywheel bench encoder                       # 64 x 64, front_left + wrist, 1 torch thread
    flywheel bench encoder --image-size 96 --threads 2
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
    print(json.dumps(result))
    return 0
