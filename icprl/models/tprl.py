"""The T-PRL transformers: the in-context reward estimator R_psi (Figure 5), DIT's Q and V
transformers (Figure 6) and DP²T's pair-conditioned policy. All are :class:`ContextQueryTransformer`
with their own tokens; every query sees the whole context.

A *step codec* turns states and actions into features, so the same models serve DarkRoom (one-hot
cells and actions, :class:`GridCodec`) and Meta-World (standardised, masked observations and raw
4-d actions, :class:`BoxCodec`). Step features ``x(s, a, s') = [f(s), g(a), f(s')]``.
- R_psi: context = the preferred trajectory's steps, then the non-preferred one's. The two *separate
  embedding modules* are realised as one linear layer over ``[x, 0]`` (preferred) and ``[0, x]``
  (non-preferred), which is exactly two independent linear embeddings. Query ``[f(s), g(a)]``.
- Q / V: context = a reward-labelled trajectory ``[x, r_hat]`` of the same task; query
  ``[f(s), g(a), t / H]`` (Q) or ``[f(s), t / H]`` (V): returns-to-go depend on the time left.
- DP²T (T-PRL): context = both trajectories, each step ``[x, 1[this trajectory is preferred]]``;
  discrete actions: logits; continuous: the tanh-squashed mean of N(a; T(s, D), gamma I).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from icprl.config import ModelConfig
from icprl.datasets.pairs import PairBatch
from icprl.models.gaussian import add_obs_buffers, fit_obs_buffers
from icprl.models.policy import PolicySpec
from icprl.models.transformer import ContextQueryTransformer, full_visible


def cell_features(obs: torch.Tensor, size: int) -> torch.Tensor:
    cells = obs.long()
    return torch.cat([F.one_hot(cells[..., 0], size), F.one_hot(cells[..., 1], size)], -1).float()


class GridCodec(nn.Module):
    """DarkRoom: one-hot x and y of a cell, one-hot actions. No parameters or buffers."""

    discrete = True

    def __init__(self, size: int, n_actions: int):
        super().__init__()
        self.size, self.n_actions = size, n_actions
        self.state_dim, self.action_dim = 2 * size, n_actions

    def state(self, obs: torch.Tensor) -> torch.Tensor:
        return cell_features(obs, self.size)

    def action(self, action: torch.Tensor) -> torch.Tensor:
        return F.one_hot(action.long(), self.n_actions).float()


class BoxCodec(nn.Module):
    """Continuous control: observations standardised with the pretraining data's statistics and
    masked (buffers, so a checkpoint carries them), actions as they are (in [-1, 1])."""

    discrete = False

    def __init__(self, obs_dim: int, act_dim: int, obs_mask: torch.Tensor | None = None):
        super().__init__()
        self.state_dim, self.action_dim = obs_dim, act_dim
        self.obs_mean: torch.Tensor
        self.obs_std: torch.Tensor
        self.obs_mask: torch.Tensor
        add_obs_buffers(self, obs_dim, obs_mask)

    def set_normalisation(self, obs: torch.Tensor) -> BoxCodec:
        """Standardise with the mean and std of ``obs`` ``(..., obs_dim)`` (constant entries: std 1)."""
        fit_obs_buffers(self, obs, self.state_dim)
        return self

    def state(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std * self.obs_mask

    def action(self, action: torch.Tensor) -> torch.Tensor:
        return action.float()


Codec = GridCodec | BoxCodec


def step_features(codec: Codec, obs, action, next_obs) -> torch.Tensor:
    return torch.cat([codec.state(obs), codec.action(action), codec.state(next_obs)], -1)


def step_dim(codec: Codec) -> int:
    return 2 * codec.state_dim + codec.action_dim


class RewardEstimator(nn.Module):
    def __init__(self, codec: Codec, horizon: int, cfg: ModelConfig):
        super().__init__()
        self.codec, self.horizon = codec, horizon
        d = step_dim(codec)
        self.net = ContextQueryTransformer(cfg, 2 * d, codec.state_dim + codec.action_dim, max_context=2 * horizon)
        self.head = nn.Linear(cfg.n_embd, 1)

    def context_tokens(self, pos: tuple[torch.Tensor, ...], neg: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """``pos`` / ``neg`` = (obs, action, next_obs) of the preferred / non-preferred trajectory."""
        xp, xn = step_features(self.codec, *pos), step_features(self.codec, *neg)
        zeros = torch.zeros_like(xp)
        return torch.cat([torch.cat([xp, zeros], -1), torch.cat([zeros, xn], -1)], 1)  # (B, 2H, 2 step_dim)

    def forward(self, tokens: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Estimated rewards ``(B, Q)`` of query pairs ``obs (B, Q, ...)``, ``action (B, Q[, d])``."""
        query = torch.cat([self.codec.state(obs), self.codec.action(action)], -1)
        visible = full_visible(query.shape[1], tokens.shape[1], tokens.device)
        return self.head(self.net(tokens, query, visible))[..., 0]

    def encode_context(self, tokens: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The context's per-layer keys and values, for :meth:`rewards_cached` (no gradients)."""
        return self.net.encode_context(tokens)

    @torch.no_grad()
    def rewards_cached(self, cache, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """:meth:`forward`'s rewards from an encoded context: its queries see only the context and
        themselves, so this equals the joint pass up to rounding, and one context serves many
        query trajectories."""
        query = torch.cat([self.codec.state(obs), self.codec.action(action)], -1)
        return self.head(self.net.query_cached(cache, query))[..., 0]


class ValueNet(nn.Module):
    """DIT's Q (``with_action=True``) or V transformer over a reward-labelled context trajectory."""

    def __init__(self, codec: Codec, horizon: int, cfg: ModelConfig, with_action: bool):
        super().__init__()
        self.codec, self.horizon, self.with_action = codec, horizon, with_action
        q_dim = codec.state_dim + (codec.action_dim if with_action else 0) + 1
        self.net = ContextQueryTransformer(cfg, step_dim(codec) + 1, q_dim, max_context=horizon)
        self.head = nn.Linear(cfg.n_embd, 1)

    def context_tokens(self, obs, action, next_obs, reward) -> torch.Tensor:
        return torch.cat([step_features(self.codec, obs, action, next_obs), reward[..., None]], -1)

    def forward(self, tokens: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Values ``(B, H)`` at every step of a query trajectory ``obs (B, H, ...)`` (and its actions)."""
        h = obs.shape[1]
        t = (torch.arange(h, device=obs.device, dtype=torch.float32) / self.horizon).expand(obs.shape[0], h)
        parts = [self.codec.state(obs)]
        if self.with_action:
            parts.append(self.codec.action(action))
        query = torch.cat([*parts, t[..., None]], -1)
        return self.head(self.net(tokens, query, full_visible(h, tokens.shape[1], tokens.device)))[..., 0]


class PairPolicy(nn.Module):
    """DP²T for T-PRL: T(a | s, (tau1, tau2, y)). Discrete codecs give logits ``(B, Q, A)``, continuous
    ones the Gaussian's mean action in [-1, 1] ``(B, Q, d)``."""

    def __init__(self, codec: Codec, horizon: int, cfg: ModelConfig):
        super().__init__()
        self.codec, self.horizon = codec, horizon
        self.net = ContextQueryTransformer(cfg, step_dim(codec) + 1, codec.state_dim, max_context=2 * horizon)
        self.head = nn.Linear(cfg.n_embd, codec.action_dim)

    def context_tokens(self, first: tuple[torch.Tensor, ...], second: tuple[torch.Tensor, ...], label) -> torch.Tensor:
        """``first`` / ``second`` = (obs, action, next_obs); ``label (B,)`` 1 where ``first`` is preferred."""
        x1, x2 = step_features(self.codec, *first), step_features(self.codec, *second)
        y = label.float()[:, None, None]
        return torch.cat(
            [
                torch.cat([x1, y.expand(-1, x1.shape[1], 1)], -1),
                torch.cat([x2, (1 - y).expand(-1, x2.shape[1], 1)], -1),
            ],
            1,
        )

    def _out(self, h: torch.Tensor) -> torch.Tensor:
        out = self.head(h)
        return out if self.codec.discrete else torch.tanh(out)

    def forward(self, tokens: torch.Tensor, query_obs: torch.Tensor) -> torch.Tensor:
        visible = full_visible(query_obs.shape[1], tokens.shape[1], tokens.device)
        return self._out(self.net(tokens, self.codec.state(query_obs), visible))

    def encode_context(self, tokens: torch.Tensor, keep: torch.Tensor | None = None):
        return self.net.encode_context(tokens, keep)

    def logits_cached(self, cache, query_obs: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        return self._out(self.net.query_cached(cache, self.codec.state(query_obs), keep))

    mean_cached = logits_cached


class DeployablePair(nn.Module):
    """PairPolicy behind the interface the deployment loops expect (a context's tokens, then cached
    queries)."""

    def __init__(self, core: PairPolicy):
        super().__init__()
        self.core = core
        if core.codec.discrete:
            assert isinstance(core.codec, GridCodec)
            self.spec = PolicySpec("iprl", core.codec.size, core.codec.n_actions, core.horizon)
        self.act_dim = core.codec.action_dim

    def context_tokens(self, c: PairBatch) -> torch.Tensor:
        return self.core.context_tokens(
            (c.obs_1, c.action_1, c.next_obs_1), (c.obs_2, c.action_2, c.next_obs_2), c.label
        )

    def forward(
        self, tokens: torch.Tensor, query_obs: torch.Tensor, visible: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.core(tokens, query_obs)

    def encode_context(self, tokens, keep=None):  # keep: the DarkRoom loop's skipped-pair mask (None here)
        return self.core.encode_context(tokens, keep)

    def logits_cached(self, cache, query_obs, keep=None):
        return self.core.logits_cached(cache, query_obs, keep)

    mean_cached = logits_cached
