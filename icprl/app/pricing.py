"""The start line's estimate priced from the store's own records of the plan's fits.

A fit this store ran before has a trial record (``runtime.trial_records``) with its measured time; a
sweep that runs the same fit again takes about as long on the same machine, and under ``--resume`` one
in storage costs its evaluation alone. The model's other fits are scaled by how the measured ones
compare with it, study by study (:func:`icprl.estimate.calibrate`). The run names come from each study's
``fit_names`` (the names its fits will have, where known before its data stage)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

from icprl import estimate, studies
from icprl.config import ExperimentConfig
from icprl.report.records import Job
from icprl.runtime.fit import finished_checkpoint
from icprl.runtime.trial_records import read_trial
from icprl.store import storage


class Priced(NamedTuple):
    costs: list[estimate.StudyCost]
    calibration: estimate.Calibration
    by_name: dict[str, float]
    """Each fit's priced seconds by run name, where the name is known (the trials' ETA paces by them)."""


def fit_names(study: str, cfg: ExperimentConfig) -> Mapping[Job, str] | None:
    """The run names ``study``'s fits will have at ``cfg``, or None where not known before its data stage."""
    known = getattr(studies.get(study), "fit_names", None)
    return known(cfg) if known is not None else None


def from_store(
    variants: Sequence[tuple[str, ExperimentConfig]], costs: list[estimate.StudyCost], resume: bool
) -> Priced:
    """``costs`` (one per ``(study, config)`` of ``variants``) priced from the records in each config's
    storage: a fit with a record costs what it took, one ``--resume`` will reuse (a record, or a
    finished checkpoint) its evaluation only, the rest the model's time at this store's pace."""
    measured: dict[estimate.TrialKey, float] = {}
    reused: dict[estimate.TrialKey, float] = {}
    named: dict[estimate.TrialKey, str] = {}
    for i, ((study, cfg), c) in enumerate(zip(variants, costs, strict=True)):
        names = fit_names(study, cfg) if c.trials else None
        if not names:
            continue
        store = storage.root(cfg.storage)
        for t in c.trials:
            name = names.get((t.algo, t.seed))
            if name is None:
                continue
            key = (i, t.algo, t.seed)
            named[key] = name
            rec = read_trial(store, name)
            timing = rec.get("timing") if rec is not None else None
            if timing is not None and timing.fit_seconds is not None:
                measured[key] = timing.fit_seconds + timing.eval_seconds
            if resume and (rec is not None or finished_checkpoint(store, name) is not None):
                reused[key] = timing.eval_seconds if timing is not None and timing.eval_seconds else t.eval_seconds
    priced, cal = estimate.calibrate(costs, measured, reused, [study for study, _ in variants])
    by_name = {
        named[(i, t.algo, t.seed)]: t.seconds
        for i, c in enumerate(priced)
        for t in c.trials
        if (i, t.algo, t.seed) in named
    }
    return Priced(priced, cal, by_name)


def describe(cal: estimate.Calibration) -> str:
    """What the estimate took from the store, for the start line ("" where nothing)."""
    parts = []
    if cal.measured:
        parts.append(f"{cal.measured} fit(s) at their time in this store's records")
    if cal.reused:
        parts.append(f"{cal.reused} reused by --resume, their evaluation only")
    if cal.measured + cal.reused and cal.scaled:
        paces = ", ".join(f"{study} x {pace:.2f}" for study, pace in cal.paces.items())
        parts.append(f"the other {cal.scaled} at the model's time x this store's pace ({paces})")
    return ", ".join(parts)
