"""Config trees as plain data: dicts (checkpoints, manifests), flat params (MLflow), hashes, overrides."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from typing import Any, TypeVar

from icprl.config import schema
from icprl.config.schema import NEUTRAL, ExperimentConfig

T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Rebuild a (nested) config dataclass; unknown keys raise with their name."""
    kwargs: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key, value in data.items():
        if key not in fields:
            raise ValueError(f"{cls.__name__} has no field {key!r}")
        ftype = fields[key].type
        sub = _CONFIG_CLASSES.get(ftype if isinstance(ftype, str) else getattr(ftype, "__name__", ""))
        if sub is not None and isinstance(value, dict):
            kwargs[key] = from_dict(sub, value)
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def flatten(cfg: Any, prefix: str = "") -> dict[str, str]:
    """``{"train.beta": "1.0", ...}``: every hyperparameter as one flat string map (MLflow params)."""
    out: dict[str, str] = {}
    for key, value in (to_dict(cfg) if dataclasses.is_dataclass(cfg) else cfg).items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = json.dumps(value) if isinstance(value, list) else str(value)
    return out


def hash_view(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a :func:`to_dict` of a ``cls``) less its :data:`NEUTRAL` fields that are at their default,
    at every level: what every hash of a config reads."""
    out = dict(data)
    for f in dataclasses.fields(cls):
        if f.name not in out:
            continue
        if f.metadata.get(NEUTRAL) and out[f.name] == _default(f):
            del out[f.name]
            continue
        ftype = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        if ftype in _CONFIG_CLASSES and isinstance(out[f.name], dict):
            out[f.name] = hash_view(_CONFIG_CLASSES[ftype], out[f.name])
    return out


def _default(f: dataclasses.Field) -> Any:
    """A field's default as :func:`to_dict` writes it (a section's, from its factory, as a dict)."""
    if f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
        return to_dict(value) if dataclasses.is_dataclass(value) else value
    return f.default


def config_hash(*parts: Any) -> str:
    """Short content hash of config dataclasses (canonical JSON, :func:`hash_view`), used to name datasets
    and fits."""
    views = [hash_view(type(p), to_dict(p)) if dataclasses.is_dataclass(p) else p for p in parts]
    blob = json.dumps(views, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


NOT_FITTED = ("preset", "eval", "online", "tracking", "storage", "pack_fits")
"""Sections no fit reads: the deployment settings (``eval.*``, ``online.*``), where results go, how fits
share Train workers (``pack_fits``) and the preset's name (its fields are hashed as they are)."""


def fit_config(cfg: ExperimentConfig, sections: Sequence[str] | None = None) -> dict[str, Any]:
    """``cfg`` as its fits see it, for :func:`config_hash`: the ``sections`` a study reads (default: all),
    less :data:`NOT_FITTED`. Fits are named by this, so variants that differ only in how or where they
    deploy (``eval.teacher``, ``eval.split``, ``online.query``), or in where they store their results, share
    their fits, and a study's fits do not change with another study's sections."""
    out = hash_view(ExperimentConfig, to_dict(cfg))
    keep = set(out) if sections is None else set(sections)
    return {k: v for k, v in out.items() if k in keep and k not in NOT_FITTED}


def one_fit(cfg: ExperimentConfig, algo_field: str, algo: str) -> ExperimentConfig:
    """``cfg`` as the fit of one algorithm sees it, for naming that fit: the algorithm list (at the
    dotted ``algo_field``) cut to ``algo`` and the seed list emptied (a fit's name carries its seed). A
    variant that trains fewer algorithms or seeds (``--ablation`` with ``algo: [icpo]``) so names, and
    shares, the same fits. Where the algorithm's section trains each algorithm its own way
    (``MetaWorldConfig.per_algo``), its entry is folded into the section's ``train``."""
    cut = override(cfg, {algo_field: [algo], "seeds": []})
    section, node = _per_algo_section(cut, algo_field)
    if node is None:
        return cut
    # its own training folded into ``train``: set there or per algorithm, the same training is one fit
    folded = dataclasses.replace(node, train=node.train_of(algo), per_algo=type(node.per_algo)())
    return dataclasses.replace(cut, **{section: folded})


def fit_train(cfg: ExperimentConfig, train_field: str, algo: str) -> Any:
    """The ``TrainConfig`` that ``algo``'s fits of the study whose ``TrainConfig`` is at ``train_field``
    run: the section's ``train_of(algo)`` where it has per-algorithm training (Meta-World I-PRL), else
    the field itself."""
    _, node = _per_algo_section(cfg, train_field)
    return node.train_of(algo) if node is not None else field_at(cfg, train_field)


def _per_algo_section(cfg: ExperimentConfig, dotted: str) -> tuple[str, Any]:
    """The section holding the field at ``dotted`` (its path, and itself where it trains each algorithm
    its own way, i.e. has ``train_of``; else None)."""
    section = dotted.rpartition(".")[0]
    node = field_at(cfg, section) if section else cfg
    return section, (node if hasattr(node, "train_of") else None)


_CONFIG_CLASSES: dict[str, type] = {
    name: c for name, c in vars(schema).items() if isinstance(c, type) and dataclasses.is_dataclass(c)
}
"""Every config dataclass of this module by name (how :func:`from_dict` finds nested types)."""


def field_at(cfg: Any, dotted: str) -> Any:
    """The field (or section) of ``cfg`` at a dotted path, e.g. ``"tprl.train"`` (a study's ``train_field``)."""
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def override(cfg: ExperimentConfig, changes: dict[str, Any]) -> ExperimentConfig:
    """A copy of ``cfg`` with dotted-path fields replaced, e.g. ``{"train.lam": 5.0, "algos": ["icpo"]}``.

    An unknown path, or a value of another type than the field's, raises naming the path.
    """
    tree = to_dict(cfg)
    for path, value in changes.items():
        *sections, leaf = path.split(".")
        node = tree
        for key in sections:
            if not isinstance(node.get(key), dict):
                raise ValueError(f"config has no section {key!r} (in {path!r})")
            node = node[key]
        if leaf not in node or isinstance(node[leaf], dict):
            raise ValueError(f"config has no field {path!r}")
        old = node[leaf]
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not type(old):
            raise ValueError(f"config field {path!r} is a {type(old).__name__}, got {value!r}")
        node[leaf] = value
    return from_dict(ExperimentConfig, tree)
