"""Where a sweep's wall time went (``profile.md`` of every sweep, ``python -m icprl.app.bench --profile-sweep``).

Per study: its experts and dataset (wall time, one study after another), then per fit what its Tune
trial saw and what its Train worker measured: Train's start-up and end (controller, placement group,
worker processes, checkpoint upload: the fit's wall time less the worker's own), the worker opening
its data and building the model, optimizer steps, validation passes, and the deployment on an
evaluation actor; then the wall time the study waited for its remote work after the trial phase
(the ``baselines`` column: its baselines, and the deployments of fits it shares with another variant;
both start when the trials end and run beside the other studies' reports, so a baseline done by
then counts 0) and its report (figures, tables, MLflow logging). The
fit columns are sums over the study's fits, which run side by side (``cluster CPUs // CPUs per
fit`` at once), so they add up to more than the trial phase's wall time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from icprl.report.records import TrialTiming


@dataclass(frozen=True)
class FitProfile:
    """One fit and its deployment, in seconds."""

    algo: str
    seed: int
    fit_seconds: float | None
    """``TorchTrainer.fit()``'s wall time in the trial; None where a finished fit was reused."""
    worker_seconds: float
    """The worker's own fit (opening data, building the model, steps, validation)."""
    steps_seconds: float
    val_seconds: float
    eval_seconds: float

    @property
    def train_overhead(self) -> float:
        """Train's start-up and end: the fit's wall time less the worker's own (NaN when reused)."""
        return math.nan if self.fit_seconds is None else max(0.0, self.fit_seconds - self.worker_seconds)

    @property
    def load_seconds(self) -> float:
        """The worker opening its data and building the model (its time outside steps and validation)."""
        return max(0.0, self.worker_seconds - self.steps_seconds - self.val_seconds)


def fit_profile(algo: str, seed: int, timing: TrialTiming) -> FitProfile:
    """A fit's profile from its trial's timing record (a reused fit's worker figures count as 0)."""
    return FitProfile(
        algo, seed, timing.fit_seconds, timing.worker_seconds or 0.0, timing.steps_seconds or 0.0,
        timing.val_seconds or 0.0, timing.eval_seconds,
    )  # fmt: skip


@dataclass(frozen=True)
class StudyProfile:
    study: str
    variant: str
    experts_seconds: float
    data_seconds: float
    fits: tuple[FitProfile, ...]
    baselines_seconds: float
    report_seconds: float
    """The study's report: its figures and tables, and logging them to MLflow."""

    def fit_sums(self) -> dict[str, float]:
        ran = [f for f in self.fits if f.fit_seconds is not None]
        return {
            "train": sum(f.train_overhead for f in ran),
            "load": sum(f.load_seconds for f in ran),
            "steps": sum(f.steps_seconds for f in ran),
            "validation": sum(f.val_seconds for f in ran),
            "deploy": sum(f.eval_seconds for f in self.fits),
        }


def _s(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.0f}" if x >= 10 else f"{x:.1f}"


COLUMNS = ("experts", "data", "fits", "Train start+end", "fit: load", "fit: steps", "fit: validation",
           "deploy", "baselines", "report")  # fmt: skip
_FIT_SUMS = ("train", "load", "steps", "validation", "deploy")
"""The keys of :meth:`StudyProfile.fit_sums`, in column order."""
_AFTER_FITS = (*_FIT_SUMS, "baselines", "report")


def profile_table(profiles: Sequence[StudyProfile], sweep_seconds: float, trials_seconds: float, cpus: int) -> str:
    """The profile as markdown: a row per study (seconds), the totals, and where the sweep's wall time went."""
    head = "| study | " + " | ".join(COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    total = dict.fromkeys(("experts", "data", *_AFTER_FITS), 0.0)
    n_fits = 0
    for p in profiles:
        sums = p.fit_sums()
        ran = sum(f.fit_seconds is not None for f in p.fits)
        n_fits += ran
        row = {"experts": p.experts_seconds, "data": p.data_seconds, **sums, "baselines": p.baselines_seconds,
               "report": p.report_seconds}  # fmt: skip
        for k, v in row.items():
            total[k] += v
        name = p.study if p.variant == "default" else f"{p.study} [{p.variant}]"
        fits = f"{ran}" + (f" (+{len(p.fits) - ran} reused)" if ran < len(p.fits) else "")
        cells = [_s(row["experts"]), _s(row["data"]), fits] + [_s(row[k]) for k in _AFTER_FITS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    cells = [_s(total["experts"]), _s(total["data"]), str(n_fits)] + [_s(total[k]) for k in _AFTER_FITS]
    lines.append("| **all** | " + " | ".join(cells) + " |")
    fit_total = sum(total[k] for k in _FIT_SUMS)
    prep = total["experts"] + total["data"]
    after = total["baselines"] + total["report"]
    other = max(0.0, sweep_seconds - prep - trials_seconds - after)
    share = (lambda x: f"{100 * x / sweep_seconds:.0f} %") if sweep_seconds > 0 else (lambda x: "-")
    lines += [
        "",
        f"Sweep wall time {_s(sweep_seconds)} s on {cpus} CPUs: experts and data {_s(prep)} s ({share(prep)}), "
        f"the trial phase {_s(trials_seconds)} s ({share(trials_seconds)}), baselines and reports {_s(after)} s "
        f"({share(after)}), the rest (Ray start, planning, Tune start, closing the sweep's MLflow run) "
        f"{_s(other)} s ({share(other)}).",
        f"The fit and deploy columns sum to {_s(fit_total)} trial-seconds in {_s(trials_seconds)} s of trial phase; "
        f"of those, Train's start-up and end {_s(total['train'])} ({_pct(total['train'], fit_total)}), optimizer "
        f"steps {_s(total['steps'])} ({_pct(total['steps'], fit_total)}), validation {_s(total['validation'])} "
        f"({_pct(total['validation'], fit_total)}), deployment {_s(total['deploy'])} "
        f"({_pct(total['deploy'], fit_total)}).",
    ]
    return "\n".join(lines) + "\n"


def _pct(x: float, of: float) -> str:
    return f"{100 * x / of:.0f} %" if of > 0 else "-"
