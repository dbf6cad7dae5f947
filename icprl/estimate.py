"""How long a sweep will take, estimated from its plan before anything runs.

Each study states its work (:class:`StudyCost`: its data stage, SAC experts to train, and per trial
the optimiser steps and sequence length of every training stage); this module prices it with a
model of this kind of machine and of Ray's fixed costs:

- one optimiser step, on one torch thread, of a transformer that runs its ``C`` context tokens and then
  its ``Q`` query tokens (each query sees the context and itself: ``models/transformer.py``'s two
  passes): ``STEP_OVERHEAD * n_layer + FLOPs / FLOPS + QUERY_SCORE_SECONDS * B L h Q (C + 1)``, with
  ``FLOPs = 6 B (C + Q) (12 L d^2) + 6 B L d C (C + Q)`` (weights and attention, forward and backward).
  The last term is the query pass's attention outside SDPA (a masked matmul, softmax and their
  gradients over ``(B, h, Q, C + 1)`` scores), which costs far more per score than its FLOPs say. The
  constants fit steps measured inside laptop sweeps, two fits side by side on 2 cores (the
  :data:`CALIBRATION` table);
- each fit pays ``FIT_STARTUP`` seconds of Ray Train start-up (measured on the smoke sweep: a
  controller, a worker and helper actors, about 24 s of CPU on 2 cores) and its evaluation;
- SAC experts run ``SAC_STEPS_PER_S`` environment steps a second per actor, their evaluations
  included, for :func:`expected_sac_steps` steps (their retries' expected share included);
- trials run ``concurrent`` at a time (the sweep's rule: cluster CPUs // CPUs per fit).

The model assumes every fit reaches ``max_steps``; one that stops early takes less. Its constants are
one host's, so :func:`calibrate` prices a plan's fits from a store's records of them where it has some
(the fits it ran before at their measured time, the others at this machine's pace). An estimate of the
right order, not a promise.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

from icprl.config import ModelConfig, SACConfig, TrainConfig
from icprl.pretrain.fit import VAL_CHUNK

STEP_OVERHEAD = 0.02
"""Seconds per optimiser step and layer that do not scale with FLOPs (kernel launches, Python)."""
FLOPS = 6.7e10
"""Effective FLOP/s of one torch thread for our transformer shapes, two fits side by side (fitted with
``QUERY_SCORE_SECONDS`` to :data:`CALIBRATION` by least squares of the relative error, ``STEP_OVERHEAD`` kept;
the paper-size bench step, 6 x 256 alone on one thread, ran at 7e10 on the same host)."""
QUERY_SCORE_SECONDS = 3.9e-8
"""Seconds per query-pass attention score (batch row x layer x head x query x context key, the query's own
key included), forward and backward: about 1.2 ms per query of a Meta-World I-PRL step (ICPO at 50 and
150 queries: 0.203 and 0.325 s); the FLOP count alone (the model before) priced them at 0.109 and 0.130 s."""
VALIDATION_COST = 0.5
"""A validation chunk's forward pass, as a share of a training step's forward and backward at the same shapes."""
FIT_STARTUP = 30.0
"""Seconds of Ray Train start-up per fit, in wall time with two fits side by side on 2 cores."""
MUJOCO_STEPS_PER_S = 1900.0
"""Meta-World rollout steps a second over 2 Ray workers in a study's data stage, per row of 150 steps
(the laptop I-PRL study: 4,672 rows in 378 s, 2026-12-18; 9,272 at 400 contexts per task in 691 s,
2026-12-25; at 1,300 the estimate said 22 min for the latter)."""
TPRL_TRAJECTORY_COST = 1.15
"""A Meta-World T-PRL trajectory's generation time over an I-PRL context's, both 150 steps (one process,
200 pretraining rows each: 0.156 s against 0.136 s, 2026-12-25)."""
CACHED_DATA_SECONDS = 1.0
"""A study's data stage when its dataset is already in storage (its manifest is read, nothing made)."""
SAC_STEPS_PER_S = 88.0
"""SB3 SAC environment steps per second per expert actor, evaluations and snapshot branches included
(the laptop preset's 28 experts, two actors on 2 cores: 546k steps in 103.7 actor-minutes, 2026-12-18)."""
CONVERGED_AFTER = 1.35
"""A converging expert's steps over its ``converge_min_steps`` (the laptop experts: 20,192 on average over 15,000)."""


MISSED_BAR = 3 / 28
"""The share of expert runs whose kept networks succeed less than ``converge_success`` (the laptop
preset's v4 experts, seed 0: 3 of 28, 2026-12-21), each trained again under ``sac.retries``."""


@dataclass(frozen=True)
class MeasuredStep:
    """One training step measured inside a sweep (the checkpoint's ``step_seconds``: steps only, validation
    apart), two fits side by side on the 2-core AVX2 AMD EPYC, fp32, one torch thread each."""

    what: str
    model: ModelConfig
    batch: int
    context: int
    queries: int
    seconds: float


_LAPTOP = ModelConfig(n_layer=4, n_head=2, n_embd=32)
CALIBRATION: tuple[MeasuredStep, ...] = (
    # the median of 3 seeds' fits. python jobs/full_sweep.py --preset laptop --studies metaworld_iprl (2026-12-25)
    MeasuredStep("Meta-World I-PRL DPT", _LAPTOP, 32, 150, 16, 0.123),
    MeasuredStep("Meta-World I-PRL DP²T", _LAPTOP, 32, 150, 16, 0.122),
    MeasuredStep("Meta-World I-PRL ICPO, 50 queries", _LAPTOP, 32, 150, 50, 0.203),
    # the same, --eval-split validation --set metaworld.contexts_per_task=400 --set metaworld.train.icpo_queries=150
    MeasuredStep("Meta-World I-PRL ICPO, 150 queries", _LAPTOP, 32, 150, 150, 0.325),
    # python jobs/full_sweep.py --preset laptop --studies darkroom_iprl,dueling_bandit (2026-12-25)
    MeasuredStep("dueling bandits ICPO", _LAPTOP, 32, 200, 50, 0.256),
    MeasuredStep("DarkRoom I-PRL DPT", _LAPTOP, 64, 100, 26, 0.199),
    MeasuredStep("DarkRoom I-PRL DP²T", _LAPTOP, 64, 100, 26, 0.188),
    MeasuredStep("DarkRoom I-PRL ICPO", _LAPTOP, 64, 100, 50, 0.260),
)
"""The steps :func:`step_seconds`'s constants were fitted to (``tests/test_math.py`` holds each within 25 %)."""


def expected_sac_steps(sac: SACConfig) -> int:
    """Steps an expert is expected to train: its budget, or about its minimum when it stops at
    convergence; with ``sac.retries``, times the expected number of attempts (a run misses the bar
    with probability ``MISSED_BAR``, independently of the seed: 1 + p + ... + p^retries)."""
    if sac.converge_patience <= 0:
        one = sac.max_steps
    else:
        one = min(
            sac.max_steps,
            int(max(sac.converge_min_steps, sac.eval_every * (sac.converge_patience + 1)) * CONVERGED_AFTER),
        )
    return int(one * sum(MISSED_BAR**k for k in range(sac.retries + 1)))


def duration(seconds: float) -> str:
    """``45s``, ``12 min``, ``2.3 h``: how the job prints estimates, ETAs and wall times."""
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{seconds:.0f}s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def step_seconds(model: ModelConfig, batch: int, context: int, queries: int = 0) -> float:
    """Estimated seconds of one training step of ``model`` on ``batch`` rows of ``context`` context
    tokens and ``queries`` query tokens."""
    L, d, h, B, C, Q = model.n_layer, model.n_embd, model.n_head, batch, context, queries  # noqa: N806 - the formula's names
    flops = 6 * B * (C + Q) * 12 * L * d * d + 6 * B * L * d * C * (C + Q)
    return STEP_OVERHEAD * L + flops / FLOPS + QUERY_SCORE_SECONDS * B * L * h * Q * (C + 1)


@dataclass(frozen=True)
class Stage:
    """One model a trial trains: its name (ICRG: reward, value, policy), steps and step cost."""

    name: str
    max_steps: int
    seconds_per_step: float
    eval_every: int

    @classmethod
    def of(
        cls, name: str, model: ModelConfig, train: TrainConfig, context: int, queries: int, models: int = 1,
        val_rows: int = 0, val_queries: int | None = None,
    ) -> Stage:  # fmt: skip
        """``models`` transformers trained side by side on each step (ICRG's Q and V), each on ``context``
        context and ``queries`` query tokens a row; every ``train.eval_every`` steps a validation pass
        scores ``val_rows`` rows (at most ``train.val_rows``) with ``val_queries`` queries each (ICPO
        scores every step there; default ``queries``), or where ``val_rows`` is 0 about 8 batches."""
        step = step_seconds(model, train.batch_size, context, queries)
        rows = min(val_rows, train.val_rows) if train.val_rows > 0 else val_rows
        if rows <= 0:
            val = 8 / 3 * step
        else:  # pretrain.fit.mean_loss: chunks of VAL_CHUNK rows, forward only
            q = queries if val_queries is None else val_queries
            full, rest = divmod(rows, VAL_CHUNK)
            val = full * step_seconds(model, VAL_CHUNK, context, q)
            val = VALIDATION_COST * (val + (step_seconds(model, rest, context, q) if rest else 0.0))
        return cls(name, train.max_steps, models * (step + val / max(1, train.eval_every)), train.eval_every)


def iprl_stage(algo: str, model: ModelConfig, train: TrainConfig, context: int, queries: int, val_rows: int) -> Stage:
    """An I-PRL fit's one stage: ICPO trains on ``train.icpo_queries`` sampled context steps (0: every one)
    and validates on every one; DPT and DP²T score ``queries`` query states a row in both."""
    if algo == "icpo":
        return Stage.of(algo, model, train, context, train.icpo_queries or context, 1, val_rows, context)
    return Stage.of(algo, model, train, context, queries, 1, val_rows)


@dataclass(frozen=True)
class TrialCost:
    algo: str
    seed: int
    stages: tuple[Stage, ...]
    eval_seconds: float
    measured: float | None = None
    """Its seconds as measured (:func:`calibrate`), which replace the model's."""
    scale: float = 1.0
    """The model's seconds times this (:func:`calibrate`: this machine's pace)."""

    @property
    def max_steps(self) -> int:
        """Steps of the longest stage (the display shows stage k's step s as k * max_steps + s)."""
        return max(s.max_steps for s in self.stages)

    @property
    def modelled(self) -> float:
        """The model's seconds: Train's start-up, every stage to ``max_steps``, the evaluation."""
        return FIT_STARTUP + sum(s.max_steps * s.seconds_per_step for s in self.stages) + self.eval_seconds

    @property
    def seconds(self) -> float:
        return self.measured if self.measured is not None else self.scale * self.modelled


def tprl_trials(
    algos: tuple[str, ...], seeds: tuple[int, ...], model: ModelConfig, train: Callable[[str], TrainConfig],
    horizon: int, queries: int, eval_seconds: float,
) -> tuple[TrialCost, ...]:  # fmt: skip
    """A T-PRL study's trials: DP²T one model on the pair (2H context steps) and its query states; ICRG
    three in turn: the reward estimator (the conditioning pair's 2H steps, a scored pair's 2H as
    queries), Q and V side by side and then the policy (a trajectory's H steps, the target
    trajectory's H as queries)."""
    h = horizon
    stages = {
        "dp2t": (("dp2t", 2 * h, queries, 1),),
        "icrg": (("reward", 2 * h, 2 * h, 1), ("values", h, h, 2), ("policy", h, h, 1)),
    }
    return tuple(
        TrialCost(
            a, s,
            tuple(Stage.of(n, model, train(a), c, q, k) for n, c, q, k in stages.get(a, ((a, 2 * h, queries, 1),))),
            eval_seconds,
        )
        for a in algos
        for s in seeds
    )  # fmt: skip


@dataclass(frozen=True)
class StudyCost:
    data_seconds: float
    """Dataset generation (and calibration) in the driver and Ray Data."""
    experts: tuple[str, ...]
    """Digests of the SAC experts the study needs (each trained once per sweep, unless cached)."""
    expert_steps: int
    """SAC steps of each expert."""
    trials: tuple[TrialCost, ...]
    report_seconds: float = 5.0
    """Its summaries and MLflow logging, after the trials, in the driver."""
    remote_seconds: float = 0.0
    """One-CPU work after the trials (deployments of fits shared with another variant), beside the
    reports on the cluster's CPUs."""

    def deploying_for(self, seconds: float) -> StudyCost:
        """The same study whose every fit deploys for ``seconds`` (the online studies' own deployments)."""
        return replace(self, trials=tuple(replace(t, eval_seconds=seconds) for t in self.trials))


TrialKey = tuple[int, str, int]
"""A trial of a plan's costs: its study's index in them, its algorithm and its seed."""


@dataclass(frozen=True)
class Calibration:
    """How :func:`calibrate` priced the plan's fits from a store's records of the same fits."""

    measured: int = 0
    """Fits that ran before in this store (their record's time): each priced at it."""
    reused: int = 0
    """Fits ``--resume`` reuses: each priced at its evaluation alone."""
    factor: float = 1.0
    """The median, over every fit measured, of its measured seconds over the model's (1 where none was)."""
    scaled: int = 0
    """The other fits: priced by the model times their study's pace."""
    paces: Mapping[str, float] = field(default_factory=dict)
    """The pace each study of the scaled fits took: the median ratio of its own measured fits, or
    ``factor`` where it has none."""


def calibrate(
    costs: list[StudyCost],
    measured: Mapping[TrialKey, float],
    reused: Mapping[TrialKey, float],
    studies: Sequence[str] | None = None,
) -> tuple[list[StudyCost], Calibration]:
    """``costs`` priced from a store's records of the same fits: ``measured`` gives the seconds a fit
    took before (its Train fit and its evaluation), ``reused`` the evaluation seconds of a fit that is in
    storage and will be reused (``--resume``). Every other fit's model time is scaled by its study's
    measured fits (their median ratio; ``studies`` names each cost's study), or by all of them where
    its study has none: the model's constants are one machine's (:data:`CALIBRATION`) and err by study
    (their shapes), and a store's own fits say how fast this one is, early stopping included."""
    groups = list(studies) if studies is not None else [""] * len(costs)
    ratios: dict[str, list[float]] = {}
    for i, c in enumerate(costs):
        for t in c.trials:
            if (k := (i, t.algo, t.seed)) in measured and t.modelled > 0:
                ratios.setdefault(groups[i], []).append(measured[k] / t.modelled)
    every = [r for rs in ratios.values() for r in rs]
    factor = statistics.median(every) if every else 1.0
    out, n_measured, n_reused, paces = [], 0, 0, {}
    for i, c in enumerate(costs):
        trials = []
        for t in c.trials:
            k = (i, t.algo, t.seed)
            if k in reused:
                trials.append(replace(t, measured=reused[k]))
                n_reused += 1
            elif k in measured:
                trials.append(replace(t, measured=measured[k]))
                n_measured += 1
            else:
                pace = paces[groups[i]] = statistics.median(ratios[groups[i]]) if groups[i] in ratios else factor
                trials.append(replace(t, scale=pace))
        out.append(replace(c, trials=tuple(trials)))
    n_all = sum(len(c.trials) for c in costs)
    return out, Calibration(n_measured, n_reused, factor, n_all - n_measured - n_reused, paces)


def sweep_seconds(
    costs: list[StudyCost], cpus: int, fit_cpus: float, cached_experts: set[str], packed: bool = False
) -> dict[str, float]:
    """``{"data": ..., "experts": ..., "trials": ..., "report": ..., "total": ...}`` in seconds. ``packed``
    (``pack_fits``): every fit in turn in one trial, which pays ``FIT_STARTUP`` once, their
    evaluations side by side on ``concurrent`` evaluation actors. The experts of ``cached_experts`` are
    in storage already."""
    concurrent = max(1, int(cpus // max(fit_cpus, 1e-9)))
    todo: dict[str, int] = {}
    for c in costs:
        for e in c.experts:
            if e not in cached_experts:
                todo[e] = c.expert_steps
    rounds = math.ceil(len(todo) / max(1, cpus))
    experts = rounds * (max(todo.values()) / SAC_STEPS_PER_S) if todo else 0.0
    trials = [t.seconds for c in costs for t in c.trials]
    slots = [0.0] * concurrent
    if packed and trials:  # runtime.trials.packs: one pack
        evals = sum(t.eval_seconds for c in costs for t in c.trials)
        fits = sum(trials) - len(trials) * FIT_STARTUP - evals  # every fit's steps, one after another
        slots = [FIT_STARTUP + fits + evals / concurrent]
    else:  # longest first, each to the slot that frees first (runtime.trials.longest_first, then Tune's FIFO queue)
        for sec in sorted(trials, reverse=True):
            i = slots.index(min(slots))
            slots[i] += sec
    out = {
        "data": sum(c.data_seconds for c in costs),
        "experts": experts,
        "trials": max(slots) if trials else 0.0,
        # the driver writes the reports one after another while the shared deployments run on the CPUs
        "report": max(sum(c.report_seconds for c in costs), sum(c.remote_seconds for c in costs) / max(1, cpus)),
    }
    out["total"] = sum(out.values())
    return out
