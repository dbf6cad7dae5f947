"""R_psi at work (section 6.2, Algorithm 2): the in-context reward estimator's rewards on
trajectories, conditioned on a preference pair of the same task, as ICRG's training labels and its
deployment labels.

Every function here encodes each conditioning pair once and scores all its query trajectories
against that encoding (:meth:`RewardEstimator.rewards_cached`): R_psi's queries see only the context
and themselves, so that equals one joint pass per trajectory up to rounding, at about a third of the
work (ICRG's labels score four trajectories per pair: the pair's own two for the gauge, then two)."""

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
def score(
    core: RewardEstimator, ctx: Pairs, targets: tuple[Traj, ...], gauge: bool = False, chunk: int = 128
) -> tuple[list[torch.Tensor], torch.Tensor | None]:
    """R_psi(s, a | ctx pair) at every step of each of ``targets`` (``(B, H)`` each, on the CPU), row i
    of ctx conditioning row i of every target, and with ``gauge`` :func:`pair_gauge` ``(B, 1)`` (else
    None). Any of them may be on-disk columns: ``chunk`` rows are read at a time."""
    core.eval()
    dev = _device(core)
    outs: list[list[torch.Tensor]] = [[] for _ in targets]
    own: list[torch.Tensor] = []
    for lo in range(0, len(ctx), chunk):
        s = slice(lo, lo + chunk)
        pos, neg = (_slice(t, slice(None), dev) for t in ctx.ordered_rows(s))
        cache = core.encode_context(core.context_tokens(tuple(pos), tuple(neg)))
        if gauge:
            both = [core.rewards_cached(cache, t.obs, t.action) for t in (pos, neg)]
            own.append(torch.cat(both, 1).mean(1, keepdim=True).cpu())
        for out, target in zip(outs, targets, strict=True):
            tgt = _slice(target, s, dev)
            out.append(core.rewards_cached(cache, tgt.obs, tgt.action).cpu())
    return [torch.cat(o) for o in outs], torch.cat(own) if gauge else None


@torch.no_grad()
def score_shared(
    core: RewardEstimator, ctx: PairBatch, targets: tuple[Traj, ...], chunk: int = 128
) -> list[torch.Tensor]:
    """As :func:`score` with one conditioning pair (``ctx``, one row) for every row of ``targets``: its
    encoding is computed once and broadcast over them, not once a row."""
    core.eval()
    dev = _device(core)
    pos, neg = (_slice(t, slice(None), dev) for t in ctx.ordered_rows(slice(0, 1)))
    cache = core.encode_context(core.context_tokens(tuple(pos), tuple(neg)))  # batch 1: broadcast
    outs: list[list[torch.Tensor]] = [[] for _ in targets]
    for lo in range(0, len(targets[0].obs) if targets else 0, chunk):
        for out, target in zip(outs, targets, strict=True):
            tgt = _slice(target, slice(lo, lo + chunk), dev)
            out.append(core.rewards_cached(cache, tgt.obs, tgt.action).cpu())
    return [torch.cat(o) for o in outs]


def estimate_rewards(core: RewardEstimator, ctx: Pairs, target: Traj) -> torch.Tensor:
    """R_psi(s, a | ctx pair) at every step of ``target`` ``(B, H)`` (on the CPU); row i of ctx
    conditions row i."""
    return score(core, ctx, (target,))[0][0]


def pair_gauge(core: RewardEstimator, ctx: Pairs) -> torch.Tensor:
    """``(B, 1)``: R_psi's mean over the steps of each conditioning pair's own two trajectories.

    Eq. 10 fixes R_psi(. | D^T) only up to a constant per context D^T (it scores differences of sums
    of equal length), and the trained estimator's offset does drift from context to context (std
    0.15 per trajectory on the laptop validation pairs, about the size of the goal/non-goal gap).
    DIT's returns-to-go sum those rewards, so that offset becomes noise in every value target.
    Subtracting this mean fixes the constant the same way in pretraining and at deployment (the
    test pair is at hand there too)."""
    g = score(core, ctx, (), gauge=True)[1]
    assert g is not None
    return g


def label_rewards(core: RewardEstimator, ctx: Pairs, targets: tuple[Traj, ...], gauge: str) -> list[torch.Tensor]:
    """The rewards ICRG hands to DIT (training labels and Algorithm 2's deployment labels): for each
    of ``targets``, R_psi conditioned on row i of ``ctx`` at every step of its row i, minus
    :func:`pair_gauge` (from the same encoding of each context) when ``gauge == "pair"``
    (``"none"``: as R_psi gives them)."""
    if gauge not in ("pair", "none"):
        raise ValueError(f"reward_gauge must be 'pair' or 'none', got {gauge!r}")
    rewards, offset = score(core, ctx, targets, gauge=gauge == "pair")
    return rewards if offset is None else [r - offset for r in rewards]
