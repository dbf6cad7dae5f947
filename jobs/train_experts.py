"""Train (or find cached) the Meta-World SAC experts of some tasks and report how good they are.

    python jobs/train_experts.py --preset paper --tasks 0,1
    python jobs/train_experts.py --preset laptop --tasks 4,5 --set metaworld.sac.final_learning_rate=1e-4

Uses the same Ray actors and cache (``<storage>/experts/<hash>``) as the Meta-World study, so experts
trained here are reused by ``jobs/full_sweep.py`` with the same preset. For each expert it prints the
steps and wall time its training took (one CPU core per actor), its evaluations, and the success
rate of the converged policy over ``--episodes`` stochastic episodes besides the deterministic one.
"""

from __future__ import annotations

import os

# Ray folds log lines that differ only in numbers into "[repeated Nx]", which hides all but one
# expert actor's progress; it reads this when ray is first imported, so it is set before any import
os.environ.setdefault("RAY_DEDUP_LOGS", "0")

import argparse  # noqa: E402
import sys

import numpy as np

from icprl.app import flags
from icprl.behavior.expert import Expert
from icprl.config import locations, preset, settings
from icprl.runtime import cluster, experts
from icprl.store import storage
from icprl.tasks import metaworld_reach as mw


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=["smoke", "laptop", "paper"])
    ap.add_argument("--tasks", default="0,1", help="comma-separated task ids of the preset's task list")
    ap.add_argument(
        "--storage", default="icprl_store", help="the sweep's storage (default ./icprl_store, as the sweep's)"
    )
    ap.add_argument("--episodes", type=flags.positive, default=10)
    ap.add_argument("--address", default=None)
    ap.add_argument("--num-cpus", type=flags.positive, default=None)
    flags.add_set(ap, "metaworld.sac.final_learning_rate=1e-4")
    args = ap.parse_args(argv)
    try:
        cfg = settings.apply(preset(args.preset), args.sets)
    except settings.SettingError as e:
        print(e, file=sys.stderr)
        return 2
    m = cfg.metaworld
    problem = m.sac.problem("metaworld.sac.")
    if problem:
        print(problem, file=sys.stderr)
        return 2
    vecs = mw.task_vectors(m.env_name, m.n_tasks, m.split_seed)
    try:
        ids = [int(t) for t in args.tasks.split(",") if t.strip()]
    except ValueError:
        ids = [-1]
    bad = [t for t in ids if not 0 <= t < len(vecs)]
    if bad or not ids:
        print(f"--tasks {args.tasks!r}: the {args.preset} preset has tasks 0..{len(vecs) - 1}", file=sys.stderr)
        return 2
    # resolved here, once: Ray's workers run in folders of their own (icprl.config.locations)
    root = locations.resolve_path(args.storage, locations.default_base())
    try:
        storage.filesystem(storage.root(root))
    except storage.StorageError as e:
        print(f"--storage {args.storage!r}: {e}", file=sys.stderr)
        return 2
    cluster.init_ray(args.address, args.num_cpus)
    paths = experts.train_experts(m, vecs[ids], storage.join(storage.root(root), "experts"), print, ids)
    print(
        "| task | steps | train seconds | converged return | success (last 3 evals) | "
        f"deterministic success | stochastic success ({args.episodes} episodes) | "
        "low / medium / high snapshot (% of converged, step) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for t in ids:
        expert = Expert.load(paths[t])
        e = expert.manifest
        det_ret, det_succ = mw.episodes(expert.act, [mw.make_env(m.env_name, vecs[t], m.horizon)])
        envs = [mw.make_env(m.env_name, vecs[t], m.horizon) for _ in range(args.episodes)]
        _, succ = mw.episodes(expert.sample_converged, envs)
        ck = e["checkpoints"]
        snaps = " / ".join(f"{ck[f'{f:g}']['fraction']:.0%} @{ck[f'{f:g}']['step']}" for f in m.quality_fractions)
        print(
            f"| {t} | {e['steps']} | {e['train_seconds']:.0f} | {e['converged_return']:.1f} | "
            f"{e['converged_success']:.2f} | {det_succ[0]:.0f} (return {det_ret[0]:.1f}) | {np.mean(succ):.2f} | "
            f"{snaps} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
