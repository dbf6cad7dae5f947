"""The sweep driver's process around a sweep: SIGTERM ends it as Ctrl-C does (its MLflow run closed
KILLED), one line instead of a traceback, and an exit that skips the interpreter's teardown.

Used by ``jobs/full_sweep.py``; nothing here imports Ray, torch or MLflow."""

from __future__ import annotations

import os
import signal
import sys


def exit_now(code: int, bound: float = 60.0) -> None:
    """End the process once a sweep has returned: the exit handlers (Ray's shutdown, MLflow's, logging's)
    and a flush of the console run as at any exit, and the interpreter's own teardown of its modules is
    skipped. That teardown (torch, Ray, pyarrow and MLflow loaded) took 2-4 s of a 2-minute smoke sweep
    on 2 cores (docs/architecture.md) and leaves nothing behind that a sweep needs.

    The handlers get ``bound`` seconds (a watchdog thread ends the process after them), and none when
    Ray no longer answers: a SIGTERM to the whole process group (``kill -- -PGID``, a batch scheduler's
    or container's stop) reaches the local GCS and raylet too, and Tune's handler then waited 60 s on
    the GCS before Ray's core ended the process itself (docs/architecture.md, *Stopping a sweep*)."""
    import atexit
    import logging
    import threading

    def flush_and_exit() -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

    watchdog = threading.Timer(bound, flush_and_exit)
    watchdog.daemon = True
    watchdog.start()
    if not ray_unresponsive():
        atexit._run_exitfuncs()
    logging.shutdown()
    flush_and_exit()


def ray_unresponsive(timeout: float = 2.0) -> bool:
    """Whether the Ray this process joined fails to list its nodes within ``timeout`` seconds (an RPC
    that takes milliseconds while its GCS is up). False where Ray was never started here."""
    import threading

    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return False
    answered = threading.Event()

    def probe() -> None:
        try:
            ray.nodes()
        except Exception:  # an error is no answer either
            return
        answered.set()

    threading.Thread(target=probe, daemon=True).start()  # left behind if it hangs: os._exit ends it
    return not answered.wait(timeout)


class Stopped(KeyboardInterrupt):
    """SIGTERM (``ray job stop``, ``kill``): the sweep ends as on Ctrl-C, its MLflow run KILLED."""


SIGTERMS: list[int] = []
"""The SIGTERMs this driver received. A SIGTERM to the whole process group also kills the local Ray,
and Ray's error-listening thread may then interrupt the main thread with a plain KeyboardInterrupt
before :class:`Stopped` is raised: the exit still reports the SIGTERM."""


def stop_on_sigterm() -> None:
    """SIGTERM raises :class:`Stopped` in the driver. Called after ``ray.init``: Ray's own handler exits
    at once (the sweep's MLflow run closed FAILED) and its core prints a C++ stack dump first."""

    def stop(signum: int, frame: object) -> None:
        SIGTERMS.append(signum)
        if len(SIGTERMS) == 1:  # a second one while the first is handled must not cut the run's closing
            raise Stopped()

    signal.signal(signal.SIGTERM, stop)


def interrupted(e: KeyboardInterrupt) -> int:
    """Ctrl-C or SIGTERM: one line instead of a traceback (the MLflow sweep run was already closed as
    KILLED); exit status 130 or 143, as a shell gives a command killed by the signal."""
    term = isinstance(e, Stopped) or bool(SIGTERMS)
    print(
        f"\n{'Stopped (SIGTERM)' if term else 'Interrupted'}. The experts and datasets it finished are reused by "
        "any later run; the same command with --resume also reuses its finished fits.",
        file=sys.stderr,
    )
    return 143 if term else 130
