"""Meta-World deployment: one MuJoCo episode per held-out context on its task, acting with the mean
action of T(a | s, D) (deterministic; reach-v3 is deterministic given its task); and how that mean
action compares with the converged expert's at each context's query states (:func:`query_actions`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn

from icprl.config import MetaWorldConfig
from icprl.datasets import metaworld as mwdata
from icprl.models.gaussian import GaussianPolicy, gaussian_tokens
from icprl.tasks import metaworld_reach as mw


def with_gain(actions: np.ndarray, gain: float) -> np.ndarray:
    """``actions`` times ``gain``, clipped to the action box [-1, 1] (``eval.action_gain``; 1: unchanged)."""
    return actions if gain == 1.0 else np.clip(actions * gain, -1.0, 1.0)


@torch.no_grad()
def deploy_offline(
    policy: GaussianPolicy, contexts: Any, tasks: np.ndarray, m: MetaWorldConfig, chunk: int = 32, gain: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Return and success ``(N,)`` of one episode per context on its task, acting with the mean action
    of T(a | s, D) (deterministic; reach-v3 is deterministic given its task), times ``gain``."""
    tokens = lambda ids: gaussian_tokens(policy, type(contexts)(*(x[ids] for x in contexts)))  # noqa: E731
    return deploy_tokens(policy, tokens, len(contexts), tasks, m, chunk, gain)


@torch.no_grad()
def deploy_tokens(
    policy: nn.Module, tokens: Callable[[list[int]], torch.Tensor], n: int, tasks: np.ndarray, m: MetaWorldConfig,
    chunk: int = 32, gain: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The deployment loop of any policy with ``encode_context`` / ``mean_cached``: context ``i``'s
    tokens come from ``tokens([i, ...])``; one episode each on ``tasks[i]``, its mean actions times
    ``gain`` (:func:`with_gain`)."""
    policy.eval()
    returns, success = np.zeros(n), np.zeros(n)
    for lo in range(0, n, chunk):
        ids = list(range(lo, min(lo + chunk, n)))
        cache = policy.encode_context(tokens(ids))  # type: ignore[operator]
        envs = mw.take_envs(m.env_name, [tasks[i] for i in ids], m.horizon, goal_visible=True)
        obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
        ro = mwdata.Rollout(len(ids), m.horizon, obs.shape[1], envs[0].action_space.shape[0])
        for t in range(m.horizon):
            act = policy.mean_cached(cache, torch.from_numpy(obs)[:, None, :])[:, 0].numpy()  # type: ignore[operator]
            act = with_gain(act, gain)
            obs = mwdata._step(envs, act, ro, t)
        returns[ids], success[ids] = ro.reward.sum(1), ro.success
        mw.give_back(envs)
    return returns, success


ACTION_METRICS = ("action_norm", "expert_action_norm", "action_cosine")
"""What :func:`action_agreement` measures, in an evaluation's metrics (and per quality, ``<name>.<quality>``)."""


def action_agreement(mean: np.ndarray, expert: np.ndarray) -> dict[str, float]:
    """How a policy's mean actions ``(..., d)`` compare with the expert's at the same states: the mean
    Euclidean length of each (how far the arm is told to move in a step) and their mean cosine."""
    m, e = np.linalg.norm(mean, axis=-1), np.linalg.norm(expert, axis=-1)
    cos = (mean * expert).sum(-1) / np.maximum(m * e, 1e-12)
    return {"action_norm": float(m.mean()), "expert_action_norm": float(e.mean()), "action_cosine": float(cos.mean())}


@torch.no_grad()
def query_actions(policy: GaussianPolicy, contexts: Any, quality: np.ndarray, chunk: int = 64) -> dict[str, float]:
    """:func:`action_agreement` of the policy's mean action, conditioned on each deployment context, at
    that context's query states (states of another episode of its task) with the converged expert's
    deterministic action there (DPT's and DP²T's label), over all contexts and per quality."""
    policy.eval()
    means = []
    for lo in range(0, len(contexts), chunk):
        part = type(contexts)(*(x[lo : lo + chunk] for x in contexts))
        means.append(policy.mean_cached(policy.encode_context(gaussian_tokens(policy, part)), part.query_obs))
    mean, expert = torch.cat(means).numpy(), contexts.query_action.numpy()
    out = action_agreement(mean, expert)
    for q in dict.fromkeys(quality.tolist()):
        sel = quality == q
        out |= {f"{k}.{q}": v for k, v in action_agreement(mean[sel], expert[sel]).items()}
    return out
