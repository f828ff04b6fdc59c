"""Training losses (paper Eq. 2 and Eq. 4), pure torch.

- ``L_m = ||G~_m - G||²`` summed over the map's pixels, per hypothesis.
- Soft hindsight meta-loss: the winner ``m* = argmin_m L_m`` (chosen without gradient) gets weight
  ``1 - ε``, every other hypothesis ``ε / (M - 1)``; ``ε = 0.05``.
- Hypothesis dropout: whole hypotheses are dropped per sample at a rate (0.05); the argmin and the ε
  share are taken over the surviving ones (the paper does not say; this is graspbag's documented
  choice). At least one hypothesis always survives.
"""

from __future__ import annotations

import torch


def per_hypothesis_l2(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``(B, M, H, W)`` predictions against ``(B, H, W)`` targets → ``(B, M)`` sums of squares."""
    return (pred.float() - target.float()[:, None]).pow(2).sum(dim=(2, 3))


def hypothesis_dropout(
    batch: int,
    hypotheses: int,
    rate: float,
    generator: torch.Generator | None = None,
    device: str | torch.device = "cpu",
) -> torch.Tensor:
    """``(B, M)`` bool mask of surviving hypotheses; never drops them all."""
    if rate <= 0 or hypotheses == 1:
        return torch.ones(batch, hypotheses, dtype=torch.bool, device=device)
    alive = torch.rand(batch, hypotheses, generator=generator).to(device) >= rate
    # A sample that lost every hypothesis keeps one drawn at random.
    keep = torch.randint(hypotheses, (batch,), generator=generator).to(device)
    none = ~alive.any(dim=1)
    alive[none, keep[none]] = True
    return alive


def hindsight_weights(losses: torch.Tensor, alive: torch.Tensor, epsilon: float) -> torch.Tensor:
    """``(B, M)`` weights: ``1 - ε`` for the surviving winner, ``ε / (alive - 1)`` for other survivors."""
    masked = torch.where(alive, losses.detach(), torch.full_like(losses, float("inf")))
    winner = masked.argmin(dim=1)
    n_alive = alive.sum(dim=1, keepdim=True).to(losses.dtype)
    others = torch.where(n_alive > 1, epsilon / (n_alive - 1).clamp_min(1), torch.zeros_like(n_alive))
    weights = torch.where(alive, others.expand_as(losses), torch.zeros_like(losses))
    win_weight = torch.where(
        n_alive[:, 0] > 1, torch.full_like(n_alive[:, 0], 1 - epsilon), torch.ones_like(n_alive[:, 0])
    )
    return weights.scatter(1, winner[:, None], win_weight[:, None])


def hindsight_loss(
    pred: torch.Tensor, target: torch.Tensor, epsilon: float = 0.05, alive: torch.Tensor | None = None
) -> torch.Tensor:
    """The soft hindsight meta-loss, averaged over the batch; with M = 1 it is plain L2."""
    losses = per_hypothesis_l2(pred, target)
    if alive is None:
        alive = torch.ones_like(losses, dtype=torch.bool)
    return (hindsight_weights(losses, alive, epsilon) * losses).sum(dim=1).mean()


def draw_targets(
    targets: torch.Tensor, counts: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """One ground-truth map per sample, drawn uniformly among its ``counts[b]`` maps of ``(B, K, H, W)``."""
    u = torch.rand(counts.shape[0], generator=generator)
    index = (u * counts.cpu().float()).long().clamp_max(counts.cpu() - 1).to(targets.device)
    return targets[torch.arange(targets.shape[0], device=targets.device), index]
