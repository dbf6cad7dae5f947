"""The reward estimator judged on held-out pairs (T-PRL): preference accuracy and reward correlation."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from icprl.datasets.loader import select_rows
from icprl.datasets.pairs import PairBatch, conditioning_rows
from icprl.models.reward_labels import estimate_rewards, score_shared
from icprl.models.tprl import RewardEstimator


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else float("nan")


def preference_metrics(
    reward: RewardEstimator, b: PairBatch, m: Any, labels: torch.Tensor | None = None, per_quality: int | None = None
) -> dict[str, float]:
    """R_psi conditioned on each held-out pair, scoring every *other* pair of the same task:
    ``pref_accuracy`` over pairs with unequal true returns (ties carry no preference), and with
    ties counted (``pref_accuracy_all``, ties scored against their BT label); ``reward_pearson``
    between the estimated rewards of the behavior trajectory (centred per context: eq. 10 fixes
    rewards up to a constant) and the true rewards; ``reward_pearson_dit`` between the rewards DIT is
    handed (``labels``: the behavior trajectories' :func:`label_rewards`, not centred, as the policy
    sees them; default R_psi's own) and the true ones, across all held-out contexts. ``per_quality``:
    only the first that many pairs of each task and quality condition a ranking
    (:func:`~icprl.datasets.pairs.conditioning_rows`; the validation split's 100 pairs a task)."""
    correct, correct_all, n, n_all = 0, 0, 0, 0
    for rows, conditioning in conditioning_rows(m.task_id, m.quality, per_quality):
        for c in conditioning:
            others = torch.as_tensor(rows[rows != c])
            if len(others) == 0:
                continue
            tgt = select_rows(b, others)
            r1, r2 = (
                r.sum(1)
                for r in score_shared(reward, select_rows(b, torch.tensor([int(c)])), (tgt.traj(1), tgt.traj(2)))
            )
            pred = (r1 > r2).long()
            true1, true2 = tgt.reward_1.sum(1), tgt.reward_2.sum(1)
            strict = (true1 != true2) & true1.isfinite() & true2.isfinite()  # NaN: a brought pair's unknown rewards
            correct += int((pred[strict] == (true1 > true2)[strict].long()).sum())
            n += int(strict.sum())
            correct_all += int((pred == tgt.label.long()).sum())
            n_all += len(others)
    rhat = estimate_rewards(reward, b, b.traj(3)) if labels is None else labels
    # centring per context removes any gauge, so this is R_psi's own correlation either way
    centred = (rhat - rhat.mean(1, keepdim=True)).flatten().cpu().numpy()
    true = b.reward_3.flatten().cpu().numpy()
    given = rhat.flatten().cpu().numpy()
    out = {
        "pref_accuracy": correct / n if n else float("nan"),
        "pref_accuracy_all": correct_all / max(n_all, 1),
        "pref_pairs": float(n),
        "reward_pearson": _pearson(centred, true),
        "reward_pearson_dit": _pearson(given, true),
    }
    if bool(((b.reward_3 == 0) | (b.reward_3 == 1)).all()):  # sparse goal rewards (DarkRoom)
        on_goal = b.reward_3 > 0
        out["reward_hat_goal"] = float(rhat[on_goal].mean()) if on_goal.any() else float("nan")
        out["reward_hat_other"] = float(rhat[~on_goal].mean())
    elif bool(b.reward_3.isnan().all()):  # a brought dataset without true rewards: nothing to split by
        out["reward_hat_goal"] = out["reward_hat_other"] = float("nan")
    return out
