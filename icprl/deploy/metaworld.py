"""Meta-World deployment: one MuJoCo episode per held-out context on its task, acting with the mean
action of T(a | s, D) (deterministic; reach-v3 is deterministic given its task)."""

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


@torch.no_grad()
def deploy_offline(
    policy: GaussianPolicy, contexts: Any, tasks: np.ndarray, m: MetaWorldConfig, chunk: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """Return and success ``(N,)`` of one episode per context on its task, acting with the mean action
    of T(a | s, D) (deterministic; reach-v3 is deterministic given its task)."""
    tokens = lambda ids: gaussian_tokens(policy, type(contexts)(*(x[ids] for x in contexts)))  # noqa: E731
    return deploy_tokens(policy, tokens, len(contexts), tasks, m, chunk)


@torch.no_grad()
def deploy_tokens(
    policy: nn.Module, tokens: Callable[[list[int]], torch.Tensor], n: int, tasks: np.ndarray, m: MetaWorldConfig,
    chunk: int = 32,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The deployment loop of any policy with ``encode_context`` / ``mean_cached``: context ``i``'s
    tokens come from ``tokens([i, ...])``; one episode each on ``tasks[i]``."""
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
            obs = mwdata._step(envs, act, ro, t)
        returns[ids], success[ids] = ro.reward.sum(1), ro.success
        mw.give_back(envs)
    return returns, success
