"""Ray's own output into the sweep's log file, icprl's onto the console.

Ray prints from many places in the driver: its loggers (``ray``, ``ray.data``, ``ray.tune``... with
handlers made at import), Tune's experiment header and result files (``print``), the lines of every
worker and actor (the log monitor thread, through ``sys.stdout``/``sys.stderr`` at the time of each
write) and the raylet's warnings. :func:`capture` points all of them, and MLflow's logger, at one
file, and gives the caller the real stdout for its console. The ``icprl`` logger keeps a handler of
its own on the console, so icprl's warnings and errors are never among what is filtered.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

import mlflow  # noqa: F401 - both configure their loggers when imported: before capture() replaces them
import ray  # noqa: F401
import ray.data  # noqa: F401
import ray.train  # noqa: F401
import ray.tune  # noqa: F401

CAPTURED = ("ray", "ray.data", "ray.tune", "ray.train", "ray.serve", "mlflow", "alembic", "optuna", "py.warnings")
"""Loggers whose console handlers are replaced by the log file while a sweep runs."""


class _ToConsole(logging.Handler):
    def __init__(self, write: Callable[[str], None]):
        super().__init__(logging.WARNING)
        self.write = write

    def emit(self, record: logging.LogRecord) -> None:
        self.write(record.getMessage())


def icprl_logger(write: Callable[[str], None]) -> logging.Logger:
    """The ``icprl`` logger, its WARNING and above through ``write(text)`` (the console's)."""
    log = logging.getLogger("icprl")
    for h in [h for h in log.handlers if isinstance(h, _ToConsole)]:
        log.removeHandler(h)
    log.addHandler(_ToConsole(write))
    log.propagate = False
    log.setLevel(logging.INFO)
    return log


@contextlib.contextmanager
def capture(path: Path, verbose: bool = False) -> Iterator[IO[str]]:
    """Within the block, Ray's and MLflow's output go to ``path``; yields the real stdout.

    With ``verbose`` nothing is redirected (the raw stream, as Ray prints it) and the real stdout is
    yielded all the same."""
    real = sys.stdout
    if verbose:
        yield real
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    out = open(path, "a", buffering=1, encoding="utf-8")  # noqa: SIM115 - closed in finally
    handler = logging.StreamHandler(out)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    saved: list[tuple[logging.Logger, list[logging.Handler], bool]] = []
    for name in CAPTURED:
        lg = logging.getLogger(name)
        saved.append((lg, list(lg.handlers), lg.propagate))
        lg.handlers = [handler]
        lg.propagate = False
    root = logging.getLogger()
    saved.append((root, list(root.handlers), root.propagate))
    root.handlers = [handler]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            yield real
    finally:
        for lg, handlers, propagate in saved:
            lg.handlers, lg.propagate = handlers, propagate
        out.close()
