"""Evaluation on Ray: a sweep's evaluation actors (one per trial slot) and one-CPU tasks."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from typing import Any

import ray
import torch

from icprl.pretrain.fit import peak_rss_mb
from icprl.report.records import Evaluation


def _measured(out: Any) -> Any:
    """An :class:`Evaluation` gets the deploying process's peak memory; anything else is returned as is."""
    return dataclasses.replace(out, peak_rss_mb=peak_rss_mb()) if isinstance(out, Evaluation) else out


@ray.remote(num_cpus=1, scheduling_strategy="DEFAULT")
def call_remote(fn: Callable[..., Any], *args: Any) -> Any:
    """Evaluation work on one CPU (one torch thread): deployment, baselines. Launched from a Tune
    trial it must not join the trial's placement group (which books no CPU): hence ``DEFAULT``."""
    torch.set_num_threads(1)
    return _measured(fn(*args))


_eval_actor: str | None = None
"""Name of the evaluation actor of the trial running in this process (set by :func:`icprl.runtime.trials._trial`)."""
_evaluated_on: str | None = None
"""Where :func:`evaluate` last sent work: an evaluation actor's name, or ``task`` (for the record)."""


@ray.remote(num_cpus=0, max_restarts=1, scheduling_strategy="DEFAULT")
class Evaluator:
    """A sweep's evaluation actor: one per trial slot, alive for the whole Tune run, so the
    process that deploys a checkpoint (torch and the study modules imported) serves every trial
    instead of a new one-CPU task process per trial (about 5 s of start-up CPU each, measured on the
    smoke sweep on 2 cores). It books no CPU: a trial evaluates after its fit has released its
    Train worker's, and the next fit's may start meanwhile (two fits and an evaluation share 2
    cores for the evaluation's seconds; nothing waits on anything)."""

    def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        torch.set_num_threads(1)
        return _measured(fn(*args))


def evaluate(fn: Callable[..., Any], *args: Any) -> ray.ObjectRef:
    """``fn(*args)`` on this trial's evaluation actor, or on a one-CPU task outside a sweep (or
    when that actor is gone): evaluation and baselines."""
    global _evaluated_on
    if _eval_actor is not None:
        try:
            ref = ray.get_actor(_eval_actor).run.remote(fn, *args)
            _evaluated_on = _eval_actor
            return ref
        except ValueError:  # no such actor (not started by this sweep, or killed)
            pass
    _evaluated_on = "task"
    return call_remote.remote(fn, *args)


class EvaluatorPool:
    """A sweep's evaluation actors (:class:`Evaluator`), by name: started by the trial phase (one per
    trial slot), and kept by their owner past it, so the sweep's baselines and shared deployments run
    in processes that have imported torch and the studies already instead of new one-CPU task processes
    (each pays several seconds of start-up CPU). :meth:`close` kills them."""

    def __init__(self) -> None:
        self._handles: dict[str, Any] = {}

    @property
    def names(self) -> list[str]:
        return list(self._handles)

    def ensure(self, n: int) -> list[str]:
        """At least ``n`` actors (started now where fewer are up); all their names."""
        while len(self._handles) < n:
            name = f"icprl-evaluator-{os.getpid()}-{time.time_ns()}-{len(self._handles)}"
            self._handles[name] = Evaluator.options(name=name).remote()
        return self.names

    def run(self, actor: str | None, fn: Callable[..., Any], *args: Any) -> ray.ObjectRef:
        """``fn(*args)`` on this pool's actor named ``actor``, or on a one-CPU task (None, or not one of its)."""
        handle = self._handles.get(actor) if actor is not None else None
        return handle.run.remote(fn, *args) if handle is not None else call_remote.remote(fn, *args)

    def submit(self, k: int, fn: Callable[..., Any], *args: Any) -> ray.ObjectRef:
        """``fn(*args)`` on the ``k``-th actor (round-robin), or on a one-CPU task when none is up."""
        names = self.names
        return self.run(names[k % len(names)] if names else None, fn, *args)

    def close(self) -> None:
        for h in self._handles.values():
            ray.kill(h)
        self._handles = {}


def use_actor(name: str | None) -> None:
    """Send this process's next evaluations to the evaluation actor ``name`` (None: one-CPU tasks)."""
    global _eval_actor
    _eval_actor = name


def split_args(split: str) -> tuple[str, ...]:
    """The ``split`` argument of a study's ``evaluate``, left out for the held-out tasks (its default), so
    a study whose ``evaluate`` takes no split (it deploys on the held-out tasks only) runs unchanged."""
    return () if split == "test" else (split,)


def evaluated_on() -> str | None:
    """Where :func:`evaluate` last sent work (for the trial's record)."""
    return _evaluated_on
