"""Figures in the manner of the paper's (Figure 2: return by context quality per method)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from icprl.report.stats import Summary


def _subplots(*grid: int, figsize: tuple[float, float], **kw: Any) -> tuple[Any, Any]:
    """A figure and its axes without pyplot (no global backend: the Agg canvas draws it)."""
    from matplotlib.figure import Figure  # here: every Train worker imports this module, none draws

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **kw)


LABELS = {
    "dpt": "DPT (reward oracle)",
    "dp2t": "DP²T",
    "icpo": "ICPO",
    "icrg": "ICRG",
    "dts": "DTS",
    "behavior": "behavior",
}


def _save(fig: Any, title: str, path: Path) -> Path:
    """Title, lay out, write and close a figure (every figure here ends this way)."""
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def returns_by_quality(
    path: Path,
    title: str,
    qualities: Sequence[str],
    algos: Sequence[str],
    results: dict[tuple[str, str], Summary],
    behavior: dict[str, float],
    optimum: float,
    lines: dict[str, float] | None = None,
    optimum_label: str = "optimum",
) -> Path:
    """One panel per quality: a bar per method with its 95% bootstrap CI, behavior and optimum (and any other
    reference in ``lines``, label -> value) as horizontal lines."""
    fig, axes = _subplots(1, len(qualities), figsize=(4 * len(qualities), 3.6), sharey=True)
    axes = list(axes) if len(qualities) > 1 else [axes]
    for ax, q in zip(axes, qualities, strict=True):
        _bars(ax, q, algos, results, behavior[q], optimum, lines, optimum_label)
    axes[0].set_ylabel("return (mean, 95% bootstrap CI)")
    axes[-1].legend(loc="lower right", fontsize=8)
    return _save(fig, title, path)


def _yerr(mean: Sequence[float], low: Sequence[float], high: Sequence[float]) -> np.ndarray:
    """matplotlib's asymmetric error bars ``(2, n)`` from a bootstrap interval."""
    m = np.asarray(mean, dtype=float)
    return np.stack([m - np.asarray(low, dtype=float), np.asarray(high, dtype=float) - m])


def _bars(
    ax: Any,
    q: str,
    algos: Sequence[str],
    results: dict[tuple[str, str], Summary],
    behavior: float,
    optimum: float,
    lines: dict[str, float] | None = None,
    optimum_label: str = "optimum",
) -> None:
    """One quality's panel: a bar per method with its 95% bootstrap CI, behavior and optimum as lines."""
    xs = range(len(algos))
    means = [results[(a, q)].mean for a in algos]
    err = _yerr(means, [results[(a, q)].ci_low for a in algos], [results[(a, q)].ci_high for a in algos])
    palette = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b2", "#937860"]
    ax.bar(xs, means, yerr=err, capsize=4, color=[palette[i % len(palette)] for i in xs])
    ax.axhline(behavior, color="k", ls="--", lw=1.2, label="behavior")
    ax.axhline(optimum, color="gray", ls=":", lw=1.2, label=optimum_label)
    for (label, value), color in zip((lines or {}).items(), ("#8172b2", "#937860", "#da8bc3"), strict=False):
        ax.axhline(value, color=color, ls="-.", lw=1.2, label=label)
    ax.set_xticks(list(xs), [LABELS.get(a, a) for a in algos], rotation=15)
    ax.set_title(f"{q} quality context")


class Panel(NamedTuple):
    """One row of :func:`quality_grid`: an environment (or ablation) across context qualities."""

    title: str
    algos: tuple[str, ...]
    results: dict[tuple[str, str], Summary]
    behavior: dict[str, float]
    optimum: float
    optimum_label: str = "optimum"


def quality_grid(path: Path, title: str, qualities: Sequence[str], panels: Sequence[Panel]) -> Path:
    """The paper's multi-row figures (Figures 2, 3 and 9): a row per panel, a column per quality."""
    fig, axes = _subplots(len(panels), len(qualities), figsize=(4 * len(qualities), 3.4 * len(panels)), squeeze=False)
    for row, panel in zip(axes, panels, strict=True):
        for ax, q in zip(row, qualities, strict=True):
            _bars(ax, q, panel.algos, panel.results, panel.behavior[q], panel.optimum, None, panel.optimum_label)
        row[0].set_ylabel(f"{panel.title}\nreturn (mean, 95% bootstrap CI)")
        row[-1].legend(loc="lower right", fontsize=8)
    return _save(fig, title, path)


def regret_curves(
    path: Path,
    title: str,
    kinds: Sequence[str],
    curves: dict[tuple[str, str], tuple[Any, Any, Any]],
) -> Path:
    """Figure 7 style: one panel per context kind, weak regret by h per method (``curves``: mean,
    CI low, CI high per h) with its 95% bootstrap band where the interval was computed."""

    fig, axes = _subplots(1, len(kinds), figsize=(4.5 * len(kinds), 3.6), sharey=True)
    axes = list(axes) if len(kinds) > 1 else [axes]
    styles = {"icpo": "#55a868", "dpt": "#4c72b0", "dts": "#c44e52", "behavior": "k"}
    for ax, kind in zip(axes, kinds, strict=True):
        for (algo, k), (mean, low, high) in sorted(curves.items()):
            if k != kind:
                continue
            m, lo, hi = np.asarray(mean), np.asarray(low), np.asarray(high)
            h = np.arange(1, len(m) + 1)
            ls = "--" if algo == "behavior" else "-"
            ax.plot(h, m, ls, color=styles.get(algo), label=LABELS.get(algo, algo.upper()), lw=1.4)
            at = np.isfinite(lo) & np.isfinite(hi)
            ax.fill_between(h[at], lo[at], hi[at], color=styles.get(algo), alpha=0.15)
        ax.set_title(f"{kind} context")
        ax.set_xlabel("h (comparisons in context)")
    axes[0].set_ylabel("weak regret (mean, 95% bootstrap CI)")
    axes[-1].legend(fontsize=8)
    return _save(fig, title, path)


def online_curves(path: Path, title: str, curves: dict[tuple[str, str], tuple[Any, Any, Any]], optimum: float) -> Path:
    """Online deployment: return per episode per method (``curves[(algo, "eval" | "steered")]``: mean,
    CI low, CI high per episode) with its 95% bootstrap band; the evaluation episodes (greedy, no query)
    left, the steered ones right, the optimum dashed."""
    kinds = ("eval", "steered")
    fig, axes = _subplots(1, 2, figsize=(9.0, 3.6), sharey=True)
    styles = {"icpo": "#55a868", "dpt": "#4c72b0", "dp2t": "#dd8452"}
    for ax, kind in zip(axes, kinds, strict=True):
        for (algo, k), (mean, low, high) in sorted(curves.items()):
            if k != kind:
                continue
            m = np.asarray(mean)
            ep = np.arange(1, len(m) + 1)
            ax.plot(ep, m, "-o", ms=3, color=styles.get(algo), label=LABELS.get(algo, algo.upper()), lw=1.4)
            ax.fill_between(ep, np.asarray(low), np.asarray(high), color=styles.get(algo), alpha=0.15)
        ax.axhline(optimum, ls="--", color="k", lw=1, label="optimum")
        ax.set_title("evaluation episodes (greedy, no query)" if kind == "eval" else "steered episodes")
        ax.set_xlabel("episode")
    axes[0].set_ylabel("return (mean, 95% bootstrap CI)")
    axes[-1].legend(fontsize=8)
    return _save(fig, title, path)


def reward_estimates(path: Path, title: str, per_seed: dict[int, dict[str, float]]) -> Path:
    """Figure 8 style: the reward estimator's mean output on goal steps vs other steps of held-out
    behavior trajectories, and its preference accuracy and reward correlation, per seed."""

    seeds = sorted(per_seed)
    fig, (ax1, ax2) = _subplots(1, 2, figsize=(9, 3.6))
    x = np.arange(len(seeds))
    ax1.bar(x - 0.2, [per_seed[s]["reward_hat_goal"] for s in seeds], 0.4, label="steps on the goal (r = 1)")
    ax1.bar(x + 0.2, [per_seed[s]["reward_hat_other"] for s in seeds], 0.4, label="other steps (r = 0)")
    ax1.set_xticks(list(x), [f"seed {s}" for s in seeds])
    ax1.set_ylabel("mean estimated reward")
    ax1.legend(fontsize=8)
    ax2.bar(x - 0.2, [per_seed[s]["pref_accuracy"] for s in seeds], 0.4, label="preference accuracy")
    ax2.bar(x + 0.2, [per_seed[s]["reward_pearson"] for s in seeds], 0.4, label="reward Pearson r")
    ax2.set_xticks(list(x), [f"seed {s}" for s in seeds])
    ax2.set_ylim(0, 1)
    ax2.legend(fontsize=8)
    return _save(fig, title, path)


def reward_scatter(
    path: Path, title: str, points: dict[int, dict[str, Any]], per_seed: dict[int, dict[str, float]]
) -> Path:
    """Dense rewards (Meta-World): the reward estimator's output (centred per trajectory: eq. 10 fixes
    rewards up to a constant) against the true reward on held-out behavior trajectories, per seed,
    beside its preference accuracy and reward correlation."""

    seeds = sorted(per_seed)
    fig, (ax1, ax2) = _subplots(1, 2, figsize=(9, 3.6))
    for s in seeds:
        ax1.scatter(points[s]["true"], points[s]["estimated"], s=3, alpha=0.4, label=f"seed {s}")
    ax1.set_xlabel("true reward")
    ax1.set_ylabel("estimated reward (centred)")
    ax1.legend(fontsize=8, markerscale=4)
    x = np.arange(len(seeds))
    ax2.bar(x - 0.2, [per_seed[s]["pref_accuracy"] for s in seeds], 0.4, label="preference accuracy")
    ax2.bar(x + 0.2, [per_seed[s]["reward_pearson"] for s in seeds], 0.4, label="reward Pearson r")
    ax2.set_xticks(list(x), [f"seed {s}" for s in seeds])
    ax2.set_ylim(min(0.0, float(np.nanmin([0.0] + [per_seed[s]["reward_pearson"] for s in seeds]))), 1)
    ax2.legend(fontsize=8)
    return _save(fig, title, path)


class NoisePanel(NamedTuple):
    """One panel of :func:`noise_curves`: a metric by teacher (x) per method, at one quality or kind."""

    title: str
    teachers: tuple[str, ...]
    series: dict[str, tuple[list[float], list[float], list[float]]]
    """method -> (means, CI lows, CI highs), one per teacher."""
    behavior: list[float]
    ylabel: str


def noise_curves(path: Path, title: str, panels: Sequence[NoisePanel]) -> Path:
    """Return (or weak regret) against the teacher's noise, a line per method with its 95% bootstrap CI, the
    behavior's figure dashed: one panel per context quality (bandits: context kind)."""
    fig, axes = _subplots(1, len(panels), figsize=(4.4 * len(panels), 3.8), squeeze=False)
    for ax, p in zip(axes[0], panels, strict=True):
        x = np.arange(len(p.teachers))
        for algo, (mean, low, high) in p.series.items():
            ax.errorbar(
                x,
                mean,
                yerr=_yerr(mean, low, high),
                marker="o",
                capsize=3,
                lw=1.4,
                label=LABELS.get(algo, algo.upper()),
            )
        if not np.all(np.isnan(p.behavior)):
            ax.plot(x, p.behavior, "k--", lw=1, label="behavior")
        ax.set_xticks(x, p.teachers, rotation=30, ha="right", fontsize=7)
        ax.set_title(p.title)
        ax.set_ylabel(p.ylabel)
    axes[0][-1].legend(fontsize=7)
    return _save(fig, title, path)


def query_curves(
    path: Path, title: str, panels: Mapping[str, Mapping[tuple[str, str], tuple[Any, Any, Any, Any]]]
) -> Path:
    """Online deployment: the evaluation episodes' return against the queries asked so far, a panel per
    study, a line per (variant, method) with its 95% bootstrap band (``(queries, mean, low, high)``
    per episode)."""
    fig, axes = _subplots(1, len(panels), figsize=(5.0 * len(panels), 3.8), squeeze=False)
    for ax, (name, lines) in zip(axes[0], panels.items(), strict=True):
        for (variant, algo), (asked, mean, low, high) in lines.items():
            x = np.asarray(asked)
            label = f"{LABELS.get(algo, algo.upper())}, {variant}"
            (line,) = ax.plot(x, np.asarray(mean), "-o", ms=3, lw=1.4, label=label)
            ax.fill_between(x, np.asarray(low), np.asarray(high), color=line.get_color(), alpha=0.12)
        ax.set_title(name)
        ax.set_xlabel("queries asked (per run, cumulative)")
        ax.set_ylabel("return of the evaluation episode")
        ax.legend(fontsize=7)
    return _save(fig, title, path)
