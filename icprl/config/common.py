"""The settings every study shares (the bottom of :mod:`.schema`, which re-exports them): the names of
qualities and algorithms, the model and its training, and each algorithm's own training length
(``per_algo`` sections)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Literal

Quality = Literal["low", "medium", "high"]
QUALITIES: tuple[Quality, ...] = ("low", "medium", "high")
Algo = Literal["dpt", "dp2t", "icpo"]
ALGOS: tuple[Algo, ...] = ("dpt", "dp2t", "icpo")
NEUTRAL = "hash_neutral_at_default"
"""Field metadata of a setting added after stores were named by the config's hashes: at its default it
is left out of them (:func:`icprl.config.serde.hash_view`), so adding it renames no dataset and no fit
(its value is still recorded everywhere else: manifests, checkpoints, MLflow params)."""


@dataclass(frozen=True)
class ModelConfig:
    """GPT-2 style causal transformer (appendix G)."""

    n_layer: int = 4
    n_head: int = 2
    n_embd: int = 32
    dropout: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 3e-4
    """Adam learning rate (appendix G)."""
    weight_decay: float = 1e-4
    batch_size: int = 64
    max_steps: int = 2000
    """Upper bound on optimiser steps; early stopping usually ends training first."""
    eval_every: int = 100
    """Validation (on held-apart *pretraining* tasks) every this many steps."""
    patience: int = 5
    """Stop after this many validations without improvement; the best checkpoint is kept."""
    keep: Literal["best", "last"] = field(default="best", metadata={NEUTRAL: True})
    """Which step a fit keeps: the best validation loss's, stopping early after ``patience`` validations
    without improvement (default), or the last of ``max_steps`` (validation every ``eval_every`` steps is
    still logged; no early stop). Meta-World I-PRL keeps its last: ICPO's validation loss there is
    miscalibrated, and all three methods deployed better from their last step (docs/results.md)."""
    val_rows: int = field(default=0, metadata={NEUTRAL: True})
    """Score at most this many rows of the validation split per validation, evenly spaced through it
    (0: every row, the default; at 0 it leaves fit names unchanged). The paper check (``--check``) sets
    256: a pass costs the same per row, and the check projects the whole split's pass from them
    (``val_seconds_full``)."""
    beta: float = 1.0
    """ICPO inverse temperature beta (eq. 9)."""
    lam: float = 0.1
    """ICPO lambda scaling the non-preferred log-probability (eq. 9; appendix L)."""
    icpo_query_mask: Literal["leave_one_out", "prefix"] = "prefix"
    """Which context steps an ICPO query state s_h sees: the steps before h (default), or all but h.
    ``leave_one_out`` leaks the label: step h+1's token holds s_{h+1}, the result of the preferred action."""
    icpo_queries: int = 50
    """Context steps scored per ICPO training batch (a random subset); 0 scores all of them."""
    grad_clip: float = 1.0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Chosen once by :func:`icprl.runtime.cluster.resolve_device`."""
    num_workers: int = 1
    """Ray Train workers per fit (at least 1: Train's in-process local mode, 0, cannot run inside a
    Tune trial, where ``ray.train.get_context`` raises; measured with ray 2.60)."""
    cpus_per_worker: float = 1.0
    """CPUs each Train worker books (fractions let several small fits share a core; measured on the
    smoke sweep on 2 cores, 0.5 did not help: a fit's ~40 s of process start-up is CPU-bound)."""
    torch_threads: int = 1
    """Intra-op threads per training worker (CPU)."""
    precision: Literal["fp32", "bf16", "auto"] = "fp32"
    """``bf16``: each step's forward pass and loss (and validation's) under ``torch.autocast`` in
    bfloat16; weights, gradients and the optimizer stay fp32, so do checkpoints and deployment.
    ``auto``: bf16 where the device computes it natively (CUDA, or a CPU with AVX512-BF16 or AMX-BF16),
    fp32 elsewhere; a fit reports which as ``bf16`` (1 or 0), so its MLflow run shows it.
    Measured on one core with AMX-BF16 (``python -m icprl.app.bench``, our DarkRoom model, batch 32):
    x0.5 at 4 x 32 (the laptop size), x0.97 at 4 x 64, x1.19 at 4 x 128, x1.3-1.6 at 6 x 256 (paper).
    On a CPU without AVX512-BF16 or AMX autocast emulates bf16: x0.035 at the paper size on a 2-core AVX2
    EPYC (77 s a step against 2.7 s), so a fit warns there (``icprl.pretrain.fit.native_bf16``)."""


@dataclass(frozen=True)
class TrainLength:
    """How long one algorithm trains, which step it keeps and in what precision, where it differs from
    its study's shared ``train`` (0 or empty: the shared value)."""

    max_steps: int = 0
    eval_every: int = 0
    patience: int = 0
    keep: Literal["", "best", "last"] = ""
    precision: Literal["", "fp32", "bf16", "auto"] = field(default="", metadata={NEUTRAL: True})
    """As ``TrainConfig.precision``, for this algorithm's fits only."""


def train_of(train: TrainConfig, own: TrainLength | None) -> TrainConfig:
    """``train`` with ``own``'s non-zero, non-empty entries (None: ``train`` itself)."""
    if own is None:
        return train
    changes = {f.name: getattr(own, f.name) for f in fields(own) if getattr(own, f.name)}
    return replace(train, **changes) if changes else train


def length_problem(per_algo: object, prefix: str) -> str | None:
    """The first entry of a ``per_algo`` section (at ``prefix``, e.g. ``"tprl.per_algo."``) no fit can
    train with, as one line naming it, or None."""
    section = prefix.removesuffix("per_algo.").rstrip(".")
    for f in fields(per_algo):  # type: ignore[arg-type]
        own = getattr(per_algo, f.name)
        for key in (g.name for g in fields(own) if g.type == "int"):
            if getattr(own, key) < 0:
                return f"{prefix}{f.name}.{key} = {getattr(own, key)}: must be >= 1, or 0 for {section}.train's"
    return None


@dataclass(frozen=True)
class MetaWorldLengths:
    """Each Meta-World I-PRL algorithm's own :class:`TrainLength` (chosen on the validation tasks:
    docs/results.md)."""

    dpt: TrainLength = field(default_factory=TrainLength)
    dp2t: TrainLength = field(default_factory=TrainLength)
    icpo: TrainLength = field(default_factory=TrainLength)


class PerAlgo:
    """``train_of`` of a section with ``train`` and ``per_algo`` (Meta-World I-PRL, both T-PRL studies)."""

    train: TrainConfig
    per_algo: MetaWorldLengths | TPRLLengths

    def train_of(self, algo: str) -> TrainConfig:
        """The training ``algo``'s fits run: ``train`` with ``algo``'s non-zero :attr:`per_algo` entries."""
        return train_of(self.train, getattr(self.per_algo, algo, None))


@dataclass(frozen=True)
class TPRLLengths:
    """Each T-PRL algorithm's own :class:`TrainLength` (ICRG's three stages share its entry)."""

    dp2t: TrainLength = field(default_factory=TrainLength)
    icrg: TrainLength = field(default_factory=TrainLength)
