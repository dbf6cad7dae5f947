"""The T-PRL transformers for DarkRoom: the in-context reward estimator R_psi (Figure 5), DIT's Q and
V transformers (Figure 6) and DP²T's pair-conditioned policy. All are :class:`ContextQueryTransformer`
with their own tokens; every query sees the whole context.

Step features ``x(s, a, s') = [1hot(x), 1hot(y), 1hot(a), 1hot(x'), 1hot(y')]``.
- R_psi: context = the preferred trajectory's steps, then the non-preferred one's. The two *separate
  embedding modules* are realised as one linear layer over ``[x, 0]`` (preferred) and ``[0, x]``
  (non-preferred), which is exactly two independent linear embeddings. Query ``[f(s), 1hot(a)]``.
- Q / V: context = a reward-labelled trajectory ``[x, r_hat]`` of the same task; query
  ``[f(s), 1hot(a), t / H]`` (Q) or ``[f(s), t / H]`` (V): returns-to-go depend on the time left.
- DP²T (T-PRL): context = both trajectories, each step ``[x, 1[this trajectory is preferred]]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from icprl.config import ModelConfig
from icprl.models.transformer import ContextQueryTransformer, full_visible


def cell_features(obs: torch.Tensor, size: int) -> torch.Tensor:
    cells = obs.long()
    return torch.cat([F.one_hot(cells[..., 0], size), F.one_hot(cells[..., 1], size)], -1).float()


def step_features(obs, action, next_obs, size: int, n_actions: int) -> torch.Tensor:
    return torch.cat(
        [cell_features(obs, size), F.one_hot(action.long(), n_actions).float(), cell_features(next_obs, size)], -1
    )


def sa_features(obs, action, size: int, n_actions: int) -> torch.Tensor:
    return torch.cat([cell_features(obs, size), F.one_hot(action.long(), n_actions).float()], -1)


class RewardEstimator(nn.Module):
    def __init__(self, size: int, n_actions: int, horizon: int, cfg: ModelConfig):
        super().__init__()
        self.size, self.n_actions, self.horizon = size, n_actions, horizon
        self.step_dim = 4 * size + n_actions
        self.net = ContextQueryTransformer(cfg, 2 * self.step_dim, 2 * size + n_actions, max_context=2 * horizon)
        self.head = nn.Linear(cfg.n_embd, 1)

    def context_tokens(self, pos: tuple[torch.Tensor, ...], neg: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """``pos`` / ``neg`` = (obs, action, next_obs) of the preferred / non-preferred trajectory."""
        xp = step_features(*pos, self.size, self.n_actions)
        xn = step_features(*neg, self.size, self.n_actions)
        zeros = torch.zeros_like(xp)
        return torch.cat([torch.cat([xp, zeros], -1), torch.cat([zeros, xn], -1)], 1)  # (B, 2H, 2 step_dim)

    def forward(self, tokens: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Estimated rewards ``(B, Q)`` of query pairs ``obs (B, Q, 2)``, ``action (B, Q)``."""
        query = sa_features(obs, action, self.size, self.n_actions)
        visible = full_visible(query.shape[1], tokens.shape[1], tokens.device)
        return self.head(self.net(tokens, query, visible))[..., 0]


class ValueNet(nn.Module):
    """DIT's Q (``with_action=True``) or V transformer over a reward-labelled context trajectory."""

    def __init__(self, size: int, n_actions: int, horizon: int, cfg: ModelConfig, with_action: bool):
        super().__init__()
        self.size, self.n_actions, self.horizon, self.with_action = size, n_actions, horizon, with_action
        ctx_dim = 4 * size + n_actions + 1
        q_dim = 2 * size + (n_actions if with_action else 0) + 1
        self.net = ContextQueryTransformer(cfg, ctx_dim, q_dim, max_context=horizon)
        self.head = nn.Linear(cfg.n_embd, 1)

    def context_tokens(self, obs, action, next_obs, reward) -> torch.Tensor:
        return torch.cat([step_features(obs, action, next_obs, self.size, self.n_actions), reward[..., None]], -1)

    def forward(self, tokens: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Values ``(B, H)`` at every step of a query trajectory ``obs (B, H, 2)`` (and its actions)."""
        h = obs.shape[1]
        t = (torch.arange(h, device=obs.device, dtype=torch.float32) / self.horizon).expand(obs.shape[0], h)
        parts = [cell_features(obs, self.size)]
        if self.with_action:
            parts.append(F.one_hot(action.long(), self.n_actions).float())
        query = torch.cat([*parts, t[..., None]], -1)
        return self.head(self.net(tokens, query, full_visible(h, tokens.shape[1], tokens.device)))[..., 0]


class PairPolicy(nn.Module):
    """DP²T for T-PRL: T(a | s, (tau1, tau2, y))."""

    def __init__(self, size: int, n_actions: int, horizon: int, cfg: ModelConfig):
        super().__init__()
        self.size, self.n_actions, self.horizon = size, n_actions, horizon
        self.net = ContextQueryTransformer(cfg, 4 * size + n_actions + 1, 2 * size, max_context=2 * horizon)
        self.head = nn.Linear(cfg.n_embd, n_actions)

    def context_tokens(self, first: tuple[torch.Tensor, ...], second: tuple[torch.Tensor, ...], label) -> torch.Tensor:
        """``first`` / ``second`` = (obs, action, next_obs); ``label (B,)`` 1 where ``first`` is preferred."""
        x1 = step_features(*first, self.size, self.n_actions)
        x2 = step_features(*second, self.size, self.n_actions)
        y = label.float()[:, None, None]
        return torch.cat(
            [
                torch.cat([x1, y.expand(-1, x1.shape[1], 1)], -1),
                torch.cat([x2, (1 - y).expand(-1, x2.shape[1], 1)], -1),
            ],
            1,
        )

    def forward(self, tokens: torch.Tensor, query_obs: torch.Tensor) -> torch.Tensor:
        visible = full_visible(query_obs.shape[1], tokens.shape[1], tokens.device)
        return self.head(self.net(tokens, cell_features(query_obs, self.size), visible))

    def encode_context(self, tokens: torch.Tensor):
        return self.net.encode_context(tokens)

    def logits_cached(self, cache, query_obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.net.query_cached(cache, cell_features(query_obs, self.size)))
