"""The one place environment names are dispatched."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from icprl.config import EnvConfig
from icprl.tasks import darkroom


@dataclass(frozen=True)
class EnvFamily:
    name: str
    gym_id: str
    n_actions: int
    split: Callable[[EnvConfig], tuple[np.ndarray, np.ndarray]]
    """Fixed (train tasks, held-out tasks) from ``split_seed``."""
    optimal_return: Callable[[np.ndarray, EnvConfig], np.ndarray]
    """Oracle return per task, the ceiling every result is compared with."""


_FAMILIES = {
    "darkroom": EnvFamily(
        name="darkroom",
        gym_id="icprl/DarkRoom-v0",
        n_actions=darkroom.N_ACTIONS,
        split=lambda e: darkroom.task_split(e.size, e.n_tasks, e.n_test_tasks, e.split_seed),
        optimal_return=lambda goals, e: darkroom.optimal_return(goals, e.horizon, e.size, e.start),
    ),
}


def get(name: str) -> EnvFamily:
    try:
        return _FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; registered: {sorted(_FAMILIES)}") from None
