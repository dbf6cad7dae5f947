"""Where a run's results go, resolved once at the edge (the CLI) to what the user meant.

Every location a user can give (``storage``, ``tracking.tracking_uri``) may be relative. Relative to
what is decided here and nowhere else: to the directory the command was run in (the *base*). Ray
Tune runs every trial in a working folder of its own, so a relative path read downstream would
land in Ray's session folder; after :func:`resolve` every location in the config is absolute, and
:func:`icprl.store.storage.root` refuses a relative one.

The base is ``$ICPRL_HOME`` when set, else the current directory, except in a driver started by
``ray job submit --working-dir``: its current directory is Ray's unpacked copy of the working dir
(under the session folder, deleted with the session), so there the base is ``~/icprl_runs`` on the
node that runs the driver (on a cluster, the head: pass ``--storage`` a bucket so every node reads it).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from icprl.config.schema import ExperimentConfig

JOB_HOME = "~/icprl_runs"
"""The base of a submitted Ray job's default locations (its working dir is Ray's temporary copy)."""


def in_ray_job_copy(cwd: Path) -> bool:
    """Whether ``cwd`` is a ``ray job submit --working-dir`` copy (Ray unpacks those under
    ``<session>/runtime_resources/working_dir_files/``)."""
    return "runtime_resources" in cwd.resolve().parts


def default_base() -> Path:
    """The directory relative locations are resolved against (see the module's docstring)."""
    if os.environ.get("ICPRL_HOME"):
        return Path(os.environ["ICPRL_HOME"]).expanduser().resolve()
    cwd = Path.cwd()
    if in_ray_job_copy(cwd):
        return Path(JOB_HOME).expanduser().resolve()
    return cwd.resolve()


def resolve_path(ref: str, base: Path) -> str:
    """A storage ref with a relative local path made absolute against ``base``; URIs are kept."""
    s = str(ref)
    if s.startswith("file://"):
        s = s[len("file://") :]
    if "://" in s:
        return s
    p = Path(s).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def resolve_tracking_uri(uri: str, base: Path) -> str:
    """An MLflow tracking URI with a relative SQLite file or local store made absolute.

    ``sqlite:///mlflow.db`` (relative: three slashes) becomes ``sqlite:////<base>/mlflow.db``; a plain
    path or ``file:`` store becomes an absolute ``file://`` URI; servers (``http(s)://``) and other
    databases are kept as given."""
    if uri.startswith("sqlite:///"):
        path = uri[len("sqlite:///") :]
        if path.startswith("/") or path == ":memory:" or not path:
            return uri
        return "sqlite:///" + str((base / Path(path).expanduser()).resolve())
    if uri.startswith("file:"):
        path = uri[len("file:") :].removeprefix("//")
        return "file://" + resolve_path(path, base)
    if "://" in uri or uri.startswith("databricks"):
        return uri
    return "file://" + resolve_path(uri, base)


def resolve(cfg: ExperimentConfig, base: Path | None = None) -> ExperimentConfig:
    """``cfg`` with its storage and tracking locations absolute (against ``base``, default
    :func:`default_base`)."""
    base = default_base() if base is None else base
    return dataclasses.replace(
        cfg,
        storage=resolve_path(cfg.storage, base),
        tracking=dataclasses.replace(cfg.tracking, tracking_uri=resolve_tracking_uri(cfg.tracking.tracking_uri, base)),
    )
