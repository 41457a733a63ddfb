"""The intra-episode hinge losses of reward learning (Sec. II-D of the sketching paper).

Given two frames x_t and x_q of the same episode, the paper's losses are, verbatim:

    L_rank(psi)    = max{0, r_psi(x_t) - r_psi(x_q) + mu_r} * 1[s(x_q) - s(x_t) > mu_s]

    L_success(psi) = max{0, tau_r1 - r_psi(x)} * 1[s(x) > tau_s]
                   + max{0, r_psi(x) - tau_r2} * 1[s(x) < tau_s]

    L = L_rank + lambda * L_success

with mu_s = 0.2, mu_r = 0.1, tau_s = 0.85, tau_r1 = 0.9, tau_r2 = 0.7, lambda = 10. Here s is the
sketch and r_psi the model's reward. Read: where the sketch puts x_q above x_t by more than mu_s, the
model must put it above by at least mu_r; frames sketched in the green area (s > tau_s) must be
predicted above tau_r1, the others (s < tau_s) below tau_r2. Note both indicators of L_success use
tau_s and are strict: a frame sketched exactly at tau_s contributes nothing.

The paper does not say how pairs and frames are averaged; here L_rank is the mean over every ordered
pair (t, q), t != q, of valid frames within one row (one episode's frames), inactive pairs counting as
zero — the expectation over uniformly drawn intra-episode pairs — averaged over rows; L_success is the
mean over every valid frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class SketchLossConstants:
    """The constants of Sec. II-D (defaults are the paper's)."""

    mu_s: float = 0.2
    """Sketch margin: a pair counts for L_rank only where the sketches differ by more than this."""
    mu_r: float = 0.1
    """Reward margin: the model must separate such a pair by at least this."""
    tau_s: float = 0.85
    """Sketch success threshold (the UI's green area)."""
    tau_r1: float = 0.9
    """Predicted reward a successful frame must exceed."""
    tau_r2: float = 0.7
    """Predicted reward an unsuccessful frame must stay below."""
    lam: float = 10.0
    """Weight lambda of L_success in the total loss."""

    def __post_init__(self) -> None:
        if not (0 <= self.mu_s <= 1 and 0 <= self.mu_r <= 1 and 0 <= self.tau_r2 <= self.tau_r1 <= 1):
            raise ValueError(f"invalid loss constants {self}")
        if not 0 < self.tau_s < 1 or self.lam < 0:
            raise ValueError(f"invalid loss constants {self}")


PAPER_CONSTANTS = SketchLossConstants()


def _rows(reward: torch.Tensor, sketch: torch.Tensor, mask: torch.Tensor | None):
    if reward.shape != sketch.shape:
        raise ValueError(f"reward {tuple(reward.shape)} and sketch {tuple(sketch.shape)} differ")
    if reward.ndim == 1:  # one episode
        reward, sketch = reward[None], sketch[None]
        mask = None if mask is None else mask[None]
    if reward.ndim != 2:
        raise ValueError(f"expected (T,) or (B, T) rewards, got {tuple(reward.shape)}")
    mask = torch.ones_like(reward, dtype=torch.bool) if mask is None else mask.to(torch.bool)
    return reward, sketch.to(reward.dtype), mask


def rank_loss(
    reward: torch.Tensor,
    sketch: torch.Tensor,
    mask: torch.Tensor | None = None,
    constants: SketchLossConstants = PAPER_CONSTANTS,
) -> torch.Tensor:
    """L_rank over all intra-row pairs: a scalar.

    reward, sketch: (B, T) or (T,), row b holding frames of one episode. mask: same shape, False
    marks padding. Mean over ordered pairs (t, q), t != q, both valid, of
        max(0, r[t] - r[q] + mu_r) * 1[s[q] - s[t] > mu_s],
    then mean over rows that have at least one pair.
    """
    reward, sketch, mask = _rows(reward, sketch, mask)
    # [b, t, q]: frame t against frame q of row b
    hinge = torch.relu(reward[:, :, None] - reward[:, None, :] + constants.mu_r)
    active = (sketch[:, None, :] - sketch[:, :, None]) > constants.mu_s
    t = reward.shape[1]
    pair_valid = mask[:, :, None] & mask[:, None, :] & ~torch.eye(t, dtype=torch.bool, device=reward.device)
    per_pair = torch.where(active & pair_valid, hinge, torch.zeros_like(hinge))
    pairs = pair_valid.sum(dim=(1, 2))
    has_pairs = pairs > 0
    if not has_pairs.any():
        return reward.sum() * 0.0  # keeps the graph; nothing to rank
    per_row = per_pair.sum(dim=(1, 2))[has_pairs] / pairs[has_pairs]
    return per_row.mean()


def success_loss(
    reward: torch.Tensor,
    sketch: torch.Tensor,
    mask: torch.Tensor | None = None,
    constants: SketchLossConstants = PAPER_CONSTANTS,
) -> torch.Tensor:
    """L_success, mean over valid frames: a scalar.

    Per frame: max(0, tau_r1 - r) * 1[s > tau_s] + max(0, r - tau_r2) * 1[s < tau_s].
    """
    reward, sketch, mask = _rows(reward, sketch, mask)
    successful = sketch > constants.tau_s
    unsuccessful = sketch < constants.tau_s
    per_frame = torch.relu(constants.tau_r1 - reward) * successful + torch.relu(reward - constants.tau_r2) * unsuccessful
    per_frame = torch.where(mask, per_frame, torch.zeros_like(per_frame))
    count = mask.sum()
    if count == 0:
        return reward.sum() * 0.0
    return per_frame.sum() / count


def sketch_loss(
    reward: torch.Tensor,
    sketch: torch.Tensor,
    mask: torch.Tensor | None = None,
    constants: SketchLossConstants = PAPER_CONSTANTS,
) -> dict[str, torch.Tensor]:
    """The total loss L = L_rank + lambda * L_success, with its parts: {"loss", "rank", "success"}."""
    rank = rank_loss(reward, sketch, mask, constants)
    success = success_loss(reward, sketch, mask, constants)
    return {"loss": rank + constants.lam * success, "rank": rank, "success": success}
