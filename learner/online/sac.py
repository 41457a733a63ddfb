"""SAC and DDPG learners for online learning from demonstrations, with every STIR2 component.

    learner = OnlineLearner(config, obs_dim=27, action_dim=7)
    action = learner.act(features, explore=True)          # float32 (A,) in [-1, 1]
    metrics = learner.update(sample)                      # one gradient step on a replay.Sample

SAC (Haarnoja et al. 2018): tanh-squashed Gaussian actor, twin critics with Polyak-averaged targets,
entropy temperature tuned towards -|A|. DDPG (Lillicrap et al. 2016): tanh deterministic actor, one
critic, target actor and critic, Gaussian exploration noise. On top, switched by `OnlineConfig`:
n-step critic loss (lambda_n), Q-filtered BC actor loss on the batch's demonstrations (lambda_BC),
SAIL's modified reward (lambda_SAIL; SAC trains a value network V_psi with a target copy for it),
L2 on the weight matrices. The losses themselves are `learner.online.losses`; the actor networks are `learner.online.networks`'s, the
same classes the actors run.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import nn

from learner.online import losses as L
from learner.online.config import OnlineConfig
from learner.online.replay import Sample
from learner.online.networks import (DeterministicActor, FrozenEncoder, GaussianActor, OnlineActorConfig, StateFeatures,
                                     actor_to_safetensors, mlp)


class QNetwork(nn.Module):
    """(obs (B, D), action (B, A)) -> Q (B,)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim + action_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((obs, action), dim=-1)).squeeze(-1)


class ValueNetwork(nn.Module):
    """obs (B, D) -> V (B,)."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


def _adam(module_or_params, lr: float) -> torch.optim.Adam:
    params = module_or_params.parameters() if isinstance(module_or_params, nn.Module) else module_or_params
    # foreach: one call per operation over all of a network's tensors instead of one per tensor; on CPU
    # the same kernels, bit for bit (torch's default picks it only on GPUs)
    return torch.optim.Adam(params, lr=lr, foreach=True)


# The update's bookkeeping on whole networks, on parameter lists gathered once (walking the modules for
# them every update cost more than the arithmetic), each the same maths as its reference in `losses` or
# torch (tests/test_online_losses.py checks them against it).


def add_l2_gradient(weights: list[torch.Tensor], l2_weight: float) -> None:
    """grad += d/dW [l2_weight * sum ||W||^2] = 2 l2_weight W for every weight matrix W: the gradient of
    `losses.l2_penalty`'s term, added after the loss's backward instead of building the penalty's graph
    (a square, a sum and their backward per matrix: ~2 ms of a ~25 ms update, docs/BENCHMARKS.md)."""
    if l2_weight <= 0:
        return
    for w in weights:
        if w.grad is None:  # no gradient from the loss: the penalty's alone
            w.grad = torch.zeros_like(w)
    torch._foreach_add_([w.grad for w in weights], weights, alpha=2.0 * l2_weight)


def clip_grad_norm(params: list[torch.Tensor], max_norm: float) -> None:
    """`nn.utils.clip_grad_norm_` (2-norm over all gradients, scaled by max_norm / (norm + 1e-6) when
    above max_norm), without its pass multiplying every gradient by 1.0 when the norm is below."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    coef = max_norm / (total + 1e-6)
    if bool(coef < 1.0):
        torch._foreach_mul_(grads, coef)


def polyak(targets: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    """`losses.polyak_update` on parameter lists: target <- (1 - tau) target + tau online, the same two
    operations per tensor."""
    with torch.no_grad():
        torch._foreach_mul_(targets, 1.0 - tau)
        torch._foreach_add_(targets, online, alpha=tau)


class OnlineLearner:
    """One SAC or DDPG agent; `update` is one gradient step of every network it has."""

    def __init__(self, config: OnlineConfig, obs_dim: int, action_dim: int) -> None:
        self.config = config
        self.action_dim = action_dim
        torch.manual_seed(config.seed)
        hidden = config.hidden_dims
        self.sac = config.algorithm == "sac"
        if self.sac:
            self.actor: nn.Module = GaussianActor(obs_dim, action_dim, hidden)
            self.critics = nn.ModuleList([QNetwork(obs_dim, action_dim, hidden) for _ in range(2)])
            self.log_alpha = torch.tensor(math.log(config.initial_temperature), requires_grad=True)
            self.alpha_opt = _adam([self.log_alpha], config.temperature_lr)
            self.target_entropy = -float(action_dim) if config.target_entropy is None else config.target_entropy
        else:
            self.actor = DeterministicActor(obs_dim, action_dim, hidden)
            self.critics = nn.ModuleList([QNetwork(obs_dim, action_dim, hidden)])
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)  # DDPG's mu'; unused by SAC
        self.actor_opt = _adam(self.actor, config.actor_lr)
        self.critic_opt = _adam(self.critics, config.critic_lr)
        self.value = self.target_value = None
        if self.sac and config.sail_weight > 0:
            self.value = ValueNetwork(obs_dim, hidden)
            self.target_value = copy.deepcopy(self.value).requires_grad_(False)
            self.value_opt = _adam(self.value, config.value_lr)
        self.steps = 0
        # Parameter lists for the update's bookkeeping (the same tensors the modules hold; load_state_dict
        # copies into them, so they stay valid across a checkpoint's restore).
        self._critic_params = list(self.critics.parameters())
        self._actor_params = list(self.actor.parameters())
        self._critic_weights = [p for p in self._critic_params if p.dim() >= 2]  # what losses.l2_penalty sums
        self._actor_weights = [p for p in self._actor_params if p.dim() >= 2]
        pairs = [(self.target_critics, self.critics)]
        pairs += [(self.target_value, self.value)] if self.value is not None else []
        pairs += [(self.target_actor, self.actor)] if not self.sac else []
        self._polyak_targets = [list(t.parameters()) for t, _ in pairs]
        self._polyak_online = [list(o.parameters()) for _, o in pairs]
        self.obs_mean = torch.zeros(obs_dim)
        self.obs_std = torch.ones(obs_dim)

    def set_normaliser(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Every observation the networks see becomes (x - mean) / max(std, min_feature_std)."""
        self.obs_mean = torch.as_tensor(mean, dtype=torch.float32)
        self.obs_std = torch.as_tensor(np.maximum(std, self.config.min_feature_std), dtype=torch.float32)

    def _norm(self, obs) -> torch.Tensor:
        return (torch.as_tensor(obs, dtype=torch.float32) - self.obs_mean) / self.obs_std

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp().detach() if self.sac else torch.zeros(())

    # --- acting ---------------------------------------------------------------------------------

    def _act_input(self, features: np.ndarray, frames: np.ndarray | None) -> torch.Tensor:
        """The networks' input (1, D) for one observation's features (a pixel learner adds its frames')."""
        return self._norm(features).reshape(1, -1)

    @torch.no_grad()
    def act(self, features: np.ndarray, explore: bool, rng: np.random.Generator | None = None,
            frames: np.ndarray | None = None) -> np.ndarray:
        obs = self._act_input(features, frames)
        if self.sac:
            action = self.actor.sample(obs)[0] if explore else self.actor.mode(obs)
            return action[0].numpy().astype(np.float32)
        action = self.actor(obs)[0].numpy()
        if explore:
            rng = rng or np.random.default_rng()
            action = action + rng.normal(0.0, self.config.exploration_noise, action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def actor_config(self, features: StateFeatures | FrozenEncoder) -> OnlineActorConfig:
        """What an actor needs to rebuild this actor (learner.online.networks), for `features`."""
        spec = features.spec if isinstance(features, FrozenEncoder) else features
        return OnlineActorConfig(self.config.algorithm, self.action_dim, self.config.hidden_dims, spec,
                                 self.config.exploration_noise)

    def actor_safetensors(self, features: StateFeatures | FrozenEncoder) -> bytes:
        """The actor and the normaliser as the safetensors payload actors load (`online:<name>`); with a
        frozen encoder its weights too, so actors compute the same features."""
        tensors = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        tensors.update(obs_mean=self.obs_mean, obs_std=self.obs_std)
        if isinstance(features, FrozenEncoder):
            tensors.update({f"encoder.{k}": v for k, v in features.encoder.state_dict().items()})
        return actor_to_safetensors(self.actor_config(features), tensors)

    @torch.no_grad()
    def q_values(self, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The critic's Q(s_t, a_t) (T,) of an episode's features (T, D) and actions (T, A): SAC's smaller twin, as
        its targets take them; DDPG's one critic. For the over-estimation against the Monte-Carlo return."""
        obs = self._norm(features)
        action = torch.as_tensor(actions, dtype=torch.float32)
        if self.sac:
            return torch.minimum(*(q(obs, action) for q in self.critics)).numpy()
        return self.critics[0](obs, action).numpy()

    # --- learning -------------------------------------------------------------------------------

    def _inputs(self, sample: Sample, use_n: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The networks' inputs for a batch: s (B, D), through which the critic loss's gradient reaches whatever
        made it (a pixel learner's encoder), then the bootstrap states s' (and s_{t+m} after them when `use_n`)
        as the actor reads them and as the target critics do, without gradient. On state all three are the
        normalised features, the last two one tensor."""
        obs = self._norm(sample.obs)
        with torch.no_grad():
            boot = self._norm(np.concatenate((sample.next_obs, sample.n_obs)) if use_n else sample.next_obs)
        return obs, boot, boot

    def _next_values(self, actor_obs: torch.Tensor, critic_obs: torch.Tensor) -> torch.Tensor:
        """V'(s) of the bootstrap states, without gradient: the actor's next actions from `actor_obs`, the
        target critics' values on `critic_obs` (the same states, each network's input)."""
        if self.sac:
            action, log_prob = self.actor.sample(actor_obs)
            q1, q2 = (q(critic_obs, action) for q in self.target_critics)
            return L.soft_state_value(q1, q2, log_prob, self.alpha)
        return self.target_critics[0](critic_obs, self.target_actor(actor_obs))

    def _sail_correction(self, obs: torch.Tensor, action: torch.Tensor, return_to_go: torch.Tensor) -> torch.Tensor:
        """lambda (max(G_t, Q'(s, a)) - V^(s)), the SAIL term added to r_t (eq. 5.4), without gradient."""
        if self.sac:
            target_q = torch.minimum(*(q(obs, action) for q in self.target_critics))
            state_value = self.target_value(obs)
        else:
            target_q = self.target_critics[0](obs, action)
            state_value = self.target_critics[0](obs, self.target_actor(obs))
        return L.sail_reward(torch.zeros_like(return_to_go), return_to_go, target_q, state_value, self.config.sail_weight)

    def update(self, sample: Sample) -> dict:
        """One step of the critics, the actor, the temperature and the value network. Returns metrics,
        with "td_errors" (B,) numpy: the 1-step TD errors for the priorities."""
        c = self.config
        t = lambda x: torch.as_tensor(x)  # noqa: E731
        action = t(sample.action)
        weights, is_demo = t(sample.weights), t(sample.is_demo)
        use_n = c.n_step_weight > 0
        obs, boot_actor_obs, boot_critic_obs = self._inputs(sample, use_n)
        with torch.no_grad():
            boot = self._next_values(boot_actor_obs, boot_critic_obs)
            reward, n_reward = t(sample.reward), t(sample.n_reward)
            if c.sail_weight > 0:
                correction = self._sail_correction(obs, action, t(sample.return_to_go))
                sail_correction = float(correction.mean())
                reward, n_reward = reward + correction, n_reward + correction
            b = len(obs)
            target_1 = L.td_target(reward, t(sample.discount), boot[:b])
            target_n = L.td_target(n_reward, t(sample.n_discount), boot[b:]) if use_n else None

        # critics
        per_critic = [L.critic_loss(q(obs, action), target_1, target_n, weights, c.n_step_weight) for q in self.critics]
        critic_loss = sum((loss for loss, _ in per_critic[1:]), per_critic[0][0])
        deltas = [delta.abs() for _, delta in per_critic]
        self.critic_opt.zero_grad()
        critic_loss.backward()
        add_l2_gradient(self._critic_weights, c.l2_weight)  # + l2_weight * losses.l2_penalty(critics)
        clip_grad_norm(self._critic_params, c.max_grad_norm)
        self.critic_opt.step()

        # actor (+ BC on the batch's demonstrations), on s detached: a pixel encoder learns from the critic's loss
        # alone (on state a no-op). The critics only pass the gradient on to the actions:
        # gradients for their own parameters would be discarded by the next critic step's zero_grad, so
        # none are computed (a third of the critics' backward work in this step)
        metrics: dict = {} if c.sail_weight <= 0 else {"sail_correction": sail_correction}
        alpha = self.alpha
        obs = obs.detach()
        for p in self._critic_params:
            p.requires_grad_(False)
        try:
            if self.sac:
                new_action, log_prob = self.actor.sample(obs)
                q_new = [q(obs, new_action) for q in self.critics]
                actor_loss = L.sac_actor_loss(q_new[0], q_new[1], log_prob, alpha)
            else:
                new_action = self.actor(obs)
                actor_loss = L.ddpg_actor_loss(self.critics[0](obs, new_action))
            bc = torch.zeros(())
            if c.bc_weight > 0 and bool(is_demo.any()):
                policy_action = self.actor.mode(obs)
                q_demo = q_policy = None
                if c.bc_q_filter:
                    with torch.no_grad():
                        q_demo = (torch.minimum(*(q(obs, action) for q in self.critics)) if self.sac
                                  else self.critics[0](obs, action))
                        q_policy = (torch.minimum(*(q(obs, policy_action) for q in self.critics)) if self.sac
                                    else self.critics[0](obs, policy_action))
                bc = L.bc_loss(policy_action, action, is_demo, q_demo, q_policy, c.bc_reduction)
                metrics["bc_demos"] = int(is_demo.sum())
                if q_demo is not None:  # how many of them the Q-filter lets through (the review: 0-17% after 500 updates)
                    metrics["bc_passed"] = int((is_demo & (q_demo > q_policy)).sum())
            actor_total = actor_loss + c.bc_weight * bc if c.bc_weight > 0 else actor_loss
            self.actor_opt.zero_grad()
            actor_total.backward()
        finally:
            for p in self._critic_params:
                p.requires_grad_(True)
        add_l2_gradient(self._actor_weights, c.l2_weight)  # + l2_weight * losses.l2_penalty(actor)
        clip_grad_norm(self._actor_params, c.max_grad_norm)
        self.actor_opt.step()

        if self.sac:
            alpha_loss = L.temperature_loss(self.log_alpha, log_prob, self.target_entropy)
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            self.alpha_opt.step()
            alpha = self.alpha  # after its step, as the value target uses it
            metrics["alpha"] = float(alpha)
            if self.value is not None:
                v_loss = L.value_loss(self.value(obs), q_new[0].detach(), q_new[1].detach(), log_prob.detach(), alpha)
                self.value_opt.zero_grad()
                v_loss.backward()
                self.value_opt.step()
                metrics["value_loss"] = float(v_loss.detach())
        for targets, online in zip(self._polyak_targets, self._polyak_online):  # critics, SAC's V, DDPG's mu
            polyak(targets, online, c.target_smoothing)
        self.steps += 1
        metrics.update(critic_loss=float(critic_loss.detach()), actor_loss=float(actor_loss.detach()), bc_loss=float(bc.detach()),
                       q_mean=float(target_1.mean()), td_errors=torch.stack(deltas).mean(0).numpy())
        return metrics
