"""Run the icprl studies end to end: ``python jobs/full_sweep.py --preset smoke|laptop|paper``.

Locally it starts its own Ray; under ``ray job submit`` (or with ``--address``) it joins the cluster.
Results go to MLflow (``--tracking-uri``, default ``sqlite:///mlflow.db`` in the working directory),
and the final table is printed.
"""

from __future__ import annotations

import os

# Ray folds log lines that differ only in numbers into "[repeated Nx]", which hides all but one
# expert actor's progress; it reads this when ray is first imported, so it is set before any import
os.environ.setdefault("RAY_DEDUP_LOGS", "0")

import argparse  # noqa: E402
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

from icprl import distributed, spaces, storage, studies, sweep
from icprl.config import ExperimentConfig, override, preset

STUDIES = studies.NAMES


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="laptop", choices=["smoke", "laptop", "paper"])
    ap.add_argument("--studies", default=",".join(STUDIES), help=f"comma-separated, from {STUDIES}")
    ap.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS or a local Ray)")
    ap.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    ap.add_argument("--tracking-uri", default=None, help="MLflow store or server (default: sqlite:///mlflow.db)")
    ap.add_argument(
        "--storage",
        default=None,
        help="datasets, checkpoints and Ray results: a path or a bucket URI, s3://bucket/icprl (default: icprl_store)",
    )
    ap.add_argument("--seeds", type=int, default=None, help="number of pretraining seeds (default: the preset's)")
    ap.add_argument("--device", default=None, choices=["auto", "cpu", "cuda"])
    ap.add_argument(
        "--space",
        action="append",
        default=[],
        help="a tune_spaces/*.json file; its study runs the file's algorithms (repeatable)",
    )
    ap.add_argument("--ablation", default=None, help="run this grid of each --space file (e.g. lambda_nonpreferred)")
    ap.add_argument(
        "--resume",
        action="store_true",
        help="reuse the checkpoints of fits a killed run finished (datasets are always reused)",
    )
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    cfg = preset(args.preset)
    if args.tracking_uri:
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, tracking_uri=args.tracking_uri))
    if args.storage:
        try:  # a URI whose scheme pyarrow cannot open is refused before any Ray or MLflow work
            root = storage.root(args.storage)
            storage.filesystem(root)
        except storage.StorageError as e:
            print(f"--storage: {e}", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, storage=root)
    if args.seeds:
        cfg = dataclasses.replace(cfg, seeds=tuple(range(args.seeds)))
    if args.device:  # every study's TrainConfig
        cfg = override(cfg, {f"{s.train_field}.device": args.device for s in studies.REGISTRY.values()})
    chosen = [s.strip() for s in args.studies.split(",") if s.strip()]
    unknown = sorted(set(chosen) - set(STUDIES))
    if unknown:
        print(f"unknown studies {unknown}; available: {list(STUDIES)}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    distributed.init_ray(args.address, args.num_cpus)
    files = {spaces.load(f)["study"]: f for f in args.space}
    plan = [
        (name, label, variant)
        for name in chosen
        for label, variant in (
            spaces.variants(cfg, files[name], args.ablation) if name in files else [("default", cfg)]
        )
    ]
    spec = {
        "preset": cfg.preset,
        "studies": chosen,
        "spaces": [str(f) for f in args.space],
        "ablation": args.ablation,
        "seeds": list(cfg.seeds),
        "storage": str(cfg.storage),
        "device": args.device,
    }
    key = sweep.sweep_key(spec)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    sweep_tags = {"preset": cfg.preset, "studies": ",".join(chosen), "ablation": args.ablation or "none"}
    sweep_id = sweep.open_sweep(
        cfg.tracking, cfg.tracking.experiment, f"sweep-{cfg.preset}-{stamp}", key, sweep_tags, args.resume
    )
    print(f"MLflow sweep run {sweep_id} (experiment {cfg.tracking.experiment!r}, {cfg.tracking.tracking_uri})")
    tags_of = lambda label: {"variant": label, "ablation": args.ablation or "none"}  # noqa: E731
    rows: list[sweep.SweepRow] = []
    curves: dict[str, object] = {}
    status = "FAILED"
    try:
        # every study builds its data in turn, then the trials of all of them share one Tune run
        gens = [
            _announced(name, label, variant, args.resume, {**tags_of(label), "sweep_run_id": sweep_id})
            for name, label, variant in plan
        ]
        for (name, label, variant), result in zip(plan, distributed.drive_all(gens), strict=True):
            print(studies.get(name).describe(variant, result), flush=True)
            rows += sweep.rows_of(name, label, result)
            if name == "dueling_bandit":
                curves[label] = result.curves
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        out = Path(tempfile.mkdtemp(prefix="icprl-sweep-"))
        sweep.close_sweep(
            cfg.tracking, cfg.tracking.experiment, sweep_id, rows, curves, out, cfg.preset,
            {"sweep_seconds": time.perf_counter() - t0, "studies_done": len({(r.study, r.variant) for r in rows})},
            status,
        )  # fmt: skip
    print("\nSweep results (mean ± 95% CI; also results.csv in the sweep run)\n" + sweep.format_markdown(rows))
    print(
        f"\nTotal wall time {time.perf_counter() - t0:.0f}s. Open the results: "
        f"mlflow ui --backend-store-uri {cfg.tracking.tracking_uri}  (sweep run {sweep_id})"
    )
    return 0


def _announced(name: str, label: str, cfg: ExperimentConfig, resume: bool, tags: dict[str, str]):
    """A study's steps, with a header line when its data stage begins."""
    print(f"=== study {name} (preset {cfg.preset}, variant {label}) ===", flush=True)
    return (yield from studies.get(name).steps()(cfg, lambda m: print(m, flush=True), resume, tags))


if __name__ == "__main__":
    sys.exit(main())
