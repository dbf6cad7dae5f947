"""Trajectory pairs as tensors (both T-PRL studies): the ``tprl`` / ``mwtprl`` tables' rows, and
which other row of the same task conditions each one."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch

from icprl.datasets.loader import select_rows, to_device


class Traj(NamedTuple):
    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]


class PairBatch(NamedTuple):
    """Rows of the ``tprl`` table. ``reward_*`` are the true rewards: metrics only, never model input."""

    obs_1: torch.Tensor
    action_1: torch.Tensor
    next_obs_1: torch.Tensor
    obs_2: torch.Tensor
    action_2: torch.Tensor
    next_obs_2: torch.Tensor
    obs_3: torch.Tensor
    action_3: torch.Tensor
    next_obs_3: torch.Tensor
    label: torch.Tensor
    query_obs: torch.Tensor
    query_action: torch.Tensor
    reward_1: torch.Tensor
    reward_2: torch.Tensor
    reward_3: torch.Tensor

    def __len__(self) -> int:
        return self.obs_1.shape[0]

    def select(self, idx: Any) -> PairBatch:
        """Rows ``idx`` (what :func:`icprl.deploy.darkroom.deploy_offline` asks of its contexts)."""
        return select_rows(self, idx)

    def to(self, device: torch.device) -> PairBatch:
        return to_device(self, device)

    def traj(self, k: int) -> Traj:
        return Traj(getattr(self, f"obs_{k}"), getattr(self, f"action_{k}"), getattr(self, f"next_obs_{k}"))

    def ordered(self) -> tuple[Traj, Traj]:
        """(preferred, non-preferred) trajectory of every pair."""
        return self.ordered_rows(slice(None))

    def ordered_rows(self, idx: Any) -> tuple[Traj, Traj]:
        """(preferred, non-preferred) trajectory of the pairs at ``idx``, reading only their two
        trajectories and label (the fields may be on-disk columns)."""
        y = self.label[idx].bool()
        t1 = Traj(self.obs_1[idx], self.action_1[idx], self.next_obs_1[idx])
        t2 = Traj(self.obs_2[idx], self.action_2[idx], self.next_obs_2[idx])
        pick = lambda a, b: torch.where(y.view(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
        return Traj(*map(pick, t1, t2)), Traj(*map(pick, t2, t1))


class PartnerRows(NamedTuple):
    """The pairs ``rows`` of ``batch``, in that order, read only when a slice of them is asked for:
    the conditioning pairs of a whole split without copying them."""

    batch: PairBatch
    rows: torch.Tensor

    def __len__(self) -> int:
        return len(self.rows)

    def ordered_rows(self, idx: Any) -> tuple[Traj, Traj]:
        return self.batch.ordered_rows(self.rows[idx])


def same_task_partners(task_id: np.ndarray) -> np.ndarray:
    """For each row, the next row of the same task (cyclically; itself when it is its task's only
    row): the pair that conditions R_psi and DIT when this row is scored."""
    partner = np.empty(len(task_id), np.int64)
    for t in np.unique(task_id):
        rows = np.flatnonzero(task_id == t)
        partner[rows] = np.roll(rows, -1) if len(rows) > 1 else rows
    return partner


def conditioning_rows(
    task_id: np.ndarray, quality: np.ndarray | None = None, per_quality: int | None = None
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """For each task: its rows, and those of them that condition the ranking of its other pairs
    (``preference_metrics``, the Bayes bound): every row, or with ``per_quality`` the first
    ``per_quality`` rows of each quality. A validation task holds 100 pairs at the laptop preset, so
    ranking from all of them would be 100 x 99 scorings a task against a held-out task's 12 x 11."""
    for t in np.unique(task_id):
        rows = np.flatnonzero(task_id == t)
        if per_quality is None or quality is None:
            yield rows, rows
            continue
        q = np.asarray(quality)[rows]
        yield rows, np.sort(np.concatenate([rows[q == v][:per_quality] for v in np.unique(q)]))
