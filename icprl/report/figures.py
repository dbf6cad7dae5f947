"""The sweep's paper-style figures from its long-format rows: Figure 2 (I-PRL returns by quality),
Figure 3 (T-PRL), Figure 7 (bandit regret), Figure 9 (a study's grid variants), the teacher-noise
figures and the online return-against-queries figure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from icprl.config import QUALITIES
from icprl.report import plots
from icprl.report.records import ResultRow
from icprl.report.stats import Summary


def _panel(rows: Sequence[ResultRow], title: str, label_of: Any) -> plots.Panel:
    # bars for the methods measured at every quality; the behavior is drawn as a line, and rows like
    # Meta-World's SAC-from-scratch (quality "-") stay in the table only
    results = {(label_of(r), r.quality): Summary(r.mean, r.ci_low, r.ci_high, r.iqm, r.n) for r in rows}
    bars = tuple(
        b
        for b in dict.fromkeys(label_of(r) for r in rows)
        if b != "behavior" and all((b, q) in results for q in QUALITIES)
    )
    rows = [r for r in rows if r.quality in QUALITIES]
    behavior = {r.quality: r.behavior for r in rows}
    optimum_label = "expert" if rows[0].env == "metaworld_reach" else "optimum"
    return plots.Panel(title, bars, results, behavior, rows[0].optimum, optimum_label)


def figures(
    rows: Sequence[ResultRow],
    titles: Mapping[str, str],
    curves: Sequence[Mapping[tuple[str, str], tuple[Any, Any, Any]]],
    out: Path,
    preset: str,
    query_curves: Sequence[tuple[str, Mapping[tuple[str, str], Any]]] = (),
) -> list[Path]:
    """Figure 2 (I-PRL returns by quality, a row per environment), Figure 3 (T-PRL), Figure 7 (bandit
    regret) and Figure 9 (a row per study whose grid has several variants: ICPO by variant); each
    only where the sweep ran what it needs. Panels show a study's first variant."""
    out.mkdir(parents=True, exist_ok=True)
    made = []
    returns = [r for r in rows if r.metric == "return"]
    by_study: dict[str, list[ResultRow]] = {}
    for r in returns:
        by_study.setdefault(r.study, []).append(r)
    first = {s: rs[0].variant for s, rs in by_study.items()}
    for name, setting, title in (
        ("fig2_iprl.png", "iprl", "I-PRL: return by context quality"),
        ("fig3_tprl.png", "tprl", "T-PRL: return by context quality"),
    ):
        panels = [
            _panel([r for r in by_study[s] if r.variant == first[s]], titles.get(s, s), lambda r: r.algo)
            for s in by_study
            if by_study[s][0].setting == setting
        ]
        if panels:
            made.append(plots.quality_grid(out / name, f"{title} ({preset})", QUALITIES, panels))
    if curves:  # a panel per context kind of every bandit study (offline kinds, online), its first variant's
        merged: dict[tuple[str, str], Any] = {}
        for c in curves:
            for key, curve in c.items():
                merged.setdefault(key, curve)
        made.append(
            plots.regret_curves(
                out / "fig7_bandits.png",
                f"Dueling bandits: weak regret ({preset})",
                tuple(dict.fromkeys(kind for _, kind in merged)),
                merged,
            )
        )
    ablation = []
    for s, rs in by_study.items():
        variants = tuple(dict.fromkeys(r.variant for r in rs))
        if len(variants) < 2:
            continue
        algo = "icpo" if any(r.algo == "icpo" for r in rs) else rs[0].algo
        chosen = [r for r in rs if r.algo == algo]
        ablation.append(_panel(chosen, f"{titles.get(s, s)}: {algo}", lambda r: r.variant))
    if ablation:
        made.append(plots.quality_grid(out / "fig9_ablation.png", f"Ablations ({preset})", QUALITIES, ablation))
    made += noise_figures(rows, titles, out, preset)
    if query_curves:  # online studies: every variant's (strategy, budget) return against its queries
        panels: dict[str, dict[tuple[str, str], Any]] = {}
        for study, lines in query_curves:
            panels.setdefault(titles.get(study, study), {}).update(lines)
        title = f"Online: return against queries ({preset})"
        made.append(plots.query_curves(out / "fig_online_queries.png", title, panels))
    return made


TEACHER_KEYS = ("data.teacher=", "eval.teacher=")


def noise_figures(rows: Sequence[ResultRow], titles: Mapping[str, str], out: Path, preset: str) -> list[Path]:
    """Per study whose variants are teachers (a ``teacher_*`` grid): its metric (return; bandits: weak
    regret at the last reported step) against the teacher, a line per method, a panel per quality."""
    made = []
    for study in dict.fromkeys(r.study for r in rows):
        mine = [r for r in rows if r.study == study and r.variant.startswith(TEACHER_KEYS)]
        variants = tuple(dict.fromkeys(r.variant for r in mine))
        if len(variants) < 2:
            continue
        metrics = [m for m in dict.fromkeys(r.metric for r in mine) if m == "return" or m.startswith("weak_regret@h")]
        if not metrics:
            continue
        metric = "return" if "return" in metrics else max(metrics, key=lambda m: int(m.split("@h")[1]))
        chosen = [r for r in mine if r.metric == metric]
        cell = {(r.variant, r.algo, r.quality): r for r in chosen}
        panels = []
        for q in dict.fromkeys(r.quality for r in chosen if r.quality != "-"):
            algos = [a for a in dict.fromkeys(r.algo for r in chosen) if a != "behavior"]
            series = {
                a: tuple([getattr(cell[(v, a, q)], f) for v in variants] for f in ("mean", "ci_low", "ci_high"))
                for a in algos
                if all((v, a, q) in cell for v in variants)
            }
            behavior = [next((r.behavior for r in chosen if r.variant == v and r.quality == q), float("nan"))
                        for v in variants]  # fmt: skip
            labels = tuple(v.split("=", 1)[1] for v in variants)
            panels.append(plots.NoisePanel(str(q), labels, series, behavior, f"{metric} (mean, 95% bootstrap CI)"))
        if panels:
            side = "deployment contexts" if variants[0].startswith("eval.") else "pretraining and deployment"
            title = f"{titles.get(study, study)}: teacher noise at {side} ({preset})"
            made.append(plots.noise_curves(out / f"fig_teachers_{study}.png", title, panels))
    return made
