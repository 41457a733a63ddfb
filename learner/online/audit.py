"""How far the critic's Q is from the return it is trained to predict, measured by rolling the policy out.

`OnlineTrainer` records, per agent episode, the critic's Q on the episode's own steps next to the episode's
Monte-Carlo return (`q_episode`, `return_episode`). That gap is not the critic's error: an episode that fails
is cut at the task's time limit (reach: 100 steps), where the critic bootstraps (a time limit is no terminal),
so its target there is the value of going on, not 0; and SAC's soft Q counts the policy's entropy bonus
-alpha log pi at every later step. `value_audit` measures the error itself:

- it runs the trained policy as it trains (SAC: sampled actions with their log-probabilities; DDPG: the
  deterministic actor its target critic evaluates) from the task's own start states, on a separate env
  with the time limit raised to `horizon` (1000 steps by default), so an episode ends at success or runs
  on long enough that gamma^k of what is cut off is below 1% for the steps compared;
- per step it compares Q(s_t, a_t) (SAC: the smaller twin, as the targets take it) with
    G_t        = sum_k gamma^k r_{t+k}                                   (the env's rewards),
    G_t^soft   = G_t + sum_{k>=1} gamma^k alpha (-log pi(a_{t+k} | s_{t+k}))   (SAC's soft return),
    G_t^R2     = G_t^soft + the episode's R2 bonus as R2 would relabel it now (b_k on the last L steps of a success);
  the critic's 1-step target is G^R2's recursion, its n-step target (lambda_n) counts no entropy in its
  first n rewards, so its fixed point lies between G^R2 without entropy and G^R2; SAIL's correction is
  left out (it is itself a function of the critic);
- steps of episodes cut at `horizon` (or by the cage's safety stop) are compared only where
  gamma^(T - t) < 0.01, so `horizon` must exceed 459 steps at gamma 0.99.

A critic trained with `time_limit_terminal` learns the return within the task's time limit, not beyond
it; its audit row compares it with the longer rollout all the same (for reach the two agree on
failures, which do not succeed later, and differ by what successes after step 100 add).

It uses its own env and seeds and draws its actions under `torch.random.fork_rng`, so a run audited at its
end is the same run as one that is not.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from learner.online.loop import Rollout, _episode
from learner.online.r2 import episode_bonuses
from learner.online.replay import discounted_return_to_go

AUDIT_SEED_OFFSET = 700_000
"""Audit episode i of a run with seed s starts from env seed s * 1e6 + 700000 + i (unused by training)."""
CUTOFF = 0.01
"""Steps of an episode cut at the horizon count only where gamma^(T - t) is below this."""


def compared_tail(gamma: float) -> int | None:
    """How many last steps of an episode cut at the horizon are not compared: gamma^k >= CUTOFF for k below it
    (459 at gamma 0.99); None for gamma 1 (no step of a cut episode is)."""
    return math.ceil(math.log(CUTOFF) / math.log(gamma)) if gamma < 1.0 else None


def check_horizon(horizon: int, gamma: float) -> None:
    """Refuse a horizon at which no step of an episode it cuts could be compared."""
    tail = compared_tail(gamma)
    if tail is None or horizon <= tail:
        raise ValueError(f"an audit horizon of {horizon} steps compares no step of an episode it cuts at discount {gamma}: "
                         f"it must exceed {tail} (gamma^k < {CUTOFF} after k = {tail} steps)" if tail is not None else
                         f"the value audit needs a discount below 1, got {gamma}")


def _rollout(loop, seed: int, horizon: int) -> tuple[Rollout, np.ndarray]:
    """One episode of the policy on the audit's env, and each step's -log pi(a_t | s_t) (SAC; empty for DDPG)."""
    learner, entropy = loop.learner, []
    loop.audit_env.unwrapped.max_steps = horizon

    def act(_obs, features, _frames):
        x = learner._act_input(features, None)
        if learner.sac:
            action, log_prob = learner.actor.sample(x)
            entropy.append(-float(log_prob[0]))
        else:
            action = learner.actor(x)
        return action[0].numpy().astype(np.float32)

    with torch.no_grad():
        ep = _episode(loop.audit_env, act, loop.task.features, seed)
    return ep, np.asarray(entropy, np.float32)


def returns(rewards: np.ndarray, entropy: np.ndarray | None, alpha: float, gamma: float,
            bonuses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G, G^soft, G^R2) per step of one episode (see the module docstring): rewards, entropy -log pi(a_t | s_t)
    (None: no entropy term, DDPG) and R2 bonuses, all (T,)."""
    g = discounted_return_to_go(rewards, gamma).astype(np.float64)
    soft = g.copy()
    if entropy is not None and len(rewards) > 1:
        # sum_{k>=1} gamma^k alpha H_{t+k} = gamma * (the return-to-go of alpha H from t+1)
        later = discounted_return_to_go(alpha * np.asarray(entropy[1:], np.float64), gamma).astype(np.float64)
        soft[:-1] += gamma * later
    return g, soft, soft + discounted_return_to_go(bonuses, gamma).astype(np.float64)


def value_audit(loop, episodes: int = 10, horizon: int = 1000) -> dict:
    """The critic's Q against the returns above, over `episodes` rollouts of `loop`'s trained policy
    (an `OnlineLoop`; state features only). Means over the compared steps; per episode the first step's."""
    if loop.config.pixels:
        raise ValueError("the value audit runs on state or frozen-encoder features, not end-to-end pixels")
    c, learner = loop.config, loop.learner
    gamma = c.discount
    check_horizon(horizon, gamma)
    if not hasattr(loop, "audit_env"):
        loop.audit_env = loop.task.make_env()
    tail = compared_tail(gamma)
    alpha = float(learner.alpha)
    bonus = float(loop.schedule.bonus) if c.r2 else 0.0
    q_all, g_all, soft_all, r2_all, first = [], [], [], [], []
    successes = steps = 0
    with torch.random.fork_rng():
        torch.manual_seed(c.seed * 1_000_000 + AUDIT_SEED_OFFSET)
        for i in range(episodes):
            ep, entropy = _rollout(loop, c.seed * 1_000_000 + AUDIT_SEED_OFFSET + i, horizon)
            n = len(ep.actions)
            steps += n
            successes += ep.success
            q = learner.q_values(ep.feats[:-1], ep.actions).astype(np.float64)
            bonuses = episode_bonuses(n, ep.success and c.r2_relabel_online, bonus, c.r2_relabel_steps)
            g, soft, relabelled = returns(ep.rewards, entropy if learner.sac else None, alpha, gamma, bonuses)
            keep = np.ones(n, bool)
            if not ep.terminated:
                keep[max(0, n - tail):] = False
            first.append({"q": float(q[0]), "return": float(g[0]), "soft_return": float(soft[0]),
                          "relabelled_return": float(relabelled[0]), "steps": n, "success": ep.success,
                          "terminated": ep.terminated, "compared": bool(keep[0])})
            q_all.append(q[keep])
            g_all.append(g[keep])
            soft_all.append(soft[keep])
            r2_all.append(relabelled[keep])
    q_all, g_all, soft_all, r2_all = (np.concatenate(a) if a else np.zeros(0) for a in (q_all, g_all, soft_all, r2_all))
    mean = lambda a: float(a.mean()) if len(a) else None  # noqa: E731
    return {
        "episodes": episodes, "horizon": horizon, "steps": steps, "compared_steps": int(len(q_all)),
        "success_rate": successes / max(1, episodes), "alpha": alpha, "r2_bonus": bonus,
        "q": mean(q_all), "return": mean(g_all), "soft_return": mean(soft_all), "relabelled_return": mean(r2_all),
        "over_estimation": mean(q_all - r2_all), "over_estimation_env": mean(q_all - g_all),
        "first_steps": first,
    }
