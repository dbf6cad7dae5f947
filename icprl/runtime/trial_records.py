"""A trial's record under ``<storage>/trials/<run name>/``: its checkpoint, evaluation and timing, and
what its evaluation depended on, so that ``--resume`` skips a trial that finished and runs again one
whose deployment changed."""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from icprl.config import ExperimentConfig, config_hash, hash_view
from icprl.report.records import Evaluation
from icprl.store import storage

TRIAL_RESULT = "trial.pkl"
"""A finished trial's checkpoint path and evaluation, under ``<storage>/trials/<run name>/``."""


def trial_dir(store: str | Path, run_name: str) -> str:
    return storage.join(storage.root(store), "trials", run_name)


def read_trial(store: str | Path, run_name: str) -> dict[str, Any] | None:
    """A finished trial's record, or None (missing, or cut short by a kill before its rename)."""
    f = storage.join(trial_dir(store, run_name), TRIAL_RESULT)
    try:
        rec = pickle.loads(storage.read_bytes(f))
    except Exception:  # noqa: BLE001 - missing or unreadable: the trial runs again
        return None
    # a record of an older icprl (its evaluation a plain dict) is run again
    return rec if isinstance(rec, dict) and isinstance(rec.get("eval"), Evaluation) else None


def deployment_key(study: str, dataset: str, cfg_dict: Mapping[str, Any]) -> str:
    """What a trial's evaluation depends on beyond its fit: the study that deploys it, the dataset it
    deploys on and the whole config. Variants that share a fit (same run name: they differ in
    ``eval.teacher`` or in the ``online`` section, or are ``darkroom_iprl`` and ``darkroom_iprl_online``)
    differ here, so a ``--resume`` reuses another variant's fit but never its evaluation. Which other
    algorithms and seeds the sweep runs (``algos`` at any level, ``seeds``) and where it logs (``tracking``)
    do not change one fit's evaluation, and nor does whether fits were packed (``pack_fits``), so they are
    left out."""
    drop = {"algos", "seeds", "tracking", "pack_fits"}
    view = hash_view(ExperimentConfig, dict(cfg_dict))  # a setting added later, at its default, changes nothing
    cfg = {k: ({n: x for n, x in v.items() if n != "algos"} if isinstance(v, Mapping) else v)
           for k, v in view.items() if k not in drop}  # fmt: skip
    return config_hash(study, dataset, cfg)


def write_trial(store: str | Path, run_name: str, record: dict[str, Any]) -> None:
    storage.write_bytes(storage.join(trial_dir(store, run_name), TRIAL_RESULT), pickle.dumps(record))
