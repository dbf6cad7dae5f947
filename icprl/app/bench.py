"""Benchmarks of every stage, side by side in one run: ``python -m icprl.app.bench [--tiny] [--out FILE]``.

Prints a table and writes JSON. Ratios are what matter; absolute times depend on the machine.
Stages: environment steps (vectorised vs a plain Python loop), I-PRL data generation on 1 and 2 Ray
workers, pretraining step time (ours vs Hugging Face ``GPT2Model`` used the DPT way), deployment
(batched over tasks vs one task at a time), SB3 SAC steps on reach-v3 in one and two Ray actors, and
end-to-end study wall times read from an MLflow store. The rollout stages live in bench_rollout.py,
memory and device in bench_memory.py, SAC and the sweep in bench_sweep.py; this module has
pretraining, the command and its report.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

import metaworld  # noqa: F401  (registers Meta-World/*)
import ray
import torch

from icprl.app.bench_memory import bench_memory, device_check
from icprl.app.bench_rollout import bench_data, bench_deploy, bench_env, best_seconds
from icprl.app.bench_sweep import bench_sac, e2e_from_mlflow, profile_sweep
from icprl.config import ModelConfig, TrainConfig, preset
from icprl.datasets.loader import ContextBatch
from icprl.models import transformer as tfm
from icprl.models.policy import DiscretePolicy, PolicySpec
from icprl.objectives.dpt import dpt_loss
from icprl.pretrain.fit import autocast, keep_freed_memory, native_bf16

# ----------------------------------------------------------------------------------- pretraining
_CONTEXT = 100  # the DarkRoom horizon both pretraining steps carry


def _ours_step(model_cfg: ModelConfig, batch: int, n_queries: int, precision: str = "fp32") -> Callable[[], None]:
    """One optimizer step of our DarkRoom policy, its forward pass and loss in ``precision`` (as a fit's)."""

    h = _CONTEXT
    policy = DiscretePolicy(PolicySpec("iprl", 10, 5, h), model_cfg)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    b = ContextBatch(
        obs=torch.randint(0, 10, (batch, h, 2), generator=g).float(),
        next_obs=torch.randint(0, 10, (batch, h, 2), generator=g).float(),
        query_obs=torch.randint(0, 10, (batch, n_queries, 2), generator=g).float(),
        query_action=torch.randint(0, 5, (batch, n_queries), generator=g),
        action_a=torch.randint(0, 5, (batch, h), generator=g),
        action_b=torch.randint(0, 5, (batch, h), generator=g),
        label=torch.randint(0, 2, (batch, h), generator=g).float(),
    )
    visible = tfm.prefix_visible(n_queries, h)

    def step() -> None:
        with autocast(precision, torch.device("cpu")):
            loss = dpt_loss(policy(policy.context_tokens(b), b.query_obs, visible), b.query_action)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def _hf_step(model_cfg: ModelConfig, batch: int) -> Callable[[], None] | None:
    """DPT reference style: [query, c_1..c_H] as 101 input embeddings, a prediction at every position."""
    try:
        from transformers import GPT2Config, GPT2Model
    except ImportError:
        return None
    h, token_dim = _CONTEXT, 51
    config = GPT2Config(
        n_positions=h + 1,
        n_embd=model_cfg.n_embd,
        n_layer=model_cfg.n_layer,
        n_head=model_cfg.n_head,
        resid_pdrop=0.0,
        embd_pdrop=0.0,
        attn_pdrop=0.0,
        use_cache=False,
    )
    body, embed, head = (
        GPT2Model(config),
        torch.nn.Linear(token_dim, model_cfg.n_embd),
        torch.nn.Linear(model_cfg.n_embd, 5),
    )
    params = list(body.parameters()) + list(embed.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(batch, h + 1, token_dim, generator=g)
    y = torch.randint(0, 5, (batch, h + 1), generator=g)

    def step() -> None:
        out = body(inputs_embeds=embed(x)).last_hidden_state  # (B, H + 1, E)
        loss = torch.nn.functional.cross_entropy(head(out).flatten(0, 1), y.flatten())
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def bench_pretraining(
    sizes: dict[str, tuple[ModelConfig, TrainConfig, int]], min_seconds: float, bf16: bool
) -> list[dict[str, Any]]:
    """``bf16``: time the bf16 autocast step too (NaN where not). Per sample both score the same number of
    predictions against a 100-step context (ours: ``n_queries`` query tokens beside it; GPT2-DPT: its 101
    positions, the query state first); per token divides by the tokens each carries."""
    rows = []
    for name, (mc, tc, n_queries) in sizes.items():
        t_ours = best_seconds(_ours_step(mc, tc.batch_size, n_queries), min_seconds, 2)
        t_bf16 = (
            best_seconds(_ours_step(mc, tc.batch_size, n_queries, "bf16"), min_seconds, 2) if bf16 else float("nan")
        )
        hf = _hf_step(mc, tc.batch_size)
        t_hf = best_seconds(hf, min_seconds, 2) if hf else float("nan")
        ours_tokens, hf_tokens = _CONTEXT + n_queries, _CONTEXT + 1  # per sample
        rows.append(
            {
                "size": name,
                "layers": mc.n_layer,
                "width": mc.n_embd,
                "batch": tc.batch_size,
                "ours_queries": n_queries,
                "ours_tokens_per_sample": ours_tokens,
                "hf_tokens_per_sample": hf_tokens,
                "ours_tokens_per_s": tc.batch_size * ours_tokens / t_ours,
                "hf_tokens_per_s": tc.batch_size * hf_tokens / t_hf,
                "speedup_per_token": (t_hf / t_ours) * ours_tokens / hf_tokens,
                "speedup_per_token_bf16": (t_hf / t_bf16) * ours_tokens / hf_tokens,
                "ours_step_ms": 1e3 * t_ours,
                "ours_bf16_step_ms": 1e3 * t_bf16,
                "hf_gpt2_step_ms": 1e3 * t_hf,
                "ours_samples_per_s": tc.batch_size / t_ours,
                "hf_samples_per_s": tc.batch_size / t_hf,
                "speedup": t_hf / t_ours,
                "speedup_bf16": t_hf / t_bf16,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tiny", action="store_true", help="seconds-long run of every stage (tests)")
    ap.add_argument("--out", default="bench.json")
    ap.add_argument("--mlflow-uri", default=None, help="store to read end-to-end study times from")
    ap.add_argument(
        "--device-check",
        default=None,
        metavar="DEVICE",
        help="only the paper-size DarkRoom fit and deployment on DEVICE (cuda, cpu), fp32 and bf16 autocast",
    )
    ap.add_argument("--skip", default="", help="comma-separated stages to skip (env,data,pretrain,deploy,sac,memory)")
    ap.add_argument(
        "--profile-sweep",
        nargs=argparse.REMAINDER,
        default=None,
        metavar="SWEEP FLAGS",
        help="run jobs/full_sweep.py with the flags that follow (its defaults: the laptop preset, all studies, "
        "./icprl_store) and print where its time went: each study's experts, data, Train start-up and end, "
        "steps, validation, deployment, reports (the profile.md every sweep writes)",
    )
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    if args.profile_sweep is not None:
        res = {"profile": profile_sweep(args.profile_sweep)}
        Path(args.out).write_text(json.dumps(res, indent=2))
        return res
    if args.device_check:
        rows = (  # tiny: the code path only (batch 2; bf16 is emulated, ~25x slower, on CPUs without it)
            device_check(args.device_check, 2, 4, batch=2, warmup=1) if args.tiny else device_check(args.device_check)
        )
        Path(args.out).write_text(json.dumps({"device_check": rows}, indent=2))
        print(format_report({"device_check": rows}))
        return {"device_check": rows}
    tiny = args.tiny
    torch.set_num_threads(1)
    res: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpus": torch.get_num_threads(),
            "tiny": tiny,
            # as every fit's process does (icprl.pretrain.fit.fit_module); GPT2-DPT's steps get it too
            "keep_freed_memory": keep_freed_memory(),
        }
    }
    try:  # one local Ray for the stages that use it (data, sac, memory): a start and end is 7 s here
        _stages(res, tiny, skip)
    finally:
        ray.shutdown()
    if args.mlflow_uri:
        res["e2e"] = e2e_from_mlflow(args.mlflow_uri)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(format_report(res))
    return res


def _stages(res: dict[str, Any], tiny: bool, skip: set[str]) -> None:
    """Every stage not in ``skip``, its figures into ``res``."""
    if "env" not in skip:
        res["env"] = bench_env((1, 100, 10_000), 0.05 if tiny else 0.5)
    if "pretrain" not in skip:
        lap, pap = preset("laptop"), preset("paper")
        sizes = {"laptop": (lap.model, lap.train, lap.data.queries_per_context)}
        if not tiny:
            sizes["paper"] = (pap.model, pap.train, pap.env.horizon + 1)
        # an emulated bf16 (no AVX512-BF16 / AMX) is some 29x slower than fp32: minutes a row to say so
        res["pretrain"] = bench_pretraining(sizes, 0.1 if tiny else 2.0, tiny or native_bf16(torch.device("cpu")))
    if "deploy" not in skip:
        res["deploy"] = bench_deploy(4 if tiny else 20, 2 if tiny else 12, 1 if tiny else 4)
    # the stages with Ray last: its processes stay up from the first to the end
    if "data" not in skip:
        paper = preset("paper").data
        res["data"] = bench_data(2, 8) if tiny else bench_data(paper.contexts_per_task, paper.n_shards)
    if "sac" not in skip:
        res["sac"] = bench_sac(150 if tiny else 1500)
    if "memory" not in skip:
        res["memory"] = bench_memory((2,) if tiny else (100, 1000), 2 if tiny else 50)


def format_report(res: dict[str, Any]) -> str:
    out = []
    for r in res.get("env", []):
        out.append(
            f"env      {r['episodes']:>6} episodes: vectorised {r['vectorised_steps_per_s']:>12,.0f} steps/s, "
            f"plain Python {r['python_steps_per_s']:>11,.0f} steps/s, x{r['speedup']:.1f}"
        )
    if "data" in res:
        d = res["data"]
        out.append(
            f"data     {d['contexts']} I-PRL contexts: 1 worker {d['contexts_per_s_1_worker']:.0f}/s, 2 workers "
            f"{d['contexts_per_s_2_workers']:.0f}/s, efficiency {d['scaling_efficiency']:.2f} "
            f"(in-process generator alone {d['contexts_per_s_in_process']:.0f}/s)"
        )
    for r in res.get("pretrain", []):
        bf16 = f"ours in bf16 autocast {r['ours_bf16_step_ms']:.1f} ms/step, x{r['speedup_bf16']:.2f}"
        out.append(
            f"pretrain {r['size']:6s} ({r['layers']}x{r['width']}, batch {r['batch']}): "
            f"ours {r['ours_step_ms']:.1f} ms/step ({r['ours_samples_per_s']:.0f} samples/s), "
            f"HF GPT2Model {r['hf_gpt2_step_ms']:.1f} ms/step, x{r['speedup']:.2f}; "
            f"{'bf16 not timed (this CPU emulates it)' if math.isnan(r['ours_bf16_step_ms']) else bf16}; "
            f"per token ({r['ours_tokens_per_sample']} against {r['hf_tokens_per_sample']} a sample) "
            f"x{r['speedup_per_token']:.2f} fp32, x{r['speedup_per_token_bf16']:.2f} bf16"
        )
    if "deploy" in res:
        d = res["deploy"]
        out.append(
            f"deploy   {d['episodes']} episodes: batched {d['batched_episodes_per_s']:.0f}/s, one task at a time "
            f"{d['one_task_at_a_time_episodes_per_s']:.0f}/s, x{d['speedup']:.1f}; one episode at a time "
            f"{d['one_episode_at_a_time_episodes_per_s']:.1f}/s, x{d['speedup_vs_one_episode']:.0f}"
        )
    if "sac" in res:
        s = res["sac"]
        out.append(
            f"sac      reach-v3, {s['steps']} steps: one actor {s['one_actor_steps_per_s']:.0f} steps/s, two actors "
            f"{s['two_actors_steps_per_s_each']:.0f} steps/s each ({s['two_actors_total_steps_per_s']:.0f} total)"
        )
    for r in res.get("device_check", []):
        out.append(
            f"device   {r['name']} {r['precision']}: paper-size DarkRoom model, batch {r['batch']}, "
            f"{r['step_ms']:.1f} ms/step over {r['steps']} steps, deployment of {r['episodes']} episodes "
            f"{r['deploy_seconds']:.1f} s, peak memory {r['peak_memory_mb']:.0f} MiB, loss {r['first_loss']:.3f} -> "
            f"{r['last_loss']:.3f}"
        )
    for r in res.get("memory", []):
        out.append(
            f"memory   {r['contexts_per_task']:>5} contexts/task ({r['contexts']:,} rows, {r['parquet_mb']:.0f} MiB "
            f"Parquet): Train worker peak RSS {r['train_worker_peak_rss_mb']:.0f} MiB (x{r['vs_first']:.2f}), "
            f"{r['step_ms']:.0f} ms/step; loading the splits into memory instead peaks at "
            f"{r['in_memory_loader_peak_rss_mb']:.0f} MiB"
        )
    for r in res.get("e2e", []):
        out.append(f"e2e      {r['experiment']} ({r['preset']}): {r['study_seconds']:.0f} s")
    return "\n".join(out)


if __name__ == "__main__":
    main()
