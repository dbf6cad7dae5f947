from __future__ import annotations

import pytest

from icprl.config import preset
from icprl.datasets import build


@pytest.fixture(scope="session")
def smoke_cfg():
    return preset("smoke")


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory, smoke_cfg):
    """A real smoke-sized dataset written by the in-process path (the Ray path is tested to agree)."""
    plan = build.plan(smoke_cfg.env, smoke_cfg.data)
    return build.write_local(plan, tmp_path_factory.mktemp("datasets"))


def job_env(tmpdir: str | None = None) -> dict[str, str]:
    """The environment for running the job as a user would: no inherited cluster, no Ray token auth,
    no ICPRL_HOME; with ``tmpdir``, Ray's session folders (and every temporary file) go there."""
    import os

    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    for key in ("RAY_ADDRESS", "ICPRL_HOME"):
        env.pop(key, None)
    if tmpdir:
        env["TMPDIR"] = tmpdir
    return env


def fresh_copy(dest):
    """A copy of the repository as a fresh clone has it (tracked and unignored files; no stores)."""
    import shutil
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=root, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    for rel in listed:
        src = root / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def short_tmp(prefix: str) -> str:
    """A fresh folder with a short path under /tmp: Ray puts its sockets under TMPDIR (108-byte limit)."""
    import tempfile

    return tempfile.mkdtemp(prefix=prefix, dir="/tmp")


def written_files(top) -> set[str]:
    """Every file under ``top``, as paths relative to it."""
    from pathlib import Path

    return {str(p.relative_to(top)) for p in Path(top).rglob("*") if p.is_file()}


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


def sweep_probe(body: str, run_name: str = "full_sweep_probe", timeout: float = 120, env: dict[str, str] | None = None):
    """Run ``body`` in a fresh Python after ``g = runpy.run_path("jobs/full_sweep.py", run_name=run_name)``
    (a script, not a package module: ``g`` holds its functions); the completed process, output captured."""
    import subprocess
    import sys
    from pathlib import Path

    job = Path(__file__).resolve().parents[1] / "jobs" / "full_sweep.py"
    code = f"import runpy, sys\ng = runpy.run_path(sys.argv[1], run_name={run_name!r})\n{body}"
    return subprocess.run(
        [sys.executable, "-c", code, str(job)], capture_output=True, text=True, timeout=timeout, env=env
    )
