"""The paper check's figures (``jobs/full_sweep.py --preset paper --check``): what each study's data,
fits and deployment cost at the check, what it asserts, and the full preset extrapolated from it.

Measured per study: dataset rows (per split) and bytes on disk, data time on this cluster, SAC
expert steps/s, each fit's optimizer-step and validation-pass time at full model size, peak resident
memory of the driver, each Train worker and the evaluation process. Asserted: the rows are the
study's :meth:`~icprl.studies.base.Study.rows` at the check's config, every checkpoint's transformers
have the preset's depth and width, every best validation loss and deployed value is finite.

Extrapolated (to the preset before the cut, upper bounds: every fit to ``max_steps``, every expert to
``sac.max_steps``), with ``r`` = full rows / check rows of the same split:

  data  = generation seconds (the manifest's) x r(all splits) x cluster CPUs / N CPUs
  fit   = stages x max_steps x t_step + stages x (max_steps / eval_every) x t_val x r(val)
          + (fit seconds - steps x t_step - t_val') x r(train)   [opening, labelling]
  study = experts + data + ceil(fits / N) x fit, for N workers of the measured kind (CPU here)

where t_val is a stage's pass over the check's validation split, timed on ``val_rows`` of its rows and
scaled by the split's rows / those, and t_val' what the check's passes (one per stage) took.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as pads

from icprl import estimate, studies
from icprl.app.console import bytes_text
from icprl.config import ExperimentConfig, field_at
from icprl.pretrain import checkpoint
from icprl.store import io, storage

BLOCK = re.compile(r"(?:^|\.)blocks\.(\d+)\.qkv\.weight$")


@dataclass
class FitFigures:
    algo: str
    seed: int
    stages: int
    steps: int
    step_seconds: float
    val_seconds: float
    seconds: float
    peak_rss_mb: float
    best_val_loss: float
    parameters: int
    val_seconds_full: float = float("nan")
    """A validation pass over the whole split: ``val_seconds`` scaled by split rows / rows scored
    (``TrainConfig.val_rows``); ``val_seconds`` where every row was scored."""

    def __post_init__(self) -> None:
        if math.isnan(self.val_seconds_full):
            self.val_seconds_full = self.val_seconds


@dataclass
class StudyFigures:
    study: str
    rows: dict[str, dict[str, int]]
    expected_rows: dict[str, dict[str, int]]
    full_rows: dict[str, dict[str, int]]
    bytes: int
    data_seconds: float
    generation_seconds: float
    expert_step_seconds: float | None
    fits: list[FitFigures]
    eval_seconds: float
    eval_peak_rss_mb: float
    fits_full: int
    max_steps: int
    eval_every: int
    problems: list[str] = field(default_factory=list)
    projection: dict[str, float] = field(default_factory=dict)


def split_counts(dataset: str, table: str) -> dict[str, int]:
    """Rows per split of one table, read from the ``split`` column alone."""
    local = storage.local(dataset, last=io.MANIFEST)
    files = sorted(str(f) for f in (local / table).glob("*.parquet"))
    col = pads.dataset(files, format="parquet").to_table(columns=["split"]).column("split")
    values, counts = np.unique(np.asarray(col.to_numpy(zero_copy_only=False)).astype(str), return_counts=True)
    return {str(v): int(c) for v, c in zip(values, counts, strict=True)}


def _bytes(dataset: str) -> int:
    local = storage.local(dataset, last=io.MANIFEST)
    return sum(f.stat().st_size for f in Path(local).rglob("*") if f.is_file())


def _shapes(state: Mapping[str, Any], prefix: str = "") -> list[tuple[str, int, int]]:
    """``(model, layers, width)`` of every transformer in a (possibly nested) state dict."""
    nested = {k: v for k, v in state.items() if isinstance(v, Mapping)}
    out = [s for k, v in nested.items() for s in _shapes(v, f"{prefix}{k}/")]
    blocks: dict[str, dict[int, int]] = {}
    for k, v in state.items():
        m = BLOCK.search(k) if not isinstance(v, Mapping) else None
        if m:
            owner = k[: m.start()]
            blocks.setdefault(owner, {})[int(m.group(1))] = int(v.shape[1])
    out += [(f"{prefix}{owner or 'model'}", len(b), next(iter(b.values()))) for owner, b in blocks.items()]
    return out


def _count(state: Mapping[str, Any]) -> int:
    return sum(_count(v) if isinstance(v, Mapping) else int(np.prod(v.shape)) for v in state.values())


def measure(name: str, cfg: ExperimentConfig, full: ExperimentConfig, result: Any) -> StudyFigures:
    """One study's figures from its check run (a :class:`~icprl.runtime.driver.StudyResult`)."""
    study = studies.get(name)
    manifest = io.read_manifest(result.dataset)
    expected = {t: dict(v) for t, v in study.rows(cfg).items()}
    rows = {t: split_counts(result.dataset, t) for t in expected}
    problems = []
    for t, want in expected.items():
        if rows[t] != want:
            problems.append(f"{name}: table {t} has rows {rows[t]} per split, expected {want}")
    model = field_at(cfg, study.train_field.rsplit(".", 1)[0] + ".model" if "." in study.train_field else "model")
    fits = []
    for (algo, seed), ck in sorted(result.checkpoints.items()):
        c = checkpoint.read(storage.local(ck))
        state = c["state_dict"]
        for owner, layers, width in _shapes(state):
            if (layers, width) != (model.n_layer, model.n_embd):
                problems.append(
                    f"{name} {algo}: {owner} has {layers} layers x {width}, the preset says "
                    f"{model.n_layer} x {model.n_embd}"
                )
        if not _shapes(state):
            problems.append(f"{name} {algo}: no transformer block found in the checkpoint")
        if not math.isfinite(float(c["best_val_loss"])):
            problems.append(f"{name} {algo}: best validation loss {c['best_val_loss']}")
        stages = len(c.get("stages", {})) or 1
        fits.append(
            FitFigures(
                algo, seed, stages, int(c["steps"]), float(c.get("step_seconds", float("nan"))),
                float(c.get("val_seconds", float("nan"))), float(c["seconds"]),
                float(c.get("peak_rss_mb", float("nan"))), float(c["best_val_loss"]), _count(state),
                float(c.get("val_seconds_full", c.get("val_seconds", float("nan")))),
            )
        )  # fmt: skip
    evals = list(result.evals.values())
    for (algo, _), ev in result.evals.items():
        values = np.asarray(ev.values, dtype=float)
        if values.size == 0 or not np.isfinite(values).all():
            problems.append(f"{name} {algo}: deployment gave {values.size} values, not all finite")
    expert_steps = None
    if study.prerequisites(cfg) is not None:
        infos = [io.read_manifest(p) for p in result.experts.values()]
        if infos:
            expert_steps = sum(i["train_seconds"] for i in infos) / max(1, sum(i["steps"] for i in infos))
    full_tc = field_at(full, study.train_field)
    fig = StudyFigures(
        name, rows, expected, {t: dict(v) for t, v in study.rows(full).items()}, _bytes(result.dataset),
        float(result.data_seconds), float(manifest.get("generation_seconds", 0.0)), expert_steps, fits,
        sum(e.seconds for e in evals), max((e.peak_rss_mb for e in evals), default=0.0),
        len(field_at(full, study.algo_field)) * len(full.seeds), full_tc.max_steps, full_tc.eval_every, problems,
    )  # fmt: skip
    return fig


def project(f: StudyFigures, full: ExperimentConfig, cpus: int) -> dict[str, float]:
    """Seconds of the full preset by phase (the module's formulas; upper bounds)."""

    def ratio(split: str | None) -> float:
        got = sum(v.get(split, 0) if split else sum(v.values()) for v in f.rows.values())
        want = sum(v.get(split, 0) if split else sum(v.values()) for v in f.full_rows.values())
        return want / got if got else float("nan")

    fit_s = []
    for x in f.fits:
        validations = x.stages * (f.max_steps / f.eval_every)
        # the check validates once per stage, and ``val_seconds`` sums the stages' passes
        overhead = max(0.0, x.seconds - x.steps * x.step_seconds - x.val_seconds)
        fit_s.append(
            x.stages * f.max_steps * x.step_seconds
            + validations * (x.val_seconds_full / x.stages) * ratio("val")
            + overhead * ratio("train")
        )
    out = {
        # the dataset's own generation time (its manifest's; a dataset found in storage costs nothing now)
        "data_core_seconds": (f.generation_seconds or f.data_seconds) * ratio(None) * cpus,
        "fit_seconds_max": max(fit_s, default=0.0),
        "fits": float(f.fits_full),
    }
    if f.expert_step_seconds is not None:
        m = full.metaworld
        out["expert_core_seconds"] = f.expert_step_seconds * m.sac.max_steps * m.n_tasks
    return out


def study_seconds(p: Mapping[str, float], n: int) -> float:
    """The study on ``n`` workers (one core each, as measured): experts and data spread over ``n``
    cores, the fits ``ceil(fits / n)`` rounds of the longest."""
    return (p.get("expert_core_seconds", 0.0) + p["data_core_seconds"]) / n + math.ceil(p["fits"] / n) * p[
        "fit_seconds_max"
    ]


def table(figs: Sequence[StudyFigures], driver_rss_mb: float, cpus: int) -> str:
    """The markdown tables of the check."""
    lines = [
        f"Paper check on {cpus} CPUs (no GPU): driver peak RSS {driver_rss_mb:.0f} MiB.",
        "",
        "| study | rows (train/val/test) | on disk | generation | fits | step s (paper model, CPU) "
        "| val pass s (the val split) | Train worker peak RSS | evaluator peak RSS |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in figs:
        rows = "; ".join(f"{t} {v.get('train', 0)}/{v.get('val', 0)}/{v.get('test', 0)}" for t, v in f.rows.items())
        steps = ", ".join(f"{x.algo} {x.step_seconds:.2f}" for x in f.fits)
        vals = ", ".join(f"{x.algo} {x.val_seconds_full:.1f}" for x in f.fits)
        rss = max((x.peak_rss_mb for x in f.fits), default=float("nan"))
        lines.append(
            f"| {f.study} | {rows} | {bytes_text(f.bytes)} | {estimate.duration(f.generation_seconds)} | {len(f.fits)} "
            f"| {steps} | {vals} | {rss:.0f} MiB | {f.eval_peak_rss_mb:.0f} MiB |"
        )
    lines += [
        "",
        "Full preset, extrapolated (upper bounds: every fit to max_steps, every expert to sac.max_steps; CPU "
        "step times, one core per worker; GPU step times were not measured here):",
        "",
        "| study | rows (all splits) | on disk | experts | data | one fit | fits | on 1 worker | on 8 | on 64 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in figs:
        p = f.projection
        full_rows = sum(sum(v.values()) for v in f.full_rows.values())
        got = sum(sum(v.values()) for v in f.rows.values())
        on = [estimate.duration(study_seconds(p, n)) for n in (1, 8, 64)]
        lines.append(
            f"| {f.study} | {full_rows:,} | {bytes_text(f.bytes * full_rows / max(got, 1))} "
            f"| {estimate.duration(p.get('expert_core_seconds', 0.0))} | {estimate.duration(p['data_core_seconds'])} "
            f"| {estimate.duration(p['fit_seconds_max'])} | {int(p['fits'])} | {on[0]} | {on[1]} | {on[2]} |"
        )
    problems = [x for f in figs for x in f.problems]
    lines += ["", "Checks: " + ("all passed" if not problems else f"{len(problems)} FAILED")]
    lines += [f"- {x}" for x in problems]
    return "\n".join(lines)


def write(figs: Sequence[StudyFigures], driver_rss_mb: float, cpus: int, out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "paper_check.md", out / "paper_check.json"
    md.write_text(table(figs, driver_rss_mb, cpus) + "\n")
    payload = {"cpus": cpus, "driver_peak_rss_mb": driver_rss_mb, "studies": [asdict(f) for f in figs]}
    js.write_text(json.dumps(payload, indent=2, default=float))
    return md, js
