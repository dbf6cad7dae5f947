"""In-Context Preference Optimisation (section 6.1; eqs. 9 and 11)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def icpo_loss(
    logp_a: torch.Tensor,
    logp_b: torch.Tensor,
    label: torch.Tensor,
    beta: float,
    lam: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 9 as a loss: ``-mean log sigmoid(beta * (log T(a+|s,D) - lam * log T(a-|s,D)))``.

    The uniform reference policy's terms cancel (section 6.1). ``logp_a``/``logp_b`` ``(B, H)`` are
    log-probabilities of the pair's two actions, ``label`` ``(B, H)`` is 1 where ``a`` is preferred, 0
    where ``b`` is; a soft label y (a teacher's tie: 0.5) weighs the two orders, ``y * loss(a over b) +
    (1 - y) * loss(b over a)`` (the cross-entropy form of eq. 9, equal to it on hard labels).
    ``mask`` (``(B, H)`` bool) drops steps from the mean; we drop pairs whose two actions coincide,
    which carry no preference information, and pairs the teacher skipped.
    """
    if not (logp_a.shape == logp_b.shape == label.shape):
        raise ValueError(f"shapes differ: {logp_a.shape}, {logp_b.shape}, {label.shape}")
    y = label.to(logp_a.dtype)
    a_over_b = -F.logsigmoid(beta * (logp_a - lam * logp_b))  # (B, H)
    b_over_a = -F.logsigmoid(beta * (logp_b - lam * logp_a))
    per_step = y * a_over_b + (1 - y) * b_over_a  # (B, H)
    return _masked_mean(per_step, mask)


def icpo_gaussian_loss(
    mean: torch.Tensor,
    action_pos: torch.Tensor,
    action_neg: torch.Tensor,
    beta: float,
    gamma: float,
    lam: float = 1.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 11: ICPO with a Gaussian policy N(a; mean, gamma I) of fixed covariance.

    ``log N(a) = -||a - mean||^2 / (2 gamma) + const``, so eq. 8 with a uniform reference becomes
    ``-log sigmoid(beta / (2 gamma) * (||a- - mean||^2 - lam * ||a+ - mean||^2))`` (constants cancel
    for ``lam = 1``; ``lam`` scales the preferred term as in appendix L's Meta-World ablation).
    Shapes: mean/action_pos/action_neg ``(B, H, act_dim)``.
    """
    if not (mean.shape == action_pos.shape == action_neg.shape):
        raise ValueError(f"shapes differ: {mean.shape}, {action_pos.shape}, {action_neg.shape}")
    if gamma <= 0:
        raise ValueError(f"gamma must be > 0, got {gamma}")
    d_pos = (action_pos - mean).pow(2).sum(-1)  # (B, H)
    d_neg = (action_neg - mean).pow(2).sum(-1)
    per_step = -F.logsigmoid(beta / (2 * gamma) * (d_neg - lam * d_pos))
    return _masked_mean(per_step, mask)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)
