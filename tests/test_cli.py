"""The command line before Ray: every bad input gets one line naming the flag and exit status 2 with no
Ray session started; ``--set`` and ``--dry-run``; locations resolved against where the command ran;
``import icprl`` registers the DarkRoom env; the paper-shaped tables and the console's plain mode."""

from __future__ import annotations

import importlib.util
import io
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import ray
from conftest import sweep_probe

from icprl import estimate
from icprl.app import cli
from icprl.app.console import Console
from icprl.config import locations, preset, settings
from icprl.report import tables
from icprl.report.records import ResultRow
from icprl.store import storage

ROOT = Path(__file__).resolve().parents[1]


def _job():
    spec = importlib.util.spec_from_file_location("full_sweep", ROOT / "jobs" / "full_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def job():
    return _job()


@pytest.fixture()
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ICPRL_HOME", raising=False)
    return tmp_path


def _space(tmp_path: Path, study: str = "darkroom_iprl") -> str:
    f = tmp_path / "space.json"
    f.write_text(json.dumps({"study": study, "axes": {"algo": ["icpo"]}, "ablations": {"lam": {"train.lam": [1.0]}}}))
    return str(f)


BAD = {
    "preset": (["--preset", "huge"], "argument --preset: invalid choice: 'huge'"),
    "studies": (["--studies", "darkroom_iprl,nosuch"], "--studies 'darkroom_iprl,nosuch': unknown ['nosuch']"),
    "seeds-zero": (["--seeds", "0"], "argument --seeds: expected a whole number >= 1, got '0'"),
    "seeds-negative": (["--seeds", "-1"], "argument --seeds: expected a whole number >= 1, got '-1'"),
    "num-cpus": (["--num-cpus", "0"], "argument --num-cpus: expected a whole number >= 1, got '0'"),
    "device": (["--device", "tpu"], "argument --device: invalid choice: 'tpu'"),
    "storage": (["--storage", "nosuch://bucket/x"], "--storage: storage 'nosuch://bucket/x': cannot open it"),
    "tracking-uri": (["--tracking-uri", "sqlite:///no/such/dir/m.db"], "--tracking-uri 'sqlite:///no/such/dir/m.db'"),
    "space-missing": (["--space", "nosuch.json"], "--space 'nosuch.json': nosuch.json: cannot read"),
    "ablation-without-space": (["--ablation", "beta"], "--ablation 'beta': needs a --space file"),
    "set-key": (
        ["--set", "train.lrr=1e-3"],
        "--set 'train.lrr=1e-3': the config has no field 'train.lrr'; did you mean",
    ),
    "set-value": (["--set", "train.max_steps=many"], "--set 'train.max_steps=many': train.max_steps takes int"),
    "set-literal": (["--set", "env.start=corner"], "env.start takes one of 'random', 'origin', got 'corner'"),
    "set-form": (["--set", "train.lr"], "--set 'train.lr': expected dotted.key=value"),
    "set-range": (["--set", "train.num_workers=0"], "train.num_workers = 0: a sweep's fits need at least one"),
    "val-rows": (
        ["--studies", "darkroom_tprl", "--set", "tprl.train.val_rows=-1"],
        "tprl.train.val_rows = -1: must be >= 0 (0: every validation row)",
    ),
    "teacher": (["--set", "data.teacher=mistake(2)"], "data.teacher: mistake(2) in 'mistake(2)': expected a flip"),
    "teacher-setting": (
        ["--studies", "darkroom_iprl", "--set", "eval.teacher=myopic(0.9)"],
        "eval.teacher: myopic(0.9) weighs a trajectory's steps; it applies to T-PRL studies only",
    ),
    "sac-eval-episodes": (
        ["--studies", "metaworld_iprl", "--set", "metaworld.sac.eval_episodes=0"],
        "metaworld.sac.eval_episodes = 0: must be >= 1",
    ),
    "sac-refine-buffer": (
        ["--studies", "metaworld_tprl", "--set", "metaworld.sac.buffer_size=100"],
        "metaworld.sac.buffer_size = 100 is below max_steps = 300: snapshot refinement rewinds",
    ),
    "per-algo-length": (
        ["--studies", "metaworld_iprl", "--set", "metaworld.per_algo.icpo.max_steps=-5"],
        "metaworld.per_algo.icpo.max_steps = -5: must be >= 1, or 0 for metaworld.train's",
    ),
    "online-share-range": (["--set", "data.online_share=1.5"], "data.online_share = 1.5: a share of the pretraining"),
    "action-gain": (["--set", "eval.action_gain=0"], "eval.action_gain = 0.0: must be > 0"),
    "online-share-study": (
        ["--studies", "darkroom_iprl,darkroom_tprl", "--set", "data.online_share=0.5"],
        "data.online_share = 0.5: darkroom_tprl does not read it",
    ),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_input_is_one_line_before_ray(name, job, in_tmp, capsys):
    argv, message = BAD[name]
    assert job.main(["--preset", "smoke", *argv] if name != "preset" else argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert err[0].startswith("full_sweep.py: error: ")
    assert not ray.is_initialized()
    assert not (in_tmp / "icprl_store").exists() and not (in_tmp / "mlflow.db").exists()  # nothing written


def test_space_and_ablation_are_checked_against_the_file(job, in_tmp, capsys):
    space = _space(in_tmp)
    cases = {
        ("--space", space, "--ablation", "nosuch"): f"--ablation 'nosuch': {space} has no such grid; it has ['lam']",
        ("--studies", "dueling_bandit", "--space", space): "its study 'darkroom_iprl' is not among --studies",
    }
    for argv, message in cases.items():
        assert job.main(["--preset", "smoke", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert not ray.is_initialized()


def test_set_parses_to_the_field_type_and_reaches_every_variant(in_tmp):
    plan = cli.build(["--preset", "smoke", "--set", "train.lr=3e-4", "--set", "tprl.algos=icrg",
                      "--set", "metaworld.sac.max_steps=450", "--set", "tprl.resample_contexts=false",
                      "--studies", "darkroom_iprl,darkroom_tprl"])  # fmt: skip
    cfg = plan.cfg
    assert cfg.train.lr == 3e-4 and cfg.tprl.algos == ("icrg",) and cfg.metaworld.sac.max_steps == 450
    assert cfg.tprl.resample_contexts is False
    assert plan.n_trials == 3 + 1  # darkroom_iprl: 3 algos x 1 seed; darkroom_tprl: icrg only
    assert settings.parse("data.target_fractions=0.1,0.5,0.9") == ("data.target_fractions", [0.1, 0.5, 0.9])
    assert settings.parse("seeds=[0, 1]") == ("seeds", [0, 1])


def test_dry_run_prints_the_plan_and_starts_nothing(job, in_tmp, capsys):
    assert job.main(["--preset", "smoke", "--dry-run", "--set", "train.max_steps=40"]) == 0
    out = capsys.readouterr().out
    assert "Plan: preset smoke, 8 study run(s), 12 trials" in out  # the online studies deploy the offline ones' fits
    assert f"storage: {in_tmp / 'icprl_store'}" in out and f"sqlite:///{in_tmp / 'mlflow.db'}" in out
    assert "settings: train.max_steps=40" in out and "estimated time: about" in out
    assert not ray.is_initialized() and not list(in_tmp.iterdir())


def test_show_config_lists_every_setting_in_the_form_set_takes(job, in_tmp, capsys):
    argv = ["--preset", "smoke", "--studies", "dueling_bandit", "--set", "bandit.n_arms=7"]
    assert job.main([*argv, "--show-config"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# preset smoke, studies dueling_bandit")
    entries = [line.split("  # ")[0].strip() for line in lines[1:]]
    assert "bandit.n_arms=7" in entries and "seeds=0" in entries and not any(e.startswith("env.") for e in entries)
    assert any(re.match(r"bandit\.dts_alpha=0\.51 +# float\. DTS exploration parameter alpha", x) for x in lines)
    # every line is a --set that reproduces the config it was printed from
    plan = cli.build(argv)
    assert (
        cli.build(["--preset", "smoke", "--studies", "dueling_bandit", *sum((["--set", e] for e in entries), [])]).cfg
        == plan.cfg
    )
    assert not ray.is_initialized()


def test_check_cuts_the_preset_and_refuses_a_space(in_tmp):
    plan = cli.build(["--preset", "paper", "--check", "--studies", "darkroom_iprl"])
    assert plan.cfg.preset == "paper-check" and plan.full.preset == "paper" and plan.cfg.env.n_tasks == 6
    with pytest.raises(cli.UsageError, match="--check measures one preset"):
        cli.build(["--check", "--space", _space(in_tmp), "--studies", "darkroom_iprl"])


def test_estimate_grows_with_the_plan(in_tmp):
    smoke = cli.estimate_seconds(cli.build(["--preset", "smoke"]), 2).phases
    laptop = cli.estimate_seconds(cli.build([]), 2).phases
    longer = cli.estimate_seconds(cli.build(["--preset", "smoke", "--set", "train.max_steps=3000"]), 2).phases
    assert 60 < smoke["total"] < 20 * 60 < laptop["total"]
    assert longer["trials"] > smoke["trials"] and longer["data"] == smoke["data"]
    assert cli.estimate_seconds(cli.build(["--preset", "smoke"]), 4).phases["trials"] < smoke["trials"]
    # the smoke preset packs its 12 fits into one trial (pack_fits): one Train start-up instead of twelve,
    # its fits in turn (on 2 CPUs, unpacked, two at a time) and their evaluations two at a time
    unpacked = cli.estimate_seconds(cli.build(["--preset", "smoke", "--set", "pack_fits=false"]), 2).phases
    plan = cli.build(["--preset", "smoke"])
    trials = [t for c in cli.costs(plan) for t in c.trials]
    fits = sum(t.seconds - estimate.FIT_STARTUP - t.eval_seconds for t in trials)
    evals = sum(t.eval_seconds for t in trials)
    assert smoke["trials"] == pytest.approx(estimate.FIT_STARTUP + fits + evals / 2)
    assert unpacked["trials"] == pytest.approx((12 * estimate.FIT_STARTUP + fits + evals) / 2, rel=0.1)


def test_the_start_line_prices_fits_from_the_stores_records(in_tmp):
    """A fit this store ran before (its trial record) is priced at its measured time, the plan's other fits
    at the model's times that pace; under ``--resume`` the recorded fit costs its evaluation alone. The run
    names the estimate looks up are the ones the studies' trials get from their data plans."""
    import numpy as np

    from icprl import studies
    from icprl.app import pricing
    from icprl.report.records import Evaluation, TrialTiming
    from icprl.runtime.trial_records import write_trial

    argv = ["--studies", "darkroom_iprl,darkroom_tprl,dueling_bandit"]
    plan = cli.build(argv)
    for v in plan.variants:
        info = studies.get(v.study)
        assert pricing.fit_names(v.study, v.cfg) == info.trials(v.cfg, info.data(v.cfg, {}, lambda _: None)).names
    model = cli.estimate_seconds(plan, 2)
    assert model.priced.calibration == estimate.Calibration(
        scaled=plan.n_trials, paces=dict.fromkeys(plan.studies, 1.0)
    )
    assert "a rough estimate from the plan" in cli.describe_estimate(model, 2)
    (dpt,) = [t for t in model.priced.costs[0].trials if (t.algo, t.seed) == ("dpt", 0)]
    name = pricing.fit_names("darkroom_iprl", plan.variants[0].cfg)[("dpt", 0)]
    ev = Evaluation(np.zeros((1, 1)), np.zeros(1, dtype=np.int64), np.array(["low"]), 4.0, 1)
    write_trial(
        plan.cfg.storage, name, {"job": ("dpt", 0), "eval": ev, "timing": TrialTiming(2 * dpt.modelled - 4, 4.0)}
    )
    again = cli.estimate_seconds(cli.build(argv), 2)
    paces = {
        "darkroom_iprl": 2.0,
        "darkroom_tprl": 2.0,
        "dueling_bandit": 2.0,
    }  # its own record; the others' (none): every study's
    assert again.priced.calibration == estimate.Calibration(
        measured=1, factor=2.0, scaled=plan.n_trials - 1, paces=paces
    )
    assert again.phases["trials"] == pytest.approx(2 * model.phases["trials"])
    assert again.priced.by_name[name] == pytest.approx(2 * dpt.modelled)
    line = cli.describe_estimate(again, 2)
    assert f"1 fit(s) at their time in this store's records, the other {plan.n_trials - 1} at the model's" in line
    assert "time x this store's pace (darkroom_iprl x 2.00, darkroom_tprl x 2.00, dueling_bandit x 2.00)" in line
    resumed = cli.estimate_seconds(cli.build([*argv, "--resume"]), 2)
    assert resumed.priced.calibration == estimate.Calibration(
        reused=1, factor=2.0, scaled=plan.n_trials - 1, paces=paces
    )
    assert resumed.priced.by_name[name] == 4.0
    assert "1 reused by --resume, their evaluation only" in cli.describe_estimate(resumed, 2)


def test_a_meta_world_dataset_already_in_storage_costs_no_data_time(in_tmp):
    """Once every expert is in storage (a retry's where attempt 0 missed the bar) the estimate knows the
    Meta-World datasets' digests, the ones the data stage's plans give them, and prices a dataset whose
    manifest is in storage as read, not made (it printed "data 22 min" for one, 2026-12-25)."""
    from icprl import studies
    from icprl.behavior import sac_experts
    from icprl.datasets import metaworld as mwdata
    from icprl.datasets import mw_tprl as mtdata
    from icprl.store import schema

    argv = ["--preset", "smoke", "--studies", "metaworld_iprl,metaworld_tprl", "--set", "metaworld.sac.retries=1"]
    plan = cli.build(argv)

    def digests(p):
        return [studies.get(v.study).stored_dataset(v.cfg) for v in p.variants]

    assert digests(plan) == ["", ""]  # no experts yet: not known
    m = plan.cfg.metaworld
    root = Path(storage.root(plan.cfg.storage))

    def expert(task, attempt, success):
        d = root / "experts" / sac_experts.expert_digest(m, task, attempt)
        d.mkdir(parents=True)
        manifest = {"converged_success": success, "converged_return": 1.0, "schema_version": schema.SCHEMA_VERSION}
        (d / "manifest.json").write_text(json.dumps(manifest))
        return str(d)

    tasks = mwdata.tasks_and_split(m)[0]
    kept = {t: expert(task, 0, 0.2 if t == 1 else 1.0) for t, task in enumerate(tasks)}
    assert digests(plan) == ["", ""]  # task 1 missed the bar: its retry is not there
    assert [studies.get(v.study).fit_names(v.cfg) for v in plan.variants] == [None, None]  # named by the experts
    kept[1] = expert(tasks[1], 1, 1.0)  # the retry the experts stage keeps
    for v in plan.variants:  # the names the fits get from the data plan on the kept experts
        info = studies.get(v.study)
        assert info.fit_names(v.cfg) == info.trials(v.cfg, info.data(v.cfg, kept, lambda _: None)).names
    before = cli.estimate_seconds(plan, 2).phases
    cs = cli.costs(plan)
    for v, digest in zip(plan.variants, digests(plan), strict=True):
        made = (
            mwdata.plan(v.cfg.metaworld, kept, v.cfg.data.teacher, v.cfg.eval.teacher)
            if v.study == "metaworld_iprl"
            else mtdata.plan(v.cfg, kept)
        )
        assert digest == made.digest
    more = cli.build([*argv, "--set", "metaworld.contexts_per_task=8"])
    assert digests(more)[0] != digests(plan)[0] and cli.costs(more)[0].data_seconds > cs[0].data_seconds
    assert digests(more)[1] == digests(plan)[1]  # the T-PRL pairs do not read contexts_per_task
    (root / "datasets" / digests(plan)[0]).mkdir(parents=True)
    (root / "datasets" / digests(plan)[0] / "manifest.json").write_text("{}")
    after = cli.estimate_seconds(cli.build(argv), 2).phases
    assert after["data"] == pytest.approx(before["data"] - cs[0].data_seconds + estimate.CACHED_DATA_SECONDS)
    assert after["trials"] == before["trials"] and after["experts"] == before["experts"] == 0


def test_locations_resolve_against_the_base(tmp_path, monkeypatch):
    base = tmp_path / "here"
    assert locations.resolve_path("icprl_store", base) == str(base / "icprl_store")
    assert locations.resolve_path("/abs/x", base) == "/abs/x"
    assert locations.resolve_path("s3://b/k", base) == "s3://b/k"
    assert locations.resolve_tracking_uri("sqlite:///mlflow.db", base) == f"sqlite:///{base / 'mlflow.db'}"
    assert locations.resolve_tracking_uri("sqlite:////abs/m.db", base) == "sqlite:////abs/m.db"
    assert locations.resolve_tracking_uri("http://127.0.0.1:5000", base) == "http://127.0.0.1:5000"
    assert locations.resolve_tracking_uri("mlruns", base) == f"file://{base / 'mlruns'}"
    cfg = locations.resolve(preset("smoke"), base)
    assert cfg.storage == str(base / "icprl_store")
    # a `ray job submit` driver runs in Ray's temporary copy of the working dir: not there
    job_copy = tmp_path / "session_x" / "runtime_resources" / "working_dir_files" / "_ray_pkg_1"
    job_copy.mkdir(parents=True)
    monkeypatch.chdir(job_copy)
    monkeypatch.delenv("ICPRL_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert locations.default_base() == tmp_path / "home" / "icprl_runs"
    monkeypatch.setenv("ICPRL_HOME", str(tmp_path / "mine"))
    assert locations.default_base() == tmp_path / "mine"
    with pytest.raises(storage.StorageError, match="relative path"):
        storage.root("icprl_store")


def test_import_icprl_registers_darkroom_cheaply():
    code = (
        "import sys, icprl, gymnasium, importlib; env = gymnasium.make('icprl/DarkRoom-v0', goal=(1, 2)); "
        "obs, _ = env.reset(seed=0); importlib.reload(icprl); "
        "print(env.observation_space.contains(obs), 'torch' in sys.modules, 'ray' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "False", "False"]  # registered, reload-safe, and no heavy import


def _row(study, algo, quality, metric, mean, behavior=math.nan, optimum=1.0, env="darkroom"):
    ci = (mean - 0.5, mean + 0.5, mean)
    return ResultRow(study, "default", env, "iprl", algo, quality, metric, mean, *ci, 60, behavior, optimum)


def test_paper_tables_are_methods_by_quality_and_regret_by_h():
    rows = []
    for algo, base in (("dpt", 80), ("icpo", 60)):
        for q, m, b in zip(("low", "medium", "high"), (base, base + 8, base + 9), (18.2, 36.9, 75.0), strict=True):
            rows.append(_row("darkroom_iprl", algo, q, "return", m, b, 94.47))
    rows += [_row("dueling_bandit", "icpo", k, f"weak_regret@h{h}", r, r + 0.1, 0.0, "dueling_bandit")
             for k in ("uniform", "dts") for h, r in ((10, 0.34), (200, 0.2))]  # fmt: skip
    rows.append(_row("darkroom_iprl", "icrg", "all", "pref_accuracy", 0.86))
    text = tables.paper_tables(rows, {})
    assert "| method | low | medium | high |  (return, n = 60)" in text
    assert "| dpt | 80 [79.5, 80.5] iqm 80 | 88 [87.5, 88.5] iqm 88 | 89 [88.5, 89.5] iqm 89 |" in text
    assert "| behavior | 18.2 | 36.9 | 75 |" in text and "| optimum | 94.5 | 94.5 | 94.5 |" in text
    assert "| method | context | h10 | h200 |  (weak regret, n = 60)" in text
    assert "| icpo | dts | 0.34 [-0.16, 0.84] iqm 0.34 | 0.2 [-0.3, 0.7] iqm 0.2 |" in text
    assert "| behavior | dts | 0.44 | 0.3 |" in text
    assert "icrg (all): pref_accuracy 0.86 [0.36, 1.36] iqm 0.86 (n = 60)" in text
    # returns in the thousands print whole, not as 1.05e+03 (Meta-World's are up to 1500)
    mw = [_row("metaworld_iprl", "dpt", "low", "return", 1054.4, 246.2, 1214.0, "metaworld_reach")]
    text = tables.paper_tables(mw, {})
    assert "| dpt | 1054 [1054, 1055] iqm 1054 |" in text and "| expert | 1214 |" in text and "e+0" not in text


def test_console_eta_paces_the_plan_by_the_trials_finished(monkeypatch):
    """Trials of unequal plans (ICRG's 30 min beside DP²T's 6): the ETA is the plan scaled by the
    finished trials' time over their plan, not the mean time per trial; a trial past the plan keeps it
    at least at that trial's own steps left."""
    from icprl.app import console as console_mod

    now = [0.0]
    monkeypatch.setattr(console_mod.time, "perf_counter", lambda: now[0])
    c = Console(io.StringIO(), interactive=False, heartbeat=0)
    plan = {"icrg 0": 1800.0, "icrg 1": 1800.0, "dp2t 0": 360.0, "dp2t 1": 360.0}
    c.trials_planned(4, 2520.0, plan)  # the estimate: two ICRG side by side, then the two DP²T
    assert c.eta() == "42 min"
    for name in ("icrg 0", "icrg 1"):
        c.trial_started(name, 100, ())
    now[0] = 600.0
    assert c.eta() == "32 min"  # no trial finished: the plan less the time gone
    now[0] = 2160.0  # both ICRG fits took 1.2x their plan
    c.trial_finished("icrg 0")
    c.trial_finished("icrg 1")
    assert c.eta() == "14 min"  # 2520 s x 1.2 - 2160 s; the mean per trial would say 36 min
    c.trial_started("dp2t 0", 50, ())
    c.trial_result("dp2t 0", 10, 1.0)
    now[0] = 3600.0  # far past the paced plan: dp2t 0 has done 10 of its 50 steps in 1440 s
    assert c.eta() == "1.6 h"
    c.close()


def test_console_plain_lines_name_each_trial_and_the_eta():
    buf = io.StringIO()
    c = Console(buf, interactive=False, heartbeat=0)
    c.trials_planned(2, 120.0)
    c.trial_started("darkroom_iprl icpo seed 0", 30, ())
    c.trial_result("darkroom_iprl icpo seed 0", 15, 1.25)
    assert "darkroom_iprl icpo seed 0 15/30 val 1.250" in c.status()
    c.trial_started("darkroom_tprl icrg seed 0", 20, ("reward", "values", "policy"))
    c.trial_result("darkroom_tprl icrg seed 0", 10, 2.0, "values")
    assert "darkroom_tprl icrg seed 0 30/60" in c.status()  # stage 2 of 3, step 10 of 20
    c.trial_finished("darkroom_iprl icpo seed 0", "best val loss 1.2000")
    c.trial_failed("darkroom_tprl icrg seed 0", "RuntimeError: boom; traceback: /x/error.txt")
    c.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 4 and "trial started: darkroom_iprl icpo seed 0 (1 of 2)" in lines[0]
    assert "trial finished: darkroom_iprl icpo seed 0 in 0s, best val loss 1.2000 (1/2 done)" in lines[2]
    assert "ERROR: trial FAILED: darkroom_tprl icrg seed 0" in lines[3] and "error.txt" in lines[3]


def test_what_a_process_imports_before_it_needs_it():
    """The studies load without Meta-World or SB3 (the Train controller, a DarkRoom trial's workers and the
    evaluators of other studies never build an environment), and the report logger's process, which runs
    ``jobs/full_sweep.py``'s top level again (multiprocessing's spawn), loads no icprl there."""
    probe = (
        "assert not [m for m in sys.modules if m.startswith('icprl')], 'full_sweep.py top level loaded icprl'\n"
        "import icprl.studies\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'metaworld', 'stable_baselines3', 'mujoco'})\n"
        "assert not heavy, heavy\n"
    )
    p = sweep_probe(probe, run_name="__mp_main__")
    assert p.returncode == 0, p.stderr[-2000:]
