"""What a person running a sweep sees: one live display on a terminal, plain lines elsewhere.

On a terminal, a ``rich`` progress display holds a bar for the whole sweep (trials done of all, ETA),
a line per study (its stage: data, trials, logging, done) and a line per running trial (algorithm,
seed, step of max steps, validation loss, elapsed, ETA); messages print above it. Where stdout is
not a terminal (CI, ``ray job submit``, a pipe) the same events are plain lines: each trial's start
and end, and every ``heartbeat`` seconds (two minutes) one line with the running trials and the sweep's ETA.

Everything Ray prints goes to the sweep's log file instead (:func:`icprl.runtime_log.capture`);
this module writes to the stream it was given, which is the real stdout.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import IO, Any

from rich.console import Console as RichConsole
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from icprl.estimate import duration


@dataclass
class _Trial:
    name: str
    total: int
    """Optimiser steps over all of the trial's stages (ICRG has three)."""
    stages: tuple[str, ...]
    started: float
    done_steps: int = 0
    val_loss: float | None = None
    stage: str = ""
    task: Any = None


@dataclass
class _Sweep:
    total: int = 0
    done: int = 0
    failed: int = 0
    started: float = 0.0
    estimate: float = 0.0
    """Seconds the plan's estimate gives the trial phase."""
    planned: dict[str, float] = field(default_factory=dict)
    """The plan's seconds of each trial, by name (the ETA's pace)."""
    paced: list[tuple[float, float]] = field(default_factory=list)
    """(planned, taken) seconds of every finished trial the plan priced."""
    trials: dict[str, _Trial] = field(default_factory=dict)


class Console:
    """The sweep's console. Thread-safe: Tune callbacks and the heartbeat thread both write."""

    def __init__(self, stream: IO[str], interactive: bool | None = None, heartbeat: float = 120.0):
        self.rich = RichConsole(file=stream, highlight=False, soft_wrap=True)
        self.interactive = self.rich.is_terminal if interactive is None else interactive
        self.t0 = time.perf_counter()
        self.heartbeat = heartbeat
        self._lock = threading.RLock()
        self._sweep = _Sweep()
        self._studies: dict[str, Any] = {}
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None
        self.progress: Progress | None = None
        if self.interactive:
            self.progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(bar_width=24),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.rich,
                redirect_stdout=False,
                redirect_stderr=False,
                refresh_per_second=2,
            )
            self.progress.start()

    # ------------------------------------------------------------------------------------- lines
    def stamp(self) -> str:
        return f"[{time.perf_counter() - self.t0:6.0f}s]"

    def line(self, text: str) -> None:
        """A message, with the sweep's clock in front of its first line."""
        with self._lock:
            self.rich.print(f"{self.stamp()} {text}", markup=False)

    def text(self, text: str) -> None:
        """A block printed as is (the results tables)."""
        with self._lock:
            self.rich.print(text, markup=False)

    def warn(self, text: str) -> None:
        with self._lock:
            self.rich.print(f"{self.stamp()} WARNING: {text}", markup=False, style="yellow")

    def error(self, text: str) -> None:
        with self._lock:
            self.rich.print(f"{self.stamp()} ERROR: {text}", markup=False, style="bold red")

    # ----------------------------------------------------------------------------------- studies
    def study(self, name: str, stage: str, trials: int = 0) -> None:
        """A study entered ``stage`` (``data``, ``trials``, ``logging``, ``done``); its bar counts its
        ``trials`` as they end (trial names start with the study's)."""
        with self._lock:
            if self.progress is None:  # plain lines: the study's own messages say as much
                return
            task = self._studies.get(name)
            if task is None:
                self._studies[name] = self.progress.add_task(name, total=trials or None, info=stage)
            else:
                self.progress.update(task, info=stage)

    # ------------------------------------------------------------------------------------ trials
    def trials_planned(self, total: int, estimate: float, planned: Mapping[str, float] | None = None) -> None:
        with self._lock:
            self._sweep.total, self._sweep.estimate, self._sweep.started = total, estimate, time.perf_counter()
            self._sweep.planned = dict(planned or {})
            if self.progress is not None:
                self._sweep_task = self.progress.add_task("sweep: trials", total=total, info="")
            elif total and self.heartbeat > 0:
                self._beat = threading.Thread(target=self._heartbeat, daemon=True)
                self._beat.start()

    def trial_started(self, name: str, max_steps: int, stages: tuple[str, ...]) -> None:
        with self._lock:
            t = _Trial(name, max_steps * max(1, len(stages)), stages, time.perf_counter())
            self._sweep.trials[name] = t
            n = len(self._sweep.trials) + self._sweep.done + self._sweep.failed
            if self.progress is not None:
                t.task = self.progress.add_task(f"  {name}", total=t.total, info="")
            else:
                self.line(f"trial started: {name} ({min(n, self._sweep.total)} of {self._sweep.total})")

    def trial_result(self, name: str, step: int, val_loss: float | None, stage: str = "") -> None:
        with self._lock:
            t = self._sweep.trials.get(name)
            if t is None:
                return
            per = t.total // max(1, len(t.stages))
            k = t.stages.index(stage) if stage in t.stages else 0
            t.done_steps, t.stage = min(t.total, k * per + step), stage
            if val_loss is not None:
                t.val_loss = val_loss
            if self.progress is not None and t.task is not None:
                self.progress.update(t.task, completed=t.done_steps, info=self._info(t))

    def trial_finished(self, name: str, text: str = "") -> None:
        self._end(name, "finished", text)

    def trial_failed(self, name: str, text: str) -> None:
        self._end(name, "FAILED", text)

    def _end(self, name: str, what: str, text: str) -> None:
        with self._lock:
            t = self._sweep.trials.pop(name, None)
            s = self._sweep
            s.done, s.failed = s.done + (what == "finished"), s.failed + (what != "finished")
            taken = time.perf_counter() - t.started if t else 0.0
            took = f" in {duration(taken)}" if t else ""
            if t is not None and what == "finished" and s.planned.get(name, 0) > 0:
                s.paced.append((s.planned[name], taken))
            msg = (
                f"trial {what}: {name}{took}" + (f", {text}" if text else "") + f" ({s.done + s.failed}/{s.total} done)"
            )
            if self.progress is not None:
                if t is not None and t.task is not None:
                    self.progress.remove_task(t.task)
                for study, task in self._studies.items():
                    if name.startswith(f"{study} "):
                        self.progress.advance(task)
                self.progress.update(self._sweep_task, completed=s.done + s.failed, info=f"ETA {self.eta()}")
            (self.line if what == "finished" else self.error)(msg)

    @staticmethod
    def _info(t: _Trial) -> str:
        stage = f"{t.stage} " if t.stage else ""
        loss = f"val {t.val_loss:.4f}" if t.val_loss is not None else ""
        return f"{stage}{loss}"

    def eta(self) -> str:
        """Time left for the trials. With each trial's planned seconds: the plan's estimate scaled by the
        pace of the trials finished so far (their time taken over their planned time), less the time
        gone, and at least the longest running trial's steps left at its own rate (a trial past the
        plan, or a first trial far slower than planned). Trials of very different lengths (ICRG's three
        stages beside a DP²T fit) then count for what they are. Without planned seconds: the estimate
        until one finished, then the mean time per trial."""
        s = self._sweep
        ended = s.done + s.failed
        elapsed = time.perf_counter() - s.started
        if s.planned:
            pace = sum(took for _, took in s.paced) / sum(plan for plan, _ in s.paced) if s.paced else 1.0
            now = time.perf_counter()
            # no less than any running trial's own steps left at its own rate (its max_steps: early
            # stopping can only shorten it)
            running = [
                (now - t.started) * (t.total - t.done_steps) / t.done_steps for t in s.trials.values() if t.done_steps
            ]
            return duration(max([s.estimate * pace - elapsed, *running]))
        left = s.estimate - elapsed if ended == 0 else elapsed / ended * (s.total - ended)
        return duration(left)

    def status(self) -> str:
        """One line: trials done, the running ones (step of total, validation loss), the ETA."""
        with self._lock:
            s = self._sweep
            running = "; ".join(
                f"{t.name} {t.done_steps}/{t.total}" + (f" val {t.val_loss:.3f}" if t.val_loss is not None else "")
                for t in s.trials.values()
            )
            return (
                f"trials {s.done}/{s.total} done" + (f", running: {running}" if running else "") + f"; ETA {self.eta()}"
            )

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.heartbeat):
            with self._lock:
                if self._sweep.done + self._sweep.failed >= self._sweep.total:
                    return
                self.line(self.status())

    def close(self) -> None:
        self._stop.set()
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


def bytes_text(n: float) -> str:
    """``512 B``, ``3.2 MiB``, ``19.8 GiB``."""
    for unit in ("B", "KiB", "MiB"):
        if n < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"
