"""Dueling-bandit deployment (appendix K.1): weak regret of a pretrained policy, of Double Thompson
Sampling fed the same comparisons, and of the comparisons themselves."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from icprl.behavior.dts import DoubleThompsonSampling
from icprl.datasets.loader import kept_steps
from icprl.models.bandit import BanditPolicy
from icprl.tasks import dueling_bandit as db


@torch.no_grad()
def policy_regret(
    policy: BanditPolicy, b: Any, thetas: np.ndarray, phi: np.ndarray, seed: int, chunk: int = 64
) -> np.ndarray:
    """Weak regret ``(B, H)``: at h the first arm is argmax T(a | D[:h]), the second uniform."""
    policy.eval()
    r = db.arm_rewards(thetas, phi)
    rng = np.random.default_rng(seed)
    n, horizon = b.first.shape
    visible = torch.arange(horizon)[None, :] < torch.arange(1, horizon + 1)[:, None]  # (H, H): prefix h
    first = np.empty((n, horizon), np.int64)
    for lo in range(0, n, chunk):
        s = slice(lo, lo + chunk)
        tokens = policy.context_tokens(b.first[s], b.second[s], b.label[s])
        first[s] = policy(tokens, visible, kept_steps(b.label[s])).argmax(-1).numpy()
    second = rng.integers(0, policy.n_arms, size=(n, horizon))
    return db.weak_regret(r, first, second)


def dts_regret(b: Any, thetas: np.ndarray, phi: np.ndarray, alpha: float, seed: int) -> np.ndarray:
    """Weak regret ``(B, H)`` of DTS fed the first h comparisons of each context, then asked for a pair."""
    r = db.arm_rewards(thetas, phi)
    n, horizon = b.first.shape
    first, second = np.empty((n, horizon), np.int64), np.empty((n, horizon), np.int64)
    f, s, y = b.first.numpy(), b.second.numpy(), b.label.numpy()
    for i in range(n):
        dts = DoubleThompsonSampling(phi.shape[0], alpha, seed=seed * 1_000_003 + i)
        for h in range(horizon):
            dts.update(int(f[i, h]), int(s[i, h]), float(y[i, h]))
            first[i, h], second[i, h] = dts.select_pair()
    return db.weak_regret(r, first, second)


def behavior_regret(b: Any, thetas: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Weak regret ``(B, H)`` of the comparisons that made each context."""
    return db.weak_regret(db.arm_rewards(thetas, phi), b.first.numpy(), b.second.numpy())
