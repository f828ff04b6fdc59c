from __future__ import annotations

import pytest
import torch

from graspbag.model.losses import (
    draw_targets,
    hindsight_loss,
    hindsight_weights,
    hypothesis_dropout,
    per_hypothesis_l2,
)


def test_l2_per_hypothesis_by_hand() -> None:
    target = torch.zeros(1, 2, 2)
    target[0, 0, 0] = 1.0
    pred = torch.zeros(1, 3, 2, 2)
    pred[0, 1, 0, 0] = 1.0  # exact
    pred[0, 2] = 1.0  # three pixels off by 1
    assert per_hypothesis_l2(pred, target).tolist() == [[1.0, 0.0, 3.0]]


def test_hindsight_by_hand() -> None:
    # Losses 1, 0, 3: the winner is hypothesis 1; eps = 0.05 shared by the other two.
    target = torch.zeros(1, 2, 2)
    target[0, 0, 0] = 1.0
    pred = torch.zeros(1, 3, 2, 2, requires_grad=True)
    with torch.no_grad():
        pred[0, 1, 0, 0] = 1.0
        pred[0, 2] = 1.0
    loss = hindsight_loss(pred, target, epsilon=0.05)
    assert loss.item() == pytest.approx(0.95 * 0 + 0.025 * 1 + 0.025 * 3)
    loss.backward()
    assert pred.grad is not None
    # The winner's gradient is scaled by 1 - eps, the others' by eps / 2.
    assert pred.grad[0, 2, 1, 1].item() == pytest.approx(0.025 * 2 * 1.0)
    assert pred.grad[0, 0, 0, 0].item() == pytest.approx(0.025 * 2 * -1.0)


def test_dropout_moves_the_argmin_to_the_survivors() -> None:
    losses = torch.tensor([[1.0, 0.0, 3.0, 2.0]])
    alive = torch.tensor([[True, False, True, True]])
    w = hindsight_weights(losses, alive, 0.05)
    assert w[0].tolist() == pytest.approx([0.95, 0.0, 0.025, 0.025])
    only = hindsight_weights(losses, torch.tensor([[False, False, True, False]]), 0.05)
    assert only.tolist() == [[0.0, 0.0, 1.0, 0.0]]


def test_single_hypothesis_is_plain_l2() -> None:
    pred = torch.ones(2, 1, 3, 3)
    target = torch.zeros(2, 3, 3)
    assert hindsight_loss(pred, target).item() == pytest.approx(9.0)


def test_hypothesis_dropout_never_drops_everything() -> None:
    g = torch.Generator().manual_seed(0)
    alive = hypothesis_dropout(1000, 3, 0.9, g)
    assert alive.any(dim=1).all()
    assert 0.05 < alive.float().mean().item() < 0.45
    assert hypothesis_dropout(4, 1, 0.5).all()
    assert (
        hypothesis_dropout(2000, 5, 0.05, torch.Generator().manual_seed(1)).float().mean() - 0.95
    ).abs() < 0.02


def test_draw_targets_stays_within_each_count() -> None:
    targets = torch.arange(3 * 4).float().view(3, 4, 1, 1).expand(3, 4, 2, 2).contiguous()
    counts = torch.tensor([1, 2, 4])
    g = torch.Generator().manual_seed(0)
    seen: dict[int, set[int]] = {0: set(), 1: set(), 2: set()}
    for _ in range(200):
        drawn = draw_targets(targets, counts, g)[:, 0, 0]
        for b in range(3):
            seen[b].add(int(drawn[b].item()) - 4 * b)
    assert seen == {0: {0}, 1: {0, 1}, 2: {0, 1, 2, 3}}
