"""One frozen, typed configuration tree (the presets are :mod:`icprl.config.presets`).

Every setting of an experiment lives in one :class:`ExperimentConfig`. Models' settings are kept
apart from training's (``ModelConfig`` vs ``TrainConfig``), and nothing crosses a module boundary as
a free-form dict: :func:`to_dict` / :func:`from_dict` are only used to serialise (checkpoints, dataset
manifests, MLflow params) and to hash.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Literal

Quality = Literal["low", "medium", "high"]
QUALITIES: tuple[Quality, ...] = ("low", "medium", "high")
Algo = Literal["dpt", "dp2t", "icpo"]
ALGOS: tuple[Algo, ...] = ("dpt", "dp2t", "icpo")
NEUTRAL = "hash_neutral_at_default"
"""Field metadata of a setting added after stores were named by the config's hashes: at its default it
is left out of them (:func:`icprl.config.serde.hash_view`), so adding it renames no dataset and no fit
(its value is still recorded everywhere else: manifests, checkpoints, MLflow params)."""


@dataclass(frozen=True)
class EnvConfig:
    name: str = "darkroom"
    """Environment family, dispatched by :mod:`icprl.tasks.registry` only."""
    size: int = 10
    """DarkRoom: side of the square grid."""
    horizon: int = 100
    """Steps per episode (context trajectories and deployment alike)."""
    n_tasks: int = 100
    """Number of tasks (DarkRoom: goals); the grid has ``size**2`` cells, one goal per cell."""
    n_test_tasks: int = 20
    """Held-out tasks, never used for training, tuning or early stopping."""
    split_seed: int = 0
    """Seed of the fixed train/test task split, independent of every training seed."""
    start: Literal["random", "origin"] = "random"
    """Start state: uniformly random cell (the paper) or (0, 0) (DPT parity)."""


@dataclass(frozen=True)
class DataConfig:
    seed: int = 0
    """Seed of data generation; shards derive their own seeds from it."""
    contexts_per_task: int = 100
    """Pretraining contexts (one trajectory of ``horizon`` steps each) per training task."""
    eval_contexts_per_task: int = 4
    """Deployment contexts per held-out task and quality."""
    val_fraction: float = 0.1
    """Fraction of the pretraining tasks kept apart for validation and early stopping."""
    queries_per_context: int = 26
    """Query states with optimal-action labels per context, query k seeing an evenly spaced prefix
    length from 0 to ``horizon``; 0 means ``horizon + 1`` (every prefix)."""
    target_fractions: tuple[float, float, float] = (0.2, 0.4, 0.8)
    """Return of the low / medium / high behavior policies as a fraction of the optimum."""
    bt_temperature: float = 1.0
    """Bradley-Terry temperature: P(a > a') = sigmoid((A*(s,a) - A*(s,a')) / temperature) (eq. 3)."""
    teacher: str = "stochastic(1)"
    """Who labels every study's pretraining pairs (:mod:`icprl.tasks.teachers`): ``stochastic(r)``,
    ``mistake(eps)``, ``myopic(gamma)`` (T-PRL), ``equal(margin)``, ``skip(threshold)``, composed with ``+``
    (``myopic(0.9)+mistake(0.1)``). The default is the paper's Bradley-Terry labeller."""
    calibration_episodes: int = 4000
    """Episodes simulated per bisection step when calibrating the mixing probability p."""
    n_shards: int = 4
    """Units of parallel work (Ray Data blocks) the generation is split into."""
    online_share: float = field(default=0.0, metadata={NEUTRAL: True})
    """DarkRoom I-PRL: the share of each pretraining task's contexts made the way an online deployment makes
    its own (``online.query = sample2``): both actions of a pair drawn from the behavior mixture, the preferred
    one taken, and the context ``horizon`` steps of two consecutive episodes, so it crosses an episode's
    reset as the online window does. The rest are eq. 2's (a mixture action against a uniform one, one
    episode). Held-out contexts are always eq. 2's. At 0 (the paper) it names no store differently."""


@dataclass(frozen=True)
class ModelConfig:
    """GPT-2 style causal transformer (appendix G)."""

    n_layer: int = 4
    n_head: int = 2
    n_embd: int = 32
    dropout: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 3e-4
    """Adam learning rate (appendix G)."""
    weight_decay: float = 1e-4
    batch_size: int = 64
    max_steps: int = 2000
    """Upper bound on optimiser steps; early stopping usually ends training first."""
    eval_every: int = 100
    """Validation (on held-apart *pretraining* tasks) every this many steps."""
    patience: int = 5
    """Stop after this many validations without improvement; the best checkpoint is kept."""
    keep: Literal["best", "last"] = field(default="best", metadata={NEUTRAL: True})
    """Which step a fit keeps: the best validation loss's, stopping early after ``patience`` validations
    without improvement (default), or the last of ``max_steps`` (validation every ``eval_every`` steps is
    still logged; no early stop). Meta-World I-PRL keeps its last: ICPO's validation loss there is
    miscalibrated, and all three methods deployed better from their last step (docs/results.md)."""
    val_rows: int = field(default=0, metadata={NEUTRAL: True})
    """Score at most this many rows of the validation split per validation, evenly spaced through it
    (0: every row, the default; at 0 it leaves fit names unchanged). The paper check (``--check``) sets
    256: a pass costs the same per row, and the check projects the whole split's pass from them
    (``val_seconds_full``)."""
    beta: float = 1.0
    """ICPO inverse temperature beta (eq. 9)."""
    lam: float = 0.1
    """ICPO lambda scaling the non-preferred log-probability (eq. 9; appendix L)."""
    icpo_query_mask: Literal["leave_one_out", "prefix"] = "prefix"
    """Which context steps an ICPO query state s_h sees: the steps before h (default), or all but h.
    ``leave_one_out`` leaks the label: step h+1's token holds s_{h+1}, the result of the preferred action."""
    icpo_queries: int = 50
    """Context steps scored per ICPO training batch (a random subset); 0 scores all of them."""
    grad_clip: float = 1.0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Chosen once by :func:`icprl.runtime.cluster.resolve_device`."""
    num_workers: int = 1
    """Ray Train workers per fit (at least 1: Train's in-process local mode, 0, cannot run inside a
    Tune trial, where ``ray.train.get_context`` raises; measured with ray 2.60)."""
    cpus_per_worker: float = 1.0
    """CPUs each Train worker books (fractions let several small fits share a core; measured on the
    smoke sweep on 2 cores, 0.5 did not help: a fit's ~40 s of process start-up is CPU-bound)."""
    torch_threads: int = 1
    """Intra-op threads per training worker (CPU)."""
    precision: Literal["fp32", "bf16", "auto"] = "fp32"
    """``bf16``: each step's forward pass and loss (and validation's) under ``torch.autocast`` in
    bfloat16; weights, gradients and the optimizer stay fp32, so do checkpoints and deployment.
    ``auto``: bf16 where the device computes it natively (CUDA, or a CPU with AVX512-BF16 or AMX-BF16),
    fp32 elsewhere; a fit reports which as ``bf16`` (1 or 0), so its MLflow run shows it.
    Measured on one core with AMX-BF16 (``python -m icprl.app.bench``, our DarkRoom model, batch 32):
    x0.5 at 4 x 32 (the laptop size), x0.97 at 4 x 64, x1.19 at 4 x 128, x1.3-1.6 at 6 x 256 (paper).
    On a CPU without AVX512-BF16 or AMX autocast emulates bf16: x0.035 at the paper size on a 2-core AVX2
    EPYC (77 s a step against 2.7 s), so a fit warns there (``icprl.pretrain.fit.native_bf16``)."""


@dataclass(frozen=True)
class EvalConfig:
    episodes_per_context: int = 4
    """Deployment episodes from random start states per deployment context."""
    action_selection: Literal["sample", "greedy"] = "greedy"
    """Take the argmax of T(a|s, D), or sample from it (appendix H's wording)."""
    teacher: str = ""
    """Who labels the deployment contexts of every study (as ``data.teacher``); empty: ``data.teacher``.
    Fits do not depend on it: a sweep varying only this deploys the same fits on other contexts."""
    split: Literal["test", "val"] = "test"
    """Which tasks every deployment and table of the sweep uses: ``test``, the held-out tasks, or ``val``,
    the validation tasks, for choosing settings without touching the held-out ones (``--eval-split
    validation``; the studies that support it list ``val`` in their ``eval_splits``). Fits do not depend on it."""
    action_gain: float = field(default=1.0, metadata={NEUTRAL: True})
    """Meta-World deployments only: each mean action is multiplied by this, then clipped to the action box
    [-1, 1]. 1: as the policy gives it (the paper's). A diagnostic of the mean action's length (ICPO's is
    half DP²T's, docs/results.md), to be chosen on the validation tasks. Fits do not depend on it."""


@dataclass(frozen=True)
class OnlineConfig:
    """Online deployment of the DarkRoom I-PRL fits (study ``darkroom_iprl_online``, #20;
    :mod:`icprl.deploy.online`): the context starts empty and fills with the agent's own steps."""

    episodes: int = 20
    """K: episodes per held-out goal, the context carried over (a window of the last ``env.horizon`` steps)."""
    query: str = "sample2"
    """Which pair the agent asks about: sample2, top2, policy_vs_uniform, context_bootstrap."""
    queries_per_episode: int = -1
    """Queries in each episode (its first steps); -1: every step. Without one the agent acts greedily
    and adds nothing to its context."""
    query_budget: int = -1
    """Queries over all K episodes; -1: no limit beyond ``queries_per_episode``."""
    runs_per_goal: int = 2
    """Independent online deployments per held-out goal (their own start states and teacher draws)."""
    tprl_pairs: str = field(default="consecutive", metadata={NEUTRAL: True})
    """T-PRL online (``darkroom_tprl_online``) only: which two episodes the teacher compares.
    ``consecutive``: every two new episodes (one query per two); ``incumbent``: each new episode against
    the best so far, the preferred one kept (one query per episode from the second)."""


@dataclass(frozen=True)
class BanditConfig:
    """The dueling-bandit study (appendix K.1): problems, data, and its own model and training."""

    n_arms: int = 20
    dim: int = 10
    horizon: int = 200
    n_train: int = 20_000
    """Pretraining problems, one uniform context each (the paper: 100k)."""
    n_val: int = 1000
    """Pretraining problems kept apart for validation and early stopping."""
    n_test: int = 200
    """Held-out problems; each gets one context of every kind (uniform, Dirichlet, DTS)."""
    feature_seed: int = 0
    """Seed of the arm features shared by every problem."""
    problem_seed: int = 0
    """Seed of the problem draws (pretraining and held-out come from separate streams)."""
    data_seed: int = 0
    dts_alpha: float = 0.51
    """DTS exploration parameter alpha (Wu & Liu, 2016)."""
    n_shards: int = 4
    dpt_queries: int = 26
    """DPT oracle: optimal-arm queries per context at evenly spaced prefixes."""
    algos: tuple[str, ...] = ("icpo", "dpt")
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(lr=1e-3, max_steps=1500, patience=4))


@dataclass(frozen=True)
class SACConfig:
    """Stable-Baselines3 SAC for the per-task Meta-World experts (SB3 defaults unless stated).

    Width, batch, learning rate and warm-up are not SB3's defaults ([256, 256], 256, 3e-4, 100): on
    reach-v3 here the defaults first succeeded at about 40k steps at 76-88 steps/s, these at 4-8k
    at 97-109 steps/s (docs/results.md, "SAC experts for Meta-World reach")."""

    max_steps: int = 150_000
    """Environment steps at most (the ``paper`` preset: 1000 episodes of 150 steps)."""
    eval_every: int = 1000
    """Evaluate the policy and snapshot the actor every this many steps (after ``dense_eval_until``)."""
    dense_eval_every: int = 500
    """... and every this many steps up to ``dense_eval_until``: the low-quality snapshots (20 % of the
    converged return) lie in the first few thousand steps."""
    dense_eval_until: int = 5000
    eval_episodes: int = 10
    """Stochastic episodes per evaluation: a snapshot's return is their mean (contexts sample the
    behavior policies), and the converged return is the mean of the last three evaluations."""
    converge_patience: int = 0
    """0: train for ``max_steps``. Otherwise stop once the evaluated return has not improved by more
    than ``converge_tol`` (relative) for this many evaluations in a row *and* each had a success rate
    of at least ``converge_success``."""
    converge_tol: float = 0.02
    converge_success: float = 0.9
    converge_min_steps: int = 0
    """No convergence before this many steps: reach's success comes well before its return's plateau
    (one task succeeded at 10k steps with return 880 and plateaued at 1350 from 16k)."""
    best_window: int = 3
    """A run with a convergence criterion (``converge_patience`` > 0) that reaches ``max_steps``
    without meeting it keeps the networks at the end of its best window of this many evaluations in a
    row (the highest mean success, then the highest mean return) instead of its last: SAC on reach can
    succeed and then drift a few cm off the goal (docs/results.md, "best window"). The converged
    return is that window's mean, and the behavior snapshots come from before its end. 0: keep the
    last. Runs without a criterion (``converge_patience`` = 0, a fixed budget) keep their last."""
    learning_rate: float = 1e-3
    final_learning_rate: float = field(default=0.0, metadata={NEUTRAL: True})
    """0: a constant ``learning_rate``. Otherwise the learning rate falls linearly from
    ``learning_rate`` at step 0 to this at ``max_steps`` (set for each training chunk, between
    evaluations), so that a run that has found the goal drifts less off it."""
    batch_size: int = 128
    buffer_size: int = 1_000_000
    learning_starts: int = 1500
    """Uniform random actions for this many steps before the first update (10 episodes of 150)."""
    net_arch: tuple[int, ...] = (128, 128)
    train_freq: int = 1
    """Environment steps between updates (SB3's ``train_freq``; ``gradient_steps`` updates each)."""
    gradient_steps: int = 1
    fused_adam: bool = True
    """Adam's fused kernel for the actor and critic: 7.8 ms per SAC step on a CPU core instead of 9.0
    (the same update up to rounding)."""
    refine_every: int = 100
    """Where the return jumped past a snapshot's target between two evaluations, branch training from
    the evaluation before the jump and evaluate every this many steps until it passes the target
    (reach's return can climb from 40 % to 90 % of the converged return within 500 steps). 0: off."""
    refine_tol: float = 0.05
    """... for snapshots further than this (a fraction of the converged return) from their target."""
    seed: int = 0
    retries: int = field(default=0, metadata={NEUTRAL: True})
    """A run whose kept networks succeed less than ``converge_success`` of the time (the mean of its
    last, or best, window) is trained again from scratch with the next seed (``seed + 1``, ...), up to
    this many times; the expert is the attempt with the highest success, then return. Attempt 0 is the
    expert of the same settings without retries, so turning this on reuses every cached expert and
    trains only the retries. SAC from scratch (the baseline) is always attempt 0."""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """SB3's device. Small MLPs at batch 128 run faster on a CPU core than on a GPU; ``auto`` takes CUDA."""
    gpus_per_expert: float = 0.0
    """Ray GPU share of each expert actor (set with ``device: cuda`` on GPU nodes)."""
    max_actors: int = 0
    """Expert actors alive at once; 0 = one per CPU of the cluster now (a local Ray: its cores)."""

    def problem(self, prefix: str = "sac.") -> str | None:
        """The first setting an expert cannot train with, as one line naming ``prefix + field``, or None
        (the CLI asks before Ray starts; ``train_expert`` before it trains)."""
        for key in ("eval_every", "dense_eval_every", "eval_episodes"):
            if getattr(self, key) < 1:
                return f"{prefix}{key} = {getattr(self, key)}: must be >= 1"
        if not 0 <= self.final_learning_rate <= self.learning_rate:
            return (
                f"{prefix}final_learning_rate = {self.final_learning_rate}: must be 0 (off) or in "
                f"(0, {prefix}learning_rate = {self.learning_rate}]"
            )
        if self.best_window < 0:
            return f"{prefix}best_window = {self.best_window}: must be >= 0"
        if self.retries < 0:
            return f"{prefix}retries = {self.retries}: must be >= 0"
        if self.refine_every < 0 or self.refine_tol < 0:
            return f"{prefix}refine_every = {self.refine_every}, refine_tol = {self.refine_tol}: must be >= 0"
        if self.refine_every and self.buffer_size < self.max_steps:
            return (
                f"{prefix}buffer_size = {self.buffer_size} is below max_steps = {self.max_steps}: snapshot "
                f"refinement rewinds the replay buffer, which must never wrap (set {prefix}refine_every=0)"
            )
        return None


@dataclass(frozen=True)
class TrainLength:
    """How long one algorithm trains, which step it keeps and in what precision, where it differs from
    its study's shared ``train`` (0 or empty: the shared value)."""

    max_steps: int = 0
    eval_every: int = 0
    patience: int = 0
    keep: Literal["", "best", "last"] = ""
    precision: Literal["", "fp32", "bf16", "auto"] = field(default="", metadata={NEUTRAL: True})
    """As ``TrainConfig.precision``, for this algorithm's fits only."""


def train_of(train: TrainConfig, own: TrainLength | None) -> TrainConfig:
    """``train`` with ``own``'s non-zero, non-empty entries (None: ``train`` itself)."""
    if own is None:
        return train
    changes = {f.name: getattr(own, f.name) for f in fields(own) if getattr(own, f.name)}
    return replace(train, **changes) if changes else train


def length_problem(per_algo: object, prefix: str) -> str | None:
    """The first entry of a ``per_algo`` section (at ``prefix``, e.g. ``"tprl.per_algo."``) no fit can
    train with, as one line naming it, or None."""
    section = prefix.removesuffix("per_algo.").rstrip(".")
    for f in fields(per_algo):  # type: ignore[arg-type]
        own = getattr(per_algo, f.name)
        for key in (g.name for g in fields(own) if g.type == "int"):
            if getattr(own, key) < 0:
                return f"{prefix}{f.name}.{key} = {getattr(own, key)}: must be >= 1, or 0 for {section}.train's"
    return None


@dataclass(frozen=True)
class MetaWorldLengths:
    """Each Meta-World I-PRL algorithm's own :class:`TrainLength` (chosen on the validation tasks:
    docs/results.md)."""

    dpt: TrainLength = field(default_factory=TrainLength)
    dp2t: TrainLength = field(default_factory=TrainLength)
    icpo: TrainLength = field(default_factory=TrainLength)


class _PerAlgo:
    """``train_of`` of a section with ``train`` and ``per_algo`` (Meta-World I-PRL, both T-PRL studies)."""

    train: TrainConfig
    per_algo: MetaWorldLengths | TPRLLengths

    def train_of(self, algo: str) -> TrainConfig:
        """The training ``algo``'s fits run: ``train`` with ``algo``'s non-zero :attr:`per_algo` entries."""
        return train_of(self.train, getattr(self.per_algo, algo, None))


@dataclass(frozen=True)
class MetaWorldConfig(_PerAlgo):
    """The Meta-World reach I-PRL study (appendices D-F): tasks, experts, data, model and training."""

    env_name: str = "reach-v3"
    horizon: int = 150
    n_tasks: int = 50
    """Tasks drawn from ML1's 50 training goals (seeded by ``split_seed``)."""
    n_test_tasks: int = 5
    """Held-out tasks, never used for training, tuning or early stopping."""
    n_val_tasks: int = 4
    """Pretraining tasks kept apart for validation and early stopping."""
    split_seed: int = 0
    sac: SACConfig = field(default_factory=SACConfig)
    checkpoint_fractions: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.8)
    """Snapshots kept per expert, chosen by measured return as these fractions of the converged return."""
    pair_fractions: tuple[float, float] = (0.2, 0.8)
    """I-PRL pretraining: each step one action from each of these two checkpoints (appendix F)."""
    quality_fractions: tuple[float, float, float] = (0.2, 0.4, 0.8)
    """Deployment contexts of low / medium / high quality: both actions of every pair from this checkpoint."""
    advantage_samples: int = 32
    """Monte-Carlo actions from the converged policy for E_{a'~pi}[Q(s, a')] in A*(s, a)."""
    bt_temperature: float = 1.0
    """P(a > a') = sigmoid((A*(s,a) - A*(s,a')) / temperature)."""
    contexts_per_task: int = 1000
    eval_contexts_per_task: int = 3
    """Deployment contexts per held-out task and quality (each deployed for one episode)."""
    queries_per_context: int = 16
    """Query states (from another trajectory of the same task) with the expert's action, for DPT/DP²T."""
    data_seed: int = 0
    reward_scale: float = 0.1
    """Rewards enter DPT's context tokens multiplied by this (reach-v3 rewards lie in [0, 10])."""
    policy_obs: Literal["proprio", "all", "goal_visible"] = "proprio"
    """What the transformer policies see of each observation: only the hand
    (:data:`icprl.tasks.metaworld_reach.PROPRIO`), everything but the goal (``all``), or everything with
    the goal (``goal_visible``: appendix D's literal observation, an ablation that shows how much of a
    return is reading the goal rather than learning it in context). The object's position is fixed per
    task and irrelevant to reach, so it identifies pretraining tasks without saying anything about the goal."""
    sac_scratch_episodes: int = 1000
    """SAC-from-scratch baseline: the best evaluated snapshot of the held-out task's SAC run within
    this many episodes (section 7); must not exceed ``sac.max_steps / horizon``."""
    gamma: float = 0.1
    """Fixed variance of the Gaussian policy N(a; T(s, D), gamma I) (eq. 11 and the DPT likelihood)."""
    algos: tuple[str, ...] = ("dpt", "dp2t", "icpo")
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(lam=1.0, icpo_queries=50))
    """ICPO's ``lam`` scales the *preferred* squared distance here (appendix L, Meta-World)."""
    per_algo: MetaWorldLengths = field(default_factory=MetaWorldLengths, metadata={NEUTRAL: True})
    """Training length and kept step of each algorithm where it differs from ``train``
    (``metaworld.per_algo.icpo.max_steps=3000``). A fit is named by the training it gets
    (:func:`icprl.config.serde.one_fit` folds its algorithm's entry into ``train``), so the same fit
    set through ``train`` or here is one fit, and one algorithm's entry renames no other's fits."""

    def length_problem(self, prefix: str = "metaworld.per_algo.") -> str | None:
        """The first :attr:`per_algo` entry no fit can train with, as one line naming it, or None."""
        return length_problem(self.per_algo, prefix)


@dataclass(frozen=True)
class TPRLLengths:
    """Each T-PRL algorithm's own :class:`TrainLength` (ICRG's three stages share its entry)."""

    dp2t: TrainLength = field(default_factory=TrainLength)
    icrg: TrainLength = field(default_factory=TrainLength)


@dataclass(frozen=True)
class TPRLConfig(_PerAlgo):
    """The DarkRoom T-PRL study (section 6.2, appendices F, H, J): trajectory-pair contexts, ICRG
    (in-context reward estimator + DIT) and DP²T. Tasks, horizon and behavior mixtures are ``env`` and
    ``data``'s (the I-PRL study's calibration)."""

    pairs_per_task: int = 5000
    """Pretraining trajectory pairs per task (appendix F)."""
    eval_pairs_per_task: int = 4
    """Deployment pairs per held-out task and quality."""
    bt_temperature: float = 1.0
    """P(tau1 > tau2) = sigmoid((R(tau1) - R(tau2)) / temperature) on true returns (eq. 4)."""
    discount: float = 0.95
    """gamma of DIT's in-trajectory returns-to-go (eq. 12)."""
    eta: float = 2.0
    """DIT's temperature: weights exp(A / eta) (eq. 14); the paper gives no value. 2.0 was chosen on
    the validation goals (laptop, seed 0, gauged rewards: returns 36.0 / 38.4 / 1.7 at eta 0.5,
    49.1 / 81.4 / 83.3 at 1.0, 76.4 / 93.1 / 94.6 at 2.0)."""
    weight_clip: float = 20.0
    """DIT weights are normalised to mean 1 over each batch, then clipped at this value."""
    resample_contexts: bool = True
    """Eq. 10: every scored pair of every batch is conditioned on a freshly drawn other pair of its
    task (False: always the same partner row, ``same_task_partners``)."""
    reward_gauge: Literal["pair", "none"] = "pair"
    """The rewards DIT trains and deploys on: R_psi's minus their mean over the conditioning pair's own
    steps (``"pair"``; eq. 10 fixes them only up to a constant per context), or as R_psi gives them
    (``"none"``, the paper's literal reading)."""
    queries_per_context: int = 26
    """DP²T: query states with optimal actions per pair."""
    algos: tuple[str, ...] = ("dp2t", "icrg")
    model: ModelConfig = field(default_factory=ModelConfig)
    """Every T-PRL transformer (reward estimator, Q, V, policies): appendix G's 4 x 32 x 4 for DarkRoom."""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(lr=1e-3, max_steps=1200, patience=4))
    """Each of ICRG's stages (reward, values, policy) and DP²T train with these settings, but for
    their ``per_algo`` entries."""
    per_algo: TPRLLengths = field(default_factory=TPRLLengths, metadata={NEUTRAL: True})
    """Training of each algorithm where it differs from ``train`` (``tprl.per_algo.icrg.precision=bf16``);
    folded into ``train`` to name its fits, as ``metaworld.per_algo``."""


@dataclass(frozen=True)
class MWTPRLConfig(_PerAlgo):
    """The Meta-World reach T-PRL study (section 7, appendices F, H, J): pairs of rollouts of each
    task's 50 %-return SAC checkpoint, labelled by Bradley-Terry on their true returns; ICRG and DP²T.
    Tasks, split, experts, horizon and what the policies see are ``metaworld``'s (the experts are
    shared with the I-PRL study)."""

    pair_fraction: float = 0.5
    """Pretraining pairs: both trajectories from this checkpoint (appendix F); one of
    ``metaworld.checkpoint_fractions``."""
    pairs_per_task: int = 5000
    eval_pairs_per_task: int = 3
    """Deployment pairs per held-out task and quality (``metaworld.quality_fractions``' checkpoints)."""
    bt_temperature: float = 1.0
    """P(tau1 > tau2) = sigmoid((R(tau1) - R(tau2)) / temperature) on true returns (eq. 4)."""
    discount: float = 0.95
    """gamma of DIT's in-trajectory returns-to-go (eq. 12)."""
    eta: float = 1.0
    """DIT's temperature: weights exp(A / eta) (eq. 14)."""
    weight_clip: float = 20.0
    """DIT weights are normalised to mean 1 over each batch, then clipped at this value."""
    resample_contexts: bool = True
    """Eq. 10: every scored pair of every batch is conditioned on a freshly drawn other pair of its
    task (False: always the same partner row)."""
    reward_gauge: Literal["pair", "none"] = "none"
    """As ``tprl.reward_gauge``; ``"none"`` here until it is measured on Meta-World (the README's
    Meta-World T-PRL figures were taken without it)."""
    queries_per_context: int = 16
    """DP²T: query states (from another trajectory of the task) with the converged expert's action."""
    gamma: float = 0.1
    """Fixed variance of the Gaussian policies N(a; T(s, D), gamma I) (DP²T's and DIT's likelihoods)."""
    reward_scale: float = 1.0
    """Estimated rewards enter the DIT policy's context tokens multiplied by this."""
    algos: tuple[str, ...] = ("dp2t", "icrg")
    model: ModelConfig = field(default_factory=ModelConfig)
    """Every transformer of the study (reward estimator, Q, V, policies); appendix G: 8 x 256 x 8."""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(lr=1e-3, max_steps=1000, patience=4))
    """Each of ICRG's stages (reward, values, policy) and DP²T train with these settings, but for
    their ``per_algo`` entries."""
    per_algo: TPRLLengths = field(default_factory=TPRLLengths, metadata={NEUTRAL: True})
    """Training of each algorithm where it differs from ``train`` (``metaworld_tprl.per_algo.icrg.precision=bf16``);
    folded into ``train`` to name its fits, as ``metaworld.per_algo``."""


@dataclass(frozen=True)
class TrackingConfig:
    tracking_uri: str = "sqlite:///mlflow.db"
    """MLflow store or server; the default is MLflow's local SQLite store in the working directory."""
    experiment: str = "icprl"
    """The one MLflow experiment of every study, so nesting shows sweep -> study -> trial runs; studies
    are told apart by the tag ``study`` (``darkroom_iprl``, ...)."""


@dataclass(frozen=True)
class ExperimentConfig:
    preset: str = "laptop"
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    bandit: BanditConfig = field(default_factory=BanditConfig)
    metaworld: MetaWorldConfig = field(default_factory=MetaWorldConfig)
    tprl: TPRLConfig = field(default_factory=TPRLConfig)
    metaworld_tprl: MWTPRLConfig = field(default_factory=MWTPRLConfig)
    algos: tuple[str, ...] = ALGOS
    seeds: tuple[int, ...] = (0, 1, 2)
    """Pretraining seeds; results are reported over tasks and these seeds."""
    storage: str = "icprl_store"
    """Root for datasets, checkpoints and Ray results (a shared path on a cluster)."""
    pack_fits: bool = False
    """Run a sweep's fits in one trial: one TorchTrainer that trains them in turn on one worker group, so
    Train's start-up (about 16 s of CPU a fit, docs/architecture.md) is paid once, and their evaluations
    side by side. For sweeps of many short fits (the smoke preset); the results are the same."""
