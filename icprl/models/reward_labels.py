"""R_psi at work (section 6.2, Algorithm 2): the in-context reward estimator's rewards on
trajectories, conditioned on a preference pair of the same task, as ICRG's training labels and its
deployment labels."""

from __future__ import annotations

import torch
from torch import nn

from icprl.datasets.pairs import PairBatch, PartnerRows, Traj
from icprl.models.tprl import RewardEstimator

Pairs = PairBatch | PartnerRows
"""Conditioning pairs, row i conditioning row i of the target: tensors, or rows read on demand."""


def _device(core: nn.Module) -> torch.device:
    p = next(iter(core.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


def _slice(t: Traj, s: slice, device: torch.device) -> Traj:
    return Traj(t.obs[s].to(device), t.action[s].to(device), t.next_obs[s].to(device))


@torch.no_grad()
def estimate_rewards(core: RewardEstimator, ctx: Pairs, target: Traj, chunk: int = 128) -> torch.Tensor:
    """R_psi(s, a | ctx pair) at every step of ``target`` ``(B, H)`` (on the CPU); row i of ctx
    conditions row i. Either may be on-disk columns: ``chunk`` rows are read at a time."""
    core.eval()
    dev, out = _device(core), []
    for lo in range(0, len(target), chunk):
        s = slice(lo, lo + chunk)
        pos, neg = (_slice(t, slice(None), dev) for t in ctx.ordered_rows(s))
        tokens = core.context_tokens(tuple(pos), tuple(neg))
        tgt = _slice(target, s, dev)
        out.append(core(tokens, tgt.obs, tgt.action).cpu())
    return torch.cat(out)


@torch.no_grad()
def pair_gauge(core: RewardEstimator, ctx: Pairs, chunk: int = 128) -> torch.Tensor:
    """``(B, 1)``: R_psi's mean over the steps of each conditioning pair's own two trajectories.

    Eq. 10 fixes R_psi(. | D^T) only up to a constant per context D^T (it scores differences of sums
    of equal length), and the trained estimator's offset does drift from context to context (std
    0.15 per trajectory on the laptop validation pairs, about the size of the goal/non-goal gap).
    DIT's returns-to-go sum those rewards, so that offset becomes noise in every value target.
    Subtracting this mean fixes the constant the same way in pretraining and at deployment (the
    test pair is at hand there too)."""
    core.eval()
    dev, out = _device(core), []
    for lo in range(0, len(ctx), chunk):
        pos, neg = (_slice(t, slice(None), dev) for t in ctx.ordered_rows(slice(lo, lo + chunk)))
        tokens = core.context_tokens(tuple(pos), tuple(neg))
        out.append(torch.cat([core(tokens, pos.obs, pos.action), core(tokens, neg.obs, neg.action)], 1).cpu())
    return torch.cat(out).mean(1, keepdim=True)


def label_rewards(core: RewardEstimator, ctx: Pairs, targets: tuple[Traj, ...], gauge: str) -> list[torch.Tensor]:
    """The rewards ICRG hands to DIT (training labels and Algorithm 2's deployment labels): for each
    of ``targets``, R_psi conditioned on row i of ``ctx`` at every step of its row i, minus
    :func:`pair_gauge` (computed once per context) when ``gauge == "pair"`` (``"none"``: as R_psi
    gives them)."""
    if gauge not in ("pair", "none"):
        raise ValueError(f"reward_gauge must be 'pair' or 'none', got {gauge!r}")
    offset = pair_gauge(core, ctx) if gauge == "pair" else 0.0
    return [estimate_rewards(core, ctx, t) - offset for t in targets]
