"""Losses of the online learners from demonstrations (SAC, DDPG, STIR2), as pure functions.

Shapes: B transitions; every per-transition tensor is (B,), actions are (B, A). Formulas and
constants from chapter 5 of the thesis (eqs. 5.2-5.4) and sacr2 (eqs. 4-8):

    y_1   = r~_t + gamma (1 - term_t) V'(s_{t+1})                           1-step target
    y_n   = r~_t + sum_{0<k<m} gamma^k r_{t+k} + gamma^m (1 - term) V'(s_{t+m})   n-step target (m <= n)
    L_critic = mean_i w_i (Q(s_i, a_i) - y_1)^2 + lambda_n mean_i w_i (Q(s_i, a_i) - y_n)^2      (5.2)
    V'(s) = min_j Q'_j(s, a') - alpha log pi(a'|s), a' ~ pi(.|s)   (SAC)    |   Q'(s, mu'(s))   (DDPG)
    L_actor  = mean_i [alpha log pi(a~_i|s_i) - min_j Q_j(s_i, a~_i)]  (SAC)  |  -mean_i Q(s_i, mu(s_i))  (DDPG)
               + lambda_BC L_BC                                                               (5.3)
    L_BC  = mean over the batch's demonstrations of ||pi(s_i) - a_i||^2 1[Q(s_i, a_i) > Q(s_i, pi(s_i))]
    r~_t  = r_t + lambda_SAIL (max(G_t, Q'(s_t, a_t)) - V^(s_t))                                (5.4)
    L_V   = mean_i (V(s_i) - [min_j Q_j(s_i, a~_i) - alpha log pi(a~_i|s_i)])^2   (SAC's value network)
    L_alpha = -mean_i log alpha (log pi(a~_i|s_i) + H_target)             (SAC temperature tuning)

Where the papers write a sum over demonstrations (L_BC) we average, as Nair et al. do with their
1/N_D factor, so lambda_BC = 2 does not scale with the batch size. In the n-step target the SAIL
correction is applied once, to the first transition's reward (the action whose advantage it is).
"""

from __future__ import annotations

import torch
from torch import nn


def soft_state_value(q1: torch.Tensor, q2: torch.Tensor, log_prob: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """SAC's V(s) = min(Q1, Q2)(s, a') - alpha log pi(a'|s) for a' drawn from the policy."""
    return torch.minimum(q1, q2) - alpha * log_prob


def td_target(reward: torch.Tensor, discount: torch.Tensor, next_value: torch.Tensor) -> torch.Tensor:
    """y = r + discount * V'(s'); discount already holds gamma^m (1 - terminal)."""
    return reward + discount * next_value


def sail_reward(reward: torch.Tensor, return_to_go: torch.Tensor, target_q: torch.Tensor,
                state_value: torch.Tensor, weight: float) -> torch.Tensor:
    """r~ = r + lambda (max(G_t, Q'(s, a)) - V^(s)) (thesis eq. 5.4; SAIL, Ferret et al. 2020)."""
    return reward + weight * (torch.maximum(return_to_go, target_q) - state_value)


def critic_loss(q: torch.Tensor, target_1: torch.Tensor, target_n: torch.Tensor | None, weights: torch.Tensor,
                n_step_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """L_1 + lambda_n L_n with IS weights (eq. 5.2). Targets carry no gradient. Returns (loss, delta_1)."""
    delta_1 = q - target_1.detach()
    loss = (weights * delta_1.pow(2)).mean()
    if target_n is not None and n_step_weight > 0:
        loss = loss + n_step_weight * (weights * (q - target_n.detach()).pow(2)).mean()
    return loss, delta_1.detach()


def sac_actor_loss(q1: torch.Tensor, q2: torch.Tensor, log_prob: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """mean [alpha log pi(a~|s) - min_j Q_j(s, a~)] (sacr2 eq. 5), a~ reparameterised."""
    return (alpha * log_prob - torch.minimum(q1, q2)).mean()


def ddpg_actor_loss(q: torch.Tensor) -> torch.Tensor:
    """-mean Q(s, mu(s)) (deterministic policy gradient)."""
    return -q.mean()


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """-mean log alpha (log pi + H_target): alpha rises when the entropy falls below the target."""
    return -(log_alpha * (log_prob.detach() + target_entropy)).mean()


def value_loss(value: torch.Tensor, q1: torch.Tensor, q2: torch.Tensor, log_prob: torch.Tensor,
               alpha: torch.Tensor | float) -> torch.Tensor:
    """mean (V(s) - [min_j Q_j(s, a~) - alpha log pi(a~|s)])^2, the target without gradient (thesis, SAIL for SAC)."""
    target = soft_state_value(q1, q2, log_prob, alpha).detach()
    return (value - target).pow(2).mean()


def bc_loss(policy_actions: torch.Tensor, demo_actions: torch.Tensor, is_demo: torch.Tensor,
            q_demo: torch.Tensor | None = None, q_policy: torch.Tensor | None = None,
            reduction: str = "mean") -> torch.Tensor:
    """Q-filtered behaviour cloning (Nair et al. 2018; thesis eq. 5.3) over the batch's demonstrations.

    policy_actions, demo_actions (B, A); is_demo (B,) bool; q_demo = Q(s, a_demo), q_policy =
    Q(s, pi(s)) (B,) or both None for no filter. The squared distance where the filter holds, averaged
    over the demonstrations (`reduction` "mean") or summed (eq. 5.3's sum, "sum"); 0 when the batch
    holds no demonstration."""
    keep = is_demo.to(policy_actions.dtype)
    if q_demo is not None and q_policy is not None:
        keep = keep * (q_demo > q_policy).to(policy_actions.dtype).detach()
    squared = (policy_actions - demo_actions.detach()).pow(2).sum(dim=-1)
    total = (keep * squared).sum()
    if reduction == "sum":
        return total
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    return total / is_demo.to(policy_actions.dtype).sum().clamp(min=1.0)


def l2_penalty(*modules: nn.Module) -> torch.Tensor:
    """Sum of squares of the weight matrices (not the biases) of the modules (DDPGfD / SAC-BC's L2 loss)."""
    total = torch.zeros(())
    for module in modules:
        for name, param in module.named_parameters():
            if param.dim() >= 2:
                total = total + param.pow(2).sum()
    return total


def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online, in place."""
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.mul_(1.0 - tau).add_(o, alpha=tau)
