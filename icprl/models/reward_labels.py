"""R_psi at work (section 6.2, Algorithm 2): the in-context reward estimator's rewards on
trajectories, conditioned on a preference pair of the same task, as ICRG's training labels and its
deployment labels."""

from __future__ import annotations

import torch

from icprl.datasets.loader import select_rows
from icprl.datasets.pairs import PairBatch, Traj
from icprl.models.tprl import RewardEstimator


@torch.no_grad()
def estimate_rewards(core: RewardEstimator, ctx: PairBatch, target: Traj, chunk: int = 128) -> torch.Tensor:
    """R_psi(s, a | ctx pair) at every step of ``target`` ``(B, H)``; row i of ctx conditions row i."""
    core.eval()
    out = []
    for lo in range(0, len(target), chunk):
        s = slice(lo, lo + chunk)
        pos, neg = select_rows(ctx, s).ordered()
        tokens = core.context_tokens(tuple(pos), tuple(neg))
        out.append(core(tokens, target.obs[s], target.action[s]))
    return torch.cat(out)


@torch.no_grad()
def pair_gauge(core: RewardEstimator, ctx: PairBatch, chunk: int = 128) -> torch.Tensor:
    """``(B, 1)``: R_psi's mean over the steps of each conditioning pair's own two trajectories.

    Eq. 10 fixes R_psi(. | D^T) only up to a constant per context D^T (it scores differences of sums
    of equal length), and the trained estimator's offset does drift from context to context (std
    0.15 per trajectory on the laptop validation pairs, about the size of the goal/non-goal gap).
    DIT's returns-to-go sum those rewards, so that offset becomes noise in every value target.
    Subtracting this mean fixes the constant the same way in pretraining and at deployment (the
    test pair is at hand there too)."""
    pos, neg = ctx.ordered()
    return torch.cat([estimate_rewards(core, ctx, pos, chunk), estimate_rewards(core, ctx, neg, chunk)], 1).mean(
        1, keepdim=True
    )


def label_rewards(core: RewardEstimator, ctx: PairBatch, targets: tuple[Traj, ...], gauge: str) -> list[torch.Tensor]:
    """The rewards ICRG hands to DIT (training labels and Algorithm 2's deployment labels): for each
    of ``targets``, R_psi conditioned on row i of ``ctx`` at every step of its row i, minus
    :func:`pair_gauge` (computed once per context) when ``gauge == "pair"`` (``"none"``: as R_psi
    gives them)."""
    if gauge not in ("pair", "none"):
        raise ValueError(f"reward_gauge must be 'pair' or 'none', got {gauge!r}")
    offset = pair_gauge(core, ctx) if gauge == "pair" else 0.0
    return [estimate_rewards(core, ctx, t) - offset for t in targets]
