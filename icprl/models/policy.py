"""Transformer policies T(a | s, D) with a discrete action head, for I-PRL and DPT contexts.

Tokens (one per context step, as in DPT): I-PRL ``[f(s), 1hot(a), 1hot(a'), y, f(s')]``;
DPT ``[f(s), 1hot(a), r, f(s')]``; query ``f(s)``. ``f`` is the environment's observation feature
(DarkRoom: one-hot x then one-hot y).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from icprl.config import ModelConfig
from icprl.datasets.loader import ContextBatch, soft_labels
from icprl.models.transformer import ContextQueryTransformer


@dataclass(frozen=True)
class PolicySpec:
    """What a policy is built from besides its :class:`ModelConfig` (saved in checkpoints)."""

    context_kind: Literal["iprl", "dpt"]
    grid_size: int
    n_actions: int
    horizon: int


class DiscretePolicy(nn.Module):
    def __init__(self, spec: PolicySpec, cfg: ModelConfig):
        super().__init__()
        self.spec = spec
        f, a = 2 * spec.grid_size, spec.n_actions
        ctx_dim = 2 * f + (2 * a + 1 if spec.context_kind == "iprl" else a + 1)
        self.net = ContextQueryTransformer(cfg, ctx_dim, f, max_context=spec.horizon)
        self.head = nn.Linear(cfg.n_embd, a)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` cells -> ``(..., 2 * size)`` one-hot features."""
        cells = obs.long()
        n = self.spec.grid_size
        return torch.cat([F.one_hot(cells[..., 0], n), F.one_hot(cells[..., 1], n)], dim=-1).float()

    def context_tokens(self, b: ContextBatch) -> torch.Tensor:
        """``(B, H, ctx_dim)`` tokens of a batch of contexts."""
        a = self.spec.n_actions
        parts = [self.features(b.obs)]
        if self.spec.context_kind == "iprl":
            assert b.action_a is not None and b.action_b is not None and b.label is not None
            y = soft_labels(b.label)[..., None]
            parts += [F.one_hot(b.action_a, a).float(), F.one_hot(b.action_b, a).float(), y]
        else:
            assert b.action is not None and b.reward is not None
            parts += [F.one_hot(b.action, a).float(), b.reward[..., None]]
        parts.append(self.features(b.next_obs))
        return torch.cat(parts, dim=-1)

    def forward(
        self, tokens: torch.Tensor, query_obs: torch.Tensor, visible: torch.Tensor, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Logits ``(B, Q, n_actions)`` for query cells ``(B, Q, 2)`` given context tokens (of which the
        steps ``keep`` ``(B, H)`` allows, :func:`~icprl.datasets.loader.kept_steps`: skipped pairs dropped)."""
        h = self.net(tokens, self.features(query_obs), visible, keep)  # (B, Q, E)
        return self.head(h)

    def encode_context(
        self, tokens: torch.Tensor, keep: torch.Tensor | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return self.net.encode_context(tokens, keep)

    def logits_cached(
        self, cache: list[tuple[torch.Tensor, torch.Tensor]], query_obs: torch.Tensor, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Same as ``forward`` with the whole context visible, from :meth:`encode_context`'s cache."""
        return self.head(self.net.query_cached(cache, self.features(query_obs), keep))
