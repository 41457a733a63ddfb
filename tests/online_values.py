"""What the online agents' small training tests measure: Q of the demonstrations' goal transitions against
Q of random steps, before the first update and after a short run (tests/test_online_pve.py, test_online_pixels.py)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from learner.online.loop import OnlineLoop


def state_copy(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def goal_and_random_q(loop: OnlineLoop, q: Callable[[OnlineLoop, np.ndarray], float],
                      updates: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Run `loop` for `updates` updates; ((goal, random) before the first update, (goal, random) after), where
    goal is `q` of the initial buffer's demonstration transitions that end in the task's terminal (+100) and
    random of its non-demonstration, non-final steps."""
    start_training, at_start = loop.start_training, {}

    def start_and_measure() -> None:  # Q on the initial buffer, before the first update
        start_training()
        n, buf = len(loop.agent_buffer), loop.agent_buffer
        at_start["goal"] = np.flatnonzero(buf.final[:n] & buf.terminal[:n] & buf.is_demo[:n])
        at_start["random"] = np.flatnonzero(~buf.is_demo[:n] & ~buf.final[:n])
        at_start["q"] = q(loop, at_start["goal"]), q(loop, at_start["random"])

    loop.start_training = start_and_measure
    summary = loop.run(total_updates=updates)
    assert summary.updates == updates and summary.demo_episodes >= 4 and summary.history
    return at_start["q"], (q(loop, at_start["goal"]), q(loop, at_start["random"]))
