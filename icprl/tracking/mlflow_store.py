"""MLflow behind one small class: runs, params, metrics, histories, tags and artifacts.

All logging happens in one process at a time, the driver or its report logger
(:mod:`icprl.tracking.background`), never in Ray's workers (results come back from Ray first), so many
processes never write one SQLite file at once. Nesting across processes uses the ``mlflow.parentRunId`` tag.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from icprl.config import TrackingConfig

# only the driver and its report logger import this package (Ray Train workers and evaluation actors never log), so
# MLflow's import (about 0.8 s) is not paid per worker process

_BATCH = 100
"""Params per ``log_batch`` call (MLflow's limit)."""
_ENTRIES = 1000
"""Params, metrics and tags per ``log_batch`` call (MLflow's limit)."""


def artifact_location(tracking_uri: str) -> str | None:
    """Where a new experiment of a local store keeps its artifacts: ``mlruns/`` beside the SQLite file
    (MLflow's own default, ``./mlruns``, is relative to whichever process creates the experiment: in a
    ``ray job submit`` driver, Ray's temporary copy of the working dir). Servers choose for themselves."""
    if tracking_uri.startswith("sqlite:///"):
        return "file://" + str(Path(tracking_uri[len("sqlite:///") :]).parent / "mlruns")
    return None


class Tracker:
    def __init__(self, cfg: TrackingConfig, experiment: str):
        self.client = MlflowClient(tracking_uri=cfg.tracking_uri)
        exp = self.client.get_experiment_by_name(experiment)
        self.experiment_id = (
            exp.experiment_id if exp else self.client.create_experiment(experiment, artifact_location(cfg.tracking_uri))
        )
        self.uri = cfg.tracking_uri

    def start(
        self, name: str, tags: Mapping[str, str], params: Mapping[str, str] | None = None, parent: str | None = None
    ) -> str:
        all_tags = {"mlflow.runName": name, **tags}
        if parent:
            all_tags["mlflow.parentRunId"] = parent
        run = self.client.create_run(self.experiment_id, tags=all_tags, run_name=name)
        if params:
            self.params(run.info.run_id, params)
        return run.info.run_id

    def record(
        self,
        name: str,
        tags: Mapping[str, str],
        params: Mapping[str, str],
        metrics: Mapping[str, float],
        history: Iterable[Mapping[str, float]] = (),
        parent: str | None = None,
        artifacts: Iterable[tuple[Path, str | None]] = (),
    ) -> str:
        """A finished run in as few store calls as MLflow allows: its params (at most 100 a call), its
        ``metrics`` (step 0) and its ``history`` (a row per step, ``step`` its step) share calls of at
        most 1000 entries. Each call reloads the run with everything logged to it so far (the SQL store's
        check that it is active), which made a run of our 214 params and a loss curve cost 5-7 calls.
        ``artifacts`` are ``(path, folder)`` pairs, logged before the run ends. A call that fails on
        the way (a bad value, a missing artifact) ends the run FAILED before it raises, so no run is
        left RUNNING in the UI."""
        run = self.start(name, tags, parent=parent)
        try:
            now = int(time.time() * 1000)
            values = [Metric(k, float(v), now, 0) for k, v in metrics.items()]
            values += [Metric(k, float(v), now, int(r["step"])) for r in history for k, v in r.items() if k != "step"]
            items = [Param(k, str(v)) for k, v in params.items()]
            while items or values:
                batch, items = items[:_BATCH], items[_BATCH:]
                room = _ENTRIES - len(batch)
                these, values = values[:room], values[room:]
                self.client.log_batch(run, params=batch, metrics=these)
            for path, folder in artifacts:
                self.artifact(run, path, folder)
        except BaseException:
            self.finish(run, "FAILED")
            raise
        self.finish(run)
        return run

    def params(self, run_id: str, params: Mapping[str, str]) -> None:
        items = [Param(k, str(v)) for k, v in params.items()]
        for i in range(0, len(items), _BATCH):
            self.client.log_batch(run_id, params=items[i : i + _BATCH])

    def metrics(self, run_id: str, values: Mapping[str, float], step: int = 0) -> None:
        now = int(time.time() * 1000)
        items = [Metric(k, float(v), now, step) for k, v in values.items()]
        for i in range(0, len(items), _ENTRIES):
            self.client.log_batch(run_id, metrics=items[i : i + _ENTRIES])

    def tags(self, run_id: str, tags: Mapping[str, str]) -> None:
        self.client.log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def artifact(self, run_id: str, path: Path, artifact_path: str | None = None) -> None:
        if os.path.isdir(path):
            self.client.log_artifacts(run_id, str(path), artifact_path)
        else:
            self.client.log_artifact(run_id, str(path), artifact_path)

    def finish(self, run_id: str, status: str = "FINISHED") -> None:
        self.client.set_terminated(run_id, status=status)
