"""The command line of ``jobs/full_sweep.py``: flags, their checks and the sweep's plan, before Ray.

Everything a user types is checked here, before any Ray session starts: a bad value ends the
command with one line naming the flag, the value and what is allowed, and exit status 2. The
plan (studies, grid variants, trials, where results go, the estimated time) is computed here too,
so ``--dry-run`` prints it without starting anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from icprl import estimate, studies
from icprl.app import pricing, provenance, rerun, spaces
from icprl.app.flags import UsageError, parser
from icprl.config import (
    ExperimentConfig,
    TrainConfig,
    config_hash,
    field_at,
    fit_config,
    length_problem,
    locations,
    one_fit,
    override,
    preset,
    presets,
    settings,
)  # fmt: skip
from icprl.store import storage
from icprl.tasks import teachers


@dataclass(frozen=True)
class Variant:
    study: str
    label: str
    cfg: ExperimentConfig


@dataclass(frozen=True)
class Plan:
    """A checked command: every location absolute, every variant's config built."""

    args: argparse.Namespace
    cfg: ExperimentConfig
    studies: tuple[str, ...]
    variants: tuple[Variant, ...]
    full: ExperimentConfig | None = None
    """With ``--check``: the preset the check was cut from (what its figures are extrapolated to)."""
    search: Any = None
    """With ``--tune``: the checked search space (:class:`icprl.runtime.search.SearchSpec`)."""

    @property
    def n_trials(self) -> int:
        """The fits the sweep trains: variants that share their fits (:func:`fit_key`) count them once."""
        return len({(fit_key(v, a), s) for v in self.variants for a in _algos(v) for s in v.cfg.seeds})


def fit_key(v: Variant, algo: str) -> tuple[str, str, str, str]:
    """What names a variant's fits of ``algo`` (as the driver's ``share_fits`` sees them): its study's env
    and setting (darkroom_iprl_online's fits are darkroom_iprl's), the algorithm and its config less the
    deployment-only settings, the other algorithms and the seeds."""
    info = studies.get(v.study)
    return (info.env, info.setting, algo, config_hash(fit_config(one_fit(v.cfg, info.algo_field, algo), info.sections)))


def _algos(v: Variant) -> tuple[str, ...]:
    return tuple(field_at(v.cfg, studies.get(v.study).algo_field))


def _train(v: Variant) -> TrainConfig:
    return field_at(v.cfg, studies.get(v.study).train_field)


def build(argv: list[str] | None = None, doc: str | None = None) -> Plan:
    """Parse and check ``argv``; raise :class:`UsageError` with the one line to print."""
    args = parser(doc).parse_args(argv)
    chosen = tuple(dict.fromkeys(s.strip() for s in args.studies.split(",") if s.strip()))
    unknown = [s for s in chosen if s not in studies.REGISTRY]
    if unknown or not chosen:
        raise UsageError(f"--studies {args.studies!r}: unknown {unknown or 'empty'}; choose from {list(studies.NAMES)}")
    if args.from_run:
        chosen, cfg = _from_run(args)
    else:
        cfg = preset(args.preset)
    try:
        cfg = settings.apply(cfg, [*_config_files(args.config), *args.sets])
    except settings.SettingError as e:
        raise UsageError(str(e)) from None
    spec = None
    if args.tune:
        if args.space or args.check or args.from_run:
            raise UsageError("--tune runs one search; it cannot be combined with --space, --check or --from-run")
        try:
            spec = spaces.load_search(args.tune, args.metric)
        except ValueError as e:
            raise UsageError(f"--tune {args.tune!r}: {e}") from None
        chosen = (spec.study,)
    if args.dataset:
        if len(chosen) != 1 or args.space or args.check:
            raise UsageError(
                "--dataset brings one study's data: name that study alone (--studies darkroom_iprl, "
                "darkroom_tprl or dueling_bandit), without --space or --check"
            )
        if not Path(args.dataset).expanduser().is_dir():
            raise UsageError(f"--dataset {args.dataset!r}: not a folder (its <table>.parquet files: docs/datasets.md)")
        args.dataset = str(Path(args.dataset).expanduser().resolve())  # tags, manifests and Ray tasks get one path
    if args.tracking_uri:
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, tracking_uri=args.tracking_uri))
    if args.storage:
        cfg = dataclasses.replace(cfg, storage=args.storage)
    if args.seeds:
        cfg = dataclasses.replace(cfg, seeds=tuple(range(args.seeds)))
    if args.device:  # every study's TrainConfig
        cfg = override(cfg, {f"{s.train_field}.device": args.device for s in studies.REGISTRY.values()})
    if args.eval_split:
        cfg = override(cfg, {"eval.split": {"validation": "val"}.get(args.eval_split, args.eval_split)})
    full = None
    if args.check:
        if args.space:
            raise UsageError("--check measures one preset; it cannot be combined with --space")
        full, cfg = cfg, presets.check(cfg)
    cfg = locations.resolve(cfg)
    try:  # a URI whose scheme pyarrow cannot open is refused before any Ray or MLflow work
        storage.filesystem(storage.root(cfg.storage))
    except storage.StorageError as e:
        raise UsageError(f"--storage: {e}") from None  # the message names the value
    _check_tracking(cfg.tracking.tracking_uri, args.tracking_uri)
    files: dict[str, str] = {}
    for f in args.space:
        try:
            space = spaces.load(f)
        except ValueError as e:
            raise UsageError(f"--space {f!r}: {e}") from None
        if space["study"] not in chosen:
            raise UsageError(f"--space {f!r}: its study {space['study']!r} is not among --studies {list(chosen)}")
        files[space["study"]] = f
        grids = sorted(space.get("ablations", {}))
        if args.ablation and args.ablation not in grids:
            raise UsageError(f"--ablation {args.ablation!r}: {f} has no such grid; it has {grids}")
    if args.ablation and not files:
        raise UsageError(f"--ablation {args.ablation!r}: needs a --space file that defines that grid")
    variants = []
    for name in chosen:
        try:
            pairs = spaces.variants(cfg, files[name], args.ablation) if name in files else [("default", cfg)]
        except ValueError as e:
            raise UsageError(f"--space {files[name]!r}: {e}") from None
        variants += [Variant(name, label, v) for label, v in pairs]
    for v in variants:
        problem = check(v.cfg, v.study)
        if problem:
            raise UsageError(problem)
    return Plan(args, cfg, chosen, tuple(variants), full, spec)


def _config_files(files: list[str]) -> list[str]:
    """``--config`` files as ``--set`` items (``key=value``), in order."""
    items = []
    for f in files:
        try:
            data = json.loads(Path(f).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise UsageError(f"--config {f!r}: cannot read it ({e})") from None
        if not isinstance(data, dict):
            raise UsageError(f'--config {f!r}: expected a JSON object of settings, e.g. {{"train.lr": 0.001}}')
        for key, value in data.items():
            text = ",".join(str(v) for v in value) if isinstance(value, list) else str(value)
            items.append(f"{key}={text}")
    return items


def _from_run(args: argparse.Namespace) -> tuple[tuple[str, ...], ExperimentConfig]:
    """The study and config of ``--from-run``'s run, if this checkout may rerun it."""
    if args.space or args.check:
        raise UsageError("--from-run reruns one study run's config; it cannot be combined with --space or --check")
    uri = args.tracking_uri or locations.resolve(preset(args.preset)).tracking.tracking_uri
    try:
        src = rerun.read(args.from_run, uri)
        problem = rerun.code_problem(src, provenance.commit(), args.allow_code_change)
        if problem:
            raise UsageError(problem)
        if src.study not in studies.REGISTRY:
            raise UsageError(f"--from-run {args.from_run!r}: its study {src.study!r} is not in this code's registry")
        brought = src.tags.get("data_source", "generated")
        if brought != "generated" and not args.dataset:  # the run trained on a brought folder: the same one
            if not Path(brought).is_dir():
                raise UsageError(
                    f"--from-run {args.from_run!r}: the run trained on the brought dataset {brought}, which is gone; "
                    "pass --dataset FOLDER"
                )
            args.dataset = brought
        return (src.study,), rerun.config(src)
    except rerun.RerunError as e:
        raise UsageError(str(e)) from None


def _check_tracking(uri: str, given: str | None) -> None:
    if uri.startswith("sqlite:///"):
        parent = Path(uri[len("sqlite:///") :]).parent
        if not parent.is_dir():
            raise UsageError(f"--tracking-uri {given or uri!r}: the folder {parent} does not exist")
    elif uri.startswith("file://"):
        if not Path(uri[len("file://") :]).parent.is_dir():
            raise UsageError(f"--tracking-uri {given or uri!r}: the folder of {uri} does not exist")


def check(cfg: ExperimentConfig, study: str) -> str | None:
    """The first setting of ``cfg`` that ``study`` cannot run with, as one line, or None."""
    if not cfg.seeds:
        return "seeds: empty; a study needs at least one pretraining seed"
    info, v = studies.get(study), Variant(study, "", cfg)
    tc = _train(v)
    if tc.num_workers < 1:
        return (
            f"{info.train_field}.num_workers = {tc.num_workers}: a sweep's fits need at least one Ray Train "
            "worker (Train's local mode, 0, does not run inside a Tune trial)"
        )
    for key in ("max_steps", "batch_size", "eval_every"):
        if getattr(tc, key) < 1:
            return f"{info.train_field}.{key} = {getattr(tc, key)}: must be >= 1"
    if tc.val_rows < 0:
        return f"{info.train_field}.val_rows = {tc.val_rows}: must be >= 0 (0: every validation row)"
    if not _algos(v):
        return f"{info.algo_field}: empty; the study has no algorithm to run"
    section = info.train_field.rpartition(".")[0]
    per_algo = getattr(field_at(cfg, section), "per_algo", None) if section else None
    if per_algo is not None:  # metaworld, tprl, metaworld_tprl: each algorithm's own training
        problem = length_problem(per_algo, f"{section}.per_algo.")
        if problem:
            return problem
    if study.startswith("metaworld"):
        m = cfg.metaworld
        if m.sac_scratch_episodes * m.horizon > m.sac.max_steps:
            return (
                f"metaworld.sac_scratch_episodes = {m.sac_scratch_episodes} needs "
                f"{m.sac_scratch_episodes * m.horizon} SAC steps, more than metaworld.sac.max_steps = {m.sac.max_steps}"
            )
        problem = m.sac.problem("metaworld.sac.")
        if problem:
            return problem
        if m.n_test_tasks + m.n_val_tasks >= m.n_tasks:
            return (
                f"metaworld: n_test_tasks + n_val_tasks = {m.n_test_tasks + m.n_val_tasks} leaves no pretraining task"
            )
    if cfg.eval.action_gain <= 0:
        return f"eval.action_gain = {cfg.eval.action_gain}: must be > 0 (1: the policy's own mean actions)"
    if cfg.env.n_test_tasks >= cfg.env.n_tasks:
        return f"env.n_test_tasks = {cfg.env.n_test_tasks}: must be below env.n_tasks = {cfg.env.n_tasks}"
    share = cfg.data.online_share
    if not 0.0 <= share <= 1.0:
        return f"data.online_share = {share}: a share of the pretraining contexts, from 0 to 1"
    if share and not getattr(info, "online_contexts", False):
        return (
            f"data.online_share = {share}: {study} does not read it (only DarkRoom I-PRL's pretraining contexts "
            "are made online-like: darkroom_iprl, darkroom_iprl_online; choose those with --studies)"
        )
    try:
        teachers.pair(cfg.data.teacher, cfg.eval.teacher, info.setting, getattr(info, "teacher_scale", False))
    except teachers.TeacherError as e:
        return f"{e} ({study})"
    splits = getattr(info, "eval_splits", ("test",))
    if cfg.eval.split not in splits:
        return (
            f"eval.split = {cfg.eval.split!r}: {study} deploys on {' or '.join(map(repr, splits))} only "
            "(validation for the others: jobs/evaluate.py --split validation)"
        )
    own = getattr(info, "check_config", None)  # a study's own sections (darkroom_iprl_online's online.*)
    return own(cfg) if own is not None else None


def costs(plan: Plan) -> list[estimate.StudyCost]:
    """Each variant's cost; a variant whose fits an earlier one makes (they differ only in ``eval.teacher``
    or ``online``, or are another study's of the same env and setting: the driver's ``share_fits``) costs
    its deployments only, fit by fit (an ``algo: [icpo]`` ablation shares the default's ICPO fits)."""
    out, seen = [], set()
    for v in plan.variants:
        c = studies.get(v.study).cost(v.cfg)
        keys = [(fit_key(v, t.algo), t.seed) for t in c.trials]
        mine = tuple(t for t, k in zip(c.trials, keys, strict=True) if k not in seen)
        shared = sum(t.eval_seconds for t, k in zip(c.trials, keys, strict=True) if k in seen)
        out.append(dataclasses.replace(c, trials=mine, remote_seconds=c.remote_seconds + shared))
        seen.update(keys)
    return out


class PlanEstimate(NamedTuple):
    phases: dict[str, float]
    """Seconds by phase (:func:`icprl.estimate.sweep_seconds`)."""
    priced: pricing.Priced
    """The fits as priced, the store's records of them included."""


def estimate_seconds(plan: Plan, cpus: int, cs: list[estimate.StudyCost] | None = None) -> PlanEstimate:
    """The sweep's estimated time by phase, with the experts and datasets already in storage counted as cached
    and the fits priced from the store's records of them where it has some (:mod:`icprl.app.pricing`; not
    for packed fits, whose records share one start-up); ``cs`` are the plan's :func:`costs` where the caller
    has them already."""
    cs = costs(plan) if cs is None else cs
    root = storage.root(plan.cfg.storage)
    cached = {e for c in cs for e in c.experts if storage.exists(storage.join(root, "experts", e, "manifest.json"))}
    cs = [
        dataclasses.replace(c, data_seconds=estimate.CACHED_DATA_SECONDS)
        if not plan.args.dataset and _dataset_made(v, root)
        else c
        for v, c in zip(plan.variants, cs, strict=True)
    ]
    if plan.cfg.pack_fits or plan.args.dataset:  # a brought dataset's fits are named by its digest too
        priced = pricing.Priced(cs, estimate.Calibration(), {})
    else:
        priced = pricing.from_store([(v.study, v.cfg) for v in plan.variants], cs, plan.args.resume)
    fit_cpus = max(_train(v).num_workers * _train(v).cpus_per_worker for v in plan.variants)
    return PlanEstimate(estimate.sweep_seconds(priced.costs, cpus, fit_cpus, cached, packed=plan.cfg.pack_fits), priced)


def _dataset_made(v: Variant, root: str) -> bool:
    """Whether the variant's dataset is in storage already, where its study knows the digest before its
    data stage (``stored_dataset``: Meta-World's, once every expert is there)."""
    known = getattr(studies.get(v.study), "stored_dataset", None)
    digest = known(v.cfg) if known is not None else ""
    return bool(digest) and storage.exists(storage.join(root, "datasets", digest, "manifest.json"))


def describe_estimate(est: PlanEstimate, cpus: int) -> str:
    phases = est.phases
    parts = ", ".join(f"{k} {estimate.duration(v)}" for k, v in phases.items() if k != "total" and v >= 1)
    store = pricing.describe(est.priced.calibration)
    how = f"fits: {store}" if store else "a rough estimate from the plan"
    return f"about {estimate.duration(phases['total'])} on {cpus} CPUs ({parts}; {how})"


def describe_plan(plan: Plan, cpus: int, logs: Path) -> str:
    cfg = plan.cfg
    lines = [f"Plan: preset {cfg.preset}, {len(plan.variants)} study run(s), {plan.n_trials} trials"]
    for v in plan.variants:
        algos = ", ".join(_algos(v))
        lines.append(f"  {v.study} [{v.label}]: {algos} x seeds {list(v.cfg.seeds)}")
    if plan.args.sets:
        lines.append(f"  settings: {' '.join(plan.args.sets)}")
    lines += [
        f"  storage: {cfg.storage}",
        f"  MLflow: {cfg.tracking.tracking_uri} (experiment {cfg.tracking.experiment!r})",
        f"  Ray's log: {logs / 'ray.log'}",
        f"  estimated time: {describe_estimate(estimate_seconds(plan, cpus), cpus)}",
    ]
    return "\n".join(lines)


TOP_LEVEL = ("preset", "seeds", "storage", "tracking")


def show_config(plan: Plan) -> str:
    """``--show-config``: every setting the chosen studies read, ``key=value`` as ``--set`` takes it,
    with its type and doc."""
    sections = set(TOP_LEVEL)
    for name in plan.studies:
        sections.update(studies.get(name).sections)
    rows = settings.describe(plan.cfg, tuple(sections))
    width = max(len(r[0]) for r in rows)
    head = f"# preset {plan.cfg.preset}, studies {', '.join(plan.studies)}; change any with --set key=value"
    return "\n".join([head] + [f"{k:<{width}}  # {t}. {d}".rstrip(". ").rstrip() for k, t, d in rows])


def log_dir(cfg: ExperimentConfig, sweep_name: str) -> Path:
    """This machine's folder for the sweep's log files: under the storage when it is local, else
    under the node's cache (the sweep run in MLflow gets a copy either way)."""
    root = storage.root(cfg.storage)
    base = Path(root) if not storage.is_uri(root) else storage.cache_dir()
    return base / "logs" / sweep_name


def local_cpus(plan: Plan) -> int:
    return plan.args.num_cpus or os.cpu_count() or 1


def fail(message: str) -> int:
    print(f"full_sweep.py: error: {message}", file=sys.stderr)
    return 2
