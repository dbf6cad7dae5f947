"""The dueling-bandit policy T(a | D): comparisons only, no query state (appendix K.1)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from icprl.config import ModelConfig
from icprl.datasets.loader import soft_labels
from icprl.models.transformer import ContextQueryTransformer


class BanditPolicy(nn.Module):
    """Context token per comparison ``[1hot(a), 1hot(a'), y, 1hot(winner) - 1hot(loser)]``; every query
    token is the same learned embedding (there is no state), so query k differs from query j only in
    the prefix it may see.

    The last block re-encodes (a, a', y) without adding information (it is zero when a = a'): it makes
    "net wins per arm" a plain average over tokens, which attention computes in one step.
    ``winner_features=False`` keeps the raw triple only.
    """

    def __init__(self, n_arms: int, horizon: int, cfg: ModelConfig, winner_features: bool = True):
        super().__init__()
        self.n_arms, self.horizon, self.winner_features = n_arms, horizon, winner_features
        dim = (3 if winner_features else 2) * n_arms + 1
        self.net = ContextQueryTransformer(cfg, dim, 1, max_context=horizon)
        self.head = nn.Linear(cfg.n_embd, n_arms)

    def context_tokens(self, first: torch.Tensor, second: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """``(B, H, 3K + 1)`` (or ``2K + 1``) from arms ``(B, H)`` long and labels ``(B, H)``."""
        k = self.n_arms
        a, b, y = F.one_hot(first, k).float(), F.one_hot(second, k).float(), soft_labels(label)[..., None]
        parts = [a, b, y]
        if self.winner_features:
            parts.append((2 * y - 1) * (a - b))  # +1 on the winner, -1 on the loser, 0 on a tie
        return torch.cat(parts, -1)

    def forward(self, tokens: torch.Tensor, visible: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """Logits ``(B, Q, K)``, one query per row of ``visible`` ``(Q, H)``; comparisons the teacher
        skipped (``keep`` ``(B, H)`` False) are left out."""
        query = tokens.new_zeros(tokens.shape[0], visible.shape[0], 1)  # (B, Q, 1)
        return self.head(self.net(tokens, query, visible, keep))
