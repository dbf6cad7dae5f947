"""Each method's pretraining loss on a batch: which context tokens, which queries, which targets,
then the pure loss of :mod:`icprl.objectives` (DPT eq. 1, ICPO eqs. 9 and 11).

ICPO scores the context's own steps as queries, each seeing the context through a mask;
``n_queries > 0`` scores a random subset of that many steps (the same for the whole batch) to save
compute, 0 scores every step (validation).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from icprl.config import TrainConfig
from icprl.datasets.loader import ContextBatch, kept_steps, soft_labels
from icprl.models import transformer as tfm
from icprl.models.bandit import BanditPolicy
from icprl.models.gaussian import GaussianPolicy, gaussian_tokens
from icprl.models.policy import DiscretePolicy
from icprl.objectives.dpt import dpt_gaussian_loss, dpt_loss
from icprl.objectives.icpo import icpo_gaussian_loss, icpo_loss


def query_steps(horizon: int, n_queries: int, device: torch.device) -> torch.Tensor:
    """``(Q,)`` sorted context steps ICPO scores: ``n_queries`` random ones, or all of them."""
    if 0 < n_queries < horizon:
        return torch.randperm(horizon)[:n_queries].sort().values.to(device)
    return torch.arange(horizon, device=device)


def before(steps: torch.Tensor, horizon: int) -> torch.Tensor:
    """``(Q, H)``: query ``q`` sees the context steps before ``steps[q]``."""
    return torch.arange(horizon, device=steps.device)[None, :] < steps[:, None]


def pair_logps(logp: torch.Tensor, first: torch.Tensor, second: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log T(a | s, D) ``(B, Q)`` of the two compared actions from log-probabilities ``(B, Q, A)``."""
    return logp.gather(-1, first[..., None])[..., 0], logp.gather(-1, second[..., None])[..., 0]


def darkroom(
    policy: nn.Module, core: DiscretePolicy, b: ContextBatch, algo: str, tc: TrainConfig, n_queries: int = 0
) -> torch.Tensor:
    """DPT / DP²T: the optimal action at query states seeing growing prefixes; ICPO (eq. 9) on the
    context's own comparisons (``tc.icpo_query_mask``: the steps before, or all but its own)."""
    tokens = core.context_tokens(b)  # (B, H, D)
    keep = kept_steps(b.label)  # (B, H) or None: the pairs the teacher skipped are left out
    horizon = tokens.shape[1]
    if algo in ("dpt", "dp2t"):
        visible = tfm.prefix_visible(b.query_obs.shape[1], horizon, tokens.device)
        return dpt_loss(policy(tokens, b.query_obs, visible, keep), b.query_action)
    steps = query_steps(horizon, n_queries, tokens.device)  # (Q,)
    if tc.icpo_query_mask == "leave_one_out":
        visible = torch.arange(horizon, device=tokens.device)[None, :] != steps[:, None]  # (Q, H)
    else:
        visible = before(steps, horizon)  # (Q, H)
    assert b.action_a is not None and b.action_b is not None and b.label is not None
    act_a, act_b, label = b.action_a[:, steps], b.action_b[:, steps], soft_labels(b.label[:, steps])  # (B, Q)
    logp = torch.log_softmax(policy(tokens, b.obs[:, steps], visible, keep), dim=-1)  # (B, Q, A)
    logp_a, logp_b = pair_logps(logp, act_a, act_b)
    mask = act_a != act_b if keep is None else (act_a != act_b) & keep[:, steps]
    return icpo_loss(logp_a, logp_b, label, tc.beta, tc.lam, mask=mask)


def bandit(
    policy: nn.Module, core: BanditPolicy, b: Any, algo: str, tc: TrainConfig, dpt_queries: int, n_queries: int = 0
) -> torch.Tensor:
    """ICPO (eq. 9) on the context's own comparisons, each query seeing only earlier ones; or DPT's
    eq. 1 with the optimal arm at evenly spaced prefixes."""
    tokens = core.context_tokens(b.first, b.second, b.label)  # (B, H, 2K + 1)
    keep = kept_steps(b.label)
    horizon = tokens.shape[1]
    if algo == "dpt":
        lens = torch.linspace(0, horizon, dpt_queries, device=tokens.device).round().long()
        ctx_idx = torch.arange(horizon, device=tokens.device)[None, :]
        logits = policy(tokens, ctx_idx < lens[:, None], keep)  # (B, Q, K)
        return dpt_loss(logits, b.optimal_arm[:, None].expand(-1, dpt_queries))
    steps = query_steps(horizon, n_queries, tokens.device)
    logp = torch.log_softmax(policy(tokens, before(steps, horizon), keep), -1)  # (B, Q, K)
    first, second = b.first[:, steps], b.second[:, steps]
    logp_a, logp_b = pair_logps(logp, first, second)
    mask = first != second if keep is None else (first != second) & keep[:, steps]
    return icpo_loss(logp_a, logp_b, soft_labels(b.label[:, steps]), tc.beta, tc.lam, mask=mask)


def gaussian(
    policy: nn.Module, core: GaussianPolicy, b: Any, algo: str, tc: TrainConfig, gamma: float, n_queries: int = 0
) -> torch.Tensor:
    """DPT / DP²T: Gaussian likelihood of the expert's action at query states seeing evenly spaced
    prefixes. ICPO (eq. 11): the context's own steps as queries, each seeing only earlier steps."""
    tokens = gaussian_tokens(core, b)
    horizon = tokens.shape[1]
    if algo in ("dpt", "dp2t"):
        visible = tfm.prefix_visible(b.query_obs.shape[1], horizon, tokens.device)
        return dpt_gaussian_loss(policy(tokens, b.query_obs, visible), b.query_action, gamma)
    steps = query_steps(horizon, n_queries, tokens.device)
    mean = policy(tokens, b.obs[:, steps], before(steps, horizon))  # (B, Q, d)
    first_wins = b.label[:, steps, None] > 0.5
    first, second = b.first[:, steps], b.second[:, steps]
    pos, neg = torch.where(first_wins, first, second), torch.where(first_wins, second, first)
    return icpo_gaussian_loss(mean, pos, neg, tc.beta, gamma, tc.lam)
