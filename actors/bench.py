"""`flywheel bench sim`: actor env steps/s against a bare MuJoCo step+render loop of the same scene.

The bare loop is the least any actor must do per control step: 50 physics substeps (driving the
mocap target in the same chunks the env uses) and, with rendering, one offscreen render per camera
through `mujoco.Renderer`. The env loop is `CageEnv.step` with a random_watcher policy choosing the
actions (proprioception, privileged state, success and progress included). Both run on the same
compiled model, interleaved in rounds so that machine noise hits both alike; the figure is the ratio
of total steps/s.
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np

from actors.cage import CAMERA_SHAPES, CageEnv
from actors.policies import make_policy

ALL_CAMERAS = tuple(CAMERA_SHAPES)


def _bare_loop(model: mujoco.MjModel, data: mujoco.MjData, cameras: tuple[str, ...], steps: int, substeps: int, chunks: int) -> float:
    """Seconds for `steps` bare control steps."""
    renderers = {}
    for cam in cameras:
        h, w, _ = CAMERA_SHAPES[cam]
        renderers[cam] = mujoco.Renderer(model, h, w)
    rng = np.random.default_rng(0)
    mocap_start = data.mocap_pos.copy()
    try:
        began = time.perf_counter()
        for _ in range(steps):
            target = mocap_start + rng.uniform(-0.01, 0.01, mocap_start.shape)
            for _ in range(chunks):
                data.mocap_pos[:] = target
                mujoco.mj_step(model, data, nstep=substeps // chunks)
            for cam, renderer in renderers.items():
                renderer.update_scene(data, camera=cam)
                renderer.render()
        return time.perf_counter() - began
    finally:
        for renderer in renderers.values():
            renderer.close()


def _env_loop(env: CageEnv, steps: int, seed: int) -> float:
    policy = make_policy("random_watcher", env.task_name, seed)
    policy.reset(seed)
    obs, _ = env.reset(seed=seed)
    began = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(policy.act(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=seed)  # rare at these lengths; counted, as actors pay it too
    return time.perf_counter() - began


def measure(task: str, cameras: tuple[str, ...], steps: int, rounds: int, seed: int = 0) -> dict:
    """Interleave env and bare rounds; return steps/s of each and their ratio."""
    from actors.cage import env as cage_env

    env = CageEnv(task=task, cameras=cameras)
    env.reset(seed=seed)
    bare_data = mujoco.MjData(env.model)
    mujoco.mj_copyData(bare_data, env.model, env.data)
    substeps, chunks = cage_env.SUBSTEPS, cage_env._MOCAP_CHUNKS
    env_s = bare_s = 0.0
    try:
        _env_loop(env, 5, seed)  # warm-up: GL context, caches
        _bare_loop(env.model, bare_data, cameras, 5, substeps, chunks)
        for r in range(rounds):
            env_s += _env_loop(env, steps, seed + r)
            bare_s += _bare_loop(env.model, bare_data, cameras, steps, substeps, chunks)
    finally:
        env.close()
    total = steps * rounds
    return {
        "task": task,
        "cameras": list(cameras),
        "steps": total,
        "steps_per_s": round(total / env_s, 1),
        "bare_steps_per_s": round(total / bare_s, 1),
        "ratio": round(bare_s / env_s, 3),
    }


def add_parser(bench_subparsers) -> None:
    sim = bench_subparsers.add_parser("sim", help="actor env steps/s vs a bare MuJoCo step+render loop of the same scene")
    sim.add_argument("--task", default="lift_green")
    sim.add_argument("--steps", type=int, default=100, help="control steps per round and loop (default 100)")
    sim.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    sim.add_argument("--no-cloth", action="store_true", help="skip the cloth-scene measurement")
    sim.set_defaults(func=bench_sim)


def bench_sim(args: argparse.Namespace) -> int:
    rendered = measure(args.task, ALL_CAMERAS, args.steps, args.rounds)
    print(f"with rendering ({', '.join(ALL_CAMERAS)}): env {rendered['steps_per_s']} steps/s, "
          f"bare {rendered['bare_steps_per_s']} steps/s, ratio {rendered['ratio']}")
    state_only = measure(args.task, (), args.steps, args.rounds)
    print(f"without rendering: env {state_only['steps_per_s']} steps/s, bare {state_only['bare_steps_per_s']} steps/s, "
          f"ratio {state_only['ratio']}")
    result = {
        "name": "sim",
        "task": args.task,
        "steps_per_s": rendered["steps_per_s"],
        "bare_steps_per_s": rendered["bare_steps_per_s"],
        "ratio": rendered["ratio"],
        "no_render": {k: state_only[k] for k in ("steps_per_s", "bare_steps_per_s", "ratio")},
        "steps": rendered["steps"],
    }
    if not args.no_cloth:
        cloth = measure("lift_cloth", ALL_CAMERAS, max(args.steps // 2, 10), args.rounds)
        cloth_state = measure("lift_cloth", (), max(args.steps // 2, 10), args.rounds)
        print(f"cloth scene: env {cloth['steps_per_s']} steps/s rendered, {cloth_state['steps_per_s']} state only "
              f"(rigid: {rendered['steps_per_s']} / {state_only['steps_per_s']})")
        result["cloth"] = {
            "steps_per_s": cloth["steps_per_s"],
            "ratio": cloth["ratio"],
            "no_render_steps_per_s": cloth_state["steps_per_s"],
            "cost_vs_rigid": round(rendered["steps_per_s"] / cloth["steps_per_s"], 2),
            "cost_vs_rigid_no_render": round(state_only["steps_per_s"] / cloth_state["steps_per_s"], 2),
        }
    print(json.dumps(result))
    return 0
