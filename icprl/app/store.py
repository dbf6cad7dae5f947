"""What is in a store, what uses it, and removing what nothing kept uses:
``python -m icprl.app.store ls | gc --keep-last N [--dry-run] | rm NAME [--force]``.

A store (``--storage``, default ``./icprl_store``) holds ``datasets/<hash>``, ``experts/<hash>``,
``ray_results/<trial>`` (checkpoints), ``trials/<trial>`` (trial records), ``tune/<run>`` (Tune's
state, for ``--resume``) and ``logs/<sweep>``. The MLflow runs say what each entry belongs to: study
runs name their dataset (tag ``dataset_hash``), expert runs their expert (``expert_hash``), train runs
their checkpoint (``checkpoint``), sweep runs their log folder (the run name). ``gc --keep-last N``
keeps the N most recent top-level runs (sweeps, or studies run alone) with every run nested under
them, and removes every entry none of those uses; Tune folders are kept when newer than the oldest
kept run. This node's column cache (``$ICPRL_CACHE/columns``) of removed datasets goes too.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from mlflow.entities import Run
from mlflow.tracking import MlflowClient

from icprl.app.console import bytes_text
from icprl.config import ExperimentConfig, locations
from icprl.store import storage

KINDS = ("datasets", "experts", "ray_results", "trials", "tune", "logs")


@dataclass
class Entry:
    kind: str
    name: str
    ref: str
    bytes: int
    mtime: float
    users: set[str] = field(default_factory=set)
    """Names of the MLflow runs that use it."""


def entries(store: str) -> list[Entry]:
    root = storage.root(store)
    out = []
    for kind in KINDS:
        base = storage.join(root, kind)
        for name in storage.subdirs(base):
            if name.startswith(".tmp-"):
                continue
            ref = storage.join(base, name)
            size, mtime = storage.usage(ref)
            out.append(Entry(kind, name, ref, size, mtime))
    return out


def all_runs(tracking_uri: str, experiment: str) -> list[Run]:
    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    return list(client.search_runs([exp.experiment_id], max_results=50_000))


def uses(run: Run) -> set[tuple[str, str]]:
    """The store entries ``run`` names (see the module docstring)."""
    tags, out = run.data.tags, set()
    if tags.get("dataset_hash") and tags.get("kind") == "study":
        out.add(("datasets", tags["dataset_hash"]))
    if tags.get("expert_hash"):
        out.add(("experts", tags["expert_hash"]))
    if tags.get("checkpoint"):
        trial = Path(tags["checkpoint"].rstrip("/")).parent.name
        out |= {("ray_results", trial), ("trials", trial)}
    if tags.get("kind") == "sweep":
        out.add(("logs", run.info.run_name))
    return out


def link(found: list[Entry], runs: Iterable[Run]) -> None:
    by_key = {(e.kind, e.name): e for e in found}
    for r in runs:
        for key in uses(r):
            if key in by_key:
                by_key[key].users.add(r.info.run_name)


def kept_runs(runs: list[Run], keep_last: int) -> tuple[list[Run], float]:
    """The runs under the ``keep_last`` most recent top-level runs, and the oldest kept start (Unix s)."""
    by_id = {r.info.run_id: r for r in runs}

    def root(r: Run) -> Run:
        seen = set()
        while (p := r.data.tags.get("mlflow.parentRunId")) in by_id and p not in seen:
            seen.add(p)
            r = by_id[p]
        return r

    tops = sorted({root(r).info.run_id: root(r) for r in runs}.values(), key=lambda r: r.info.start_time, reverse=True)
    keep = {r.info.run_id for r in tops[:keep_last]}
    oldest = min((by_id[i].info.start_time for i in keep), default=time.time() * 1000) / 1000
    return [r for r in runs if root(r).info.run_id in keep], oldest


def describe(found: list[Entry]) -> str:
    if not found:
        return "(empty)"
    lines = [f"{'entry':<58} {'size':>10}  {'modified':<16}  used by"]
    for e in found:
        users = ", ".join(sorted(e.users)[:3]) + (f" (+{len(e.users) - 3})" if len(e.users) > 3 else "")
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(e.mtime)) if e.mtime else "-"
        lines.append(f"{e.kind + '/' + e.name:<58} {bytes_text(e.bytes):>10}  {when:<16}  {users or 'unused'}")
    lines.append(f"{len(found)} entries, {bytes_text(sum(e.bytes for e in found))}")
    return "\n".join(lines)


def collect(found: list[Entry], runs: list[Run], keep_last: int) -> list[Entry]:
    """What ``gc --keep-last`` removes."""
    kept, oldest = kept_runs(runs, keep_last)
    needed = set().union(*(uses(r) for r in kept)) if kept else set()
    return [
        e for e in found
        if (e.kind, e.name) not in needed and not (e.kind == "tune" and e.mtime >= oldest)
    ]  # fmt: skip


def remove(doomed: list[Entry], say=print) -> None:
    cache = storage.cache_dir() / "columns"
    for e in doomed:
        storage.delete(e.ref)
        say(f"removed {e.kind}/{e.name} ({bytes_text(e.bytes)})")
        if e.kind == "datasets" and cache.is_dir():
            for c in cache.glob(f"{e.name}-*"):
                shutil.rmtree(c, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    defaults = locations.resolve(ExperimentConfig())
    ap = argparse.ArgumentParser(prog="python -m icprl.app.store", description=__doc__.split("\n\n")[0])
    ap.add_argument("--storage", default=defaults.storage, help=f"default: {defaults.storage}")
    ap.add_argument("--tracking-uri", default=defaults.tracking.tracking_uri)
    ap.add_argument("--experiment", default=defaults.tracking.experiment)
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("ls", help="every entry, its size and the MLflow runs that use it")
    gc = sub.add_parser("gc", help="remove what the last N top-level runs do not use")
    gc.add_argument("--keep-last", type=int, required=True, metavar="N")
    gc.add_argument("--dry-run", action="store_true", help="say what would go, remove nothing")
    rm = sub.add_parser("rm", help="remove one entry (a dataset or expert hash, a trial name, ...)")
    rm.add_argument("name")
    rm.add_argument("--force", action="store_true", help="remove it even if MLflow runs use it")
    args = ap.parse_args(argv)
    found = entries(args.storage)
    runs = all_runs(args.tracking_uri, args.experiment)
    link(found, runs)
    if args.command == "ls":
        print(f"{args.storage} (runs from {args.tracking_uri})")
        print(describe(found))
        return 0
    if args.command == "gc":
        if args.keep_last < 1:
            print(f"store: error: --keep-last {args.keep_last}: must be at least 1", file=sys.stderr)
            return 2
        doomed = collect(found, runs, args.keep_last)
        freed = bytes_text(sum(e.bytes for e in doomed))
        if args.dry_run:
            print(describe(doomed) if doomed else "nothing to remove")
            print(f"--dry-run: {len(doomed)} entries ({freed}) would be removed")
            return 0
        remove(doomed)
        print(f"gc: removed {len(doomed)} entries ({freed}), kept {len(found) - len(doomed)}")
        return 0
    matches = [e for e in found if e.name == args.name or f"{e.kind}/{e.name}" == args.name]
    if not matches:
        print(f"store: error: no entry named {args.name!r} in {args.storage} (see: ls)", file=sys.stderr)
        return 2
    used = [e for e in matches if e.users]
    if used and not args.force:
        names = ", ".join(sorted(set().union(*(e.users for e in used)))[:5])
        print(
            f"store: error: {args.name!r} is used by MLflow runs ({names}); pass --force to remove it", file=sys.stderr
        )
        return 2
    remove(matches)
    return 0


if __name__ == "__main__":
    sys.exit(main())
