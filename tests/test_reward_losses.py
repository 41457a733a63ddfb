"""Sketch losses against values worked out by hand from Sec. II-D; oracle sketcher properties."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from reward_service.losses import PAPER_CONSTANTS, SketchLossConstants, rank_loss, sketch_loss, success_loss
from reward_service.oracle import GREEN_AREA, annotator_style, oracle_sketch, oracle_sketches


def t64(values) -> torch.Tensor:
    # float64 so that thresholds such as 0.85 compare exactly as written
    return torch.tensor(values, dtype=torch.float64)


def test_constants_are_the_papers():
    c = PAPER_CONSTANTS
    assert (c.mu_s, c.mu_r, c.tau_s, c.tau_r1, c.tau_r2, c.lam) == (0.2, 0.1, 0.85, 0.9, 0.7, 10.0)
    with pytest.raises(ValueError):
        SketchLossConstants(tau_r1=0.6, tau_r2=0.7)  # the success band must sit above the failure band


def test_rank_loss_by_hand():
    # r = [0.5, 0.3, 0.8], s = [0.1, 0.5, 0.2]; the 6 ordered pairs (t, q), t != q:
    #   (0,1): s1 - s0 = 0.4 > 0.2 active: max(0, 0.5 - 0.3 + 0.1) = 0.3
    #   (2,1): s1 - s2 = 0.3 > 0.2 active: max(0, 0.8 - 0.3 + 0.1) = 0.6
    #   (0,2): 0.1, (1,0): -0.4, (1,2): -0.3, (2,0): -0.1  inactive
    # L_rank = (0.3 + 0.6) / 6 = 0.15
    assert rank_loss(t64([0.5, 0.3, 0.8]), t64([0.1, 0.5, 0.2])).item() == pytest.approx(0.15)


def test_rank_loss_is_zero_once_the_margin_is_met():
    # (0,1) active (s1 - s0 = 1), but r1 - r0 = 0.8 >= mu_r: max(0, 0.1 - 0.9 + 0.1) = 0
    assert rank_loss(t64([0.1, 0.9]), t64([0.0, 1.0])).item() == 0.0
    # r1 - r0 = 0.05 < mu_r: max(0, 0.5 - 0.55 + 0.1) = 0.05 over 2 ordered pairs = 0.025
    assert rank_loss(t64([0.5, 0.55]), t64([0.0, 1.0])).item() == pytest.approx(0.025)
    # sketches closer than mu_s (0.15 apart): no pair counts, whatever the rewards
    assert rank_loss(t64([0.9, 0.1]), t64([0.3, 0.45])).item() == 0.0


def test_success_loss_by_hand():
    # r = [0.95, 0.8, 0.75, 0.6, 0.5], s = [0.9, 0.9, 0.5, 0.5, 0.85]
    #   frame 0: s > 0.85 -> max(0, 0.9 - 0.95) = 0
    #   frame 1: s > 0.85 -> max(0, 0.9 - 0.8)  = 0.1
    #   frame 2: s < 0.85 -> max(0, 0.75 - 0.7) = 0.05
    #   frame 3: s < 0.85 -> max(0, 0.6 - 0.7)  = 0
    #   frame 4: s = 0.85 is neither > nor < tau_s -> 0
    # L_success = (0.1 + 0.05) / 5 = 0.03
    r, s = t64([0.95, 0.8, 0.75, 0.6, 0.5]), t64([0.9, 0.9, 0.5, 0.5, 0.85])
    assert success_loss(r, s).item() == pytest.approx(0.03)


def test_total_loss_by_hand():
    # the rank example above: L_rank = 0.15; all s < 0.85 so L_success = mean(max(0, r - 0.7))
    #   = (0 + 0 + 0.1) / 3 = 0.0333...; L = 0.15 + 10 * 0.0333... = 0.48333...
    parts = sketch_loss(t64([0.5, 0.3, 0.8]), t64([0.1, 0.5, 0.2]))
    assert parts["rank"].item() == pytest.approx(0.15)
    assert parts["success"].item() == pytest.approx(0.1 / 3)
    assert parts["loss"].item() == pytest.approx(0.15 + 10 * 0.1 / 3)


def test_batched_rows_with_padding_by_hand():
    # row 0 as in test_rank_loss_by_hand: L_rank 0.15, success terms (0, 0, 0.1)
    # row 1: r = [0.2, 0.6, pad], s = [0.9, 0.3, pad], third frame masked out
    #   pairs (0,1): s1 - s0 = -0.6 inactive; (1,0): s0 - s1 = 0.6 active: max(0, 0.6 - 0.2 + 0.1) = 0.5
    #   row L_rank = 0.5 / 2 = 0.25; mean over rows (0.15 + 0.25) / 2 = 0.2
    #   success: frame 0 s = 0.9 > 0.85: 0.9 - 0.2 = 0.7; frame 1 s = 0.3: max(0, 0.6 - 0.7) = 0
    #   L_success over the 5 valid frames = (0 + 0 + 0.1 + 0.7 + 0) / 5 = 0.16
    r = t64([[0.5, 0.3, 0.8], [0.2, 0.6, 0.99]])
    s = t64([[0.1, 0.5, 0.2], [0.9, 0.3, 0.0]])
    mask = torch.tensor([[True, True, True], [True, True, False]])
    parts = sketch_loss(r, s, mask)
    assert parts["rank"].item() == pytest.approx(0.2)
    assert parts["success"].item() == pytest.approx(0.16)
    assert parts["loss"].item() == pytest.approx(0.2 + 10 * 0.16)


def test_gradients_push_the_right_way():
    # frame 1 sketched above frame 0 but predicted below: the rank gradient lowers r0 and raises r1
    r = t64([0.6, 0.4]).requires_grad_()
    rank_loss(r, t64([0.1, 0.6])).backward()
    assert r.grad[0] > 0 and r.grad[1] < 0  # descent moves r0 down, r1 up
    r = t64([0.5, 0.8]).requires_grad_()
    success_loss(r, t64([0.95, 0.2])).backward()  # r0 too low for success, r1 too high for failure
    assert r.grad[0] < 0 and r.grad[1] > 0


# --- oracle ------------------------------------------------------------------------------------


def progress_curve(t: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A lift-like progress: approach with wiggles, then success (>= 0.95) from step 120."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0, 1, t)
    p = np.clip(0.8 * x + 0.05 * np.sin(20 * x) + 0.01 * rng.standard_normal(t), 0, 0.94)
    success = np.arange(t) >= 120
    p[success] = 0.95 + 0.05 * rng.uniform(size=success.sum())
    return p.astype(np.float32), success


def test_oracle_range_shape_and_determinism():
    p, success = progress_curve()
    s = oracle_sketch(p, "ep-a", "oracle-0", success)
    assert s.dtype == np.float32 and s.shape == p.shape
    assert ((s >= 0) & (s <= 1)).all()
    np.testing.assert_array_equal(s, oracle_sketch(p, "ep-a", "oracle-0", success))
    assert not np.array_equal(s, oracle_sketch(p, "ep-b", "oracle-0", success))  # jitter per episode
    # successful steps in the green area, the others below it
    assert (s[success] > GREEN_AREA).all() and (s[~success] < GREEN_AREA).all()
    with pytest.raises(ValueError):
        oracle_sketch(np.array([0.1, np.nan]), "ep-a", 0)


@pytest.mark.parametrize("annotator", ["oracle-0", "oracle-1", "oracle-2", 7])
def test_oracle_preserves_order_within_an_episode(annotator):
    p, success = progress_curve(seed=1)
    style = annotator_style(annotator)
    s = oracle_sketch(p, "ep-order", annotator, success).astype(np.float64)
    # unsuccessful steps: order kept wherever the warped values differ by more than the jitter can undo
    idx = np.flatnonzero(~success)
    warped = (style.ceiling - style.floor) * p[idx].astype(np.float64) ** style.gamma
    gap = warped[:, None] - warped[None, :]
    clear = gap > 2 * style.jitter + 1e-6
    assert clear.sum() > 1000  # the check has teeth
    assert (s[idx][:, None] > s[idx][None, :])[clear].all()
    # successful steps likewise, on their own scale
    jdx = np.flatnonzero(success)
    frac = (p[jdx].astype(np.float64) - 0.95) / 0.05 * (1 - style.jitter - style.green_floor)
    clear = (frac[:, None] - frac[None, :]) > 2 * style.jitter + 1e-6
    assert (s[jdx][:, None] > s[jdx][None, :])[clear].all()
    # and every successful step above every unsuccessful one
    assert s[jdx].min() > s[idx].max()


def test_annotators_agree_on_order_not_on_scale():
    p, success = progress_curve(seed=2)
    sketches = oracle_sketches(p, "ep-scale", ("oracle-0", "oracle-1", "oracle-2"), success)
    below = ~success
    # order: sketches of any two annotators are almost perfectly rank-correlated
    for a in sketches:
        for b in sketches:
            ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
            assert np.corrcoef(ra, rb)[0, 1] > 0.95
    # scale: the unsuccessful part's top and range differ between annotators by far more than jitter
    tops = [float(s[below].max()) for s in sketches]
    ranges = [float(np.ptp(s[below])) for s in sketches]
    assert max(tops) - min(tops) > 0.05 or max(ranges) - min(ranges) > 0.05
    styles = [annotator_style(a) for a in ("oracle-0", "oracle-1", "oracle-2")]
    assert len({(round(st.floor, 3), round(st.ceiling, 3), round(st.gamma, 3)) for st in styles}) == 3


def test_oracle_without_success_uses_the_progress_level():
    p = np.array([0.0, 0.5, 0.94, 0.96, 1.0], np.float32)
    s = oracle_sketch(p, "ep-c", 0)
    assert (s[:3] < GREEN_AREA).all() and (s[3:] > GREEN_AREA).all()
