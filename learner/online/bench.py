"""`flywheel bench online`: the online learner's updates/s against its networks' bare passes.

One process, one torch thread (as `flywheel online run` and `flywheel online serve` run), a buffer
filled with synthetic episodes of reach's shapes (21 state features, 7 actions, 50-step episodes, 10%
demonstrations, a third of the agent's successful) at the config's capacity. Three modes, each on its
own copy of the same networks and optimisers:

  - bare: on one batch preloaded as torch tensors, exactly the network passes an update of the method
    makes (`bare_passes`: every forward, with or without gradient, at the same batch sizes, the critics
    frozen in the actor's step as there; one backward per optimiser; every optimiser's step), with
    made-up scalar losses: no targets or losses, no
    clipping, L2, Polyak averaging, metrics, sampling or priorities. The networks' compute limit.
  - step: `OnlineLearner.update` on one preloaded `Sample` (the update without the replay buffer).
  - learner: `OnlineTrainer.update()`, as the in-process loop and the service call it: R2's schedule,
    a prioritised batch with its n-step windows drawn from the buffer, the update, the new priorities.

The modes take turns in chunks of `--chunk` updates (the order rotating), so that the other jobs of a
shared machine load all three alike; each figure is the median over its chunks (a spike of load hits
a few chunks, not the medians). ratio = learner updates/s / bare updates/s (1.0: nothing but the
networks' passes), by wall clock; cpu_ratio the same by this thread's CPU time (what the other jobs'
load moves least); ms_per_update splits the learner's time into the bare passes, the update's own
work and the replay's.

    flywheel bench online                                  # SAC-STIR2, the config's networks, 30-50 s
    flywheel bench online --method ddpg-stir2 --updates 600
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time

import numpy as np

from learner.online.config import METHODS

OBS_DIM, ACTION_DIM, EPISODE_STEPS = 21, 7, 50
"""reach's state features and actions (learner.online.cage.state_features); a typical reach episode length."""


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("online", help="online learner (SAC / DDPG, R2 / STIR2) updates/s vs its "
                                                   "networks' bare passes on a preloaded batch")
    p.add_argument("--method", choices=METHODS, default="sac-stir2")
    p.add_argument("--updates", type=int, default=300, help="updates per mode (default 300)")
    p.add_argument("--chunk", type=int, default=10, help="updates per turn of a mode (default 10)")
    p.add_argument("--hidden", default="", help="hidden widths, e.g. 128,128 (default: the config's 256,256)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the config's 64")
    p.add_argument("--transitions", type=int, default=20_000, help="transitions in the buffer (default 20000)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the online learners run)")
    p.set_defaults(func=bench_online)


def bare_passes(learner, obs, action, boot_obs) -> None:
    """The network passes of one `OnlineLearner.update` and nothing else: `obs`, `action` (B, .) and the
    bootstrap states `boot_obs` ((2B, D) with the n-step loss, else (B, D)), preloaded and normalised.
    The losses are plain means of the outputs: the same forward, backward and optimiser work, none of
    the update's maths (tests/test_online_bench.py checks the passes against the update's)."""
    import torch

    c = learner.config
    with torch.no_grad():  # bootstrap values, SAIL's correction
        if learner.sac:
            boot_action, _ = learner.actor.sample(boot_obs)
            for q in learner.target_critics:
                q(boot_obs, boot_action)
        else:
            learner.target_critics[0](boot_obs, learner.target_actor(boot_obs))
        if c.sail_weight > 0:
            if learner.sac:
                for q in learner.target_critics:
                    q(obs, action)
                learner.target_value(obs)
            else:
                learner.target_critics[0](obs, action)
                learner.target_critics[0](obs, learner.target_actor(obs))
    critic = sum(q(obs, action).mean() for q in learner.critics)
    learner.critic_opt.zero_grad()
    critic.backward()
    learner.critic_opt.step()
    for p in learner._critic_params:  # as the update: the actor's step computes no critic parameter gradients
        p.requires_grad_(False)
    if learner.sac:
        new_action, log_prob = learner.actor.sample(obs)
        actor = sum(q(obs, new_action).mean() for q in learner.critics) + log_prob.mean()
    else:
        actor = learner.critics[0](obs, learner.actor(obs)).mean()
    if c.bc_weight > 0:
        policy_action = learner.actor.mode(obs)
        if c.bc_q_filter:
            with torch.no_grad():
                for a in (action, policy_action):
                    for q in learner.critics:
                        q(obs, a)
        actor = actor + policy_action.mean()
    learner.actor_opt.zero_grad()
    actor.backward()
    for p in learner._critic_params:
        p.requires_grad_(True)
    learner.actor_opt.step()
    if learner.sac:
        learner.alpha_opt.zero_grad()
        (1.0 * learner.log_alpha).backward()
        learner.alpha_opt.step()
        if learner.value is not None:
            value = learner.value(obs).mean()
            learner.value_opt.zero_grad()
            value.backward()
            learner.value_opt.step()


def bare_batch(learner, sample) -> tuple:
    """(obs, action, boot_obs) of a `Sample` as the update feeds its networks, computed once."""
    import torch

    boot = np.concatenate((sample.next_obs, sample.n_obs)) if learner.config.n_step_weight > 0 else sample.next_obs
    return learner._norm(sample.obs), torch.as_tensor(sample.action), learner._norm(boot)


def filled_trainer(config, transitions: int, seed: int = 0):
    """An `OnlineTrainer` whose buffer holds `transitions` synthetic transitions (10% demonstrations)."""
    from learner.online.trainer import OnlineTrainer

    trainer = OnlineTrainer(config, OBS_DIM, ACTION_DIM)
    rng = np.random.default_rng(seed)
    for episode in range(max(2, transitions // EPISODE_STEPS)):
        demo = episode % 10 == 0
        success = demo or episode % 3 == 0
        rewards = np.zeros(EPISODE_STEPS, np.float32)
        rewards[-1] = config.success_reward if success else 0.0
        feats = rng.normal(size=(EPISODE_STEPS + 1, OBS_DIM)).astype(np.float32)
        actions = rng.uniform(-1.0, 1.0, (EPISODE_STEPS, ACTION_DIM)).astype(np.float32)
        add = trainer.add_demo_episode if demo else trainer.add_agent_episode
        add(feats, actions, rewards, success, success)
        if not demo:
            trainer.record_episode(EPISODE_STEPS, success, 0.0)
    trainer.start_training()
    return trainer


def measure(method: str = "sac-stir2", updates: int = 300, chunk: int = 10, hidden: tuple[int, ...] | None = None,
            batch_size: int | None = None, transitions: int = 20_000, threads: int = 1) -> dict:
    import torch

    from learner.online.config import method_config
    from learner.online.replay import concat_samples

    torch.set_num_threads(threads)
    overrides = {k: v for k, v in (("hidden_dims", hidden), ("batch_size", batch_size)) if v}
    config = method_config(method, **overrides)
    trainer = filled_trainer(config, transitions)
    sample = concat_samples([s for _, s in trainer.sample_batch()])
    bare_learner, step_learner = copy.deepcopy(trainer.learner), copy.deepcopy(trainer.learner)
    batch = bare_batch(bare_learner, sample)
    modes = {"bare": lambda: bare_passes(bare_learner, *batch), "step": lambda: step_learner.update(sample),
             "learner": trainer.update}
    for run in modes.values():  # warm-up: the optimisers' state, the allocator
        for _ in range(5):
            run()
    chunk = max(1, min(chunk, updates))
    wall: dict[str, list[float]] = {name: [] for name in modes}
    cpu: dict[str, list[float]] = {name: [] for name in modes}
    names = list(modes)
    for turn in range(max(1, updates // chunk)):
        for name in names[turn % 3:] + names[:turn % 3]:
            run = modes[name]
            began, began_cpu = time.perf_counter(), time.thread_time()
            for _ in range(chunk):
                run()
            wall[name].append((time.perf_counter() - began) / chunk)
            cpu[name].append((time.thread_time() - began_cpu) / chunk)
    s = {name: float(np.median(v)) for name, v in wall.items()}
    c = {name: float(np.median(v)) for name, v in cpu.items()}
    return {"name": "online", "method": method, "hidden_dims": list(config.hidden_dims), "batch_size": config.batch_size,
            "threads": threads, "transitions": len(trainer.agent_buffer), "updates": chunk * len(wall["bare"]),
            "chunk": chunk, "bare_updates_per_s": round(1 / s["bare"], 2), "step_updates_per_s": round(1 / s["step"], 2),
            "updates_per_s": round(1 / s["learner"], 2), "ratio": round(s["bare"] / s["learner"], 3),
            "step_ratio": round(s["bare"] / s["step"], 3), "cpu_ratio": round(c["bare"] / c["learner"], 3),
            "ms_per_update": {"bare": round(1000 * s["bare"], 2), "update_work": round(1000 * (s["step"] - s["bare"]), 2),
                              "replay": round(1000 * (s["learner"] - s["step"]), 2)},
            "cpu_ms_per_update": {name: round(1000 * v, 2) for name, v in c.items()},
            "load_average": [round(x, 2) for x in os.getloadavg()]}


def bench_online(args: argparse.Namespace) -> int:
    hidden = tuple(int(h) for h in args.hidden.split(",")) if args.hidden else None
    result = measure(args.method, args.updates, args.chunk, hidden, args.batch_size, args.transitions, args.threads)
    print(f"online learner ({result['method']}, hidden {result['hidden_dims']}, batch {result['batch_size']}, "
          f"{result['threads']} thread(s)): bare passes {result['bare_updates_per_s']} updates/s, update on a "
          f"preloaded batch {result['step_updates_per_s']}, OnlineTrainer.update {result['updates_per_s']} updates/s, "
          f"ratio {result['ratio']} (CPU time {result['cpu_ratio']})")
    print(json.dumps(result))
    return 0
