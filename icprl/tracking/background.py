"""A sweep's study reports logged to MLflow in a process of their own (:class:`ReportLogger`).

A study's MLflow logging (its run, a train run per fit, its evaluation and summary runs: about 100 ms
a run in the SQL store, most of it Python) took about 60 % of its report's time in the driver, and
the reports run one after another in the driver after the trials, beside nothing on the other CPU once
the last deployment is done. One logging process, fed in order, keeps the rule that one process
writes the store (the driver writes nothing to MLflow while it runs), and lets the driver build the
next study's figures meanwhile.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import signal
import threading
import time
from collections.abc import Mapping
from concurrent.futures import Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from icprl.report.records import StudyReport


def _start(log_file: str | None) -> None:
    """The process's start: its output and MLflow's log lines into ``log_file`` (the sweep's log, as the
    driver's are while a sweep runs), and the imports logging a report needs, before the first report.
    Ctrl-C in the terminal, and ``ray job stop``'s SIGTERM (sent to the driver's every child), reach this
    process too: they are the driver's to handle (it closes this pool), so a report being logged is
    finished rather than cut off with a traceback. It ends itself once the driver is gone
    (:func:`_exit_with_parent`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _exit_with_parent(os.getppid())
    if log_file is not None:
        import logging
        import sys

        Path(log_file).parent.mkdir(parents=True, exist_ok=True)
        out = open(log_file, "a", buffering=1, encoding="utf-8")  # noqa: SIM115 - the process's stdout until it ends
        sys.stdout = sys.stderr = out
        handler = logging.StreamHandler(out)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s [report logger]: %(message)s"))
        logging.captureWarnings(True)
        for name in ("", "mlflow", "alembic", "py.warnings"):
            lg = logging.getLogger(name)
            lg.handlers = [handler]
            lg.propagate = name == ""
    import icprl.tracking.log  # noqa: F401


def _exit_with_parent(parent: int, every: float = 2.0) -> None:
    """End this process within ``every`` seconds of its parent's death (a driver killed by SIGKILL, or
    hung after its Ray was killed and then killed): a pool's worker holds both ends of its task queue,
    so it never sees the driver go, and ignores the signals that would end it."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os._exit(0)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _open_store(tracking: Any) -> None:
    """MLflow's SQL store and ``tracking``'s experiment opened once for this process (MLflow caches the
    store per URI): 1.3 s of the first report's logging on a laptop, paid while the trials run."""
    from icprl.tracking.mlflow_store import Tracker

    Tracker(tracking, tracking.experiment)


def _log(report: StudyReport, cfg: Any, tags: Mapping[str, str], parent: str | None, seconds: float | None):
    from icprl.tracking.log import log_report

    t0 = time.perf_counter()
    run_id = log_report(report, cfg, tags, parent, seconds)
    return run_id, time.perf_counter() - t0


class ReportLogger:
    """``submit(report, ...)`` logs ``report`` like :func:`icprl.tracking.log.log_report`, in one
    background process (spawned: the driver holds Ray's threads), in the order submitted; the future
    gives the study run's id and the seconds the logging took. The process's output and MLflow's log
    lines go to ``log_file`` where given. Use as a context manager, or :meth:`close`."""

    def __init__(self, log_file: Path | None = None) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._log_file = None if log_file is None else str(log_file)
        self._handed: list[Future] = []

    def start(self, tracking: Any = None) -> ProcessPoolExecutor:
        """Start the process now (imports included: about 3 s of CPU) rather than at the first report: a
        sweep starts it with its trials, whose fits leave a CPU free on a laptop. With ``tracking`` (a
        config's :class:`~icprl.config.TrackingConfig`) it opens that MLflow store and experiment too."""
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"), initializer=_start, initargs=(self._log_file,)
            )
            # the process starts at the first submit; a store that fails to open fails the first report too
            if tracking is None:
                self._pool.submit(int)
            else:
                self._pool.submit(_open_store, tracking)
        return self._pool

    def submit(
        self, report: StudyReport, cfg: Any, tags: Mapping[str, str], parent: str | None, seconds: float | None,
        remove: Path | None = None,
    ) -> Future:  # fmt: skip
        """Log ``report``; ``remove`` (the folder of its files) is deleted once it is logged."""

        def cleanup(_: Future) -> None:
            if remove is not None:
                shutil.rmtree(remove, ignore_errors=True)

        fut = self.start().submit(_log, report, cfg, tags, parent, seconds)
        fut.add_done_callback(cleanup)
        self._handed.append(fut)
        return fut

    def wait(self) -> None:
        """Until everything submitted is logged or has failed (its error stays with its future)."""
        wait(self._handed)
        self._handed = []

    def close(self) -> None:
        """Wait for what was submitted, then end the process."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=False)
            self._pool = None

    def __enter__(self) -> ReportLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is not None and self._pool is not None:  # an error or Ctrl-C: drop what has not started
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self.close()
