"""The three presets: ``smoke`` (every stage, tiny), ``laptop`` (2 CPU cores), ``paper`` (appendix G),
and :func:`check`, which cuts any of them down to a few tasks and steps at full per-task size."""

from __future__ import annotations

import dataclasses

from icprl.config.schema import (
    BanditConfig,
    DataConfig,
    EvalConfig,
    ExperimentConfig,
    MetaWorldConfig,
    MetaWorldLengths,
    ModelConfig,
    MWTPRLConfig,
    OnlineConfig,
    SACConfig,
    TPRLConfig,
    TPRLLengths,
    TrainConfig,
    TrainLength,
)


def preset(name: str) -> ExperimentConfig:
    """The named preset: ``smoke`` (tiny, for tests), ``laptop`` (2 CPU cores), ``paper`` (appendix G)."""
    if name == "smoke":
        return ExperimentConfig(
            preset="smoke",
            data=DataConfig(contexts_per_task=6, eval_contexts_per_task=1, calibration_episodes=500, n_shards=2),
            model=ModelConfig(n_layer=1, n_head=2, n_embd=16),
            train=TrainConfig(batch_size=16, max_steps=30, eval_every=15, patience=2),
            eval=EvalConfig(episodes_per_context=1),
            online=OnlineConfig(episodes=2, runs_per_goal=1),
            bandit=BanditConfig(
                n_train=300,
                n_val=30,
                n_test=20,
                n_shards=2,
                model=ModelConfig(n_layer=1, n_head=2, n_embd=16),
                train=TrainConfig(batch_size=16, max_steps=20, eval_every=10, patience=2, icpo_queries=20),
            ),
            metaworld=MetaWorldConfig(
                horizon=20,
                n_tasks=4,
                n_test_tasks=1,
                n_val_tasks=1,
                sac=SACConfig(
                    max_steps=300, eval_every=150, dense_eval_every=150, learning_starts=100, eval_episodes=2
                ),
                contexts_per_task=4,
                eval_contexts_per_task=1,
                queries_per_context=4,
                advantage_samples=4,
                sac_scratch_episodes=15,
                model=ModelConfig(n_layer=1, n_head=2, n_embd=16),
                train=TrainConfig(batch_size=4, max_steps=10, eval_every=5, patience=2, lam=1.0, icpo_queries=10),
                # exercises per-algorithm training: ICPO 12 steps, validated every 4, its last kept
                per_algo=MetaWorldLengths(icpo=TrainLength(max_steps=12, eval_every=4, keep="last")),
            ),
            tprl=TPRLConfig(
                pairs_per_task=4,
                eval_pairs_per_task=2,
                model=ModelConfig(n_layer=1, n_head=2, n_embd=16),
                train=TrainConfig(batch_size=8, max_steps=20, eval_every=10, patience=2),
            ),
            metaworld_tprl=MWTPRLConfig(
                pairs_per_task=4,
                eval_pairs_per_task=1,
                queries_per_context=4,
                model=ModelConfig(n_layer=1, n_head=2, n_embd=16),
                train=TrainConfig(batch_size=4, max_steps=10, eval_every=5, patience=2),
            ),
            seeds=(0,),
            # its fits are seconds long and Train's start-up is 80 % of their trial time (profile.md)
            pack_fits=True,
        )
    if name == "laptop":
        # lr 1e-3 (not the paper's 3e-4, meant for 256-wide models) and the step budget were chosen on
        # the validation (pretraining) tasks' losses and returns, never on the held-out goals.
        return ExperimentConfig(
            preset="laptop",
            train=TrainConfig(lr=1e-3, max_steps=1200, patience=4),
            bandit=BanditConfig(
                algos=("icpo",),
                train=TrainConfig(lr=1e-3, batch_size=32, max_steps=2000, eval_every=200, patience=3),
            ),
            # 28 tasks as the paper's split asks (20 pretraining, 3 validation, 5 held out); SAC trains to
            # convergence (success 0.9 of 10 stochastic episodes, return flat for 3 evaluations) between
            # 15k and 30k steps: about 25k steps at most made every measured task's return plateau
            metaworld=MetaWorldConfig(
                n_tasks=28,
                n_test_tasks=5,
                n_val_tasks=3,
                # retries: the 3 of 28 runs that ended below success 0.9 train once more with seed 1
                # (tasks 4 and 5 then reach 0.93 and 1.00; docs/results.md, "a second seed")
                sac=SACConfig(max_steps=30_000, converge_patience=3, converge_min_steps=15_000, retries=1),
                contexts_per_task=200,
                sac_scratch_episodes=100,
                # the last of 3,000 steps, not the best validation loss's (a step-200-500 checkpoint for
                # ICPO, whose validation loss is miscalibrated): on the validation tasks every method
                # deployed better from it (docs/results.md, "each method's last of 3,000 steps"). Its
                # weights do not depend on eval_every, so validation (the logged curve) runs every 500 steps:
                # at 100 it cost 10 % more trial-seconds (docs/results.md, "validating every 500 steps")
                train=TrainConfig(
                    lr=1e-3, batch_size=32, max_steps=3000, eval_every=500, patience=4, lam=1.0, keep="last"
                ),
            ),
            # 4 x 64 x 2 rather than appendix G's 4 x 32: on the validation tasks the reward estimator's
            # best loss went 0.341 -> 0.314 and its preference accuracy 0.892 -> 0.930 (the paper
            # preset keeps 4 x 32 x 4)
            tprl=TPRLConfig(
                pairs_per_task=100,
                model=ModelConfig(n_embd=64),
                train=TrainConfig(lr=1e-3, batch_size=32, max_steps=1500, eval_every=100, patience=4),
                # ICRG's stages in bf16 where the CPU or GPU computes it natively, DP²T in fp32: on the
                # validation tasks (seeds 0 and 1, an AVX512-BF16 EPYC) ICRG returned 52.7 / 90.8 / 93.5
                # in bf16 against 42.4 / 78.0 / 89.1 in fp32, in 26 min a fit against 33-40; DP²T in
                # bf16 fell on the held-out tasks (docs/results.md)
                per_algo=TPRLLengths(icrg=TrainLength(precision="auto")),
            ),
            metaworld_tprl=MWTPRLConfig(
                pairs_per_task=100,
                train=TrainConfig(lr=1e-3, batch_size=16, max_steps=600, eval_every=100, patience=3),
            ),
        )
    if name == "paper":
        return ExperimentConfig(
            preset="paper",
            data=DataConfig(contexts_per_task=1000, eval_contexts_per_task=10, n_shards=16, queries_per_context=0),
            model=ModelConfig(n_layer=6, n_head=8, n_embd=256),
            train=TrainConfig(batch_size=32, max_steps=100_000, eval_every=1000, patience=10, icpo_queries=0),
            eval=EvalConfig(episodes_per_context=10),
            bandit=BanditConfig(
                n_train=100_000,
                n_val=2000,
                n_test=500,
                n_shards=16,
                dpt_queries=201,
                model=ModelConfig(n_layer=6, n_head=8, n_embd=256),
                train=TrainConfig(batch_size=32, max_steps=100_000, eval_every=1000, patience=10, icpo_queries=0),
            ),
            metaworld=MetaWorldConfig(
                sac=SACConfig(max_steps=150_000, converge_patience=4, converge_min_steps=15_000),
                contexts_per_task=1000,
                eval_contexts_per_task=10,
                queries_per_context=150,
                model=ModelConfig(n_layer=6, n_head=8, n_embd=256),
                train=TrainConfig(
                    batch_size=32, max_steps=100_000, eval_every=1000, patience=10, lam=1.0, icpo_queries=0
                ),
            ),
            tprl=TPRLConfig(
                model=ModelConfig(n_layer=4, n_head=4, n_embd=32),
                train=TrainConfig(batch_size=32, max_steps=100_000, eval_every=1000, patience=10),
            ),
            metaworld_tprl=MWTPRLConfig(
                eval_pairs_per_task=10,
                queries_per_context=150,
                model=ModelConfig(n_layer=8, n_head=8, n_embd=256),
                train=TrainConfig(batch_size=32, lr=3e-4, max_steps=100_000, eval_every=1000, patience=10),
            ),
            seeds=(0, 1, 2, 3, 4),
        )
    raise ValueError(f"unknown preset {name!r}; choose smoke, laptop or paper")


CHECK_PAIR_FRACTION = 0.1
"""Meta-World T-PRL's pretraining pairs per task in :func:`check`, as a fraction of the preset's: its
generation runs about 6 pairs/s on 2 cores (laptop sweep), so the paper's 5000 pairs of the two
pretraining tasks alone would take half an hour. Its rows, bytes and time are extrapolated by 1/0.1."""


CHECK_VAL_ROWS = 256
"""Validation rows each fit of :func:`check` scores (``TrainConfig.val_rows``): a pass costs the same
per row, so the check times 256 and projects the split (the whole splits' passes summed to about
1,120 s over the 12 fits of the check in docs/scale.md, Meta-World T-PRL's ICRG 450 s alone)."""


def check(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` as a check of its own size: every study's data at ``cfg``'s size *per task* (contexts
    or pairs per task, horizons, queries; Meta-World T-PRL at :data:`CHECK_PAIR_FRACTION` of its pairs)
    and its models at full size, but on a few tasks (DarkRoom 4 pretraining + 1 validation + 1
    held-out goal; 1000 + 100 bandit problems and 4 held-out ones; Meta-World 1 + 1 + 1 tasks whose
    SAC experts train for 300 steps), each fit for 2 optimizer steps and one validation pass (of
    :data:`CHECK_VAL_ROWS` rows), and deployed on one context per held-out task and quality for one
    episode, one seed. What it measures (rows, bytes, times, memory) is what the full preset needs per
    task and per step."""
    r = dataclasses.replace
    steps = {"max_steps": 2, "eval_every": 2, "patience": 1, "val_rows": CHECK_VAL_ROWS}
    m, t, mt = cfg.metaworld, cfg.tprl, cfg.metaworld_tprl
    return r(
        cfg,
        preset=f"{cfg.preset}-check",
        env=r(cfg.env, n_tasks=6, n_test_tasks=1),
        data=r(cfg.data, eval_contexts_per_task=1),
        train=r(cfg.train, **steps),
        eval=r(cfg.eval, episodes_per_context=1),
        bandit=r(cfg.bandit, n_train=1000, n_val=100, n_test=4, train=r(cfg.bandit.train, **steps)),
        metaworld=r(
            m,
            n_tasks=3,
            n_test_tasks=1,
            n_val_tasks=1,
            sac=r(m.sac, max_steps=300, eval_every=100, dense_eval_every=100, learning_starts=100, converge_patience=0),
            eval_contexts_per_task=1,
            sac_scratch_episodes=2,
            train=r(m.train, **steps),
        ),
        tprl=r(t, eval_pairs_per_task=1, train=r(t.train, **steps)),
        metaworld_tprl=r(
            mt,
            pairs_per_task=max(1, round(mt.pairs_per_task * CHECK_PAIR_FRACTION)),
            eval_pairs_per_task=1,
            train=r(mt.train, **steps),
        ),
        seeds=cfg.seeds[:1],
    )
