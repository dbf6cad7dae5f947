from __future__ import annotations

import pytest

from icprl.config import preset
from icprl.data import build


@pytest.fixture(scope="session")
def smoke_cfg():
    return preset("smoke")


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory, smoke_cfg):
    """A real smoke-sized dataset written by the in-process path (the Ray path is tested to agree)."""
    plan = build.plan(smoke_cfg.env, smoke_cfg.data)
    return build.write_local(plan, tmp_path_factory.mktemp("datasets"))


def job_env() -> dict[str, str]:
    """The environment for running the job as a user would: no inherited cluster, no Ray token auth."""
    import os

    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    env.pop("RAY_ADDRESS", None)
    return env


def sweep_command(tmp_path, uri: str, *extra: str) -> list[str]:
    """``python jobs/full_sweep.py --preset smoke`` on a local 2-CPU Ray with its stores under tmp_path."""
    import sys
    from pathlib import Path

    job = Path(__file__).resolve().parents[1] / "jobs" / "full_sweep.py"
    return [
        sys.executable,
        str(job),
        "--preset",
        "smoke",
        "--num-cpus",
        "2",
        "--storage",
        str(tmp_path / "store"),
        "--tracking-uri",
        uri,
        *extra,
    ]
