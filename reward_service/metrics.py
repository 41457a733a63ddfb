"""How good a reward model is on episodes with a known progress measure and success predicate.

- Spearman rank correlation between predicted reward and the task's true progress, per episode, then
  the mean over episodes (episodes whose progress or prediction is constant have no correlation and
  are left out; their number is reported).
- The same Spearman over only the steps without env success (the approach and grasp before a lift,
  all of a failed episode), for episodes with at least `MIN_STEPS` of them.
- The same Spearman over the steps before success (up to and including the first step with env
  success; all of a failed episode): how well the reward orders the way to the goal, without the long
  plateau after it where progress stays at 1 and any ordering is noise.
- Pair accuracy: over the pairs of steps of one episode whose true progress differs by more than
  `min_gap` (0.1), the fraction the reward orders the same way (ties count half), mean over episodes.
  Spearman weighs every pair alike, so long stretches of near-constant progress (a held lift, an idle
  random_watcher) drag it down however well the reward orders what visibly differs; the losses only
  ask for pairs sketched more than mu_s apart to be ordered, which this measures.
- Precision and recall of predicted success — reward > tau_r1, the threshold L_success trains
  successful frames to exceed — against the environment's per-step success, over all steps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from reward_service.losses import PAPER_CONSTANTS
from reward_service.networks import RewardNet, predict_rewards
from wire.episode_file import EpisodeData


MIN_STEPS = 10


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of a (n,) array, ties sharing the mean of the ranks they span."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    ranks = np.empty(len(x), np.float64)
    # boundaries of runs of equal values in sorted order
    starts = np.flatnonzero(np.concatenate(([True], sorted_x[1:] != sorted_x[:-1])))
    ends = np.concatenate((starts[1:], [len(x)]))
    for s, e in zip(starts, ends):
        ranks[order[s:e]] = (s + 1 + e) / 2.0  # mean of ranks s+1 .. e
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho of two (n,) arrays: Pearson correlation of their average ranks; NaN if either is constant."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"need two (n,) arrays of one length, got {a.shape} and {b.shape}")
    ra, rb = average_ranks(a), average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = math.sqrt(float((ra * ra).sum()) * float((rb * rb).sum()))
    return float((ra * rb).sum() / denom) if denom > 0 else float("nan")


def pair_accuracy(reward: np.ndarray, progress: np.ndarray, min_gap: float = 0.1) -> float:
    """Fraction of pairs with progress[q] - progress[t] > min_gap that have reward[q] > reward[t] (ties 1/2).

    NaN if no pair of steps is that far apart.
    """
    r, p = np.asarray(reward, np.float64), np.asarray(progress, np.float64)
    clear = (p[None, :] - p[:, None]) > min_gap  # [t, q]: q clearly ahead of t
    n = int(clear.sum())
    if n == 0:
        return float("nan")
    dr = r[None, :] - r[:, None]
    return float(((dr > 0) + 0.5 * (dr == 0))[clear].sum() / n)


def steps_before_success(success: np.ndarray) -> int:
    """How many leading steps come before success: up to and including the first successful one (all of a
    failed episode)."""
    hits = np.flatnonzero(np.asarray(success).astype(bool))
    return int(hits[0]) + 1 if len(hits) else len(success)


def precision_recall(predicted: np.ndarray, actual: np.ndarray) -> tuple[float, float]:
    """(precision, recall) of boolean predictions; NaN where the denominator is 0."""
    predicted, actual = np.asarray(predicted, bool), np.asarray(actual, bool)
    tp = int((predicted & actual).sum())
    n_pred, n_true = int(predicted.sum()), int(actual.sum())
    return (tp / n_pred if n_pred else float("nan"), tp / n_true if n_true else float("nan"))


@dataclass(frozen=True)
class RewardMetrics:
    spearman_mean: float  # mean per-episode Spearman(predicted reward, true progress)
    spearman_min: float
    spearman_episodes: int  # episodes with a defined correlation
    spearman_unsuccessful_mean: float  # the same over each episode's steps without env success
    spearman_unsuccessful_episodes: int
    spearman_before_success_mean: float  # the same over each episode's steps up to its first success
    spearman_before_success_episodes: int
    pair_accuracy_mean: float  # mean per-episode pair accuracy (progress gap > pair_gap)
    pair_episodes: int  # episodes with at least one such pair
    pair_gap: float
    success_precision: float  # of reward > threshold against env_success, over all steps
    success_recall: float
    success_threshold: float
    episodes: int
    steps: int
    success_steps: int  # steps where env_success holds
    predicted_success_steps: int

    def to_json_dict(self) -> dict:
        """As a dict, NaN written as None (JSON has no NaN)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def metrics_from_predictions(
    rewards: Sequence[np.ndarray],
    progress: Sequence[np.ndarray],  # (also any scores standing in for rewards, e.g. sketches)
    success: Sequence[np.ndarray],
    threshold: float = PAPER_CONSTANTS.tau_r1,
    pair_gap: float = 0.1,
) -> RewardMetrics:
    """Metrics from per-episode arrays (T_i,) of predicted reward, true progress and env success."""
    rhos = [spearman(r, p) for r, p in zip(rewards, progress)]
    rhos = [x for x in rhos if math.isfinite(x)]
    failed = [spearman(r[~s.astype(bool)], p[~s.astype(bool)]) for r, p, s in zip(rewards, progress, success)
              if (~s.astype(bool)).sum() >= MIN_STEPS]
    failed = [x for x in failed if math.isfinite(x)]
    before = [spearman(r[:n], p[:n]) for r, p, s in zip(rewards, progress, success)
              if (n := steps_before_success(s)) >= MIN_STEPS]
    before = [x for x in before if math.isfinite(x)]
    accs = [pair_accuracy(r, p, pair_gap) for r, p in zip(rewards, progress)]
    accs = [x for x in accs if math.isfinite(x)]
    all_r = np.concatenate(rewards) if rewards else np.zeros(0)
    all_s = np.concatenate(success).astype(bool) if success else np.zeros(0, bool)
    predicted = all_r > threshold
    precision, recall = precision_recall(predicted, all_s)
    return RewardMetrics(
        spearman_mean=float(np.mean(rhos)) if rhos else float("nan"),
        spearman_min=float(np.min(rhos)) if rhos else float("nan"),
        spearman_episodes=len(rhos),
        spearman_unsuccessful_mean=float(np.mean(failed)) if failed else float("nan"),
        spearman_unsuccessful_episodes=len(failed),
        spearman_before_success_mean=float(np.mean(before)) if before else float("nan"),
        spearman_before_success_episodes=len(before),
        pair_accuracy_mean=float(np.mean(accs)) if accs else float("nan"),
        pair_episodes=len(accs),
        pair_gap=pair_gap,
        success_precision=precision,
        success_recall=recall,
        success_threshold=threshold,
        episodes=len(rewards),
        steps=len(all_r),
        success_steps=int(all_s.sum()),
        predicted_success_steps=int(predicted.sum()),
    )


def _episode_arrays(episode: EpisodeData | Mapping) -> tuple[Mapping[str, np.ndarray], np.ndarray, np.ndarray]:
    """(observations, progress, env_success) of an EpisodeData or a mapping with those three keys."""
    if isinstance(episode, EpisodeData):
        if episode.steps is None:
            raise ValueError(f"episode {episode.start.episode_id} has no steps")
        return episode.steps.observations, episode.steps.progress, episode.steps.env_success
    return episode["observations"], np.asarray(episode["progress"]), np.asarray(episode["env_success"])


def evaluate(model: RewardNet, episodes: Sequence[EpisodeData | Mapping], threshold: float = PAPER_CONSTANTS.tau_r1) -> RewardMetrics:
    """Metrics of `model` on episodes (EpisodeData, or {"observations", "progress", "env_success"})."""
    rewards, progress, success = [], [], []
    for episode in episodes:
        obs, prog, succ = _episode_arrays(episode)
        rewards.append(predict_rewards(model, obs))
        progress.append(np.asarray(prog, np.float64))
        success.append(np.asarray(succ))
    return metrics_from_predictions(rewards, progress, success, threshold)
