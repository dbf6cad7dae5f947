"""Search spaces: the plain-data files in ``tune_spaces/`` turned into config variants."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

from icprl import studies
from icprl.config import ExperimentConfig, override


def load(path: str | Path) -> dict[str, Any]:
    file = Path(path)
    try:
        space = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{file}: cannot read the search space ({e})") from e
    for key in ("study", "axes"):
        if key not in space:
            raise ValueError(f"{file}: missing field {key!r}")
    if space["study"] not in studies.REGISTRY:
        raise ValueError(f"{file}: field 'study' is {space['study']!r}, expected one of {sorted(studies.NAMES)}")
    return space


def variants(
    cfg: ExperimentConfig, path: str | Path, ablation: str | None = None
) -> list[tuple[str, ExperimentConfig]]:
    """``(label, config)`` for every point of the named ablation grid, or the file's default axes.

    Each grid names an ``algo`` list and config fields (dotted paths) with lists of values; every
    combination is one variant. Unknown fields or values of the wrong type raise naming the file.
    """
    space = load(path)
    study = space["study"]
    if ablation is None:
        grid: dict[str, Any] = {"algo": space["axes"].get("algo")}
    else:
        known = space.get("ablations", {})
        if ablation not in known:
            raise ValueError(f"{path}: no ablation {ablation!r}; the file has {sorted(known)}")
        grid = dict(known[ablation])
    algos = grid.pop("algo", None)
    keys = sorted(grid)
    out = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        changes: dict[str, Any] = dict(zip(keys, combo, strict=True))
        if algos:
            changes[studies.get(study).algo_field] = list(algos)
        try:
            variant = override(cfg, changes)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e
        label = ",".join(f"{k}={v}" for k, v in zip(keys, combo, strict=True)) or "default"
        out.append((label, variant))
    return out
