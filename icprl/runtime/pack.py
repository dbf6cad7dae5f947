"""A packed trial's deployments started while its later jobs still fit (:class:`EarlyDeployments`).

A pack (``ExperimentConfig.pack_fits``) fits its jobs one after another on one Train worker, and its
deployments used to wait for the last fit: in the smoke sweep the worker trained alone on one CPU for
about 20 s while the other CPU idled, then both deployed for 6 s. The Train worker now moves each job's
checkpoint to the job's own folder as the job ends and writes the job's ``fit_done`` marker with its
ref (:func:`icprl.runtime.fit.fit_jobs`); a thread of the trial watches the markers, in the pack's
order, and deploys each job as its marker appears.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any

from icprl.store import storage


class EarlyDeployments:
    """Within ``with``: ``submit(k, checkpoint_ref)`` for each ``(k, marker)`` of ``waiting``, in order, as
    soon as its marker file exists, from a thread polling every ``every`` seconds. On leaving, the
    thread stops; :attr:`submitted` holds the ``k`` it submitted, and the caller submits the rest. A
    failed ``submit`` stops the thread quietly (the caller's own submit of that job raises it again)."""

    def __init__(self, waiting: Sequence[tuple[int, str]], submit: Callable[[int, str], Any], every: float = 0.5):
        self.waiting, self.submit, self.every = list(waiting), submit, every
        self.submitted: set[int] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="icprl-early-deployments", daemon=True)

    def __enter__(self) -> EarlyDeployments:
        if self.waiting:
            self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _watch(self) -> None:
        for k, marker in self.waiting:  # a pack fits its jobs in order: each marker comes after the last
            ref = _ref_in(marker)
            while ref is None:
                if self._stop.wait(self.every):
                    return
                ref = _ref_in(marker)
            try:
                self.submit(k, ref)
            except Exception:  # noqa: BLE001 - the caller submits it again after the fit and sees the error
                return
            self.submitted.add(k)


def _ref_in(marker: str) -> str | None:
    """The checkpoint ref a marker holds, or None while it is not there (it is written whole) or names a
    checkpoint that is gone (a marker left from an earlier sweep whose fit was removed: this fit's
    worker writes it again)."""
    if not storage.exists(marker):
        return None
    ref = storage.read_bytes(marker).decode()
    return ref if ref and storage.exists(ref) else None
