"""A packed trial's deployments start as each job's fit ends (:class:`icprl.runtime.pack.EarlyDeployments`)."""

from __future__ import annotations

import threading
import time

from icprl.runtime.pack import EarlyDeployments
from icprl.store import storage


def test_each_job_is_submitted_in_order_once_its_marker_is_written(tmp_path):
    markers = [str(tmp_path / f"job{k}" / "fit_done") for k in range(3)]
    got: list[tuple[int, str, float]] = []
    t0 = time.perf_counter()

    ckpts = [tmp_path / f"ckpt-{k}" for k in range(3)]
    storage.write_bytes(markers[0], str(tmp_path / "removed-by-gc").encode())  # stale: not this fit's

    def fit() -> None:  # a pack's worker: one job after another, its checkpoint, then its marker
        for k, m in enumerate(markers[:2]):
            time.sleep(0.3)
            ckpts[k].mkdir()
            storage.write_bytes(m, str(ckpts[k]).encode())

    worker = threading.Thread(target=fit)
    with EarlyDeployments(list(enumerate(markers)), lambda k, ref: got.append((k, ref, time.perf_counter())),
                          every=0.02) as early:  # fmt: skip
        worker.start()
        worker.join()
        time.sleep(0.2)
        assert [(k, ref) for k, ref, _ in got] == [(0, str(ckpts[0])), (1, str(ckpts[1]))]  # before the "fit" returned
    assert early.submitted == {0, 1}  # the third never ended: left to the caller
    assert got[0][2] - t0 < 0.55, got  # the first went out while the second still trained
    waited = time.perf_counter()
    with EarlyDeployments([(0, str(tmp_path / "never"))], lambda k, ref: None, every=5.0):
        pass
    assert time.perf_counter() - waited < 1.0  # leaving does not wait out a poll


def test_a_submit_that_fails_stops_the_watch_and_leaves_the_job_to_the_caller(tmp_path):
    markers = [str(tmp_path / f"m{k}") for k in range(2)]
    for k, m in enumerate(markers):
        (tmp_path / f"ckpt-{k}").mkdir()
        storage.write_bytes(m, str(tmp_path / f"ckpt-{k}").encode())

    def submit(k: int, ref: str) -> None:
        raise RuntimeError("the evaluation actor is gone")

    with EarlyDeployments(list(enumerate(markers)), submit, every=0.01) as early:
        time.sleep(0.1)
    assert early.submitted == set()
