"""Figures in the manner of the paper's (Figure 2: return by context quality per method)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from icprl.stats import Summary  # noqa: E402

LABELS = {"dpt": "DPT (reward oracle)", "dp2t": "DP²T", "icpo": "ICPO"}


def returns_by_quality(
    path: Path,
    title: str,
    qualities: Sequence[str],
    algos: Sequence[str],
    results: dict[tuple[str, str], Summary],
    behavior: dict[str, float],
    optimum: float,
) -> Path:
    """One panel per quality: a bar per method with its 95% CI, behavior and optimum as lines."""
    fig, axes = plt.subplots(1, len(qualities), figsize=(4 * len(qualities), 3.6), sharey=True)
    axes = list(axes) if len(qualities) > 1 else [axes]
    for ax, q in zip(axes, qualities, strict=True):
        xs = range(len(algos))
        means = [results[(a, q)].mean for a in algos]
        cis = [results[(a, q)].ci95 for a in algos]
        ax.bar(xs, means, yerr=cis, capsize=4, color=["#4c72b0", "#dd8452", "#55a868", "#c44e52"][: len(algos)])
        ax.axhline(behavior[q], color="k", ls="--", lw=1.2, label="behavior")
        ax.axhline(optimum, color="gray", ls=":", lw=1.2, label="optimum")
        ax.set_xticks(list(xs), [LABELS.get(a, a) for a in algos], rotation=15)
        ax.set_title(f"{q} quality context")
    axes[0].set_ylabel("return (mean, 95% CI)")
    axes[-1].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
