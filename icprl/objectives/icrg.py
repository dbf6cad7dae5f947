"""ICRG (section 6.2) and DIT (appendix J) as small pure functions."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pair_reward_loss(reward_pos: torch.Tensor, reward_neg: torch.Tensor) -> torch.Tensor:
    """Eq. 10 as a loss: ``-mean log sigmoid(sum_h R(s+_h, a+_h) - sum_h R(s-_h, a-_h))``.

    ``reward_pos`` / ``reward_neg`` ``(B, H)``: estimated rewards along the preferred and the
    non-preferred trajectory of each pair."""
    if reward_pos.shape != reward_neg.shape:
        raise ValueError(f"shapes differ: {tuple(reward_pos.shape)} vs {tuple(reward_neg.shape)}")
    return -F.logsigmoid(reward_pos.sum(-1) - reward_neg.sum(-1)).mean()


def returns_to_go(rewards: torch.Tensor, discount: float) -> torch.Tensor:
    """G_h = sum_{h' >= h} discount^(h' - h) r_h' along the last axis (eq. 12's targets)."""
    out = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for h in range(rewards.shape[-1] - 1, -1, -1):
        running = rewards[..., h] + discount * running
        out[..., h] = running
    return out


def value_loss(q: torch.Tensor, v: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 12: squared errors of Q(s, a) and V(s) against the returns-to-go, averaged over steps."""
    return ((q - target) ** 2 + (v - target) ** 2).mean()


def dit_weights(advantage: torch.Tensor, eta: float, clip: float) -> torch.Tensor:
    """Eq. 14's weights exp(A / eta), normalised to mean 1 over all entries, then clipped at ``clip``.

    The paper leaves them unnormalised; exp of an advantage a few units large already dominates a batch
    (and overflows at worse), so we divide by the mean (computed stably through logsumexp) and clip."""
    if eta <= 0 or clip <= 0:
        raise ValueError(f"eta and clip must be > 0, got {eta}, {clip}")
    z = advantage / eta
    log_w = z - (torch.logsumexp(z.flatten(), 0) - torch.log(torch.tensor(float(z.numel()))))
    return log_w.exp().clamp(max=clip)


def weighted_nll(logits: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Eq. 14 as a loss: ``-mean w * log T(a | s, D)``; logits ``(B, Q, A)``, actions/weights ``(B, Q)``."""
    logp = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    return -(weights * logp).mean()


def weighted_gaussian_nll(
    mean: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Eq. 14 for a Gaussian policy N(a; mean, gamma I): ``mean w * ||a - mean||^2 / (2 gamma)`` (the
    negative log-likelihood up to a constant); mean/actions ``(B, Q, d)``, weights ``(B, Q)``."""
    if mean.shape != actions.shape or weights.shape != mean.shape[:-1]:
        raise ValueError(f"shapes disagree: means {tuple(mean.shape)}, actions {tuple(actions.shape)}, "
                         f"weights {tuple(weights.shape)}")  # fmt: skip
    if gamma <= 0:
        raise ValueError(f"gamma must be > 0, got {gamma}")
    return (weights * (actions - mean).pow(2).sum(-1)).mean() / (2 * gamma)
