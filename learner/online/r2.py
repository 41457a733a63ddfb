"""R2, reward relabelling (thesis ch. 4; SACR2), as pure functions plus one small schedule.

An episode of T transitions (s_t, a_t, r_t, s_{t+1}), t < T, ends with its final transition t = T - 1,
which carries the sparse reward R when the episode succeeded. R2 gives a bonus b to the last L
non-final transitions, t in [max(0, T - 1 - L), T - 1), of every demonstration and, in hindsight
once it has ended, of every successful episode the agent collects.

    b_max = R gamma^L / sum_{i<L} gamma^i         the largest b with b sum_{i<L} gamma^i <= R gamma^L (eq. 4.2)
    b_k   = b (1 - zeta_k)                        scheduled decay (eq. 4.3)
    zeta_k = successes among the last W episodes / W, W = 100   (Sec. 4.3.3: "the fraction of successful
                                                  episodes in the last 100-episodes window")
    safety decay: once zeta has not reached a new best for `patience` updates, b falls linearly to 0
    over `decay_updates` updates and stays there; from then on the rewards of non-final transitions
    are ignored when sampled (Algorithm 1: "set r = 0 for all non-final transitions in B").

Until W episodes have been seen, the window's missing episodes count as not (yet) successful: the
divisor is W, never the episodes seen so far, and the safety decay's patience starts only once the
window is full. Dividing by the episodes seen made one early chance success zeta = 1.0: b_k = 0 at
once, a best no later rate could beat, and the safety decay certain `patience` updates later (issue 18).

Bonuses are stored apart from the environment's rewards, so "ignore non-final rewards" is
`reward = env_reward + bonus_active * bonus`, and the cage's sparse rewards stay untouched.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np


def max_bonus(success_reward: float, discount: float, relabel_steps: int) -> float:
    """The largest bonus b allowed by b * sum_{i<L} gamma^i <= R * gamma^L (thesis eq. 4.2).

    With gamma = 1 this is the undiscounted bound b L <= R."""
    if relabel_steps < 1:
        raise ValueError(f"relabel_steps must be >= 1, got {relabel_steps}")
    geometric = sum(discount**i for i in range(relabel_steps))
    return success_reward * discount**relabel_steps / geometric


def relabel_mask(num_transitions: int, relabel_steps: int) -> np.ndarray:
    """bool (T,): which transitions of a T-transition episode receive the bonus: the last L before the
    final one (fewer when the episode is shorter than L + 1)."""
    mask = np.zeros(num_transitions, bool)
    if num_transitions >= 2:
        mask[max(0, num_transitions - 1 - relabel_steps) : num_transitions - 1] = True
    return mask


def episode_bonuses(num_transitions: int, succeeded: bool, bonus: float, relabel_steps: int) -> np.ndarray:
    """float32 (T,): the bonus of every transition of an episode, relabelled once it has ended.

    Only successful episodes (and demonstrations, which are successful) get a bonus; a failed episode
    gets zeros, because it never reached R and nothing should be propagated from it."""
    if not succeeded or bonus <= 0.0:
        return np.zeros(num_transitions, np.float32)
    return np.where(relabel_mask(num_transitions, relabel_steps), np.float32(bonus), np.float32(0.0))


def scheduled_bonus(initial_bonus: float, success_rate: float) -> float:
    """b_k = b (1 - zeta_k) (thesis eq. 4.3): the more the agent succeeds, the smaller the bonus."""
    return initial_bonus * (1.0 - min(1.0, max(0.0, success_rate)))


def safety_factor(updates_since_decay_start: int | None, decay_updates: int) -> float:
    """Linear safety decay: 1 before it starts (None), then 1 - k / decay_updates, floored at 0."""
    if updates_since_decay_start is None:
        return 1.0
    return max(0.0, 1.0 - updates_since_decay_start / decay_updates)


def sampled_rewards(env_reward: np.ndarray, bonus: np.ndarray, bonus_active: bool) -> np.ndarray:
    """The reward an update sees: the environment's plus the stored bonus while the bonus is active;
    once it has decayed to 0 the bonuses (the non-final rewards) are ignored."""
    return env_reward + bonus if bonus_active else env_reward.copy()


def rolling_success(successes: collections.abc.Sequence[bool], window: int) -> float:
    """zeta: successes among the last `window` episodes, divided by `window` (eq. 4.3's zeta_k over the
    thesis's 100-episode window, Sec. 4.3.3). Before `window` episodes the missing ones count as not yet
    successful: one success of one episode seen is 1 / window, not 1 (0 before any episode)."""
    recent = list(successes)[-window:]
    return sum(map(bool, recent)) / window


@dataclass
class R2Schedule:
    """The bonus b_k over training: scheduled decay times the safety decay.

        schedule = R2Schedule(initial_bonus=max_bonus(100, 0.99, 10))
        b = schedule.update(update_index, success_rate, window_full)   # once per update, before sampling
        schedule.active                                   # False once b has reached 0

    `window_full` says whether zeta's window holds `success_window` episodes yet. Bests are taken only
    from full windows, so the patience clock starts at the first update that sees a full window with a
    non-zero success rate: while the window fills zeta can only rise, and it is not yet the thesis's
    rate over 100 episodes (Sec. 4.3.3); before the agent has ever succeeded there is no "success stops
    improving", and erasing the bonus then would remove the only signal the demonstrations give (our
    reading of "doesn't improve over 5000 iterations", Sec. 4.4.1). The scheduled decay (eq. 4.3) uses
    zeta from the first episode on."""

    initial_bonus: float
    patience_updates: int = 5000
    decay_updates: int = 1000
    scheduled: bool = True
    best_success: float = 0.0
    best_at: int | None = None
    decay_start: int | None = None
    bonus: float = field(init=False)

    def __post_init__(self) -> None:
        self.bonus = self.initial_bonus

    def update(self, update_index: int, success_rate: float, window_full: bool = True) -> float:
        if window_full and success_rate > self.best_success:
            self.best_success, self.best_at = success_rate, update_index
        if self.decay_start is None and self.best_at is not None and update_index - self.best_at >= self.patience_updates:
            self.decay_start = update_index
        since = None if self.decay_start is None else update_index - self.decay_start
        base = scheduled_bonus(self.initial_bonus, success_rate) if self.scheduled else self.initial_bonus
        self.bonus = base * safety_factor(since, self.decay_updates)
        return self.bonus

    @property
    def active(self) -> bool:
        """Whether stored bonuses still count (Algorithm 1: b > 0)."""
        return self.bonus > 0.0
