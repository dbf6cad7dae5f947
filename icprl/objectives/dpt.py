"""DPT / DP²T supervised pretraining (eq. 1)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def dpt_loss(logits: torch.Tensor, optimal_actions: torch.Tensor) -> torch.Tensor:
    """Eq. 1 as a loss: mean over batch and query positions of ``-log T(a* | s_query, D[:k])``.

    logits ``(B, Q, A)``, optimal_actions ``(B, Q)`` long. DPT and DP²T share it; they differ only in
    the context (rewards vs preferences).
    """
    if logits.ndim != 3 or optimal_actions.shape != logits.shape[:2]:
        raise ValueError(f"logits {tuple(logits.shape)} and labels {tuple(optimal_actions.shape)} disagree")
    return F.cross_entropy(logits.flatten(0, 1), optimal_actions.flatten())


def dpt_gaussian_loss(mean: torch.Tensor, optimal_actions: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 1 for a Gaussian policy N(a; mean, gamma I): ``||a* - mean||^2 / (2 gamma)`` averaged over
    batch and queries (the negative log-likelihood up to a constant). Shapes ``(B, Q, act_dim)``."""
    if mean.shape != optimal_actions.shape:
        raise ValueError(f"means {tuple(mean.shape)} and labels {tuple(optimal_actions.shape)} disagree")
    if gamma <= 0:
        raise ValueError(f"gamma must be > 0, got {gamma}")
    return (optimal_actions - mean).pow(2).sum(-1).mean() / (2 * gamma)
