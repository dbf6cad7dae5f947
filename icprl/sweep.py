"""The sweep level: one MLflow parent run per invocation of ``jobs/full_sweep.py``.

Every study (and every variant of a search-space grid) logs its own run nested under the sweep run,
with its train / eval / summary runs nested under that, so the MLflow UI shows sweep -> studies ->
trials. When the sweep ends, its run gets the combined results table (``results.csv`` and
``results.md``: mean and 95% CI per study, variant, env, setting, algorithm and quality, beside the
behavior and the optimum) and the paper-style figures (Figures 2, 3, 7 and 9 equivalents).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from typing import Any

from icprl import plots, studies
from icprl.config import QUALITIES, TrackingConfig
from icprl.stats import Summary
from icprl.tracking import Tracker

IPRL_STUDIES = tuple(n for n, s in studies.REGISTRY.items() if s.setting == "iprl" and s.env != "dueling_bandit")
TPRL_STUDIES = tuple(n for n, s in studies.REGISTRY.items() if s.setting == "tprl")
TITLES = {n: s.title for n, s in studies.REGISTRY.items()}


@dataclass(frozen=True)
class SweepRow:
    """One line of the sweep's table. ``quality`` is the context kind for bandits; ``metric`` is
    ``return``, ``success`` or ``weak_regret@h<H>``; ``optimum`` is the expert's return on Meta-World."""

    study: str
    variant: str
    env: str
    setting: str
    algo: str
    quality: str
    metric: str
    mean: float
    ci95: float
    n: int
    behavior: float
    optimum: float


FIELDS = tuple(f.name for f in fields(SweepRow))
REGRET_AT = (10, 50, 100)
"""Horizons (besides the last) at which the bandit study's weak regret is tabled (the paper's Figure 7)."""


def rows_of(study: str, variant: str, result: Any) -> list[SweepRow]:
    """The table lines of one study's result (the object its ``run`` returns)."""
    info = studies.get(study)
    env, setting = info.env, info.setting
    out: list[SweepRow] = []
    if env == "darkroom":
        out = [
            SweepRow(
                study,
                variant,
                r.env,
                r.setting,
                r.algo,
                r.quality,
                "return",
                r.return_mean,
                r.return_ci95,
                r.n,
                r.behavior_return_mean,
                r.optimal_return_mean,
            )  # fmt: skip
            for r in result.rows
        ]
    elif env == "metaworld":
        for r in result.rows:
            for metric, s, beh, opt in (
                ("return", r.return_, r.behavior_return, r.expert_return),
                ("success", r.success, r.behavior_success, 1.0),
            ):
                out.append(SweepRow(study, variant, env, setting, r.algo, r.quality, metric, *s, beh, opt))
    elif env == "dueling_bandit":
        # Figure 7's horizons: the regret at h = 10, 50, 100 and at the last step
        behavior = {c.kind: c.mean for c in result.curves if c.algo == "behavior"}
        for c in result.curves:
            if c.algo == "behavior":
                continue
            for h in sorted({h for h in REGRET_AT if h < len(c.mean)} | {len(c.mean)}):
                beh = behavior.get(c.kind)
                out.append(
                    SweepRow(
                        study, variant, env, setting, c.algo, c.kind, f"weak_regret@h{h}", float(c.mean[h - 1]),
                        float(c.ci95[h - 1]), c.n, float(beh[h - 1]) if beh is not None else math.nan, 0.0,
                    )
                )  # fmt: skip
    # T-PRL: the reward estimator's figures on held-out pairs (over seeds), quality "all"
    for metric, s in getattr(result, "reward_metrics", {}).items():
        out.append(SweepRow(study, variant, env, setting, "icrg", "all", metric, *s, math.nan, 1.0))
    return out


def format_markdown(rows: Sequence[SweepRow]) -> str:
    lines = [
        "| study | variant | env | setting | algo | quality | metric | mean ± 95% CI | n | behavior | optimum |",
        "|" + "---|" * 11,
    ]
    for r in rows:
        lines.append(
            f"| {r.study} | {r.variant} | {r.env} | {r.setting} | {r.algo} | {r.quality} | {r.metric} "
            f"| {r.mean:.4g} ± {r.ci95:.3g} | {r.n} | {r.behavior:.4g} | {r.optimum:.4g} |"
        )
    return "\n".join(lines)


def paper_tables(rows: Sequence[SweepRow], run_ids: Mapping[tuple[str, str], str] | None = None) -> str:
    """Each study run's results in the paper's shape: methods x context quality (mean ± 95% CI),
    with the behavior and the optimum beside them; bandits: weak regret at each h; T-PRL: the reward
    estimator's figures. ``run_ids`` names each (study, variant)'s MLflow run in its title. The long
    format is ``results.csv``."""
    blocks = []
    for (study, variant), rs in _groups(rows):
        title = f"{TITLES.get(study, study)} ({study}" + (f", {variant}" if variant != "default" else "")
        run = (run_ids or {}).get((study, variant))
        title += f"; MLflow run {run})" if run else ")"
        lines = [title]
        for metric in dict.fromkeys(r.metric for r in rs if r.quality in QUALITIES):
            sel = [r for r in rs if r.metric == metric and r.quality in QUALITIES]
            lines += _pivot(metric, sel, QUALITIES, lambda r: r.algo, lambda r: r.quality)
        regret = [r for r in rs if r.metric.startswith("weak_regret@h")]
        if regret:
            hs = list(dict.fromkeys(r.metric.removeprefix("weak_regret@") for r in regret))
            lines += _pivot("weak regret", regret, hs, lambda r: f"{r.algo} | {r.quality}",
                            lambda r: r.metric.removeprefix("weak_regret@"), first="method | context")  # fmt: skip
        others: dict[tuple[str, str], list[SweepRow]] = {}  # SAC from scratch; the reward estimator's figures
        for r in rs:
            if r.quality not in QUALITIES and not r.metric.startswith("weak_regret@h"):
                others.setdefault((r.algo, r.quality), []).append(r)
        for (algo, quality), group in others.items():
            figures = ", ".join(f"{r.metric} {r.mean:.4g} ± {r.ci95:.3g}" for r in group)
            lines.append(f"{algo} ({'no context' if quality == '-' else quality}): {figures} (n = {group[0].n})")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _groups(rows: Sequence[SweepRow]) -> list[tuple[tuple[str, str], list[SweepRow]]]:
    out: dict[tuple[str, str], list[SweepRow]] = {}
    for r in rows:
        out.setdefault((r.study, r.variant), []).append(r)
    return list(out.items())


def _pivot(metric: str, rows: Sequence[SweepRow], cols: Sequence[str], row_of: Any, col_of: Any,
           first: str = "method") -> list[str]:  # fmt: skip
    """A markdown table: a line per ``row_of(r)``, a column per ``cols``; then the behavior's line
    (bandits: its own lines per context) and the optimum's, where they are numbers."""
    cell = {(row_of(r), col_of(r)): f"{r.mean:.3g} ± {r.ci95:.2g}" for r in rows}
    n = max(r.n for r in rows)
    width = len(cols) + first.count("|") + 1
    lines = [f"| {first} | " + " | ".join(cols) + f" |  ({metric}, n = {n})", "|---" * width + "|"]
    for name in dict.fromkeys(row_of(r) for r in rows):
        lines.append(f"| {name} | " + " | ".join(cell.get((name, c), "-") for c in cols) + " |")
    behavior: dict[str, dict[str, float]] = {}
    for r in rows:  # studies that measure the behavior as a method (Meta-World) have its line already
        if not math.isnan(r.behavior) and r.algo != "behavior" and all(x.algo != "behavior" for x in rows):
            behavior.setdefault(r.quality if first != "method" else "", {})[col_of(r)] = r.behavior
    for context, vals in behavior.items():
        name = f"behavior | {context}" if context else "behavior"
        lines.append(f"| {name} | " + " | ".join(f"{vals[c]:.3g}" if c in vals else "-" for c in cols) + " |")
    optimum = rows[0].optimum
    if first == "method" and not math.isnan(optimum) and metric != "success":  # a success rate's is 1
        label = "expert" if rows[0].env == "metaworld" and metric == "return" else "optimum"
        lines.append(f"| {label} | " + " | ".join(f"{optimum:.3g}" for _ in cols) + " |")
    return lines


def write_tables(rows: Sequence[SweepRow], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path = out / "results.md", out / "results.csv"
    md.write_text(format_markdown(rows) + "\n")
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIELDS)
        w.writerows(astuple(r) for r in rows)
    return [md, csv_path]


def read_csv(path: Path) -> list[SweepRow]:
    """The table back from ``results.csv`` (numbers typed as in :class:`SweepRow`)."""
    types = {f.name: f.type for f in fields(SweepRow)}
    conv = {"float": float, "int": int, "str": str}
    with open(path, newline="") as f:
        return [SweepRow(**{k: conv[str(types[k])](v) for k, v in rec.items()}) for rec in csv.DictReader(f)]


def _panel(rows: Sequence[SweepRow], title: str, label_of: Any) -> plots.Panel:
    # bars for the methods measured at every quality; the behavior is drawn as a line, and rows like
    # Meta-World's SAC-from-scratch (quality "-") stay in the table only
    results = {(label_of(r), r.quality): Summary(r.mean, r.ci95, r.n) for r in rows}
    bars = tuple(
        b
        for b in dict.fromkeys(label_of(r) for r in rows)
        if b != "behavior" and all((b, q) in results for q in QUALITIES)
    )
    rows = [r for r in rows if r.quality in QUALITIES]
    behavior = {r.quality: r.behavior for r in rows}
    optimum_label = "expert" if rows[0].env == "metaworld" else "optimum"
    return plots.Panel(title, bars, results, behavior, rows[0].optimum, optimum_label)


def figures(rows: Sequence[SweepRow], bandit_curves: Mapping[str, Any], out: Path, preset: str) -> list[Path]:
    """Figure 2 (I-PRL returns by quality, a row per environment), Figure 3 (T-PRL), Figure 7 (bandit
    regret) and Figure 9 (a row per study whose grid has several variants: ICPO by variant); each
    only where the sweep ran what it needs. Panels show a study's first variant."""
    out.mkdir(parents=True, exist_ok=True)
    made = []
    returns = [r for r in rows if r.metric == "return"]
    by_study: dict[str, list[SweepRow]] = {}
    for r in returns:
        by_study.setdefault(r.study, []).append(r)
    first = {s: rs[0].variant for s, rs in by_study.items()}
    for name, names, title in (
        ("fig2_iprl.png", IPRL_STUDIES, "I-PRL: return by context quality"),
        ("fig3_tprl.png", TPRL_STUDIES, "T-PRL: return by context quality"),
    ):
        panels = [
            _panel([r for r in by_study[s] if r.variant == first[s]], TITLES[s], lambda r: r.algo)
            for s in names
            if s in by_study
        ]
        if panels:
            made.append(plots.quality_grid(out / name, f"{title} ({preset})", QUALITIES, panels))
    if bandit_curves:
        curves = next(iter(bandit_curves.values()))
        made.append(
            plots.regret_curves(
                out / "fig7_bandits.png",
                f"Dueling bandits: weak regret ({preset})",
                tuple(dict.fromkeys(c.kind for c in curves)),
                {(c.algo, c.kind): (c.mean, c.ci95) for c in curves},
            )
        )
    ablation = []
    for s, rs in by_study.items():
        variants = tuple(dict.fromkeys(r.variant for r in rs))
        if len(variants) < 2:
            continue
        algo = "icpo" if any(r.algo == "icpo" for r in rs) else rs[0].algo
        chosen = [r for r in rs if r.algo == algo]
        ablation.append(_panel(chosen, f"{TITLES[s]}: {algo}", lambda r: r.variant))
    if ablation:
        made.append(plots.quality_grid(out / "fig9_ablation.png", f"Ablations ({preset})", QUALITIES, ablation))
    return made


def sweep_key(spec: Mapping[str, Any]) -> str:
    """Identifies "the same sweep" for ``--resume``: a hash of what the command asked for."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def open_sweep(cfg: TrackingConfig, experiment: str, name: str, key: str, tags: Mapping[str, str], resume: bool) -> str:
    """Start the sweep's parent run. On ``--resume`` an earlier unfinished run of the same sweep (a
    killed driver leaves it RUNNING) is marked KILLED and tagged with the run that takes over."""
    tr = Tracker(cfg, experiment)
    run_id = tr.start(name, {**tags, "kind": "sweep", "sweep_key": key})
    if resume:
        old = tr.client.search_runs(
            [tr.experiment_id], f"tags.kind = 'sweep' AND tags.sweep_key = '{key}' AND attributes.status != 'FINISHED'"
        )
        for r in old:
            if r.info.run_id != run_id:
                tr.tags(r.info.run_id, {"resumed_by": run_id})
                if r.info.status == "RUNNING":
                    tr.finish(r.info.run_id, "KILLED")
                tr.tags(run_id, {"resumes": r.info.run_id})
    return run_id


def close_sweep(
    cfg: TrackingConfig,
    experiment: str,
    run_id: str,
    rows: Sequence[SweepRow],
    bandit_curves: Mapping[str, Any],
    out: Path,
    preset: str,
    metrics: Mapping[str, float],
    status: str = "FINISHED",
    log_file: Path | None = None,
) -> list[Path]:
    """Log the combined table and the figures (written under ``out``) and the sweep's log file to the
    sweep run, and end it with ``status``."""
    tr = Tracker(cfg, experiment)
    files: list[Path] = []
    try:
        if rows:
            files = write_tables(rows, out) + figures(rows, bandit_curves, out / "figures", preset)
            for f in files:
                tr.artifact(run_id, f, "figures" if f.parent.name == "figures" else None)
        tr.metrics(run_id, metrics)
        if log_file is not None and log_file.is_file():
            tr.artifact(run_id, log_file, "logs")
    finally:
        tr.finish(run_id, status)
    return files
