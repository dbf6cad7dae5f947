"""How a sweep shows its trials: a :class:`Display` hears of every trial's start, progress, end and
failure (the job's live console, or plain lines), fed by a Tune callback in the driver."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, NamedTuple, Protocol

from ray.tune import Callback as TuneCallback

PACK_JOB = "pack_job"
"""The key of a packed fit's reports that says which of its jobs reported (:mod:`icprl.runtime.fit`)."""

Job = tuple[str, int]


class TrialsFailed(RuntimeError):
    """Trials of a sweep that did not finish; the message is one line: which trial, why, and where
    its full traceback is."""


class Display(Protocol):
    """What the sweep tells about its trials (:class:`icprl.console.Console` in the job)."""

    def trials_planned(self, total: int, estimate: float, planned: Mapping[str, float] | None = None) -> None: ...
    def trial_started(self, name: str, max_steps: int, stages: tuple[str, ...]) -> None: ...
    def trial_result(self, name: str, step: int, val_loss: float | None, stage: str = "") -> None: ...
    def trial_finished(self, name: str, text: str = "") -> None: ...
    def trial_failed(self, name: str, text: str) -> None: ...
    def line(self, text: str) -> None: ...


class PlainDisplay:
    """A :class:`Display` of plain lines through each batch's own progress printer (a study run
    alone, outside ``jobs/full_sweep.py``)."""

    def __init__(self, say: Callable[[str], None] = print):
        self.say = say

    def trials_planned(self, total: int, estimate: float, planned: Mapping[str, float] | None = None) -> None:
        self.say(f"trials: {total} to run")

    def trial_started(self, name: str, max_steps: int, stages: tuple[str, ...]) -> None:
        self.say(f"trial started: {name}")

    def trial_result(self, name: str, step: int, val_loss: float | None, stage: str = "") -> None:
        pass

    def trial_finished(self, name: str, text: str = "") -> None:
        self.say(f"trial finished: {name}" + (f" ({text})" if text else ""))

    def trial_failed(self, name: str, text: str) -> None:
        self.say(f"trial FAILED: {name} ({text})")

    def line(self, text: str) -> None:
        self.say(text)


def study_label(study: str, variant: str) -> str:
    """How the console names a study run: ``darkroom_iprl``, a grid's variant in brackets."""
    return study if variant in ("", "default") else f"{study}[{variant}]"


def trial_label(study: str, variant: str, job: Job) -> str:
    """How the console names a trial: ``darkroom_iprl icpo seed 0``."""
    return f"{study_label(study, variant)} {job[0]} seed {job[1]}"


def first_error_line(error: BaseException | str | None) -> str:
    """``ValueError: message`` of a trial's error (the cause of a Ray task error, not its wrapper)."""
    if error is None:
        return "no error was recorded"
    cause = getattr(error, "cause", None) or error
    if isinstance(cause, BaseException):
        text = f"{type(cause).__name__}: {cause}"
    else:
        text = str(cause)
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    # a remote traceback's text ends with the exception line
    tail = [ln for ln in lines if not ln.startswith(("File ", "Traceback", "^", "~"))]
    return (tail[-1] if tail else (lines[-1] if lines else text))[:300]


class _Progress(TuneCallback):
    """Tune callback (runs in the driver): each trial's start, progress (every validation report),
    end, failure and retry, to the sweep's display. A trial that fits a pack of jobs in turn shows as
    those jobs one after another (its reports say which job: :data:`icprl.runtime.fit.PACK_JOB`)."""

    def __init__(self, display: Display, jobs: dict[str, list[tuple[str, int, tuple[str, ...]]]]):
        """``jobs``: per trial run name, its jobs' (label, max steps, stage names) in the order they fit."""
        self.display, self.jobs = display, jobs
        self.best: dict[str, float] = {}
        self.current: dict[str, int] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Tune pickles its callbacks into the run's state (for Tuner.restore); the display (a live
        # console with a terminal and threads) stays in this process
        return {**self.__dict__, "display": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.display = self.display or PlainDisplay()

    def _run(self, trial: Any) -> str:
        return trial.config["job"]["run_name"]

    def _name(self, trial: Any) -> str:
        return self.jobs[self._run(trial)][self.current.get(self._run(trial), 0)][0]

    def _start(self, trial: Any, index: int) -> None:
        self.current[self._run(trial)] = index
        name, max_steps, stages = self.jobs[self._run(trial)][index]
        self.display.trial_started(name, max_steps, stages)

    def _finish(self, trial: Any) -> None:
        best = self.best.get(self._name(trial))
        self.display.trial_finished(self._name(trial), f"best val loss {best:.4f}" if best is not None else "")

    def on_trial_start(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._start(trial, 0)

    def on_trial_result(self, iteration: int, trials: list[Any], trial: Any, result: dict, **info: Any) -> None:
        index = result.get(PACK_JOB)
        if index is not None and int(index) > self.current.get(self._run(trial), 0):
            self._finish(trial)
            self._start(trial, int(index))
        if "val_loss" in result and "step" in result:
            stage = result.get("stage", "")
            self.display.trial_result(self._name(trial), int(result["step"]), float(result["val_loss"]), str(stage))
        if "best_val_loss" in result:  # the fit's summary (ICRG: its policy stage's)
            self.best[self._name(trial)] = float(result["best_val_loss"])

    def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._finish(trial)
        # jobs of a pack that reused a finished fit report nothing: shown as finished with the pack
        for index in range(self.current.get(self._run(trial), 0) + 1, len(self.jobs[self._run(trial)])):
            self._start(trial, index)
            self._finish(trial)

    def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        where = getattr(trial, "error_file", None) or trial.path
        self.display.trial_failed(self._name(trial), f"{first_error_line(_trial_error(trial))}; traceback: {where}")

    def on_trial_recover(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self.display.line(f"trial {self._name(trial)}: retrying after a failure")
        self.current[self._run(trial)] = 0


def _trial_error(trial: Any) -> Any:
    try:
        return trial.get_pickled_error() or trial.get_error()
    except Exception:  # noqa: BLE001 - an unreadable error file: say so rather than fail the sweep
        return "the error could not be read back"


class TrialView(NamedTuple):
    """How a sweep shows its trials: the display that hears of every trial's start, progress, end
    and failure; the batches' grid variants (``labels``); the names of the models each (batch index,
    algorithm) trains in turn (``stages``: ICRG's three); the planned seconds of the trials (the ETA)."""

    display: Display
    labels: list[str]
    stages: dict[tuple[int, str], tuple[str, ...]]
    estimate: float = 0.0
    """The trial phase's estimated seconds: for every trial of the plan, or (with ``priced``) for the
    trials the sweep will run, a ``--resume``'s reused fits priced already."""
    priced: Mapping[str, float] = MappingProxyType({})
    """Each fit's priced seconds by run name, from the store's records (``icprl.app.pricing``); a fit not
    named here is the model's (:func:`icprl.runtime.trials.planned_seconds`) times ``scale``."""
    scale: float = 1.0
