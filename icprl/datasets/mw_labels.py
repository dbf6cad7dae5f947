"""How good the Meta-World I-PRL labels are: the critic's preference against the true return difference.

A context row records every action it took, and reach-v3 is deterministic given its task, so the
state at step t is rebuilt by replaying the row's first t actions from reset. From there each of the
step's two candidate actions is taken once and the converged expert's deterministic policy finishes
the episode; the pair's *true* preference is the sign of the two branches' return difference
(discounted like SAC's critic, and undiscounted). The label's agreement with it says how much of a
preference context is right, and which direction its mistakes take.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from icprl.behavior.expert import Expert
from icprl.tasks import metaworld_reach as mw


def branch_returns(
    expert: Expert, env_name: str, task: np.ndarray, horizon: int, row: dict[str, np.ndarray], times: Sequence[int],
    gamma: float,
) -> tuple[np.ndarray, np.ndarray, float]:  # fmt: skip
    """For each ``t`` in ``times``: replay the row's ``action[:t]``, take ``action_a[t]`` (in one
    environment) or ``action_b[t]`` (in another), then the expert's deterministic actions to the horizon.
    Returns the branches' returns from step t, ``(len(times), 2)`` for [a, b], discounted by ``gamma``
    and undiscounted, and the largest difference between a replayed observation at t and the row's
    recorded one (0 when the replay rebuilt the state exactly)."""
    k = len(times)
    envs = mw.take_envs(env_name, [task] * (2 * k), horizon, goal_visible=True)
    t_of = np.repeat(np.asarray(times), 2)
    idx = list(times)
    branch = np.stack([row["action_a"][idx], row["action_b"][idx]], 1).reshape(2 * k, -1)  # (2k, d)
    obs = np.stack([e.reset(seed=0)[0] for e in envs])
    disc, plain, replay_error = np.zeros(2 * k), np.zeros(2 * k), 0.0
    for step in range(horizon):
        at_t = step == t_of
        if at_t.any():
            replay_error = max(replay_error, float(np.abs(obs[at_t] - row["obs"][step]).max()))
        act = expert.act(obs.astype(np.float32))
        act = np.where((step < t_of)[:, None], row["action"][step][None], act)
        act = np.where(at_t[:, None], branch, act)
        out = []
        for i, env in enumerate(envs):
            o, r, _, _, _ = env.step(act[i])
            if step >= t_of[i]:
                disc[i] += gamma ** (step - t_of[i]) * float(r)
                plain[i] += float(r)
            out.append(o)
        obs = np.stack(out)
    mw.give_back(envs)
    return disc.reshape(k, 2), plain.reshape(k, 2), replay_error


def agreement(first_preferred: np.ndarray, returns: np.ndarray, tie: float) -> dict[str, float]:
    """How often a label (1: the first action preferred) agrees with the sign of the true return
    difference ``returns[:, 0] - returns[:, 1]``, over the pairs whose |difference| exceeds ``tie``;
    with the share of such near-ties."""
    diff = returns[:, 0] - returns[:, 1]
    decided = np.abs(diff) > tie
    truth = diff > 0
    hits = (np.asarray(first_preferred) == 1) == truth
    return {
        "pairs": float(len(diff)),
        "ties": float(np.mean(~decided)) if len(diff) else float("nan"),
        "agreement": float(np.mean(hits[decided])) if decided.any() else float("nan"),
        "mean_abs_difference": float(np.mean(np.abs(diff))) if len(diff) else float("nan"),
    }


def nearer_expert(
    first_preferred: np.ndarray, first: np.ndarray, second: np.ndarray, expert_action: np.ndarray
) -> dict[str, float]:
    """How often a label (1: ``first`` preferred) picks the action nearer (Euclidean) to ``expert_action``,
    over every pair ``(N, d)``; and over the half of the pairs whose two distances differ the most."""
    d1 = np.linalg.norm(np.asarray(first) - expert_action, axis=-1)
    d2 = np.linalg.norm(np.asarray(second) - expert_action, axis=-1)
    hits = (np.asarray(first_preferred) == 1) == (d1 < d2)
    margin = np.abs(d1 - d2)
    wide = margin >= np.median(margin) if len(margin) else margin.astype(bool)
    return {
        "pairs": float(len(hits)),
        "agreement": float(np.mean(hits)) if len(hits) else float("nan"),
        "agreement_wide": float(np.mean(hits[wide])) if wide.any() else float("nan"),
    }
