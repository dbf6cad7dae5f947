"""``--from-run RUN_ID``: the config an MLflow run of a study was made with, read back from its params,
and whether this checkout's code is the code that made it."""

from __future__ import annotations

from dataclasses import dataclass

from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from icprl.config import ExperimentConfig, override, settings


class RerunError(ValueError):
    """A run that cannot be rerun (its message is the one line the user sees)."""


@dataclass(frozen=True)
class Source:
    run_id: str
    study: str
    kind: str
    params: dict[str, str]
    tags: dict[str, str]


def read(run_id: str, tracking_uri: str) -> Source:
    """The run's params and tags; a study run, or one of its train / eval runs."""
    try:
        run = MlflowClient(tracking_uri).get_run(run_id)
    except MlflowException as e:
        raise RerunError(f"--from-run {run_id!r}: no such run in {tracking_uri} ({e.error_code})") from None
    tags, params = dict(run.data.tags), dict(run.data.params)
    kind = tags.get("kind", "")
    if kind == "sweep":
        raise RerunError(
            f"--from-run {run_id!r}: a sweep run; pass one of its study runs (the runs nested under it, tag kind=study)"
        )
    if "study" not in tags or not params:
        raise RerunError(f"--from-run {run_id!r}: not a run of an icprl study (no 'study' tag or no params)")
    return Source(run_id, tags["study"], kind, params, tags)


def config(src: Source) -> ExperimentConfig:
    """The run's config: every config field among its params, parsed as ``--set`` parses it, over the
    defaults (a field the run's code did not have keeps this code's default)."""
    types = settings.leaf_types()
    changes = {}
    for key, text in src.params.items():
        if key in types:
            try:
                changes[key] = settings.parse(f"{key}={text}")[1]
            except settings.SettingError as e:
                raise RerunError(f"--from-run {src.run_id!r}: param {key}={text!r} does not parse here ({e})") from None
    return override(ExperimentConfig(), changes)


def code_problem(src: Source, here: str, allow_change: bool) -> str | None:
    """Why this checkout may not rerun the run (None: it may)."""
    then = src.tags.get("git_commit", "")
    if allow_change:
        return None
    if not then or then == "unknown":
        return (
            f"--from-run {src.run_id!r}: the run records no git commit, so this code may differ from its code; "
            "pass --allow-code-change to rerun it anyway"
        )
    if here == "unknown":
        return f"--from-run {src.run_id!r}: this copy is not a git checkout; pass --allow-code-change to rerun anyway"
    if then != here:
        return (
            f"--from-run {src.run_id!r}: the run was made at commit {then[:12]}, this checkout is at {here[:12]}; "
            f"check it out (git checkout {then[:12]}) or pass --allow-code-change"
        )
    if src.tags.get("git_dirty") == "true":
        return (
            f"--from-run {src.run_id!r}: the run was made from uncommitted changes (its git.diff artifact); "
            "pass --allow-code-change to rerun it with this checkout's code"
        )
    return None
