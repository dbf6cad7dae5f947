"""The transformer: masks, batched queries against one-at-a-time, the deployment cache, training."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from typing import NamedTuple

import pytest
import torch

from icprl.config import ModelConfig, TrainConfig
from icprl.models import transformer as tfm
from icprl.pretrain import checkpoint
from icprl.pretrain.fit import fit_module, mean_loss, spaced_rows
from icprl.runtime.cluster import resolve_device
from icprl.studies import darkroom_iprl


def _model(seed=0):
    torch.manual_seed(seed)
    return tfm.ContextQueryTransformer(ModelConfig(n_layer=2, n_head=2, n_embd=16), 7, 3, max_context=10).eval()


def test_attention_mask_layout():
    vis = tfm.prefix_visible(3, 4)
    assert vis.tolist() == [[False] * 4, [True, True, False, False], [True] * 4]
    m = tfm.attention_mask(vis)
    assert m.shape == (7, 7)
    assert m[:4, :4].tolist() == torch.ones(4, 4, dtype=torch.bool).tril().tolist()
    assert not m[:4, 4:].any()  # context never sees queries
    assert m[4:, 4:].tolist() == torch.eye(3, dtype=torch.bool).tolist()


def _joint_pass(m, ctx, q, vis, keep=None):
    """The reference: context and queries in one sequence under ``attention_mask`` (the layout the
    two-pass forward must equal)."""
    c = ctx.shape[1]
    x = torch.cat([m.ctx_in(ctx) + m.pos(torch.arange(c)), m.query_in(q) + m.pos.weight[m.max_context]], 1)
    mask = tfm.with_keep(tfm.attention_mask(vis), keep, c)
    for blk in m.blocks:
        x = blk(x, mask)[0]
    return m.ln_f(x[:, c:])


@pytest.mark.parametrize("layout", ["prefix", "full", "random+keep"])
def test_two_passes_equal_the_joint_pass_and_its_gradients(layout):
    m = _model(2).train()
    g = torch.Generator().manual_seed(0)
    ctx, q = torch.randn(3, 10, 7, generator=g), torch.randn(3, 11, 3, generator=g)
    keep = None
    if layout == "prefix":
        vis = tfm.prefix_visible(11, 10)  # query 0 sees no step: it attends to itself only
    elif layout == "full":
        vis = tfm.full_visible(11, 10)
    else:
        vis = torch.rand(11, 10, generator=g) > 0.5
        keep = torch.rand(3, 10, generator=g) > 0.3
    two = m(ctx, q, vis, keep)
    ref = _joint_pass(m, ctx, q, vis, keep)
    torch.testing.assert_close(two, ref, atol=1e-6, rtol=1e-5)
    params = list(m.parameters())
    g_two = torch.autograd.grad((two * ref.detach()).sum(), params)
    g_ref = torch.autograd.grad((ref * ref.detach()).sum(), params)
    for name, a, b in zip([n for n, _ in m.named_parameters()], g_two, g_ref, strict=True):
        # float32 rounding: the sums run in another order (about 3e-6 of a gradient's largest entry)
        torch.testing.assert_close(a, b, atol=2e-5 * b.abs().max().item(), rtol=1e-4, msg=name)


def test_batched_queries_equal_one_at_a_time():
    m = _model()
    ctx, q = torch.randn(2, 10, 7), torch.randn(2, 5, 3)
    vis = torch.rand(5, 10) > 0.4
    together = m(ctx, q, vis)
    for j in range(5):
        alone = m(ctx, q[:, j : j + 1], vis[j : j + 1])
        torch.testing.assert_close(together[:, j : j + 1], alone, atol=1e-5, rtol=1e-5)


def test_prefix_query_ignores_later_context():
    m = _model()
    ctx, q = torch.randn(1, 10, 7), torch.randn(1, 1, 3)
    vis = torch.arange(10)[None] < 4
    ctx2 = ctx.clone()
    ctx2[:, 6:] = torch.randn(1, 4, 7)
    torch.testing.assert_close(m(ctx, q, vis), m(ctx2, q, vis))
    assert not torch.allclose(m(ctx, q, tfm.full_visible(1, 10)), m(ctx2, q, tfm.full_visible(1, 10)))


def test_cached_context_equals_full_forward():
    m = _model(1)
    ctx, q = torch.randn(3, 10, 7), torch.randn(3, 2, 3)
    full = m(ctx, q, tfm.full_visible(2, 10))
    cached = m.query_cached(m.encode_context(ctx), q)
    torch.testing.assert_close(full, cached, atol=1e-5, rtol=1e-5)


def test_training_reduces_loss_and_checkpoint_embeds_config(tmp_path, smoke_cfg, smoke_dataset):
    reports = []
    ck_out = darkroom_iprl.STUDY.fit(
        smoke_cfg, "icpo", 0, smoke_dataset, torch.device("cpu"), lambda m, c: reports.append((m, c))
    )
    hist = ck_out["history"]
    assert hist and hist[-1]["step"] >= smoke_cfg.train.eval_every
    assert hist[0]["train_loss"] > hist[-1]["train_loss"] or hist[0]["val_loss"] > ck_out["best_val_loss"]
    assert reports[-1][1] is ck_out and all(c is None for _, c in reports[:-1])
    checkpoint.save(ck_out, tmp_path)
    policy, ck = darkroom_iprl.load_policy(tmp_path)
    assert ck["config"]["model"] == {"n_layer": 1, "n_head": 2, "n_embd": 16, "dropout": 0.0}
    assert ck["config"]["train"]["beta"] == smoke_cfg.train.beta
    problem = darkroom_iprl.problem(smoke_cfg, "icpo", smoke_dataset, torch.device("cpu"))
    problem.core.load_state_dict(policy.state_dict())
    val = mean_loss(problem.core, problem.loss, problem.val_data, torch.device("cpu"))
    assert abs(val - ck["best_val_loss"]) < 1e-5


def test_same_seed_same_training(smoke_cfg, smoke_dataset):
    runs = [
        darkroom_iprl.STUDY.fit(smoke_cfg, "dp2t", 3, smoke_dataset, torch.device("cpu"), lambda m, c: None)["history"]
        for _ in range(2)
    ]
    assert runs[0] == [{**r, "seconds": runs[0][i]["seconds"]} for i, r in enumerate(runs[1])]


def test_device_is_chosen_once_from_config():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto") == expected
    assert resolve_device("cpu") == "cpu"
    import pytest

    with pytest.raises(ValueError, match="train.device"):
        resolve_device("tpu")


def test_bf16_autocast_fit_trains_and_keeps_fp32_weights(smoke_cfg, smoke_dataset):
    """``train.precision=bf16`` on the CPU: the losses stay close to fp32's, the weights stay fp32."""
    bf = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, precision="bf16"))
    fits = {
        name: darkroom_iprl.STUDY.fit(c, "dp2t", 0, smoke_dataset, torch.device("cpu"), lambda m, ck: None)
        for name, c in (("fp32", smoke_cfg), ("bf16", bf))
    }
    h32, h16 = fits["fp32"]["history"], fits["bf16"]["history"]
    assert [h["step"] for h in h32] == [h["step"] for h in h16]
    for a, b in zip(h32, h16, strict=True):  # bfloat16 keeps 8 bits of mantissa: a loss within 2 %
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=0.02)
    assert h16[-1]["train_loss"] < h16[0]["train_loss"] + 1e-3
    assert all(v.dtype == torch.float32 for v in fits["bf16"]["state_dict"].values() if v.is_floating_point())
    assert fits["bf16"]["config"]["train"]["precision"] == "bf16"
    assert fits["bf16"]["bf16"] == 1.0 and fits["fp32"]["bf16"] == 0.0  # what each fit reports
    from icprl.pretrain.fit import autocast

    with pytest.raises(ValueError, match="train.precision must be fp32, bf16 or auto, got 'fp16'"):
        autocast("fp16", torch.device("cpu"))


def test_auto_precision_is_bf16_only_where_it_is_native(monkeypatch):
    """``train.precision=auto``: bf16 on CUDA and on CPUs with AVX512-BF16 or AMX-BF16, fp32 on the rest
    (where bf16 is emulated, many times slower)."""
    from icprl.pretrain import fit

    cpu = torch.device("cpu")
    for flags, want in ((("avx2", "fma"), "fp32"), (("avx2", "avx512_bf16"), "bf16"), (("amx_bf16",), "bf16")):
        monkeypatch.setattr(fit, "_cpu_flags", lambda flags=flags: frozenset(flags))
        assert fit.resolve_precision("auto", cpu) == want, flags
        assert fit.resolve_precision("fp32", cpu) == "fp32" and fit.resolve_precision("bf16", cpu) == "bf16"
    assert fit.resolve_precision("auto", torch.device("cuda")) == "bf16"


class _Rows(NamedTuple):
    x: torch.Tensor

    def __len__(self) -> int:
        return self.x.shape[0]


def test_a_fit_keeps_its_best_validation_step_or_its_last():
    """Training pushes w up by Adam's lr = 0.5 a step; the validation loss (w - 2)^2 is least at step 4.
    ``keep = "best"`` stops two validations later (patience 2) and keeps w = 2; ``"last"`` runs all 8 steps
    and keeps w = 4, every validation logged."""
    w = torch.nn.Parameter(torch.zeros(()))
    core = torch.nn.Linear(1, 1)
    core.w = w

    def loss(_, b: _Rows, training: bool) -> torch.Tensor:
        return -w + 0 * b.x.float().mean() if training else (w - 2) ** 2

    rows = _Rows(torch.arange(4))
    for keep, kept_w, kept_step, validations in (("best", 2.0, 4, 6), ("last", 4.0, 8, 8)):
        with torch.no_grad():
            w.zero_()
        tc = TrainConfig(lr=0.5, weight_decay=0.0, batch_size=2, max_steps=8, eval_every=1, patience=2, keep=keep)
        state, summary, hist = fit_module(core, loss, rows, rows, tc, 0, torch.device("cpu"), lambda *a: None)
        assert float(state["w"]) == pytest.approx(kept_w, abs=1e-3), keep
        assert summary["best_step"] == kept_step and len(hist) == validations, keep
        assert summary["best_val_loss"] == pytest.approx((kept_w - 2) ** 2, abs=1e-3)


def test_under_keep_last_the_kept_weights_do_not_depend_on_how_often_validation_runs(smoke_cfg, smoke_dataset):
    """Validation scores every query and draws no random numbers (ICPO samples its training queries from
    torch's generator, Meta-World's and DarkRoom's alike), so a fit that keeps its last step ends on the
    same weights, to the bit, whether it validated every step or once: Meta-World I-PRL validates every 500
    steps for it, not 100 (validation was 21 % of its fits' time)."""
    for algo in ("icpo", "dpt"):
        kept, logged = [], []
        for every in (1, smoke_cfg.train.max_steps):
            train = dataclasses.replace(smoke_cfg.train, keep="last", eval_every=every, icpo_queries=3)
            cfg = dataclasses.replace(smoke_cfg, train=train)
            ck = darkroom_iprl.STUDY.fit(cfg, algo, 1, smoke_dataset, torch.device("cpu"), lambda m, c: None)
            kept.append(ck["state_dict"])
            logged.append(len(ck["history"]))
        assert logged == [smoke_cfg.train.max_steps, 1], algo
        assert kept[0].keys() == kept[1].keys() and all(torch.equal(kept[0][k], kept[1][k]) for k in kept[0]), algo


def test_capped_validation_scores_evenly_spaced_rows_and_projects_the_split():
    """``train.val_rows = 4`` of 10 validation rows whose loss is their value: rows 0, 3, 6, 9, so the
    validation loss is their mean, 4.5; the whole split's pass is projected at 10 / 4 of the timed one."""
    assert spaced_rows(10, 4).tolist() == [0, 3, 6, 9] and spaced_rows(5, 5).tolist() == [0, 1, 2, 3, 4]
    w = torch.nn.Parameter(torch.zeros(()))

    def loss(_, b: _Rows, training: bool) -> torch.Tensor:
        return (b.x.float() + w).mean()

    core = torch.nn.Linear(1, 1)
    core.w = w
    val = _Rows(torch.arange(10))
    for cap, want in ((4, 4.5), (0, 4.5), (10, 4.5), (2, 4.5)):  # 0 and 10: every row; 2: rows 0 and 9
        tc = TrainConfig(lr=0.0, batch_size=2, max_steps=1, eval_every=1, patience=1, val_rows=cap)
        _, summary, hist = fit_module(core, loss, val, val, tc, 0, torch.device("cpu"), lambda *a: None)
        assert hist[0]["val_loss"] == pytest.approx(want)
        scored = cap if 0 < cap < 10 else 10
        assert summary["val_seconds_full"] == pytest.approx(summary["val_seconds"] * 10 / scored)
    tc = TrainConfig(lr=0.0, batch_size=2, max_steps=1, eval_every=1, patience=1, val_rows=3)
    _, _, hist = fit_module(core, loss, val, _Rows(torch.tensor([0, 0, 5, 1, 9])), tc, 0, torch.device("cpu"),
                            lambda *a: None)  # fmt: skip
    assert hist[0]["val_loss"] == pytest.approx((0 + 5 + 9) / 3)  # rows 0, 2, 4


_FAULTS = textwrap.dedent(
    """
    import resource, sys, torch
    from icprl.config import ModelConfig
    from icprl.models.transformer import ContextQueryTransformer, full_visible
    from icprl.pretrain.fit import keep_freed_memory
    torch.set_num_threads(1)
    applied = keep_freed_memory() if sys.argv[1] == "keep" else False
    torch.manual_seed(0)
    net = ContextQueryTransformer(ModelConfig(n_layer=2, n_head=2, n_embd=64), 8, 8, 200)
    ctx, qry, vis = torch.randn(8, 200, 8), torch.randn(8, 200, 8), full_visible(200, 200)
    def step():
        net(ctx, qry, vis).square().mean().backward()
    for _ in range(4):
        step()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        step()
    print(applied, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 10)
    """
)


def test_keep_freed_memory_stops_a_steps_page_faults():
    """A training step of R_psi's shape (200 + 200 tokens) touches fresh pages every step under glibc's
    default malloc; with ``keep_freed_memory`` it reuses the pages of the step before. Each setting runs
    in a fresh interpreter (mallopt is process-wide)."""

    def faults(mode: str) -> tuple[bool, float]:
        out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True)
        applied, n = out.stdout.split()
        return applied == "True", float(n)

    applied, kept = faults("keep")
    if not applied:
        pytest.skip("not glibc: mallopt is unavailable")
    _, default = faults("default")
    # batch 8, 10 steps after 4: default 1,691-3,926 a step over 8 runs, kept 0-188 (batch 4 over 3 steps
    # gave 617-2,375 against 0-210, too close to the bounds)
    assert default > 1000, default  # the default allocator refaults
    assert kept < default / 4, (kept, default)
