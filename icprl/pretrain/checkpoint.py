"""A fit's checkpoint: one ``policy.pt`` in a folder, a dict that embeds the config that made it.

Keys every study's checkpoint has: ``study``, ``algo``, ``seed``, ``config`` (the experiment config as
a dict), ``spec`` (what rebuilds the models), ``state_dict``, ``best_val_loss``, ``best_step``,
``steps``, ``history`` (validation rows) and ``seconds``. The study that wrote it reads it back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from icprl.store import storage

CHECKPOINT_FILE = "policy.pt"
REQUIRED = ("study", "algo", "seed", "config", "spec", "state_dict", "best_val_loss", "best_step", "history")


class CheckpointError(ValueError):
    """A checkpoint this code cannot use (names the file and what is missing)."""


def save(ckpt: dict[str, Any], directory: Path) -> Path:
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint for {directory} lacks {missing}")
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / CHECKPOINT_FILE
    torch.save(ckpt, path)
    return path


def read(ref: str | Path, study: str | None = None) -> dict[str, Any]:
    """The checkpoint dict in folder ``ref`` (an object-store folder: this node's copy). With ``study``,
    a checkpoint written by another study, or by a version of icprl before these keys, is refused."""
    path = storage.local(ref)
    file = path / CHECKPOINT_FILE if path.is_dir() else path
    ckpt = torch.load(file, map_location="cpu", weights_only=False)
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"{file}: not a checkpoint of this icprl version (no {missing}); train it again")
    if study is not None and ckpt["study"] != study:
        raise CheckpointError(f"{file}: a {ckpt['study']} checkpoint, not {study}'s")
    return ckpt
