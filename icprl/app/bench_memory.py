"""The memory and device stages of the benchmark (``python -m icprl.app.bench``): a Train worker's
peak RSS as its dataset grows 10x, and the paper-size DarkRoom fit and deployment on one device in
fp32 and bf16 autocast (``--device-check``)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icprl import studies
from icprl.config import preset
from icprl.datasets import build, loader
from icprl.deploy.darkroom import deploy_offline
from icprl.models.policy import DiscretePolicy
from icprl.pretrain import checkpoint, losses
from icprl.pretrain.fit import native_bf16, peak_rss_mb
from icprl.runtime import cluster
from icprl.runtime.fit import fit_policy
from icprl.store import io, storage

_IN_MEMORY = """
import sys
from icprl.datasets import loader
from icprl.pretrain.fit import peak_rss_mb
for split in ("train", "val"):
    loader.load(sys.argv[1], "iprl", split)
print(peak_rss_mb())
"""


def bench_memory(contexts: tuple[int, ...], steps: int) -> list[dict[str, Any]]:
    """A Train worker's peak RSS pretraining ICPO (laptop model, ``steps`` steps and one validation
    pass, on a real TorchTrainer) on DarkRoom datasets of ``contexts`` contexts per task, beside the
    peak RSS of a process that only loads the same splits into memory (the deployment loader)."""

    lap = preset("laptop")
    out = []
    cluster.init_ray(num_cpus=2)  # kept up: the bench shuts it down after its last stage
    with tempfile.TemporaryDirectory() as root:
        for n in contexts:
            cfg = dataclasses.replace(
                lap,
                data=dataclasses.replace(lap.data, contexts_per_task=n, calibration_episodes=500),
                train=dataclasses.replace(lap.train, max_steps=steps, eval_every=steps),
                storage=root,
            )
            ds = build.write_local(build.plan(cfg.env, cfg.data), Path(root) / "datasets")
            disk = sum(f.stat().st_size for f in Path(ds).rglob("*.parquet"))
            ck = fit_policy(cfg, studies.get("darkroom_iprl"), "icpo", 0, ds, "cpu", 1, f"bench-memory-{n}")
            c = checkpoint.read(storage.local(ck))
            loaded = subprocess.run(
                [sys.executable, "-c", _IN_MEMORY, str(ds)], capture_output=True, text=True, check=True
            )
            out.append(
                {
                    "contexts_per_task": n,
                    "contexts": int(sum(io_rows(ds).values())),
                    "parquet_mb": disk / 2**20,
                    "train_worker_peak_rss_mb": float(c["peak_rss_mb"]),
                    "step_ms": 1000 * float(c["step_seconds"]),
                    "in_memory_loader_peak_rss_mb": float(loaded.stdout.split()[-1]),
                }
            )
    base = out[0]["train_worker_peak_rss_mb"]
    for r in out:
        r["vs_first"] = r["train_worker_peak_rss_mb"] / base
    return out


def device_check(
    device: str, steps: int = 50, contexts_per_task: int = 100, batch: int | None = None, warmup: int = 3
) -> list[dict[str, Any]]:
    """The paper-size DarkRoom model (appendix G: 6 x 256 x 8) fitted in this process (no Ray) for
    ``steps`` ICPO steps at the paper's batch (or ``batch``), then deployed on one context per held-out
    goal and quality, on ``device`` in fp32 and under bf16 autocast: mean step time (after ``warmup``
    steps), deployment time and peak memory (``torch.cuda.max_memory_allocated`` on CUDA, RSS elsewhere).
    On a CPU without native bf16 (no AVX512-BF16 / AMX: ``native_bf16``) autocast emulates it: one
    paper-batch bf16 step took 77 s against fp32's 2.7 s on a 2-core AVX2 EPYC, 2026-12-17."""
    pap = preset("paper")
    cfg = dataclasses.replace(
        pap, env=dataclasses.replace(pap.env, n_tasks=12, n_test_tasks=2),
        data=dataclasses.replace(pap.data, contexts_per_task=contexts_per_task, eval_contexts_per_task=1),
        train=dataclasses.replace(pap.train, batch_size=batch or pap.train.batch_size),
    )  # fmt: skip
    dev = torch.device(device)
    out = []
    with tempfile.TemporaryDirectory() as root:
        ds = build.write_local(build.plan(cfg.env, cfg.data), root)
        train = loader.open_split(ds, "iprl", "train")
        test, meta = loader.load(ds, "iprl", "test")
        goals = np.asarray(io.read_manifest(ds)["goals"], dtype=np.int64)[meta.task_id]
        spec = studies.darkroom_iprl.policy_spec(cfg, "icpo")
        for precision in ("fp32", "bf16"):
            torch.manual_seed(0)
            core = DiscretePolicy(spec, cfg.model).to(dev)
            opt = torch.optim.AdamW(core.parameters(), lr=cfg.train.lr)
            gen = torch.Generator().manual_seed(0)
            if dev.type == "cuda":
                torch.cuda.reset_peak_memory_stats(dev)
            times, losses_seen = [], []
            for step in range(steps + warmup):
                idx = torch.randint(len(train), (cfg.train.batch_size,), generator=gen)
                b = loader.to_device(loader.select_rows(train, idx), dev)
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)
                t0 = time.perf_counter()
                with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                    loss = losses.darkroom(core, core, b, "icpo", cfg.train, cfg.train.icpo_queries)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)
                if step >= warmup:
                    times.append(time.perf_counter() - t0)
                losses_seen.append(loss.item())
            t0 = time.perf_counter()
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                returns = deploy_offline(core, test, goals, 1, cfg.env.start, "greedy", seed=0, device=dev)
            deploy_s = time.perf_counter() - t0
            peak = torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else peak_rss_mb()
            out.append(
                {
                    "device": str(dev), "name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
                    "precision": precision, "native_bf16": native_bf16(dev), "steps": steps,
                    "batch": cfg.train.batch_size,
                    "step_ms": 1000 * float(np.mean(times)), "deploy_seconds": deploy_s,
                    "episodes": int(np.asarray(returns).size), "peak_memory_mb": peak,
                    "first_loss": losses_seen[0], "last_loss": losses_seen[-1],
                    "finite": bool(np.isfinite(losses_seen).all() and np.isfinite(np.asarray(returns)).all()),
                }
            )  # fmt: skip
    return out


def io_rows(ds: str | Path) -> dict[str, int]:
    return dict(io.read_manifest(ds)["row_counts"])
