"""Prioritised replay of whole episodes' transitions, with 1-step and n-step samples.

Proportional prioritisation (Schaul et al. 2016): transition i is drawn with probability
P(i) = p_i^alpha / sum_k p_k^alpha and weighted by w_i = (N P(i))^-beta / max_j w_j in the loss.
Priorities follow sacr2 Sec. 6: p_i = delta_i^2 + epsilon (+ epsilon_D for demonstrations, SAC-fD).
New transitions get the largest priority seen so far, so each is replayed at least once soon.

Episodes are added whole, once they have ended, so R2's hindsight bonuses are known. Every stored
transition keeps its environment reward and its R2 bonus apart, whether it is its episode's final
transition, whether it was a true terminal (discount 0 after it), its episode, and the discounted
return-to-go of each reward part (SAIL's G_t). n-step windows are read at sample time and stop at
the episode's end:

    G^n_t = sum_{k<m} gamma^k r_{t+k},  m = min(n, T - t),  bootstrap gamma^m (1 - terminal_{t+m-1}) from s_{t+m}

    buffer = ReplayBuffer(obs_dim=27, action_dim=7, capacity=100_000)
    buffer.add_episode(obs (T+1, D), actions (T, A), env_rewards (T,), terminated, bonuses (T,), is_demo=False)
    pixels = ReplayBuffer(obs_dim=18, action_dim=7, capacity=100_000, frame_shape=(2, 3, 64, 64))   # + uint8 frames
    pixels.add_episode(proprio (T+1, 18), actions, env_rewards, terminated, bonuses, frames=(T+1, 2, 3, 64, 64))
    sample = buffer.sample(64, rng, beta=0.4, n_step=5, discount=0.99, bonus_active=True)
    buffer.update_priorities(sample.indices, td_errors, priority_eps=1e-3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from learner.online.r2 import sampled_rewards


class SumTree:
    """Binary tree of non-negative values over `capacity` leaves: O(log N) update and prefix search."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._size = 1
        while self._size < self.capacity:
            self._size *= 2
        self._tree = np.zeros(2 * self._size, np.float64)  # node k has children 2k, 2k+1; leaves at size + i

    @property
    def total(self) -> float:
        return float(self._tree[1])

    def get(self, indices: np.ndarray) -> np.ndarray:
        return self._tree[self._size + np.asarray(indices)]

    def set(self, indices: np.ndarray, values: np.ndarray) -> None:
        """Leaf i <- value (the last one given where an index repeats), then every ancestor re-summed
        from its two children, one level at a time: a batch's ~20 levels as array operations rather
        than a Python walk per leaf, and internal nodes that are exact sums (no drift from deltas)."""
        nodes = self._size + np.asarray(indices, np.int64).reshape(-1)
        values = np.broadcast_to(np.asarray(values, np.float64).reshape(-1), nodes.shape)
        if nodes.size == 0:
            return
        nodes, last = np.unique(nodes[::-1], return_index=True)  # the last write of a repeated index wins
        self._tree[nodes] = values[::-1][last]
        pairs = self._tree.reshape(-1, 2)  # row k: the children 2k, 2k + 1 of node k
        while nodes[0] > 1:  # every leaf is at the same depth, so each pass is one level
            nodes = nodes >> 1  # siblings give the same parent twice: the same sum, written twice
            children = pairs[nodes]
            self._tree[nodes] = children[:, 0] + children[:, 1]

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """Leaf index i of each prefix sum u in [0, total): the first i with sum_{k<=i} v_k > u."""
        prefix = np.array(prefix, np.float64)  # a copy: reduced in place below
        node = np.ones(len(prefix), np.int64)
        while node[0] < self._size:
            node *= 2
            left = self._tree[node]
            go_right = prefix >= left
            np.subtract(prefix, left, out=prefix, where=go_right)
            node += go_right
        return np.minimum(node - self._size, self.capacity - 1)


@dataclass
class Sample:
    """A batch of B transitions, numpy arrays; `weights` are the normalised IS weights."""

    indices: np.ndarray       # (B,) int, positions in the buffer
    obs: np.ndarray           # (B, D)
    action: np.ndarray        # (B, A)
    reward: np.ndarray        # (B,) r_t as the update sees it (env + active bonus)
    next_obs: np.ndarray      # (B, D) s_{t+1}
    discount: np.ndarray      # (B,) gamma (1 - terminal_t)
    n_reward: np.ndarray      # (B,) G^n_t
    n_obs: np.ndarray         # (B, D) s_{t+m}
    n_discount: np.ndarray    # (B,) gamma^m (1 - terminal_{t+m-1})
    return_to_go: np.ndarray  # (B,) G_t = sum_{t'>=t} gamma^{t'-t} r_{t'} with the same reward parts
    is_demo: np.ndarray       # (B,) bool
    weights: np.ndarray       # (B,) IS weights in (0, 1], all 1 without prioritisation
    frames: np.ndarray | None = None       # (B, K, 3, S, S) uint8 of s, a buffer with frames only
    next_frames: np.ndarray | None = None  # (B, K, 3, S, S) uint8 of s_{t+1}
    n_frames: np.ndarray | None = None     # (B, K, 3, S, S) uint8 of s_{t+m}


def concat_samples(parts: list[Sample]) -> Sample:
    """One batch from the samples of several buffers; IS weights renormalised by the batch's max."""
    if len(parts) == 1 and float(parts[0].weights.max(initial=0.0)) == 1.0:
        return parts[0]  # one buffer's batch, its weights already divided by their max: nothing to do
    fields = {k: None if getattr(parts[0], k) is None else np.concatenate([getattr(p, k) for p in parts])
              for k in Sample.__dataclass_fields__}
    fields["weights"] = fields["weights"] / max(1e-12, float(fields["weights"].max()))
    return Sample(**fields)


def discounted_return_to_go(rewards: np.ndarray, discount: float) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1}, G_T = 0, for one episode's (T,) rewards."""
    out = np.zeros(len(rewards), np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + discount * running
        out[t] = running
    return out.astype(np.float32)


def importance_weights(probabilities: np.ndarray, size: int, beta: float) -> np.ndarray:
    """w_i = (N P(i))^-beta / max_j w_j (Schaul et al. 2016), over the drawn transitions."""
    weights = (size * np.maximum(np.asarray(probabilities, np.float64), 1e-12)) ** (-beta)
    return weights / weights.max()


class ReplayBuffer:
    """A ring of transitions with a sum tree over their priorities (see the module docstring). With
    `frame_shape` each transition also holds the uint8 frames of s and of s' (the end-to-end pixel agent's):
    twice per step, as the vectors are, which keeps the ring's indexing; storing each frame once would halve them."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int, *, prioritized: bool = True,
                 priority_exponent: float = 0.6, discount: float = 0.99,
                 frame_shape: tuple[int, ...] | None = None) -> None:
        self.capacity = int(capacity)
        self.prioritized = prioritized
        self.alpha = priority_exponent
        self.discount = discount
        c = self.capacity
        self.obs = np.zeros((c, obs_dim), np.float32)
        self.next_obs = np.zeros((c, obs_dim), np.float32)
        self.action = np.zeros((c, action_dim), np.float32)
        self.env_reward = np.zeros(c, np.float32)
        self.bonus = np.zeros(c, np.float32)
        self.return_env = np.zeros(c, np.float32)
        self.return_bonus = np.zeros(c, np.float32)
        self.terminal = np.zeros(c, bool)
        self.final = np.zeros(c, bool)
        self.is_demo = np.zeros(c, bool)
        self.episode = np.full(c, -1, np.int64)
        self.frame_shape = None if frame_shape is None else tuple(int(n) for n in frame_shape)
        # np.zeros: pages are given by the OS as the ring first writes them, so an unfilled buffer costs little
        self.frames = None if frame_shape is None else np.zeros((c, *self.frame_shape), np.uint8)
        self.next_frames = None if frame_shape is None else np.zeros((c, *self.frame_shape), np.uint8)
        self.tree = SumTree(c)
        self.size = 0
        self._next = 0
        self._episodes = 0
        self._max_priority = 1.0
        self.demo_transitions = 0

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes of every array the buffer holds (allocated whole at construction: full or not)."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray)) + self.tree._tree.nbytes

    def add_episode(self, obs: np.ndarray, actions: np.ndarray, env_rewards: np.ndarray, terminated: bool,
                    bonuses: np.ndarray | None = None, *, is_demo: bool = False,
                    frames: np.ndarray | None = None) -> np.ndarray:
        """Store an ended episode: obs (T+1, D) including the last observation, actions (T, A),
        env_rewards (T,), whether it ended in a true terminal, R2 bonuses (T,); with `frame_shape` also
        frames uint8 (T+1, *frame_shape). Returns the positions."""
        steps = len(actions)
        if (frames is None) != (self.frames is None):
            raise ValueError("frames go with a buffer built with frame_shape, and only there")
        if steps == 0:
            return np.zeros(0, np.int64)
        if obs.shape[0] != steps + 1 or len(env_rewards) != steps:
            raise ValueError(f"need T+1 observations and T rewards for T={steps} actions, got {obs.shape[0]}, {len(env_rewards)}")
        if frames is not None and (frames.dtype != np.uint8 or frames.shape != (steps + 1, *self.frame_shape)):
            raise ValueError(f"frames must be uint8 {(steps + 1, *self.frame_shape)}, got {frames.dtype} {frames.shape}")
        bonuses = np.zeros(steps, np.float32) if bonuses is None else np.asarray(bonuses, np.float32)
        idx = (self._next + np.arange(steps)) % self.capacity
        self.demo_transitions -= int(self.is_demo[idx][self.episode[idx] >= 0].sum())
        self.obs[idx] = obs[:-1]
        self.next_obs[idx] = obs[1:]
        if frames is not None:
            self.frames[idx] = frames[:-1]
            self.next_frames[idx] = frames[1:]
        self.action[idx] = actions
        self.env_reward[idx] = env_rewards
        self.bonus[idx] = bonuses
        self.return_env[idx] = discounted_return_to_go(np.asarray(env_rewards, np.float32), self.discount)
        self.return_bonus[idx] = discounted_return_to_go(bonuses, self.discount)
        self.terminal[idx] = False
        self.terminal[idx[-1]] = bool(terminated)
        self.final[idx] = False
        self.final[idx[-1]] = True
        self.is_demo[idx] = is_demo
        self.episode[idx] = self._episodes
        self.tree.set(idx, np.full(steps, self._max_priority**self.alpha if self.prioritized else 1.0))
        self._episodes += 1
        self._next = int((self._next + steps) % self.capacity)
        self.size = min(self.capacity, self.size + steps)
        self.demo_transitions += steps if is_demo else 0
        return idx

    def _rewards(self, idx: np.ndarray, bonus_active: bool) -> np.ndarray:
        return sampled_rewards(self.env_reward[idx], self.bonus[idx], bonus_active)

    def sample(self, batch_size: int, rng: np.random.Generator, *, beta: float, n_step: int,
               bonus_active: bool) -> Sample:
        """B transitions drawn by priority (stratified over B equal slices of the total), or uniformly."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer")
        if self.prioritized:
            total = self.tree.total
            bounds = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
            # float round-off can walk past the last filled leaf; those leaves hold priority 0
            idx = np.minimum(self.tree.find(bounds), self.size - 1)
            weights = importance_weights(self.tree.get(idx) / total, self.size, beta)
        else:
            idx = rng.integers(0, self.size, batch_size)
            weights = np.ones(batch_size)
        return self.gather(idx, weights, n_step=n_step, bonus_active=bonus_active)

    def gather(self, idx: np.ndarray, weights: np.ndarray, *, n_step: int, bonus_active: bool) -> Sample:
        """The transitions at positions `idx` with their 1-step and n-step targets' ingredients."""
        idx = np.asarray(idx, np.int64)
        gamma = self.discount
        # The B windows as one (B, n) array: step k of a window is alive while no earlier step of it was its
        # episode's final transition and it still holds the same episode; G^n sums gamma^k r over the alive
        # steps, in float64, k by k (numpy's row sum of n < 8 terms adds them in order).
        j = (idx[:, None] + np.arange(n_step)) % self.capacity
        cut = self.final[j[:, :-1]] | (self.episode[j[:, 1:]] != self.episode[idx][:, None])
        alive = np.ones(j.shape, bool)
        alive[:, 1:] = np.logical_and.accumulate(~cut, axis=1)
        powers = np.array([gamma**k for k in range(n_step)], np.float32)  # as float32 x a float32 reward
        terms = np.where(alive, powers * self._rewards(j, bonus_active), np.float32(0.0))
        n_reward = terms.astype(np.float64).sum(axis=1)
        count = alive.sum(axis=1)
        last = j[np.arange(len(idx)), count - 1]
        return_to_go = self.return_env[idx] + (self.return_bonus[idx] if bonus_active else 0.0)
        return Sample(
            indices=idx,
            obs=self.obs[idx],
            action=self.action[idx],
            reward=self._rewards(idx, bonus_active),
            next_obs=self.next_obs[idx],
            discount=(gamma * ~self.terminal[idx]).astype(np.float32),
            n_reward=n_reward.astype(np.float32),
            n_obs=self.next_obs[last],
            n_discount=(gamma**count * ~self.terminal[last]).astype(np.float32),
            return_to_go=np.asarray(return_to_go, np.float32),
            is_demo=self.is_demo[idx].copy(),
            weights=np.asarray(weights, np.float32),
            **({} if self.frames is None else dict(frames=self.frames[idx], next_frames=self.next_frames[idx],
                                                   n_frames=self.next_frames[last])),
        )

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray, *, priority_eps: float,
                          demo_bonus: float = 0.0) -> None:
        """p_i = delta_i^2 + epsilon (+ epsilon_D for demonstrations), stored as p_i^alpha."""
        if not self.prioritized:
            return
        priority = np.asarray(td_errors, np.float64) ** 2 + priority_eps + demo_bonus * self.is_demo[indices]
        self._max_priority = max(self._max_priority, float(priority.max()))
        self.tree.set(indices, priority**self.alpha)
