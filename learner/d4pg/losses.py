"""Losses of the D4PG-like batch-RL agent, as pure functions (Sec. II-E; D4PG [7], C51 [8], DPG [62]).

Conventions. A sequence of T steps holds at step t the observation x_t, the action a_t, and the reward
r_t and dm_env discount d_t that followed a_t (d_t = 0: the episode terminated after a_t). The n-step
target of (x_t, a_t) is

    G_t = sum_{k<n} gamma^k (prod_{j<k} d_{t+j}) r_{t+k}  +  gamma^n (prod_{j<n} d_{t+j}) Q'(x_{t+n}, pi'(x_{t+n}))

Every loss that averages takes an optional `mask` (same leading shape, 1 = counts) and returns the mean
over the counted entries (0 when none count).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def masked_mean(values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of `values` over entries where mask is 1 (all entries without a mask); 0 if none count."""
    if mask is None:
        return values.mean()
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def categorical_projection(
    next_probs: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor, atoms: torch.Tensor
) -> torch.Tensor:
    """Project the distribution of r + discount * Z onto the fixed support (C51 / D4PG).

    next_probs (B, K) are probabilities over atoms (K,) (evenly spaced, increasing); rewards (B,) and
    discounts (B,) are the n-step return and the bootstrap discount (gamma^n times the dm_env discounts).
    Each shifted atom r + discount * z_i is clipped to [v_min, v_max] and its mass split between the two
    nearest atoms in proportion to closeness: atom j receives p_i * max(0, 1 - |Tz_i - z_j| / dz).
    Returns (B, K) probabilities. discount 0 collapses to a point mass at r (split between neighbours).
    """
    k = atoms.shape[0]
    v_min, v_max = atoms[0], atoms[-1]
    delta = atoms[1] - atoms[0]
    shifted = (rewards[:, None] + discounts[:, None] * atoms[None, :]).clamp(v_min, v_max)  # (B, K) Tz_i
    # Tz_i sits at fractional index position_i in [0, K - 1], between atoms lower_i and lower_i + 1; the
    # hat function gives them 1 - frac and frac. Scattering those two shares is O(B K) instead of the
    # O(B K^2) dense hat matrix (the same numbers: the other atoms' hat weights are 0).
    position = ((shifted - v_min) / delta).clamp(0.0, k - 1)  # (B, K)
    lower = position.floor().clamp(max=k - 2)  # so that lower + 1 is an atom; position K - 1 gives frac 1
    frac = position - lower  # (B, K) in [0, 1]
    index = lower.long()
    projected = torch.zeros_like(next_probs)
    projected.scatter_add_(1, index, next_probs * (1.0 - frac))
    projected.scatter_add_(1, index + 1, next_probs * frac)
    return projected


def n_step_returns(
    rewards: torch.Tensor, discounts: torch.Tensor, n: int, gamma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """n-step returns and bootstrap discounts of every full window of L transitions.

    rewards, discounts: (B, L), the reward r_t and dm_env discount d_t after action a_t.
    Returns (returns, bootstrap) each (B, L - n + 1): returns[t] = sum_{k<n} gamma^k prod_{j<k} d_{t+j} r_{t+k},
    bootstrap[t] = gamma^n prod_{j<n} d_{t+j}, the weight of the value of x_{t+n}.
    """
    length = rewards.shape[1]
    if not 1 <= n <= length:
        raise ValueError(f"n must be in [1, {length}], got {n}")
    width = length - n + 1
    returns = torch.zeros_like(rewards[:, :width])
    weight = torch.ones_like(rewards[:, :width])  # gamma^k prod_{j<k} d_{t+j}
    for k in range(n):
        returns = returns + weight * rewards[:, k : k + width]
        weight = weight * gamma * discounts[:, k : k + width]
    return returns, weight


def n_step_target_mask(mask: torch.Tensor, discounts: torch.Tensor, n: int) -> torch.Tensor:
    """Which n-step targets of a padded sequence are exact: (B, T) masks -> (B, T - n).

    mask (B, T): 1 where the transition (x_t, a_t, r_t, d_t) is real, 0 at padding. A real transition's
    successor x_{t+1} is real data even where mask[t + 1] is 0 (the episode's LAST observation, which
    took no action). discounts (B, T) are the dm_env ones. The target of step t counts when transition t
    is real and either transition t + n - 1 is real (so x_{t+n} exists to bootstrap from) or the episode
    terminated inside the window (discount 0 at a real step, so no bootstrap is needed).
    """
    mask = mask.to(discounts.dtype)
    width = mask.shape[1] - n
    alive = torch.where(mask > 0, discounts, torch.ones_like(discounts))  # padding does not terminate
    survived = torch.ones_like(mask[:, :width])
    for k in range(n):
        survived = survived * alive[:, k : k + width]
    terminated = (survived == 0).to(mask.dtype)
    return mask[:, :width] * torch.maximum(mask[:, n - 1 : n - 1 + width], terminated)


def distributional_critic_loss(
    logits: torch.Tensor, target_probs: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Cross-entropy -sum_j target_j log softmax(logits)_j, averaged: logits, target_probs (B, K) -> ()."""
    per_example = -(target_probs * F.log_softmax(logits, dim=-1)).sum(dim=-1)  # (B,)
    return masked_mean(per_example, mask)


def scalar_critic_loss(
    q_values: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None, kind: str = "huber"
) -> torch.Tensor:
    """TD loss of the non-distributional critic: q_values, targets (B,) -> ().

    kind "huber": 0.5 e^2 for |e| <= 1, |e| - 0.5 beyond (delta 1); "mse": 0.5 e^2. The targets are
    treated as constants (detached).
    """
    error = q_values - targets.detach()
    if kind == "huber":
        per_example = F.huber_loss(q_values, targets.detach(), reduction="none", delta=1.0)
    elif kind == "mse":
        per_example = 0.5 * error.square()
    else:
        raise ValueError(f"kind must be 'huber' or 'mse', got {kind!r}")
    return masked_mean(per_example, mask)


def dpg_actor_loss(q_values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Deterministic policy gradient loss -mean Q(x, pi(x)): q_values (B,) -> ().

    Its gradient with respect to the policy parameters is -mean dQ/da * dpi/dphi (Silver et al. 2014);
    only the actor's optimiser should step on it.
    """
    return -masked_mean(q_values, mask)


def dqda_clipped_q(q_values: torch.Tensor, actions: torch.Tensor, clip: float) -> torch.Tensor:
    """Q whose action gradient is clipped (Acme D4PG's `dqda_clipping`): q_values (...), actions (..., A) -> (...).

    The value is q_values'; the gradient with respect to actions is dQ/da clipped elementwise to
    [-clip, clip], and no gradient reaches anything else (the critic's weights). Each q_values[i] must
    depend on actions[i] alone, as the critic's Q at substituted actions does; its graph is used up.
    Put in place of Q in `dpg_actor_loss` or `bc_regularised_actor_loss`: their values do not change.
    """
    dqda = torch.autograd.grad(q_values.sum(), actions)[0].clamp(-clip, clip)  # (..., A), per row dQ_i/da_i
    return q_values.detach() + ((actions - actions.detach()) * dqda).sum(dim=-1)  # + 0, gradient dqda


def bc_regularised_actor_loss(q_values: torch.Tensor, policy_actions: torch.Tensor, data_actions: torch.Tensor,
                              alpha: float, mask: torch.Tensor | None = None,
                              bc_weights: torch.Tensor | None = None) -> torch.Tensor:
    """TD3+BC's actor loss (Fujimoto & Gu 2021): -lambda * mean Q(x, pi(x)) + mean_x w_x mean_i (pi(x)_i - a_i)^2.

    lambda = alpha / mean |Q| with the mean detached, so the DPG term keeps its scale whatever the
    return scale. q_values (B,), policy_actions and data_actions (B, A) -> (). bc_weights (B,), default
    1: e.g. the Q filter 1[Q(x, a) > Q(x, pi(x))] (`q_filter_weights`), which clones only the data's
    actions the critic rates above the policy's (the binary filter of CRR, Wang et al. 2020), and keeps
    the mean over all of the mask's rows. An offline regulariser that is not part of the sketching
    paper's D4PG (AgentConfig.bc_alpha = 0 turns it off).
    """
    scale = alpha / masked_mean(q_values.abs(), mask).detach().clamp(min=1e-6)
    per_row = ((policy_actions - data_actions) ** 2).mean(dim=-1)
    if bc_weights is not None:
        per_row = per_row * bc_weights.detach()
    return -scale * masked_mean(q_values, mask) + masked_mean(per_row, mask)


def q_filter_weights(q_data: torch.Tensor, q_policy: torch.Tensor) -> torch.Tensor:
    """1 where the data's action has the higher Q, else 0 (no gradient): q_data, q_policy (B,) -> (B,)."""
    return (q_data.detach() > q_policy.detach()).to(torch.float32)


def return_filter_weights(returns: torch.Tensor, bootstrap: torch.Tensor, value_next: torch.Tensor,
                          value_now: torch.Tensor) -> torch.Tensor:
    """1 where the data's n-step return beats the value of the state it started from, else 0 (no gradient).

    returns, bootstrap (B, W): the n-step sums and the bootstrap factors of `n_step_returns`; value_next
    (B, W): V(x_{t+n}); value_now (B, W): V(x_t). The one-sample advantage
    returns + bootstrap * value_next - value_now > 0 keeps an action because of what followed it in the
    data (CRR's binary filter, Wang et al. 2020, with this advantage instead of the critic's Q(x, a)).
    """
    advantage = returns + bootstrap * value_next - value_now
    return (advantage.detach() > 0).to(torch.float32)


def conservative_penalty(q_other: torch.Tensor, q_data: torch.Tensor, temperature: float = 1.0,
                         mask: torch.Tensor | None = None) -> torch.Tensor:
    """CQL(H)'s critic regulariser (Kumar et al. 2020): mean_x [tau logsumexp_j(Q(x, a_j) / tau) - Q(x, a_data)].

    q_other (B, M): Q of M actions not in the data (uniform random and the policy's); q_data (B,): Q of the
    data's action, which joins the logsumexp, so each row's term is >= 0 and is 0 only where the data's
    action dominates. Pushes Q down off the data and up on it. Not part of the sketching paper's D4PG
    (AgentConfig.cql_alpha = 0 turns it off).
    """
    pool = torch.cat((q_other, q_data.unsqueeze(-1)), dim=-1) / temperature
    return masked_mean(temperature * torch.logsumexp(pool, dim=-1) - q_data, mask)


def expected_q(logits: torch.Tensor, atoms: torch.Tensor) -> torch.Tensor:
    """Mean of the categorical value distribution: logits (..., K), atoms (K,) -> (...)."""
    return (torch.softmax(logits, dim=-1) * atoms).sum(dim=-1)
