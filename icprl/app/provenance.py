"""Where a run came from: the git commit of the code, whether the tree was dirty (and its diff), the
versions of the packages results depend on, and the command line. Collected once by the driver;
tagged on every MLflow run of the sweep and written into every checkpoint."""

from __future__ import annotations

import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

PACKAGES = (
    "icprl",
    "torch",
    "ray",
    "mlflow",
    "mujoco",
    "metaworld",
    "stable-baselines3",
    "gymnasium",
    "numpy",
    "pyarrow",
)
ROOT = Path(__file__).resolve().parents[2]
UNKNOWN = "unknown"


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=20, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout if done.returncode == 0 else None


def commit() -> str:
    """The checkout's HEAD commit, or ``unknown`` outside a git checkout (a ``ray job submit`` copy)."""
    out = _git("rev-parse", "HEAD")
    return out.strip() if out else UNKNOWN


def diff() -> str:
    """``git diff HEAD`` plus the untracked files' names ("" when clean or outside a checkout)."""
    changes = _git("diff", "HEAD") or ""
    untracked = _git("ls-files", "--others", "--exclude-standard") or ""
    if untracked.strip():
        changes += "\n# untracked files\n" + "".join(f"#   {f}\n" for f in untracked.splitlines())
    return changes


def versions() -> dict[str, str]:
    out = {}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def collect(argv: list[str] | None = None) -> dict[str, str]:
    """Flat string tags: ``git_commit``, ``git_dirty`` (``true``/``false``/``unknown``), ``command`` and
    ``version.<package>`` for each of :data:`PACKAGES`."""
    c = commit()
    status = _git("status", "--porcelain") if c != UNKNOWN else None
    dirty = UNKNOWN if status is None else ("true" if status.strip() else "false")
    args = sys.argv if argv is None else argv
    tags = {"git_commit": c, "git_dirty": dirty, "command": shlex.join([Path(sys.executable).name, *args])}
    return tags | {f"version.{k}": v for k, v in versions().items()}
