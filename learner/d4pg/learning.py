"""The D4PG-like batch-RL learner (Sec. II-E): distributional critic, DPG actor, periodic target networks.

A batch is a dict of (B, T, ...) tensors from the sequence sampler:

    "observation": {"proprio": (B, T, 24), "privileged": (B, T, 60)}     # or cameras uint8 (B, T, H, W, 3)
    "action":      (B, T, 7)      a_t in [-1, 1]
    "reward":      (B, T)         r_t, received after a_t
    "discount":    (B, T)         dm_env d_t after a_t: 0 at a true terminal, 1 otherwise (also at truncation)
    "mask":        (B, T)         optional; 1 where the transition at t is real, 0 at padding (learner/d4pg/data.py)
    "task_rows":   int            optional; rows 0 .. task_rows - 1 are the task subset's (needed by bc_task_rows)

One step: the target policy and critic, unrolled from a zero state over the whole sequence, give the
bootstrap at x_{t+n}; the online critic is trained towards the n-step target of every step t < T - n
whose target is exact (`n_step_target_mask`); then the actor ascends the online critic's Q(x_t, pi(x_t));
every target_update_period steps the online weights are copied into the targets.

    learner = D4PGLearner(AgentConfig())
    for batch in batches:
        metrics = learner.step(batch)       # {"critic_loss", "actor_loss", "q_mean", ...}
    weights = learner.policy_state_dict()   # what actors receive
"""

from __future__ import annotations

import copy
import uuid
from collections.abc import Iterable, Mapping

import torch

from learner.d4pg import losses
from learner.d4pg.config import AgentConfig
from learner.d4pg.networks import Critic, Policy

Batch = Mapping[str, object]


def _to_tensors(batch: Batch) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    obs = {k: torch.as_tensor(v) for k, v in batch["observation"].items()}
    action = torch.as_tensor(batch["action"], dtype=torch.float32)
    reward = torch.as_tensor(batch["reward"], dtype=torch.float32)
    discount = torch.as_tensor(batch["discount"], dtype=torch.float32)
    mask = batch.get("mask")
    mask = torch.ones_like(reward) if mask is None else torch.as_tensor(mask, dtype=torch.float32)
    if action.ndim != 3 or reward.shape != action.shape[:2] or discount.shape != reward.shape or mask.shape != reward.shape:
        raise ValueError(
            f"need action (B, T, A) and reward, discount, mask (B, T); got {tuple(action.shape)}, "
            f"{tuple(reward.shape)}, {tuple(discount.shape)}, {tuple(mask.shape)}"
        )
    return obs, action, reward, discount, mask


def task_row_weights(task_rows: int | None, mask: torch.Tensor) -> torch.Tensor:
    """(B, T) weights that turn a mean over the mask's rows into a mean over the task rows' (rows 0 ..
    task_rows - 1): n_mask / n_task_mask there, 0 elsewhere. ValueError without task rows to clone."""
    if task_rows is None or not 0 < int(task_rows) <= mask.shape[0]:
        raise ValueError(f"bc_task_rows needs a batch with 1..{mask.shape[0]} task rows, got task_rows={task_rows}")
    rows = torch.zeros_like(mask)
    rows[: int(task_rows)] = 1.0
    task_mask = float((rows * mask).sum())
    if task_mask == 0:
        raise ValueError("bc_task_rows: the batch's task rows are all padding")
    return rows * (float(mask.sum()) / task_mask)


class D4PGLearner:
    """Online and target actor-critic with Adam optimisers; `step(batch)` is one update of both."""

    def __init__(self, config: AgentConfig, seed: int = 0, run_id: str | None = None,
                 image_encoder: torch.nn.Module | None = None) -> None:
        """`image_encoder`: the pre-trained encoder's weights (a `learner.pve.networks.ImageEncoder`), needed
        exactly when `config.image_encoder` is set; copied into the policy's and the critic's, frozen."""
        if (config.image_encoder is None) != (image_encoder is None):
            raise ValueError("a config with an image_encoder needs its weights (learner.d4pg.vision.with_pretrained_encoder), "
                             "and only such a config takes them")
        self.config = config
        with torch.random.fork_rng():  # seeded initialisation without touching the caller's RNG
            torch.manual_seed(seed)
            self.policy = Policy(config)
            self.critic = Critic(config)
        if image_encoder is not None:
            for net in (self.policy, self.critic):
                net.encoder.image_encoder.load_state_dict(image_encoder.state_dict(), strict=True)
        self.target_policy = copy.deepcopy(self.policy)
        self.target_critic = copy.deepcopy(self.critic)
        for net in (self.target_policy, self.target_critic):
            net.requires_grad_(False)
        # fused: Adam's update in one kernel per parameter list, not a dozen small ops per tensor (the same
        # update; 0.6 ms instead of 3.5 ms per critic step on one core)
        # only what trains: a frozen image encoder's parameters are in neither optimiser (all of them otherwise)
        self.policy_params = [p for p in self.policy.parameters() if p.requires_grad]
        """The online policy's trainable parameters, in order: what the actor loss differentiates."""
        self.policy_optimizer = torch.optim.Adam(self.policy_params, lr=config.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam([p for p in self.critic.parameters() if p.requires_grad],
                                                 lr=config.critic_lr, fused=True)
        self.atoms = torch.linspace(config.v_min, config.v_max, config.num_atoms)
        self.steps = 0
        """Learner steps taken (restored from checkpoints)."""
        self.run_id = run_id or uuid.uuid4().hex[:12]
        """Names this training run in policy versions."""
        self.lineage: list[str] = []
        """Policy versions this learner's weights descend from, oldest first (appended by checkpoints)."""

    @property
    def policy_version(self) -> str:
        """Identifies the current policy weights: "<run_id>@<steps>"."""
        return f"{self.run_id}@{self.steps}"

    def _q(self, output: torch.Tensor) -> torch.Tensor:
        """Critic output (..., K) logits or (..., 1) -> expected value (...)."""
        return losses.expected_q(output, self.atoms) if self.config.distributional else output.squeeze(-1)

    def step(self, batch: Batch) -> dict[str, float]:
        """One update of critic then actor on a batch of sequences; returns scalar metrics."""
        cfg = self.config
        obs, action, reward, discount, mask = _to_tensors(batch)
        if cfg.image_encoder is not None:  # frozen, the same weights in all four networks: its features of the
            obs = self.policy.encoder.with_image_features(obs)  # frames once per batch, not in each of ~5 passes
        # checked before any update, so that a bad batch leaves the learner as it was
        rows = task_row_weights(batch.get("task_rows"), mask).reshape(-1) if cfg.bc_task_rows else None
        n = cfg.n_step
        t_len = action.shape[1]
        if t_len <= n:
            raise ValueError(f"sequences of {t_len} steps give no {n}-step target")
        width = t_len - n  # targets for t in [0, T - n), bootstrapping from x_{t+n}
        valid = losses.n_step_target_mask(mask, discount, n)  # (B, T - n)
        alive = torch.where(mask > 0, discount, torch.ones_like(discount))
        returns, bootstrap = losses.n_step_returns(
            (reward * mask)[:, : t_len - 1], alive[:, : t_len - 1], n, cfg.discount
        )  # each (B, T - n)

        # online nets in training mode, targets without keypoint noise; switched only where they are not
        # (a switch walks every submodule: 1 ms of a 60 ms update, each step)
        for net, training in ((self.policy, True), (self.critic, True), (self.target_policy, False),
                              (self.target_critic, False)):
            if net.training != training:
                net.train(training)
        with torch.no_grad():
            next_action = self.target_policy(obs)  # (B, T, A)
            target_all = self.target_critic(obs, action, eval_actions=next_action)  # (B, T, K | 1): Q'(x_t, pi'(x_t))
            target_out = target_all[:, n:]  # (B, T - n, K | 1)

        # critic, on the T - n steps with a target only: its output at t depends on x_<=t and a_<=t alone
        # (recurrent or not), so leaving the last n steps out of its inputs gives the same numbers for less work
        online_out = self.critic({k: v[:, :width] for k, v in obs.items()}, action[:, :width])  # (B, T - n, K | 1)
        if cfg.distributional:
            k = cfg.num_atoms
            target_probs = losses.categorical_projection(
                torch.softmax(target_out, dim=-1).reshape(-1, k), returns.reshape(-1), bootstrap.reshape(-1), self.atoms
            )
            critic_loss = losses.distributional_critic_loss(online_out.reshape(-1, k), target_probs, valid.reshape(-1))
        else:
            target_q = returns + bootstrap * target_out.squeeze(-1)
            critic_loss = losses.scalar_critic_loss(
                online_out.squeeze(-1).reshape(-1), target_q.reshape(-1), valid.reshape(-1), kind=cfg.critic_loss
            )
        cql = None
        if cfg.cql_alpha > 0:  # CQL(H) regulariser (off by default: the paper's critic has none)
            cql = self._conservative_penalty(obs, action, online_out, valid)
            critic_loss = critic_loss + cfg.cql_alpha * cql / (cfg.v_max - cfg.v_min)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_grad_norm = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
        self.critic_optimizer.step()

        # actor: ascend Q(x_t, h_t, pi(x_t)) of the updated critic on every real step
        policy_action = self.policy(obs)  # (B, T, A)
        q_policy = self._q(self.critic(obs, action, eval_actions=policy_action))  # (B, T)
        q_actor = q_policy  # what the actor loss differentiates: the same values
        if cfg.dqda_clip > 0:  # dQ/da clipped elementwise on its way into the policy (Acme's dqda_clipping)
            q_actor = losses.dqda_clipped_q(q_policy, policy_action, cfg.dqda_clip)
        weights, judged = None, mask  # BC filter weights (B * T,) and the rows a filter can judge (B, T)
        if cfg.bc_alpha > 0:  # TD3+BC's regulariser (off by default: the paper's actor is plain DPG)
            a_dim = action.shape[-1]
            if cfg.bc_q_filter:  # Q(x_t, a_t) of the updated critic on every step, against Q(x_t, pi(x_t))
                with torch.no_grad():
                    q_taken = self._q(self.critic(obs, action))
                weights = losses.q_filter_weights(q_taken, q_policy).reshape(-1)
            elif cfg.bc_return_filter:  # the data's n-step return against V'(x_t); 0 where no exact target
                values = self._q(target_all)  # (B, T)
                kept = losses.return_filter_weights(returns, bootstrap, values[:, n:], values[:, :width]) * valid
                weights = torch.cat((kept, torch.zeros_like(mask[:, width:])), dim=1).reshape(-1)
                judged = torch.cat((valid, torch.zeros_like(mask[:, width:])), dim=1)  # the last n: never cloned
            bc_weights = weights  # the filter's, then restricted to the task rows
            if rows is not None:
                bc_weights = rows if weights is None else weights * rows
            actor_loss = losses.bc_regularised_actor_loss(q_actor.reshape(-1), policy_action.reshape(-1, a_dim),
                                                          action.reshape(-1, a_dim), cfg.bc_alpha, mask.reshape(-1),
                                                          bc_weights)
        else:
            actor_loss = losses.dpg_actor_loss(q_actor.reshape(-1), mask.reshape(-1))
        self.policy_optimizer.zero_grad(set_to_none=True)
        # gradients for the policy's parameters only: autograd then skips the critic's weight gradients,
        # which only the actor loss would give and nothing uses (a tenth of a feed-forward update's work)
        actor_loss.backward(inputs=self.policy_params)
        actor_grad_norm = torch.nn.utils.clip_grad_norm_(self.policy_params, cfg.max_grad_norm)
        self.policy_optimizer.step()
        self.critic_optimizer.zero_grad(set_to_none=True)  # leave no gradients behind

        self.steps += 1
        if self.steps % cfg.target_update_period == 0:
            self.update_targets()

        with torch.no_grad():  # every metric in one tensor, read out once
            metrics = {}
            if cql is not None:
                metrics["cql_penalty"] = cql
            if weights is not None:  # the share of the rows the filter judged that it cloned (all rows, task or not)
                metrics["bc_kept"] = losses.masked_mean(weights.reshape(mask.shape), judged)
            metrics |= {
                "critic_loss": critic_loss,
                "actor_loss": actor_loss,
                "q_mean": losses.masked_mean(self._q(online_out), valid),
                "q_policy_mean": losses.masked_mean(q_policy, mask),
                "target_mean": losses.masked_mean(returns, valid),
                "critic_grad_norm": critic_grad_norm,
                "actor_grad_norm": actor_grad_norm,
                "valid_fraction": valid.mean(),
            }
            values = torch.stack([v.reshape(()).to(torch.float32) for v in metrics.values()]).tolist()
        return {**dict(zip(metrics, values)), "steps": float(self.steps)}

    def _conservative_penalty(self, obs, action: torch.Tensor, online_out: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """CQL(H) on the critic's targets' steps: Q of cql_actions uniform actions and of the policy's (no grad)."""
        cfg = self.config
        width = online_out.shape[1]
        with torch.no_grad():
            policy_action = self.policy(obs)
        others = [torch.rand_like(action) * 2 - 1 for _ in range(cfg.cql_actions)] + [policy_action]
        q_other = torch.stack([self._q(self.critic(obs, action, eval_actions=a)[:, :width]) for a in others], dim=-1)
        q_data = self._q(online_out)
        m = q_other.shape[-1]
        return losses.conservative_penalty(q_other.reshape(-1, m), q_data.reshape(-1), cfg.cql_temperature, valid.reshape(-1))

    def run(self, batches: Iterable[Batch], num_steps: int | None = None) -> dict[str, float]:
        """Step over `batches` (at most num_steps times); returns the last metrics."""
        metrics: dict[str, float] = {}
        for i, batch in enumerate(batches):
            if num_steps is not None and i >= num_steps:
                break
            metrics = self.step(batch)
        return metrics

    def update_targets(self) -> None:
        """Copy the online weights into the target networks."""
        self.target_policy.load_state_dict(self.policy.state_dict())
        self.target_critic.load_state_dict(self.critic.state_dict())

    def set_input_normalisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Standardise the state inputs of all four networks by mean and std (vector_dim,) (config.normalise_inputs)."""
        if not self.config.normalise_inputs:
            raise ValueError("the config has normalise_inputs=False")
        for net in self.modules().values():
            net.encoder.vector_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
            net.encoder.vector_std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """The online policy's tensors (detached, contiguous, CPU): what actors load into a `Policy`."""
        return {k: v.detach().cpu().contiguous() for k, v in self.policy.state_dict().items()}

    def modules(self) -> dict[str, torch.nn.Module]:
        """The four networks by checkpoint prefix."""
        return {
            "policy": self.policy,
            "critic": self.critic,
            "target_policy": self.target_policy,
            "target_critic": self.target_critic,
        }

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"policy_optimizer": self.policy_optimizer, "critic_optimizer": self.critic_optimizer}
