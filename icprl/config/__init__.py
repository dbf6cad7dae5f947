"""The typed configuration tree (:mod:`.schema`), its presets (:mod:`.presets`), its plain-data
forms (:mod:`.serde`), ``--set`` parsing (:mod:`.settings`) and where results go (:mod:`.locations`).
The bottom layer: it imports nothing else of icprl."""

from icprl.config.presets import preset
from icprl.config.schema import (
    ALGOS,
    QUALITIES,
    Algo,
    BanditConfig,
    DataConfig,
    EnvConfig,
    EvalConfig,
    ExperimentConfig,
    MetaWorldConfig,
    ModelConfig,
    MWTPRLConfig,
    OnlineConfig,
    Quality,
    SACConfig,
    TPRLConfig,
    TPRLLengths,
    TrackingConfig,
    TrainConfig,
    TrainLength,
    length_problem,
)
from icprl.config.serde import (
    config_hash,
    field_at,
    fit_config,
    fit_train,
    flatten,
    from_dict,
    hash_view,
    one_fit,
    override,
    to_dict,
)

__all__ = [
    "ALGOS", "QUALITIES", "Algo", "BanditConfig", "DataConfig", "EnvConfig", "EvalConfig", "ExperimentConfig",
    "MWTPRLConfig", "MetaWorldConfig", "ModelConfig", "OnlineConfig", "Quality", "SACConfig", "TPRLConfig",
    "TPRLLengths", "TrackingConfig", "TrainConfig", "TrainLength", "config_hash", "field_at", "length_problem",
    "fit_config", "fit_train", "flatten", "from_dict", "hash_view", "one_fit", "override", "preset", "to_dict",
]  # fmt: skip
