"""One frozen, typed configuration tree (the presets are :mod:`icprl.config.presets`).

Every setting of an experiment lives in one :class:`ExperimentConfig`. Models' settings are kept
apart from training's (``ModelConfig`` vs ``TrainConfig``), and nothing crosses a module boundary as
a free-form dict: :func:`to_dict` / :func:`from_dict` are only used to serialise (checkpoints, dataset
manifests, MLflow params) and to hash. The leaves every study shares (the model, training, each
algorithm's own length) are in :mod:`.common` and the SAC experts' settings in :mod:`.sac`; this module
re-exports them, so ``icprl.config.schema.TrainConfig`` still names the class (stored pickles too).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from icprl.config.common import (
    ALGOS,
    NEUTRAL,
    QUALITIES,
    Algo,
    MetaWorldLengths,
    ModelConfig,
    PerAlgo,
    Quality,
    TPRLLengths,
    TrainConfig,
    TrainLength,
    length_problem,
    train_of,
)
from icprl.config.sac import SACConfig

__all__ = [
    "ALGOS", "NEUTRAL", "QUALITIES", "Algo", "BanditConfig", "DataConfig", "EnvConfig", "EvalConfig",
    "ExperimentConfig", "MWTPRLConfig", "MetaWorldConfig", "MetaWorldLengths", "ModelConfig", "OnlineConfig",
    "PerAlgo", "Quality", "SACConfig", "TPRLConfig", "TPRLLengths", "TrackingConfig", "TrainConfig",
    "TrainLength", "length_problem", "train_of",
]  # fmt: skip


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
class MetaWorldConfig(PerAlgo):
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
class TPRLConfig(PerAlgo):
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
class MWTPRLConfig(PerAlgo):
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
