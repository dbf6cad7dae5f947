"""Meta-World deployment: one MuJoCo episode per held-out context on its task, acting with the mean
action of T(a | s, D) (deterministic; reach-v3 is deterministic given its task); how that mean
action compares with the converged expert's at each context's query states (:func:`query_actions`)
and at the states the policy itself visits (:func:`closed_loop`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Episodes:
    """Deployment episodes, one per context: return and success ``(N,)``, the observations each mean
    action was taken at (goal visible) ``(N, H, o)``, the policy's mean actions there before any gain
    ``(N, H, d)``, and the distance from the gripper's centre to the goal after each step ``(N, H)``,
    in metres (what reach's success, within 0.05, is judged on)."""

    returns: np.ndarray
    success: np.ndarray
    obs: np.ndarray
    mean: np.ndarray
    distance: np.ndarray

    def select(self, rows: Any) -> Episodes:
        return Episodes(*(x[rows] for x in (self.returns, self.success, self.obs, self.mean, self.distance)))


@torch.no_grad()
def deploy_offline(
    policy: GaussianPolicy, contexts: Any, tasks: np.ndarray, m: MetaWorldConfig, chunk: int = 32, gain: float = 1.0
) -> Episodes:
    """One episode per context on its task, acting with the mean action of T(a | s, D)
    (deterministic; reach-v3 is deterministic given its task), times ``gain``."""
    tokens = lambda ids: gaussian_tokens(policy, type(contexts)(*(x[ids] for x in contexts)))  # noqa: E731
    return episodes(policy, tokens, len(contexts), tasks, m, chunk, gain)


@torch.no_grad()
def deploy_tokens(
    policy: nn.Module, tokens: Callable[[list[int]], torch.Tensor], n: int, tasks: np.ndarray, m: MetaWorldConfig,
    chunk: int = 32, gain: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Return and success ``(N,)`` of :func:`episodes`."""
    e = episodes(policy, tokens, n, tasks, m, chunk, gain)
    return e.returns, e.success


@torch.no_grad()
def episodes(
    policy: nn.Module, tokens: Callable[[list[int]], torch.Tensor], n: int, tasks: np.ndarray, m: MetaWorldConfig,
    chunk: int = 32, gain: float = 1.0,
) -> Episodes:  # fmt: skip
    """The deployment loop of any policy with ``encode_context`` / ``mean_cached``: context ``i``'s
    tokens come from ``tokens([i, ...])``; one episode each on ``tasks[i]``, its mean actions times
    ``gain`` (:func:`with_gain`)."""
    policy.eval()
    obs_dim, act_dim = mw.spaces(m.env_name)
    returns, success = np.zeros(n), np.zeros(n)
    seen = np.zeros((n, m.horizon, obs_dim), np.float32)
    means, distance = np.zeros((n, m.horizon, act_dim), np.float32), np.zeros((n, m.horizon))
    for lo in range(0, n, chunk):
        ids = list(range(lo, min(lo + chunk, n)))
        cache = policy.encode_context(tokens(ids))  # type: ignore[operator]
        envs = mw.take_envs(m.env_name, [tasks[i] for i in ids], m.horizon, goal_visible=True)
        obs = np.stack([e.reset(seed=0)[0] for e in envs]).astype(np.float32)
        ro = mwdata.Rollout(len(ids), m.horizon, obs.shape[1], envs[0].action_space.shape[0])
        for t in range(m.horizon):
            act = policy.mean_cached(cache, torch.from_numpy(obs)[:, None, :])[:, 0].numpy()  # type: ignore[operator]
            seen[ids, t], means[ids, t] = obs, act
            obs = mwdata._step(envs, with_gain(act, gain), ro, t)
            distance[ids, t] = [mw.goal_distance(e) for e in envs]
        returns[ids], success[ids] = ro.reward.sum(1), ro.success
        mw.give_back(envs)
    return Episodes(returns, success, seen, means, distance)


ACTION_METRICS = ("arm_norm", "expert_arm_norm", "arm_cosine")
"""What :func:`action_agreement` measures, in an evaluation's metrics (and per quality, ``<name>.<quality>``).
``arm`` in these and the closed-loop names: the figures read the arm's xyz only; evaluations of older code
logged ``action_norm``, ``action_cosine``, ``visited_cosine``... over all four entries, gripper included,
so a resumed store's older records are never summarised with newer ones as one figure."""


def _lengths_and_cosines(mean: np.ndarray, expert: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Euclidean lengths of the arm's part (:data:`mw.ARM`, xyz) of ``mean`` and ``expert`` ``(..., d)``
    and their cosines, each ``(...)``: the gripper's entry, which reach ignores, would let a copy of the
    expert's arbitrary gripper command count as pointing the hand the right way."""
    mean, expert = mean[..., mw.ARM], expert[..., mw.ARM]
    m, e = np.linalg.norm(mean, axis=-1), np.linalg.norm(expert, axis=-1)
    return m, e, (mean * expert).sum(-1) / np.maximum(m * e, 1e-12)


def _with_qualities(measure: Callable[[Any], dict[str, float]], quality: np.ndarray) -> dict[str, float]:
    """``measure(rows)`` over all rows (``slice(None)``), then per quality as ``<name>.<quality>``."""
    out = measure(slice(None))
    for q in dict.fromkeys(quality.tolist()):
        out |= {f"{k}.{q}": v for k, v in measure(np.flatnonzero(quality == q)).items()}
    return out


def action_agreement(mean: np.ndarray, expert: np.ndarray) -> dict[str, float]:
    """How a policy's mean actions ``(..., d)`` compare with the expert's at the same states: the mean
    Euclidean length of each one's arm part (how far the hand is told to move in a step) and their mean
    cosine there."""
    m, e, cos = _lengths_and_cosines(mean, expert)
    return {"arm_norm": float(m.mean()), "expert_arm_norm": float(e.mean()), "arm_cosine": float(cos.mean())}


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
    return _with_qualities(lambda rows: action_agreement(mean[rows], expert[rows]), quality)


CLOSED_LOOP_METRICS = (
    "visited_arm_cosine", "approach_arm_cosine", "min_distance", "nearest_step", "final_distance", "time_in_radius",
)  # fmt: skip
"""What :func:`closed_loop` measures, in an evaluation's metrics (and per quality, ``<name>.<quality>``)."""

SUCCESS_RADIUS = 0.05
"""reach-v3's success: the gripper's centre within this many metres of the goal."""


def closed_loop(e: Episodes, expert: np.ndarray) -> dict[str, float]:
    """How deployment episodes ``e`` went, against the converged expert's deterministic actions
    ``expert (N, H, d)`` at the states they visited (means over episodes):

    - ``visited_arm_cosine``: the cosine of the arm's part (xyz) of the policy's mean action with the
      expert's, every step of its own path (not another episode's states, as :func:`query_actions`);
    - ``approach_arm_cosine``: the same up to and including the step nearest the goal (where the
      direction matters most);
    - ``min_distance`` (metres) and ``nearest_step`` (0-based): how near the gripper came, and when;
    - ``final_distance``: after the last step (held at the goal, or drifted off);
    - ``time_in_radius``: the share of steps ending within :data:`SUCCESS_RADIUS` (reach pays most there)."""
    cos = _lengths_and_cosines(e.mean, expert)[2]
    nearest = e.distance.argmin(-1)
    approach = np.arange(e.distance.shape[1])[None, :] <= nearest[:, None]
    return {
        "visited_arm_cosine": float(cos.mean()),
        "approach_arm_cosine": float(((cos * approach).sum(-1) / approach.sum(-1)).mean()),
        "min_distance": float(e.distance.min(-1).mean()),
        "nearest_step": float(nearest.mean()),
        "final_distance": float(e.distance[:, -1].mean()),
        "time_in_radius": float((e.distance <= SUCCESS_RADIUS).mean()),
    }


def closed_loop_by_quality(e: Episodes, expert: np.ndarray, quality: np.ndarray) -> dict[str, float]:
    """:func:`closed_loop` over all episodes and per quality (``<name>.<quality>``)."""
    return _with_qualities(lambda rows: closed_loop(e.select(rows), expert[rows]), quality)
