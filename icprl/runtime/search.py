"""Hyperparameter search on the validation tasks as a Ray Tune run (``--tune SPACE.json``).

Each trial samples a config from the space (Optuna's TPE through ``OptunaSearch``), fits one
(algorithm, seed) on a TorchTrainer whose validation losses reach Tune as they happen, so ASHA can
stop the unpromising fits early, then deploys the fit on the **validation** tasks' contexts and
reports ``val_return`` (bandits: ``val_weak_regret``, lower is better). The held-out tasks are never
touched: the best config is written to a file that ``--config`` takes, and its held-out evaluation
is a separate, explicit sweep.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import ray.util
import torch
from ray import tune
from ray._raylet import PlacementGroupID
from ray.tune import Callback
from ray.tune.integration.ray_train import TuneReportCallback
from ray.tune.schedulers import ASHAScheduler
from ray.tune.search.optuna import OptunaSearch
from ray.util.placement_group import PlacementGroup

from icprl.config import ExperimentConfig, fit_train, from_dict, override, to_dict
from icprl.report.records import Evaluation
from icprl.runtime.fit import PLACEMENT_GROUP, fit_policy
from icprl.store import storage
from icprl.studies.base import Study


@dataclass(frozen=True)
class SearchSpec:
    """A search-space file (``tune_spaces/search_*.json``), checked."""

    study: str
    algo: str
    seed: int
    metric: str
    mode: str
    space: Mapping[str, Mapping[str, Any]]
    """``key -> {"loguniform": [lo, hi]} | {"uniform": [lo, hi]} | {"choice": [...]} | {"randint": [lo, hi]}``."""
    grace_period: int
    reduction_factor: int


class FinalScoreSearch(OptunaSearch):
    """Optuna's TPE told each trial's final validation score only: the results a fit reports while it
    trains carry ``val_loss`` (ASHA's metric), not the search's."""

    def on_trial_result(self, trial_id: str, result: dict[str, Any]) -> None:
        if self.metric in result:
            super().on_trial_result(trial_id, result)


class TrialLog(Callback):
    """What each trial reported (its sampled settings, last step and validation loss, its validation
    score), kept in the driver: the Tune result files are off (``TUNE_DISABLE_AUTO_CALLBACK_LOGGERS``).

    It also removes the placement group of a trial's fit once the trial has ended. ASHA stops a trial
    by ending its actor, which owns the Train controller, so the fit's placement group (its workers'
    CPUs) outlives it. Train's own cleaner asks the State API whether the controller lives, and a local
    Ray started without the dashboard has none: the CPUs stay booked and the next trial's worker group
    times out (measured with ray 2.60: the third trial of two at a time). Each fit reports its group's
    id (:data:`icprl.runtime.fit.PLACEMENT_GROUP`); the group is removed by that id.
    """

    def __init__(self, keys: Sequence[str], metric: str) -> None:
        self.keys, self.metric = tuple(keys), metric
        self.rows: dict[str, dict[str, Any]] = {}

    def _row(self, trial: Any) -> dict[str, Any]:
        if trial.trial_id not in self.rows:
            cfg = trial.config or {}
            self.rows[trial.trial_id] = {
                **{k: cfg.get(k) for k in self.keys}, self.metric: None, "last_val_loss": None, "steps": 0,
                "stopped_early": False, "error": None,
            }  # fmt: skip
        return self.rows[trial.trial_id]

    def on_trial_result(
        self, iteration: int, trials: list[Any], trial: Any, result: dict[str, Any], **info: Any
    ) -> None:
        row = self._row(trial)
        if "val_loss" in result:
            row["last_val_loss"], row["steps"] = float(result["val_loss"]), int(result["step"])
        if self.metric in result:
            row[self.metric] = float(result[self.metric])

    def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        row = self._row(trial)
        row["stopped_early"] = row[self.metric] is None
        self._release(trial)

    def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._row(trial)["error"] = f"failed (traceback: {trial.path}/error.txt)"
        self._release(trial)

    @staticmethod
    def _release(trial: Any) -> None:
        hex_id = (trial.last_result or {}).get(PLACEMENT_GROUP)
        if not hex_id:
            return
        if ray.util.placement_group_table().get(hex_id, {}).get("state") not in ("CREATED", "PENDING", "RESCHEDULING"):
            return  # the fit finished and Train removed it
        ray.util.remove_placement_group(PlacementGroup(PlacementGroupID(bytes.fromhex(hex_id))))


DISTRIBUTIONS = {
    "loguniform": lambda a: tune.loguniform(*a),
    "uniform": lambda a: tune.uniform(*a),
    "randint": lambda a: tune.randint(*a),
    "choice": lambda a: tune.choice(list(a)),
}


def param_space(spec: SearchSpec) -> dict[str, Any]:
    return {k: DISTRIBUTIONS[next(iter(d))](next(iter(d.values()))) for k, d in spec.space.items()}


def validation_score(study: Study, ev: Evaluation) -> float:
    """The number a trial is ranked by: the mean return over every validation context (DarkRoom: the
    mean of each context's episodes), or for bandits the mean weak regret at the horizon."""
    v = np.asarray(ev.values, dtype=float)
    if study.name == "dueling_bandit":
        return float(v[:, -1].mean())
    return float(v.reshape(len(v), -1).mean())


def _trial(config: dict[str, Any], base: dict[str, Any], study: Study, spec: SearchSpec, dataset: str, device: str):
    cfg = override(from_dict(ExperimentConfig, base), config)
    name = f"search-{study.name}-{spec.algo}-{tune.get_context().get_trial_id()}"
    tc = fit_train(cfg, study.train_field, spec.algo)
    # no Train retry: when ASHA stops this trial, TrialLog removes the fit's placement group, and a
    # controller still alive to see its worker go would start a new group that nobody removes (the next
    # trials' workers then wait for CPUs forever; seen with the controller polling every 0.25 s)
    ckpt = fit_policy(
        cfg, study, spec.algo, spec.seed, dataset, device, tc.num_workers, name, [TuneReportCallback()], max_failures=0
    )
    # deployed in the trial's own process, which books no CPU (the fit's worker has released its CPU):
    # a one-CPU evaluation task could wait behind the next trial's fit
    torch.set_num_threads(1)
    ev = study.evaluate(cfg, ckpt, dataset, spec.seed, "val")
    # ``step`` too: ASHA reads its time attribute from every result
    tune.report({spec.metric: validation_score(study, ev), "checkpoint_path": ckpt, "step": tc.max_steps})


LOSS_NEUTRAL = ("lr", "weight_decay", "batch_size", "grad_clip")
"""Training settings that leave the validation loss's definition as it is (optimizer settings; the
model sections too): ASHA may compare two trials' validation losses only if they measure the same thing."""


def why_no_asha(study: Study, cfg: ExperimentConfig, spec: SearchSpec) -> str | None:
    """Why this search runs every sampled config to its end (no ASHA), or None.

    ICRG's fits have stages (reward model, values, policy) that each restart their steps and report a
    loss of their own. And a searched setting of the objective (ICPO's lambda or beta, T-PRL's eta, ...)
    changes what the validation loss measures: in the laptop search of 2026-12-16 the losses at
    lambda = 0.9 were 0.67 and at lambda = 0.1 1.49, so ASHA culled every small-lambda trial at its
    first rung for a loss that was never comparable."""
    if any(len(t.stages) > 1 for t in study.cost(cfg).trials if t.algo == spec.algo):
        return f"{spec.algo}'s stages each restart their steps"
    changing = [k for k in spec.space if ".model." not in f".{k}" and k.rsplit(".", 1)[-1] not in LOSS_NEUTRAL]
    if changing:
        return f"{', '.join(changing)} change{'s' if len(changing) == 1 else ''} what the validation loss measures"
    return None


def run_search(
    cfg: ExperimentConfig, study: Study, spec: SearchSpec, dataset: str, device: str, num_samples: int,
    concurrent: int, out: Path, fixed: Mapping[str, str] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The search; returns the best trial's settings, its score and the table of every trial (also
    written to ``out``: ``trials.csv``, and ``best_config.json``: the ``fixed`` settings the search ran
    with, as ``--set`` gave them, then the best trial's)."""
    tc = fit_train(cfg, study.train_field, spec.algo)
    scheduler = None if why_no_asha(study, cfg, spec) else ASHAScheduler(
        metric="val_loss", mode="min", time_attr="step",
        # one past the fit's last step: ASHA stops a trial that reaches max_t, which would cut it off
        # between its last validation loss and its deployment on the validation tasks
        max_t=tc.max_steps + 1,
        grace_period=max(tc.eval_every, min(spec.grace_period, tc.max_steps)),
        reduction_factor=spec.reduction_factor,
    )  # fmt: skip
    search = FinalScoreSearch(metric=spec.metric, mode=spec.mode, seed=spec.seed)
    trainable = tune.with_resources(
        tune.with_parameters(_trial, base=to_dict(cfg), study=study, spec=spec, dataset=dataset, device=device),
        {"CPU": 0, "memory": 256 * 2**20},
    )
    log = TrialLog(list(spec.space), spec.metric)
    tuner = tune.Tuner(
        trainable,
        param_space=param_space(spec),
        tune_config=tune.TuneConfig(
            search_alg=search, scheduler=scheduler, num_samples=num_samples, max_concurrent_trials=concurrent
        ),
        run_config=tune.RunConfig(
            name=f"search-{study.name}-{time.strftime('%Y%m%d-%H%M%S')}",
            storage_path=storage.join(storage.root(cfg.storage), "tune"),
            callbacks=[log],
            verbose=0,
        ),
    )
    # the validation losses (ASHA's metric) arrive during training, val_return (the search's) only at the
    # end: Tune's default check wants every result to carry the search's metric
    os.environ["TUNE_DISABLE_STRICT_METRIC_CHECKING"] = "1"
    tuner.fit()
    rows = list(log.rows.values())
    done = [x for x in rows if x[spec.metric] is not None]
    if not done:
        raise RuntimeError(
            f"no search trial reached its validation evaluation ({len(rows)} trials: "
            f"{sum(r['stopped_early'] for r in rows)} stopped early, "
            f"{sum(r['error'] is not None for r in rows)} failed)"
        )
    best = (max if spec.mode == "max" else min)(done, key=lambda x: x[spec.metric])
    settings = {k: best[k] for k in spec.space}
    out.mkdir(parents=True, exist_ok=True)
    # the whole config of the search, not only the searched keys: the held-out run is the same config
    (out / "best_config.json").write_text(json.dumps({**(fixed or {}), **settings}, indent=2) + "\n")
    keys = list(rows[0])
    lines = [",".join(keys)] + [",".join("" if x[k] is None else str(x[k]) for k in keys) for x in rows]
    (out / "trials.csv").write_text("\n".join(lines) + "\n")
    return {"best": settings, "score": best[spec.metric], "trials": rows}


def table(result: Mapping[str, Any], spec: SearchSpec) -> str:
    """Every trial, best first: its settings, its validation score, its steps, whether ASHA stopped it
    (at a rung, the last one included: a fit culled at its last step is not deployed)."""
    keys = list(spec.space)
    sign = -1 if spec.mode == "max" else 1
    lines = [f"| {' | '.join(keys)} | {spec.metric} | steps | stopped by ASHA |", "|" + "---|" * (len(keys) + 3)]
    for r in sorted(result["trials"], key=lambda x: (x[spec.metric] is None, sign * (x[spec.metric] or 0))):
        score = "-" if r[spec.metric] is None else f"{r[spec.metric]:.4g}"
        early = "failed" if r["error"] else "yes" if r["stopped_early"] else "no"
        values = " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys)
        lines.append(f"| {values} | {score} | {r['steps']} | {early} |")
    return "\n".join(lines)
