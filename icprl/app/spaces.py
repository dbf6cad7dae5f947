"""Search spaces: the plain-data files in ``tune_spaces/`` turned into config variants."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

from icprl import studies
from icprl.config import ExperimentConfig, field_at, override, preset, settings
from icprl.runtime import search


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


METHOD_SETTINGS = {
    "tprl.eta", "tprl.discount", "tprl.weight_clip", "tprl.reward_gauge", "metaworld.gamma", "metaworld.reward_scale",
    "metaworld_tprl.eta", "metaworld_tprl.discount", "metaworld_tprl.weight_clip", "metaworld_tprl.gamma",
    "metaworld_tprl.reward_scale", "bandit.dts_alpha",
}  # fmt: skip
"""Settings outside ``train`` / ``model`` / ``eval`` sections that leave the dataset as it is."""


def searchable(key: str) -> bool:
    """A setting a search may vary: one the dataset does not depend on (every trial shares one)."""
    parts = key.split(".")
    return key in METHOD_SETTINGS or any(p in ("train", "model", "eval") for p in parts[:-1])


def load_search(path: str | Path, metric: str | None = None) -> search.SearchSpec:
    """A ``--tune`` file: ``{"study", "algo", "seed"?, "metric"?, "mode"?, "space": {key: {dist: args}},
    "asha"?: {"grace_period", "reduction_factor"}}``, every key a settable, searchable field."""
    file = Path(path)
    try:
        raw = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{file}: cannot read the search space ({e})") from e
    for key in ("study", "algo", "space"):
        if key not in raw:
            raise ValueError(f"{file}: missing field {key!r}")
    if raw["study"] not in studies.REGISTRY:
        raise ValueError(f"{file}: field 'study' is {raw['study']!r}, expected one of {sorted(studies.NAMES)}")
    study = studies.get(raw["study"])
    algos = field_at(preset("paper"), study.algo_field)
    if raw["algo"] not in algos:
        raise ValueError(f"{file}: field 'algo' is {raw['algo']!r}; {study.name} trains {list(algos)}")
    types = settings.leaf_types()
    for key, dist in raw["space"].items():
        if key not in types:
            raise ValueError(f"{file}: space key {key!r} is not a config field (see --show-config)")
        if key.split(".")[0] not in study.sections:
            raise ValueError(
                f"{file}: space key {key!r} is not read by {study.name}, which reads "
                f"{', '.join(f'{x}.*' for x in study.sections)} (e.g. {study.train_field}.lr)"
            )
        if not searchable(key):
            raise ValueError(f"{file}: space key {key!r} changes the dataset; a search varies training settings only")
        if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in search.DISTRIBUTIONS:
            raise ValueError(f"{file}: space[{key!r}] must be one of {sorted(search.DISTRIBUTIONS)} with its arguments")
    default_metric = "val_weak_regret" if raw["study"] == "dueling_bandit" else "val_return"
    chosen = metric or raw.get("metric", default_metric)
    if chosen != default_metric:
        raise ValueError(f"{file}: metric {chosen!r}: {raw['study']} searches report {default_metric!r}")
    asha = raw.get("asha", {})
    return search.SearchSpec(
        raw["study"], raw["algo"], int(raw.get("seed", 0)), chosen,
        raw.get("mode", "min" if chosen == "val_weak_regret" else "max"), raw["space"],
        int(asha.get("grace_period", 100)), int(asha.get("reduction_factor", 2)),
    )  # fmt: skip
