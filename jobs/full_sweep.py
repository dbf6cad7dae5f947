"""Run the icprl studies end to end: ``python jobs/full_sweep.py [--preset smoke|laptop|paper]``.

With no flags: every study at the laptop preset, on a local Ray of this machine's CPUs, results in
./icprl_store and MLflow's ./mlflow.db (the start line prints the estimated time). Under
``ray job submit`` (or with ``--address``) it joins the cluster. ``--dry-run`` prints the plan only.
"""

from __future__ import annotations

import os

# Ray folds log lines that differ only in numbers into "[repeated Nx]", which hides all but one
# expert actor's progress in the log file; it reads this when ray is first imported
os.environ.setdefault("RAY_DEDUP_LOGS", "0")
# Ctrl-C: Tune's own handler would stop the trials and let the sweep report them as failed trials; without
# it the driver gets the KeyboardInterrupt and says it was interrupted (``interrupted``)
os.environ.setdefault("TUNE_DISABLE_SIGINT_HANDLER", "1")

import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

if TYPE_CHECKING:
    from icprl.app import cli

# icprl loads inside the functions, not here: the report logger's process (spawned) runs this file's
# top level again, and ``icprl.app.cli`` (every study, torch, Meta-World, MLflow, Ray Tune) cost it
# about 8 s of CPU at the start of the trials

STUDY_CLOCK = re.compile(r"^\s*\[\s*\d+s\]\s*")
"""A study's own lines start with its own clock (``[  12s] data: ...``); the console shows the sweep's."""


def main(argv: list[str] | None = None) -> int:
    from icprl.app import cli

    try:
        plan = cli.build(argv, __doc__)
    except cli.UsageError as e:
        return cli.fail(str(e))
    name = f"sweep-{plan.cfg.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    logs = cli.log_dir(plan.cfg, name)
    if plan.args.show_config:
        print(cli.show_config(plan))
        return 0
    if plan.args.dry_run:
        print(cli.describe_plan(plan, cli.local_cpus(plan), logs))
        return 0
    if plan.search is not None:
        return search(plan, logs)
    return run(plan, name, logs)


def search(plan: cli.Plan, logs: Path) -> int:
    """``--tune``: the study's data, then the search on its validation tasks; the best config to a file."""
    import ray

    from icprl import estimate, studies
    from icprl.app import cli, lifecycle, provenance
    from icprl.config import field_at
    from icprl.runtime import cluster, driver
    from icprl.runtime import output as runtime_log
    from icprl.runtime import search as tune_search
    from icprl.tracking import log as tracking

    args, cfg, spec = plan.args, plan.cfg, plan.search
    study = studies.get(spec.study)
    t0 = time.perf_counter()
    why = tune_search.why_no_asha(study, cfg, spec)
    stopping = f"no early stopping: {why}" if why else "ASHA on val_loss"
    print(
        f"icprl search: {spec.study} {spec.algo} seed {spec.seed}, {args.num_samples} configs of "
        f"{', '.join(spec.space)} (Optuna TPE, {stopping}), ranked by {spec.metric} on the validation tasks"
    )
    with runtime_log.capture(logs / "ray.log", args.verbose) as out:
        cluster.init_ray(args.address, args.num_cpus)
        lifecycle.stop_on_sigterm()
        print(f"Ray's own output: {logs / 'ray.log'}", file=out, flush=True)
        say = lambda m: print(f"{spec.study}: {m}", file=out, flush=True)  # noqa: E731
        data = driver.prepare_data(driver.StudyRun(study, cfg, say=say, dataset=args.dataset))
        device = cluster.resolve_device(field_at(cfg, study.train_field).device)
        concurrent = max(1, int(cluster.cluster_cpus() // 1))
        given = dict(item.split("=", 1) for item in [*cli._config_files(args.config), *args.sets])
        result = tune_search.run_search(
            cfg, study, spec, data.dataset, device, args.num_samples, concurrent, logs, given
        )
        tags = {"kind": "search", "study": spec.study, "algo": spec.algo, "data_source": args.dataset or "generated",
                **provenance.collect()}  # fmt: skip
        run_id = tracking.log_search(cfg, tags, spec, result, logs, time.perf_counter() - t0)
        best = logs / "best_config.json"
        brought = f" --dataset {args.dataset}" if args.dataset else ""
        for flag in ("storage", "tracking_uri", "address"):
            if getattr(args, flag):
                brought += f" --{flag.replace('_', '-')} {getattr(args, flag)}"
        print(
            f"\n{tune_search.table(result, spec)}\n\nbest {spec.metric} {result['score']:.4g} with {result['best']} "
            f"-> {best}\nThe held-out evaluation is a separate step: python jobs/full_sweep.py --preset {args.preset} "
            f"--studies {spec.study}{brought} --config {best}\nMLflow search run {run_id}; search took "
            f"{estimate.duration(time.perf_counter() - t0)}",
            file=out,
        )
        ray.shutdown()  # inside the capture: the workers' last lines go to the log, not after the table
    return 0


def run(plan: cli.Plan, name: str, logs: Path) -> int:
    """The sweep: a local Ray (or the cluster), every study's data, one Tune run of all trials, MLflow."""
    # Ray, torch and MLflow load here, not at the top: --help and --dry-run answer without them
    from icprl.tracking.background import ReportLogger

    # the studies' reports go to MLflow from a process of their own (started with the trials)
    with ReportLogger(log_file=None if plan.args.verbose else logs / "ray.log") as logger:
        return _run(plan, name, logs, logger)


def _run(plan: cli.Plan, name: str, logs: Path, logger) -> int:
    """The sweep itself; ``logger`` (:class:`~icprl.tracking.background.ReportLogger`) logs its studies' reports."""
    from icprl import estimate, studies
    from icprl.app import cli, lifecycle, provenance
    from icprl.app.console import Console
    from icprl.report import tables
    from icprl.report.records import ResultRow, StudyReport
    from icprl.runtime import cluster, driver, progress
    from icprl.runtime import output as runtime_log
    from icprl.tracking import log as tracking

    args, cfg = plan.args, plan.cfg
    prov = provenance.collect()
    console = Console(sys.stdout)
    titles = {name: s.shown_title(cfg) for name, s in studies.REGISTRY.items()}  # says so on validation tasks
    log = runtime_log.icprl_logger(console.warn)
    t0 = time.perf_counter()
    console.line(
        f"icprl {name}: {len(plan.variants)} study run(s) ({', '.join(plan.studies)}), {plan.n_trials} trials; "
        f"results in {cfg.storage}, MLflow {cfg.tracking.tracking_uri}"
    )
    rows: list[ResultRow] = []
    reports: list[StudyReport] = []
    run_ids: dict[tuple[str, str], str] = {}
    checked: list = []
    profile_md = None
    status, code = "FAILED", 1
    spec = {
        "preset": cfg.preset,
        "studies": list(plan.studies),
        "spaces": [str(f) for f in args.space],
        "ablation": args.ablation,
        "sets": list(args.sets),
        "seeds": list(cfg.seeds),
        "storage": str(cfg.storage),
        "device": args.device,
    }
    tags = {
        "preset": cfg.preset,
        "studies": ",".join(plan.studies),
        "ablation": args.ablation or "none",
        "overrides": " ".join(args.sets) or "none",
        **prov,
    }
    with runtime_log.capture(logs / "ray.log", args.verbose), ThreadPoolExecutor(1) as aside:
        # MLflow's sweep run opens while Ray starts (a new store creates its tables: about 2.4 s,
        # and ray.init mostly waits for its processes)
        opening = aside.submit(
            tracking.open_sweep, cfg.tracking, cfg.tracking.experiment, name, tracking.sweep_key(spec), tags,
            args.resume,
        )  # fmt: skip
        try:
            cluster.init_ray(args.address, args.num_cpus)
            lifecycle.stop_on_sigterm()
            cpus = cluster.cluster_cpus()
            costs = cli.costs(plan)  # each study's work: the estimate here, the trials' stage names below
            est = cli.estimate_seconds(plan, cpus, costs)
            console.line(f"estimated time: {cli.describe_estimate(est, cpus)}")
            _warn_local_storage(cfg.storage, log)
        except BaseException as e:  # no sweep ran: its MLflow run, if it opened, ends FAILED (or KILLED), not RUNNING
            if opening.exception() is None:
                end = "KILLED" if isinstance(e, KeyboardInterrupt) else "FAILED"
                tracking.close_sweep(
                    cfg.tracking, cfg.tracking.experiment, opening.result(), [], [], {}, logs, cfg.preset, {}, end
                )
            raise
        sweep_id = opening.result()
        if prov["git_dirty"] == "true":  # the uncommitted changes the results came from
            logs.mkdir(parents=True, exist_ok=True)
            (logs / "git.diff").write_text(provenance.diff())
            tracking.log_file(cfg.tracking, cfg.tracking.experiment, sweep_id, logs / "git.diff", "provenance")
        where = "" if args.verbose else f"; Ray's own output: {logs / 'ray.log'} (--verbose prints it here)"
        console.line(f"MLflow sweep run {sweep_id} (experiment {cfg.tracking.experiment!r}){where}")
        labels = [v.label for v in plan.variants]
        heads = [progress.study_label(v.study, v.label) for v in plan.variants]

        def say(head: str):
            return lambda msg: console.line(f"{head}: {STUDY_CLOCK.sub('', msg).strip()}")

        runs = [
            driver.StudyRun(
                studies.get(v.study),
                v.cfg,
                v.label,
                {
                    "variant": v.label,
                    "ablation": args.ablation or "none",
                    "sweep_run_id": sweep_id,
                    "data_source": args.dataset or "generated",
                    **prov,
                },  # fmt: skip
                say(h),
                args.resume,
                prov,
                args.dataset,
            )
            for v, h in zip(plan.variants, heads, strict=True)
        ]
        stages = {
            (i, t.algo): tuple(s.name for s in t.stages) if len(t.stages) > 1 else ()
            for i, c in enumerate(costs)
            for t in c.trials
        }
        try:
            view = progress.TrialView(
                console, labels, stages, est.phases["trials"], est.priced.by_name, est.priced.calibration.factor
            )
            results = driver.run_studies(
                runs, view, lambda i, s: console.study(heads[i], s, len(costs[i].trials)), logger
            )
            profile_md = _write_profile(results, logs, time.perf_counter() - t0, cpus)
            for v, result in zip(plan.variants, results, strict=True):
                checked.append((v, result))
                rows += result.report.rows
                reports.append(result.report)
                run_ids[(v.study, v.label)] = result.run_id
            status, code = "FINISHED", 0
        except progress.TrialsFailed as e:
            console.error(str(e))
        except KeyboardInterrupt:
            status = "KILLED"
            raise
        finally:
            console.close()
            files = tracking.close_sweep(
                cfg.tracking, cfg.tracking.experiment, sweep_id, rows, reports, titles, logs, cfg.preset,
                {"sweep_seconds": time.perf_counter() - t0, "studies_done": len({(r.study, r.variant) for r in rows})},
                status, logs / "ray.log", [profile_md] if profile_md else [],
            )  # fmt: skip
    if rows:
        over = "validation" if cfg.eval.split == "val" else "held-out"
        head = f"\nResults (mean ± 95% CI over {over} tasks x seeds)\n\n"
        console.text(head + tables.paper_tables(rows, titles, run_ids))
        tables = ", ".join(str(f) for f in files if f.suffix in (".csv", ".md"))
        console.text(f"\nFull table and figures: {tables}, {logs / 'figures'} (also on the MLflow sweep run)")
    if profile_md is not None:
        summary = profile_md.read_text().rsplit("\n\n", 1)[1].strip()  # the table itself is in the file
        console.text(f"\nWhere the time went (per study: {profile_md}): {summary}")
    if plan.full is not None and checked:
        code = max(code, _paper_check(plan, checked, logs, console, cpus))
    console.text(
        f"Sweep {status.lower()} in {estimate.duration(time.perf_counter() - t0)}. See the runs: {_mlflow_ui(cfg)}  "
        f"(sweep run {sweep_id})"
    )
    return code


def _write_profile(results, logs: Path, seconds: float, cpus: int) -> Path:
    """profile.md in the sweep's log folder: each study's experts, data, fits and reports (icprl.report.profile)."""
    from icprl.report.profile import profile_table

    table = profile_table([r.profile for r in results], seconds, results[0].trials_seconds if results else 0.0, cpus)
    logs.mkdir(parents=True, exist_ok=True)
    out = logs / "profile.md"
    out.write_text(f"# Where the sweep's time went (seconds)\n\n{table}")
    return out


def _paper_check(plan: cli.Plan, checked: list, logs: Path, console, cpus: int) -> int:
    """``--check``: each study's sizes, times and memory, what they extrapolate to, and its assertions."""
    from icprl.app import scale
    from icprl.pretrain.fit import peak_rss_mb

    figs = []
    for v, result in checked:
        f = scale.measure(v.study, v.cfg, plan.full, result)
        f.projection = scale.project(f, plan.full, cpus)
        figs.append(f)
    md, js = scale.write(figs, peak_rss_mb(), cpus, logs)
    console.text(f"\n{md.read_text()}\nPaper check figures: {md}, {js}")
    return 1 if any(f.problems for f in figs) else 0


def _mlflow_ui(cfg) -> str:
    uri = cfg.tracking.tracking_uri
    if uri.startswith(("http://", "https://")):
        return f"open {uri}"
    return f"mlflow ui --backend-store-uri {uri}"


def _warn_local_storage(store: str, log) -> None:
    """A path on this node's disk cannot be read by a cluster's other nodes."""
    import ray

    from icprl.store import storage

    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if len(nodes) > 1 and not storage.is_uri(store):
        log.warning(
            f"storage {store} is a path on this node and the cluster has {len(nodes)} nodes: unless every node "
            "mounts it, pass --storage s3://bucket/prefix"
        )


if __name__ == "__main__":
    from icprl.app.lifecycle import exit_now, interrupted

    try:
        code = main()
    except KeyboardInterrupt as e:
        code = interrupted(e)
        exit_now(code, bound=20.0)
    exit_now(code)
