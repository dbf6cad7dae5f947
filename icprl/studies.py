"""The one registry of studies: what ``jobs/full_sweep.py``, the search spaces and the sweep table
need to know of each. A new study is a module with ``steps(cfg, progress, resume, tags)`` (a
generator, see :mod:`icprl.distributed`) and ``cost(cfg)`` (its work, for the time estimate:
:mod:`icprl.estimate`), plus one entry here; the sweep tables its results (:func:`icprl.sweep.rows_of`);
``studies.get(name).run(cfg)`` runs one study alone.

Modules are imported on first use, so reading the registry costs nothing.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Study:
    name: str
    module: str
    """Its module: ``steps`` and ``cost``."""
    algo_field: str
    """Dotted config path of its algorithm list (the search-space files' ``algo`` axis)."""
    train_field: str
    """Dotted config path of its ``TrainConfig`` (``--device`` sets its ``device``)."""
    title: str
    env: str
    """``darkroom``, ``metaworld`` or ``dueling_bandit``: how its results become table rows."""
    setting: str
    """``iprl`` or ``tprl``: which paper figure its returns join."""

    def steps(self) -> Callable[..., Any]:
        return importlib.import_module(self.module).steps

    def cost(self, cfg: Any) -> Any:
        """Its :class:`icprl.estimate.StudyCost` under ``cfg`` (the sweep's time estimate)."""
        return importlib.import_module(self.module).cost(cfg)

    def run(
        self, cfg: Any, progress: Callable[[str], None] = print, resume: bool = False, tags: dict | None = None
    ) -> Any:
        """Run the whole study alone on the connected Ray cluster (its trials in a Tune run of their
        own) and log it to MLflow; ``jobs/full_sweep.py`` pools several studies' trials instead."""
        from icprl import distributed

        return distributed.drive(self.steps()(cfg, progress, resume, tags))


REGISTRY: dict[str, Study] = {
    s.name: s
    for s in (
        Study("darkroom_iprl", "icprl.study", "algos", "train", "DarkRoom I-PRL", "darkroom", "iprl"),
        Study("darkroom_tprl", "icprl.tprl_study", "tprl.algos", "tprl.train", "DarkRoom T-PRL", "darkroom", "tprl"),
        Study(
            "dueling_bandit", "icprl.bandit_study", "bandit.algos", "bandit.train", "dueling bandits",
            "dueling_bandit", "iprl",
        ),
        Study(
            "metaworld_iprl", "icprl.metaworld_study", "metaworld.algos", "metaworld.train", "Meta-World reach I-PRL",
            "metaworld", "iprl",
        ),
        Study(
            "metaworld_tprl", "icprl.mw_tprl_study", "metaworld_tprl.algos", "metaworld_tprl.train",
            "Meta-World reach T-PRL", "metaworld", "tprl",
        ),
    )
}  # fmt: skip
NAMES = tuple(REGISTRY)


def get(name: str) -> Study:
    if name not in REGISTRY:
        raise ValueError(f"unknown study {name!r}; available: {list(NAMES)}")
    return REGISTRY[name]
