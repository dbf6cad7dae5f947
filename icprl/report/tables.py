"""The results as tables: the long format (``results.csv`` / ``results.md``, one
:class:`~icprl.report.records.ResultRow` a line) and the paper's shape (methods x context quality)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import astuple, fields
from pathlib import Path
from typing import Any

from icprl.config import QUALITIES
from icprl.report.records import RESULT_FIELDS, ResultRow

REGRET_AT = (10, 50, 100)
"""Horizons (besides the last) at which the bandit study's weak regret is tabled (the paper's Figure 7)."""


def fig(x: float, digits: int = 3) -> str:
    """``x`` to ``digits`` significant digits, whole numbers from ``10**digits`` up (a return of 1054
    prints 1054, not 1.05e+03)."""
    return f"{x:.0f}" if math.isfinite(x) and abs(x) >= 10**digits else f"{x:.{digits}g}"


def cell(r: ResultRow, digits: int = 3) -> str:
    """A figure as every table prints it: mean [95% stratified-bootstrap CI], IQM (:mod:`~icprl.report.stats`);
    a single score (n = 1) has no interval and no IQM apart from itself, so it prints alone."""
    if r.n < 2:
        return fig(r.mean, digits)
    return f"{fig(r.mean, digits)} [{fig(r.ci_low, digits)}, {fig(r.ci_high, digits)}] iqm {fig(r.iqm, digits)}"


def format_markdown(rows: Sequence[ResultRow]) -> str:
    lines = [
        "| study | variant | env | setting | algo | quality | metric | mean [95% CI] | IQM | n | behavior | optimum |",
        "|" + "---|" * 12,
    ]
    for r in rows:
        lines.append(
            f"| {r.study} | {r.variant} | {r.env} | {r.setting} | {r.algo} | {r.quality} | {r.metric} "
            f"| {r.mean:.4g} [{r.ci_low:.4g}, {r.ci_high:.4g}] | {r.iqm:.4g} | {r.n} | {r.behavior:.4g} "
            f"| {r.optimum:.4g} |"
        )
    return "\n".join(lines)


def paper_tables(
    rows: Sequence[ResultRow], titles: Mapping[str, str], run_ids: Mapping[tuple[str, str], str] | None = None
) -> str:
    """Each study run's results in the paper's shape: methods x context quality (mean [95% CI], IQM),
    with the behavior and the optimum beside them; bandits: weak regret at each h; T-PRL: the reward
    estimator's figures. ``run_ids`` names each (study, variant)'s MLflow run in its title. The long
    format is ``results.csv``."""
    blocks = []
    for (study, variant), rs in _groups(rows):
        title = f"{titles.get(study, study)} ({study}" + (f", {variant}" if variant != "default" else "")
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
        online = [r for r in rs if r.metric.startswith("return@ep")]
        if online:
            eps = list(dict.fromkeys(r.metric.removeprefix("return@") for r in online))
            lines += _pivot("return", online, eps, lambda r: f"{r.algo} | {r.quality}",
                            lambda r: r.metric.removeprefix("return@"), first="method | kind")  # fmt: skip
        others: dict[tuple[str, str], list[ResultRow]] = {}  # SAC from scratch; the reward estimator's figures
        for r in rs:
            if r.quality not in QUALITIES and not r.metric.startswith(("weak_regret@h", "return@ep")):
                others.setdefault((r.algo, r.quality), []).append(r)
        for (algo, quality), group in others.items():
            figures = ", ".join(f"{r.metric} {cell(r, 4)}" for r in group)
            lines.append(f"{algo} ({'no context' if quality == '-' else quality}): {figures} (n = {group[0].n})")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _groups(rows: Sequence[ResultRow]) -> list[tuple[tuple[str, str], list[ResultRow]]]:
    out: dict[tuple[str, str], list[ResultRow]] = {}
    for r in rows:
        out.setdefault((r.study, r.variant), []).append(r)
    return list(out.items())


def _pivot(metric: str, rows: Sequence[ResultRow], cols: Sequence[str], row_of: Any, col_of: Any,
           first: str = "method") -> list[str]:  # fmt: skip
    """A markdown table: a line per ``row_of(r)``, a column per ``cols``; then the behavior's line
    (bandits: its own lines per context) and the optimum's, where they are numbers."""
    cells = {(row_of(r), col_of(r)): cell(r) for r in rows}
    n = max(r.n for r in rows)
    width = len(cols) + first.count("|") + 1
    lines = [f"| {first} | " + " | ".join(cols) + f" |  ({metric}, n = {n})", "|---" * width + "|"]
    for name in dict.fromkeys(row_of(r) for r in rows):
        lines.append(f"| {name} | " + " | ".join(cells.get((name, c), "-") for c in cols) + " |")
    behavior: dict[str, dict[str, float]] = {}
    for r in rows:  # studies that measure the behavior as a method (Meta-World) have its line already
        if not math.isnan(r.behavior) and r.algo != "behavior" and all(x.algo != "behavior" for x in rows):
            behavior.setdefault(r.quality if first != "method" else "", {})[col_of(r)] = r.behavior
    for context, vals in behavior.items():
        name = f"behavior | {context}" if context else "behavior"
        lines.append(f"| {name} | " + " | ".join(fig(vals[c]) if c in vals else "-" for c in cols) + " |")
    optimum = rows[0].optimum
    if first == "method" and not math.isnan(optimum) and metric != "success":  # a success rate's is 1
        label = "expert" if rows[0].env == "metaworld_reach" and metric == "return" else "optimum"
        lines.append(f"| {label} | " + " | ".join(fig(optimum) for _ in cols) + " |")
    return lines


def write_tables(rows: Sequence[ResultRow], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path = out / "results.md", out / "results.csv"
    md.write_text(format_markdown(rows) + "\n")
    csv_path.write_text(csv_text(rows))
    return [md, csv_path]


def csv_text(rows: Sequence[ResultRow]) -> str:
    """``results.csv``: a header of the :class:`ResultRow` fields, then a line per row."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(RESULT_FIELDS)
    w.writerows(astuple(r) for r in rows)
    return buf.getvalue()


def read_csv(path: Path) -> list[ResultRow]:
    """The table back from ``results.csv`` (numbers typed as in :class:`ResultRow`)."""
    types = {f.name: f.type for f in fields(ResultRow)}
    conv = {"float": float, "int": int, "str": str}
    with open(path, newline="") as f:
        return [ResultRow(**{k: conv[str(types[k])](v) for k, v in rec.items()}) for rec in csv.DictReader(f)]
