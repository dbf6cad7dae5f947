"""The benchmark runs end to end at a tiny size (its figures are printed, not asserted)."""

from __future__ import annotations

import json

import pytest

from icprl.app import bench


@pytest.mark.slow
def test_benchmark_tiny(tmp_path):
    out = tmp_path / "bench.json"
    res = bench.main(["--tiny", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert set(saved) >= {"env", "data", "pretrain", "deploy", "sac"}
    assert [r["episodes"] for r in res["env"]] == [1, 100, 10_000]
    assert res["data"]["contexts_per_s_1_worker"] > 0 and res["data"]["contexts_per_s_2_workers"] > 0
    assert res["pretrain"][0]["size"] == "laptop" and res["pretrain"][0]["ours_step_ms"] > 0
    assert res["pretrain"][0]["ours_bf16_step_ms"] > 0  # train.precision=bf16 beside fp32
    row = res["pretrain"][0]  # per token: ours carries the laptop's 26 query tokens, GPT2-DPT its 101 positions
    assert (row["ours_tokens_per_sample"], row["hf_tokens_per_sample"]) == (126, 101)
    assert row["speedup_per_token"] == pytest.approx(row["speedup"] * 126 / 101)
    assert res["deploy"]["episodes"] > 0 and res["sac"]["one_actor_steps_per_s"] > 0
    assert "env" in bench.format_report(res)
    (mem,) = res["memory"]  # a real TorchTrainer fit on columns read from disk
    assert mem["train_worker_peak_rss_mb"] > 100 and mem["in_memory_loader_peak_rss_mb"] > 100


@pytest.mark.slow
def test_device_check_runs_on_cpu_at_a_tiny_size(tmp_path):
    """The device check's own code path (a GPU run uses the same function with ``cuda``)."""
    res = bench.main(["--tiny", "--device-check", "cpu", "--out", str(tmp_path / "d.json")])["device_check"]
    assert [r["precision"] for r in res] == ["fp32", "bf16"]
    assert all(r["finite"] and r["step_ms"] > 0 and r["episodes"] == 6 for r in res)


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="no CUDA device on this machine")
def test_paper_size_fit_and_deployment_on_cuda(tmp_path):
    """50 steps of the paper-size DarkRoom model and a deployment on the GPU, fp32 and bf16 autocast."""
    res = bench.main(["--device-check", "cuda", "--out", str(tmp_path / "gpu.json")])["device_check"]
    assert all(r["device"].startswith("cuda") and r["finite"] for r in res)
