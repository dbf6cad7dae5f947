"""Transformer policy with a Gaussian action head of fixed covariance, N(a; T(s, D), gamma I)
(appendix G.1), for continuous control (Meta-World).

Tokens per context step: I-PRL ``[s, a, a', y, s']``; DPT ``[s, a, r, s']``; query ``s``.
Observations are standardised with the pretraining data's statistics and may be masked (both kept
as buffers, so a checkpoint carries them); the mean action is squashed by tanh into the action box
[-1, 1].
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import nn

from icprl.config import ModelConfig
from icprl.models.transformer import ContextQueryTransformer


def obs_statistics(obs: Any, obs_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-entry mean and (unbiased) std of ``obs`` ``(..., obs_dim)``; constant entries get std 1.

    ``obs`` is a tensor, an on-disk column (:class:`~icprl.store.columns.Column`, read in chunks) or a
    sequence of either; the sums run in float64 chunk by chunk, so a table larger than memory works."""
    parts = obs if isinstance(obs, list | tuple) else [obs]
    n, s1, s2 = 0, torch.zeros(obs_dim, dtype=torch.float64), torch.zeros(obs_dim, dtype=torch.float64)
    shift = None
    for part in parts:
        for chunk in part.chunks() if hasattr(part, "chunks") else [part]:
            flat = chunk.reshape(-1, obs_dim).to(torch.float64)
            if shift is None and len(flat):
                shift = flat[0].clone()  # sums of deviations from a sample: no cancellation
            if shift is not None:
                d = flat - shift
                n, s1, s2 = n + len(flat), s1 + d.sum(0), s2 + (d * d).sum(0)
    if n < 2 or shift is None:
        raise ValueError(f"observation statistics need at least 2 observations, got {n}")
    mean = s1 / n
    std = ((s2 - n * mean * mean) / (n - 1)).clamp(min=0).sqrt()
    mean, std = (mean + shift).float(), std.float()
    return mean, torch.where(std > 1e-6, std, torch.ones_like(std))


def add_obs_buffers(module: nn.Module, obs_dim: int, obs_mask: torch.Tensor | None) -> None:
    """The buffers ``obs_mean``, ``obs_std`` (identity until fitted) and ``obs_mask`` (which entries
    the model sees) of a module over boxes: saved in its state dict, so they travel in checkpoints."""
    module.register_buffer("obs_mean", torch.zeros(obs_dim))
    module.register_buffer("obs_std", torch.ones(obs_dim))
    module.register_buffer("obs_mask", torch.ones(obs_dim) if obs_mask is None else obs_mask.float())


def fit_obs_buffers(module: nn.Module, obs: torch.Tensor, obs_dim: int) -> None:
    """Set ``module``'s ``obs_mean`` / ``obs_std`` to the statistics of ``obs`` (:func:`obs_statistics`)."""
    mean, std = obs_statistics(obs, obs_dim)
    module.obs_mean.copy_(mean)  # type: ignore[operator]
    module.obs_std.copy_(std)  # type: ignore[operator]


class GaussianPolicy(nn.Module):
    def __init__(
        self,
        context_kind: Literal["iprl", "dpt"],
        obs_dim: int,
        act_dim: int,
        horizon: int,
        cfg: ModelConfig,
        reward_scale: float = 1.0,
        obs_mask: torch.Tensor | None = None,
    ):
        super().__init__()
        self.context_kind, self.obs_dim, self.act_dim, self.horizon = context_kind, obs_dim, act_dim, horizon
        self.reward_scale = reward_scale
        ctx_dim = 2 * obs_dim + (2 * act_dim + 1 if context_kind == "iprl" else act_dim + 1)
        self.net = ContextQueryTransformer(cfg, ctx_dim, obs_dim, max_context=horizon)
        self.head = nn.Linear(cfg.n_embd, act_dim)
        self.obs_mean: torch.Tensor
        self.obs_std: torch.Tensor
        self.obs_mask: torch.Tensor
        add_obs_buffers(self, obs_dim, obs_mask)

    def set_normalisation(self, obs: torch.Tensor) -> None:
        """Standardise with the mean and std of ``obs`` ``(..., obs_dim)`` (constant entries: std 1)."""
        fit_obs_buffers(self, obs, self.obs_dim)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """Standardised observations; entries outside ``obs_mask`` are zeroed (never seen)."""
        return (obs - self.obs_mean) / self.obs_std * self.obs_mask

    def context_tokens(self, obs, next_obs, first=None, second=None, label=None, action=None, reward=None):
        """``(B, H, ctx_dim)`` tokens; pass the pair and label (I-PRL) or the action and reward (DPT)."""
        parts = [self.features(obs)]
        if self.context_kind == "iprl":
            parts += [first, second, label[..., None].float()]
        else:
            parts += [action, reward[..., None] * self.reward_scale]
        parts.append(self.features(next_obs))
        return torch.cat(parts, dim=-1)

    def forward(self, tokens: torch.Tensor, query_obs: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
        """Mean actions ``(B, Q, act_dim)`` in [-1, 1]."""
        return torch.tanh(self.head(self.net(tokens, self.features(query_obs), visible)))

    def encode_context(self, tokens: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return self.net.encode_context(tokens)

    def mean_cached(self, cache: list[tuple[torch.Tensor, torch.Tensor]], query_obs: torch.Tensor) -> torch.Tensor:
        """Same as ``forward`` with the whole context visible, from :meth:`encode_context`'s cache."""
        return torch.tanh(self.head(self.net.query_cached(cache, self.features(query_obs))))


def gaussian_tokens(core: GaussianPolicy, b: Any) -> torch.Tensor:
    """A Meta-World context's tokens: compared action pairs (I-PRL) or actions and rewards (DPT)."""
    if core.context_kind == "iprl":
        return core.context_tokens(b.obs, b.next_obs, first=b.first, second=b.second, label=b.label)
    return core.context_tokens(b.obs, b.next_obs, action=b.action, reward=b.reward)
