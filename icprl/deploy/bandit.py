"""Dueling-bandit deployment (appendix K.1): weak regret of a pretrained policy, of Double Thompson
Sampling fed the same comparisons, and of the comparisons themselves. The paper's protocol is offline
(a fixed context of someone else's comparisons, the policy's first arm after each prefix h); online
(:func:`online_regret`, :func:`dts_online_regret`) each agent picks every pair it duels."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from icprl.behavior.dts import DoubleThompsonSampling
from icprl.datasets import bandit as bandit_data
from icprl.datasets.loader import kept_steps
from icprl.deploy.online import BOOTSTRAP_MASKS, propose
from icprl.models.bandit import BanditPolicy
from icprl.models.transformer import full_visible
from icprl.tasks import dueling_bandit as db
from icprl.tasks import teachers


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


class OnlineDuels(NamedTuple):
    regret: np.ndarray
    """``(B, H)`` weak regret of the pair the agent chose at each step."""
    first: np.ndarray
    second: np.ndarray
    label: np.ndarray
    """``(B, H)`` each: the context the agent built (its pairs and the teacher's labels)."""


@torch.no_grad()
def online_regret(
    policy: BanditPolicy, thetas: np.ndarray, phi: np.ndarray, strategy: str = "sample2",
    teacher: teachers.Teacher = teachers.PAPER, seed: int = 0, scale: teachers.Scale | None = None,
) -> OnlineDuels:  # fmt: skip
    """Online deployment (#20): the context starts empty; at each step h the policy, given its own h
    comparisons so far, picks the pair to duel (:func:`icprl.deploy.online.propose`: ``strategy`` on
    T(a | D_h)), the teacher labels it and it joins the context. One row per problem ``thetas`` ``(B, d)``."""
    policy.eval()
    r = db.arm_rewards(thetas, phi)
    n, horizon = len(r), policy.horizon
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    first, second = torch.zeros(n, horizon, dtype=torch.long), torch.zeros(n, horizon, dtype=torch.long)
    label = torch.zeros(n, horizon)
    for h in range(horizon):
        tokens = policy.context_tokens(first[:, :h], second[:, :h], label[:, :h])
        keep = kept_steps(label[:, :h])
        logits = policy(tokens, full_visible(1, h), keep)[:, 0]
        boot = None
        if strategy == "context_bootstrap":
            masks = torch.rand(BOOTSTRAP_MASKS, n, h, generator=gen) < 0.5
            subsets = [m if keep is None else m & keep for m in masks]
            boot = torch.stack([policy(tokens, full_visible(1, h), m)[:, 0] for m in subsets])
        a, b = (x.numpy() for x in propose(logits, strategy, gen, boot))
        y = db.duel(r, a, b, rng, teacher, scale)
        first[:, h], second[:, h], label[:, h] = torch.from_numpy(a), torch.from_numpy(b), torch.from_numpy(y)
    f, s = first.numpy(), second.numpy()
    return OnlineDuels(db.weak_regret(r, f, s), f, s, label.numpy())


def dts_online_regret(
    thetas: np.ndarray, phi: np.ndarray, alpha: float, seed: int, teacher: teachers.Teacher = teachers.PAPER,
    scale: teachers.Scale | None = None, horizon: int = 200,
) -> np.ndarray:  # fmt: skip
    """Weak regret ``(B, H)`` of DTS choosing its own pairs online from the same teacher's labels (the
    loop that makes the offline study's ``dts`` contexts, run on the deployment problems)."""
    r = db.arm_rewards(thetas, phi)
    first, second, _ = bandit_data.dts_contexts(r, horizon, alpha, np.random.default_rng(seed), teacher, scale)
    return db.weak_regret(r, first, second)
