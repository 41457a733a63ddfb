"""Offline D4PG on another env's random episodes, in one process: how many updates the plug-in loop needs
(docs/PLUGINS.md, tests/test_plugin_d4pg_loop.py).

InvertedPendulum-v5 episodes of uniformly random actions in [-3, 3]; the reward of every step is the loop
test's scripted sketch, clip(1 - |pole angle| / 0.2, 0, 1), the reward model's target, so this measures
the learner alone. The networks are built as `flywheel learner --task InvertedPendulum-v5` builds them
(`learner.d4pg.main.agent_for_spec` on the first episode's spec; its feed-forward default, batches of 32
sequences of 10 steps); the batches are windows drawn as the storage sampler draws them (every window
start of an episode equally likely, padded past its end), without storage. Every `--eval-every` updates
the policy runs 10 noise-free episodes through the `agent:` actor's code; one JSON line each.

    python -m learner.experiments.plugin_offline --episodes 100 --updates 600 --eval-every 100
    python -m learner.experiments.plugin_offline --episodes 200 --updates 2000 --eval-every 250 --set layer_norm_torso=true --set policy_head_init_scale=0.001
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from actors import plugins
from actors.policies.agent import AgentPolicy, EnvSpec
from actors.runner import run_episode
from learner.d4pg.config import AgentConfig, unit_actions
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.main import agent_for_spec
from learner.d4pg.weights import policy_to_safetensors
from wire.messages import PolicyWeights

ENV = "InvertedPendulum-v5"


class Uniform:
    """Uniformly random actions within the env's bounds, seeded per episode."""

    name = "uniform"

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = low, high

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, observation) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(np.float32)


def collect(env, episodes: int):
    """(start, [(state (T, 4), action (T, 1), sketch (T,), discount (T,))]) of `episodes` random episodes."""
    policy = Uniform(env.action_space.low, env.action_space.high)
    start, out = None, []
    for seed in range(episodes):
        messages = list(run_episode(env, policy, actor_id="offline", seed=seed))
        start = start or messages[0]
        batches = messages[1:-1]
        state = np.concatenate([b.observations["state"] for b in batches])
        out.append((state, np.concatenate([b.action for b in batches]),
                    np.clip(1.0 - np.abs(state[:, 1]) / 0.2, 0.0, 1.0).astype(np.float32),
                    np.concatenate([b.discount for b in batches])))
    return start, out


def windows(episodes, rng: np.random.Generator, config: AgentConfig) -> dict:
    """One learner batch of (B, L) windows, transition-aligned as `learner.d4pg.data.to_learner_batch` gives."""
    b, length = config.batch_size, config.sequence_length
    starts = np.array([len(e[0]) - 1 for e in episodes], np.float64)
    obs = np.zeros((b, length, config.state_dim), np.float32)
    action = np.zeros((b, length, config.action_dim), np.float32)
    reward, discount, mask = np.zeros((b, length), np.float32), np.ones((b, length), np.float32), np.zeros((b, length), np.float32)
    for i, e in enumerate(rng.choice(len(episodes), b, p=starts / starts.sum())):
        state, act, sketch, disc = episodes[e]
        s0 = int(rng.integers(0, len(state) - 1))
        n = min(length, len(state) - s0)
        obs[i, :n] = state[s0:s0 + n]
        action[i, :n] = unit_actions(act[s0:s0 + n], config.action_low, config.action_high)
        reward[i, :n - 1], discount[i, :n - 1] = sketch[s0 + 1:s0 + n], disc[s0 + 1:s0 + n]
        mask[i, :n - 1] = 1.0
    return {"observation": {"state": obs}, "action": action, "reward": reward, "discount": discount, "mask": mask}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="random episodes learned from (default 100)")
    p.add_argument("--updates", type=int, default=600)
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an AgentConfig field (JSON value), e.g. --set actor_lr=0.001")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = plugins.make_env(ENV)
    start, episodes = collect(env, args.episodes)
    cli = AgentConfig(recurrent=False, batch_size=32, sequence_length=10)  # `flywheel learner`'s defaults here
    config, _ = agent_for_spec(cli, start)
    config = dataclasses.replace(config, **{k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)})
    random_return = float(np.mean([len(e[0]) - 1 for e in episodes]))  # reward 1 per step the pole stayed up
    print(json.dumps({"episodes": args.episodes, "steps": sum(len(e[0]) for e in episodes),
                      "random_mean_return": round(random_return, 2), "config": dict(s.split("=", 1) for s in args.set)}))
    learner, rng, began = D4PGLearner(config, seed=args.seed), np.random.default_rng(args.seed), time.monotonic()
    spec = EnvSpec.of(env)
    for update in range(1, args.updates + 1):
        metrics = learner.step(windows(episodes, rng, config))
        if update % args.eval_every == 0:
            agent = AgentPolicy.from_weights(PolicyWeights.from_bytes("offline", update, update, policy_to_safetensors(learner)))
            agent.env_spec = spec
            returns = [list(run_episode(env, agent, actor_id="eval", seed=10_000 + s))[-1].total_reward for s in range(10)]
            print(json.dumps({"updates": update, "eval_mean_return": round(float(np.mean(returns)), 1),
                              "q_mean": round(float(metrics["q_mean"]), 3), "wall_s": round(time.monotonic() - began, 1)}),
                  flush=True)
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
