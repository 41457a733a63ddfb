"""`flywheel bench online` (issue 18, item 5) and the overhead taken out of the update for it.

The bench's bare baseline must make exactly the network passes of an update, or its ratio means
nothing; the update's bookkeeping on parameter lists (L2 as its gradient, the clip, Polyak) must be the
maths of `learner.online.losses` and torch it replaced; the sum tree's batched set must keep every
internal node the sum of its children.
"""

from __future__ import annotations

import collections
import copy
import json

import numpy as np
import pytest
import torch

from learner.online import losses as L
from learner.online.bench import bare_batch, bare_passes, filled_trainer
from learner.online.config import METHODS, method_config
from learner.online.replay import SumTree, concat_samples
from learner.online.sac import QNetwork, add_l2_gradient, clip_grad_norm, polyak


def _count_passes(learner, run) -> tuple[collections.Counter, collections.Counter]:
    """(network, batch size, with gradient, its parameters' too) of every forward pass of the learner's
    networks, and the steps of every optimiser, while `run()` runs."""
    passes, steps = collections.Counter(), collections.Counter()
    networks = {"actor": learner.actor, "target_actor": learner.target_actor, "value": learner.value,
                "target_value": learner.target_value}
    networks.update({f"critic{i}": q for i, q in enumerate(learner.critics)})
    networks.update({f"target_critic{i}": q for i, q in enumerate(learner.target_critics)})
    handles = []
    for name, net in networks.items():
        if net is not None:
            handles.append(net.register_forward_hook(
                lambda m, args, _out, name=name: passes.update([(name, args[0].shape[0], torch.is_grad_enabled(),
                                                                  next(m.parameters()).requires_grad)])))
    optimisers = {"critic": learner.critic_opt, "actor": learner.actor_opt, "alpha": getattr(learner, "alpha_opt", None),
                  "value": getattr(learner, "value_opt", None)}
    for name, opt in optimisers.items():
        if opt is not None:
            handles.append(opt.register_step_post_hook(lambda *_a, name=name: steps.update([name])))
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    return passes, steps


@pytest.mark.parametrize("method", METHODS)
def test_bare_passes_are_the_updates_network_passes(method):
    config = method_config(method, hidden_dims=(8,), batch_size=8, replay_capacity=2048)
    trainer = filled_trainer(config, transitions=500)
    sample = concat_samples([s for _, s in trainer.sample_batch()])
    assert sample.is_demo.any()  # BC's passes only happen on a batch with demonstrations
    learner, bare = trainer.learner, copy.deepcopy(trainer.learner)
    passes, steps = _count_passes(learner, lambda: learner.update(sample))
    bare_counts = _count_passes(bare, lambda: bare_passes(bare, *bare_batch(bare, sample)))
    assert (passes, steps) == bare_counts
    sac = method.startswith("sac")
    assert steps["alpha"] == sac and steps["value"] == (sac and config.sail_weight > 0)  # SAIL's V: SAC only
    # with the n-step loss the bootstrap passes see next and n-step states: 2B
    assert passes[("target_critic0", 16 if config.n_step_weight > 0 else 8, False, False)] >= 1
    # the critics in the actor's step: a gradient for the actions, none for their own parameters
    assert passes[("critic0", 8, True, False)] >= 1 and passes[("critic0", 8, True, True)] == 1


def test_l2_gradient_is_the_penalty_terms_gradient():
    torch.manual_seed(0)
    q = QNetwork(3, 2, (5, 4))
    obs, action = torch.randn(6, 3), torch.randn(6, 2)
    weights = [p for p in q.parameters() if p.dim() >= 2]
    # reference: autograd through loss + lambda * losses.l2_penalty (the update before issue 18)
    (q(obs, action).pow(2).mean() + 0.01 * L.l2_penalty(q)).backward()
    reference = [p.grad.clone() for p in q.parameters()]
    q.zero_grad()
    q(obs, action).pow(2).mean().backward()
    add_l2_gradient(weights, 0.01)
    for got, want in zip((p.grad for p in q.parameters()), reference):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    # biases untouched; a weight with no gradient gets the penalty's alone: 2 * 0.5 * W
    net = torch.nn.Linear(2, 2)
    add_l2_gradient([net.weight], 0.5)
    assert torch.equal(net.weight.grad, net.weight.detach()) and net.bias.grad is None
    add_l2_gradient([net.weight], 0.0)  # off: nothing added
    assert torch.equal(net.weight.grad, net.weight.detach())


@pytest.mark.parametrize("max_norm", [1e-3, 1e3])  # clipped, and not
def test_clip_grad_norm_is_torchs_bit_for_bit(max_norm):
    torch.manual_seed(1)
    a, b = QNetwork(3, 2, (5,)), QNetwork(3, 2, (5,))
    b.load_state_dict(a.state_dict())
    obs = torch.randn(4, 3).abs()
    for net in (a, b):
        net(obs, torch.ones(4, 2)).sum().backward()
    torch.nn.utils.clip_grad_norm_(a.parameters(), max_norm)
    clip_grad_norm(list(b.parameters()), max_norm)
    assert all(torch.equal(pa.grad, pb.grad) for pa, pb in zip(a.parameters(), b.parameters()))


def test_polyak_is_losses_polyak_update_bit_for_bit():
    torch.manual_seed(2)
    online, t1 = QNetwork(3, 2, (5,)), QNetwork(3, 2, (5,))
    t2 = copy.deepcopy(t1)
    L.polyak_update(t1, online, 0.005)
    polyak(list(t2.parameters()), list(online.parameters()), 0.005)
    assert all(torch.equal(x, y) for x, y in zip(t1.parameters(), t2.parameters()))


def test_sum_tree_batched_set_last_write_wins_and_nodes_are_sums():
    tree = SumTree(6)                                        # 8 leaves, depth 3
    tree.set(np.array([0, 1, 2, 3, 4, 5]), np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    assert tree.total == 21.0
    tree.set(np.array([2, 5, 2]), np.array([10.0, 0.5, 7.0]))  # index 2 twice: the last value (7) stays
    assert tree.get(np.arange(6)).tolist() == [1.0, 2.0, 7.0, 4.0, 5.0, 0.5]
    assert tree.total == 19.5                                # 1 + 2 + 7 + 4 + 5 + 0.5
    # prefix search over the new values: [0, 1) -> 0, [1, 3) -> 1, [3, 10) -> 2, ..., [19, 19.5) -> 5
    assert tree.find(np.array([0.5, 2.9, 3.0, 9.99, 10.0, 19.2])).tolist() == [0, 1, 2, 2, 3, 5]
    tree.set(np.array([], np.int64), np.array([]))           # nothing to set: unchanged
    assert tree.total == 19.5
    rng = np.random.default_rng(0)
    big = SumTree(1000)
    for _ in range(50):
        big.set(rng.integers(0, 1000, 64), rng.random(64))
    inner = big._tree[1:big._size]
    children = big._tree[2:2 * big._size:2] + big._tree[3:2 * big._size:2]
    assert np.array_equal(inner, children)                  # every node exactly the sum of its two children


def test_bench_online_prints_json_last(capsys):
    from deploy.cli import main

    threads = torch.get_num_threads()
    try:
        assert main(["bench", "online", "--method", "ddpg-stir2", "--updates", "3", "--chunk", "1", "--hidden", "16,16",
                     "--transitions", "500"]) == 0
    finally:
        torch.set_num_threads(threads)
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["name"] == "online" and last["method"] == "ddpg-stir2" and last["updates"] == 3
    assert last["bare_updates_per_s"] > 0 and last["updates_per_s"] > 0 and last["ratio"] > 0
    assert set(last["ms_per_update"]) == {"bare", "update_work", "replay"}
