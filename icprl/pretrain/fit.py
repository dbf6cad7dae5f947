"""The pretraining loop of one model, as plain Python (the runtime runs it in a Ray Train worker).

It names no study: a study hands it a :class:`Problem` (the model, its data and its loss) and gets a
checkpoint back. Validation uses held-apart *pretraining* tasks only, with each method's own
objective (ICPO never sees optimal-action labels, not even for early stopping). The best validation
state is kept.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import functools
import resource
import time
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import nn

from icprl.config import TrainConfig, to_dict
from icprl.datasets.loader import select_rows, to_device

Report = Callable[[dict[str, float], dict[str, Any] | None], None]
"""``report(metrics, checkpoint or None)``: every validation row, then the summary with the checkpoint."""
Loss = Callable[[nn.Module, Any, bool], torch.Tensor]
"""``loss(policy, batch, training)``; ``policy`` may be a DDP wrapper of the problem's ``core``."""


class Problem(NamedTuple):
    """What a study hands the loop: a model, its training and validation data, its loss."""

    study: str
    core: nn.Module
    spec: dict[str, Any]
    """Enough to rebuild ``core`` (with the config) when the study loads the checkpoint."""
    train_data: Any
    val_data: Any
    loss: Loss
    tc: TrainConfig


TIMING_KEYS = ("seconds", "steps_seconds_total", "val_seconds_total")
"""The final report's timing figures of a fit (its whole time in the worker, its steps', its validations')."""


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return frozenset(next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), []))
    except OSError:  # not Linux: unknown, assumed native
        return frozenset({"avx512_bf16"})


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively: CUDA, or a CPU with AVX512-BF16 or AMX-BF16. Elsewhere
    autocast emulates it (the paper-size step 29x slower than fp32 on a 2-core AVX2 EPYC, 2026-12-17)."""
    return device.type != "cpu" or bool({"avx512_bf16", "amx_bf16"} & _cpu_flags())


def resolve_precision(precision: str, device: torch.device) -> str:
    """``TrainConfig.precision`` on ``device``: ``auto`` is bf16 where ``device`` computes it natively
    (:func:`native_bf16`) and fp32 elsewhere; fp32 and bf16 are themselves."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"train.precision must be fp32, bf16 or auto, got {precision!r}")
    return precision


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """The forward pass's precision (``TrainConfig.precision``): bf16 autocast on ``device``, or fp32."""
    precision = resolve_precision(precision, device)
    if precision == "bf16":
        if not native_bf16(device):
            warnings.warn(
                "train.precision=bf16 on a CPU without AVX512-BF16 or AMX: bfloat16 is emulated, "
                "many times slower than fp32 (measured 29x at the paper size); use train.precision=fp32",
                RuntimeWarning, stacklevel=2,
            )  # fmt: skip
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
"""glibc's ``mallopt`` parameters (malloc.h)."""
MMAP_THRESHOLD_MAX = 32 << 20
"""The largest mmap threshold glibc accepts on 64-bit (its ``DEFAULT_MMAP_THRESHOLD_MAX``)."""


@functools.cache
def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks of up to 32 MiB for reuse instead of handing them back to
    the kernel; True where it applied (False off glibc: macOS, musl).

    A training step allocates and frees the same activation and gradient tensors every time, several
    of them megabytes large (T-PRL's reward estimator: 10 MiB attention scores per layer). By default
    glibc maps blocks that large fresh and unmaps them on free, or trims its heap, so every step
    touches its pages anew: 9,000-13,000 page faults a step for R_psi on a 2-core VM (15-22 ms of
    kernel time in a 380-415 ms step), against 0-660 with this (0-1.4 ms; docs/results.md, *bf16 for
    T-PRL, and page faults*). Results are unchanged to the bit: only where memory comes from changes.
    The process keeps its peak working set resident, which a fit reaches anyway."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # -1 as the trim threshold: never trim the heap's top (malloc(3), "M_TRIM_THRESHOLD")
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(mallopt(M_TRIM_THRESHOLD, -1))


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MiB (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def fit_module(
    core: nn.Module,
    loss_fn: Loss,
    train_data: Any,
    val_data: Any,
    tc: TrainConfig,
    seed: int,
    device: torch.device,
    report: Report,
    rank: int = 0,
    wrap: Callable[[nn.Module], nn.Module] | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, float], list[dict[str, float]]]:
    """AdamW on ``loss_fn`` over random batches of ``train_data`` with early stopping on
    ``val_data`` (``tc.keep = "last"``: no early stop, the last step kept); returns the kept state dict,
    a summary (``best_*``: the kept step's) and the validation history."""
    t0 = time.perf_counter()
    keep_freed_memory()
    precision = resolve_precision(tc.precision, device)  # what ``auto`` becomes here, once
    policy = wrap(core) if wrap else core
    val_all = len(val_data)
    if 0 < tc.val_rows < val_all:  # evenly spaced, so every task of an ordered split keeps its share
        val_data = select_rows(val_data, spaced_rows(val_all, tc.val_rows))
    opt = torch.optim.AdamW(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    gen = torch.Generator().manual_seed(seed * 1000 + rank)
    best_val, best_step, best_state, bad = float("inf"), 0, copy.deepcopy(core.state_dict()), 0
    history: list[dict[str, float]] = []
    running, n_run, step, step_time, val_time, n_val = 0.0, 0, 0, 0.0, 0.0, 0
    for step in range(1, tc.max_steps + 1):
        ts = time.perf_counter()
        idx = torch.randint(len(train_data), (tc.batch_size,), generator=gen)
        with autocast(precision, device):
            loss = loss_fn(policy, to_device(select_rows(train_data, idx), device), True)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(policy.parameters(), tc.grad_clip)
        opt.step()
        running, n_run = running + loss.item(), n_run + 1
        step_time += time.perf_counter() - ts
        if step % tc.eval_every == 0 or step == tc.max_steps:
            tv = time.perf_counter()
            with autocast(precision, device):
                val = mean_loss(policy, loss_fn, val_data, device)
            val_time, n_val = val_time + time.perf_counter() - tv, n_val + 1
            row = {
                "step": float(step),
                "train_loss": running / n_run,
                "val_loss": val,
                "samples": float(step * tc.batch_size),
                "seconds": time.perf_counter() - t0,
            }
            history.append(row)
            running, n_run = 0.0, 0
            improved = val < best_val - 1e-6
            if improved or tc.keep == "last":  # "last": every validation's state replaces the kept one
                best_val, best_step = val, step
                best_state = copy.deepcopy(core.state_dict())
            bad = 0 if improved else bad + 1
            report(row, None)
            if bad >= tc.patience and tc.keep == "best":
                break
    core.load_state_dict(best_state)
    summary = {
        "best_val_loss": best_val,
        "best_step": float(best_step),
        "steps": float(step),
        "step_seconds": step_time / max(step, 1),
        "val_seconds": val_time / max(n_val, 1),
        "steps_seconds_total": step_time,
        "val_seconds_total": val_time,
        "val_seconds_full": val_time / max(n_val, 1) * val_all / max(len(val_data), 1),
        "peak_rss_mb": peak_rss_mb(),
        "bf16": float(precision == "bf16"),
    }
    return {k: v.cpu() for k, v in best_state.items()}, summary, history


def spaced_rows(n: int, k: int) -> torch.Tensor:
    """``k`` distinct row indices of ``0..n-1`` (``k <= n``), evenly spaced, the first and last among them."""
    return torch.linspace(0, n - 1, k).round().long()


VAL_CHUNK = 256
"""Rows a validation pass scores at a time (the estimate prices its passes by it)."""


@torch.no_grad()
def mean_loss(policy: nn.Module, loss_fn: Loss, data: Any, device: torch.device, chunk: int = VAL_CHUNK) -> float:
    """Mean loss over ``data`` in chunks moved to ``device`` (every query scored), in eval mode."""
    policy.eval()
    total, n = 0.0, 0
    for i in range(0, len(data), chunk):
        b = to_device(select_rows(data, slice(i, i + chunk)), device)
        total += float(loss_fn(policy, b, False)) * len(b)
        n += len(b)
    policy.train()
    return total / n


def train(
    make: Callable[[], Problem],
    cfg: Any,
    algo: str,
    seed: int,
    device: torch.device,
    report: Report,
    rank: int = 0,
    wrap: Callable[[nn.Module], nn.Module] | None = None,
) -> dict[str, Any]:
    """Seed torch, build the problem (its model's initial weights follow the seed), fit it, report the
    summary with the checkpoint and return the checkpoint (:mod:`icprl.pretrain.checkpoint`)."""
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    problem = make()
    state, summary, history = fit_module(
        problem.core, problem.loss, problem.train_data, problem.val_data, problem.tc, seed, device, report, rank, wrap
    )
    ckpt = {
        "state_dict": state,
        "study": problem.study,
        "spec": problem.spec,
        "config": to_dict(cfg),
        "algo": algo,
        "seed": seed,
        **summary,
        "best_step": int(summary["best_step"]),
        "steps": int(summary["steps"]),
        "step_seconds": summary["step_seconds"],
        "val_seconds": summary["val_seconds"],
        "peak_rss_mb": peak_rss_mb(),
        "history": history,
        "seconds": time.perf_counter() - t0,
    }
    report({**summary, "seconds": ckpt["seconds"]}, ckpt)
    return ckpt
