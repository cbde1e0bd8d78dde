"""Training: one run harness and the algorithms that run on it (the MADDPG family, the IFDS residual search)."""
from torchrl_ctfde.training.algorithm import TrainingAlgorithm
from torchrl_ctfde.training.builders import (
    CONF_DIR,
    Components,
    build_collector,
    build_components,
    build_env,
    compose_config,
    load_train_config,
    policy_spec,
    variant_defaults,
)
from torchrl_ctfde.training.harness import ACTOR_FILE, ALGORITHMS, CHECKPOINT, evaluate_policy, train, train_seeds

__all__ = [
    "ACTOR_FILE",
    "ALGORITHMS",
    "CHECKPOINT",
    "Components",
    "CONF_DIR",
    "TrainingAlgorithm",
    "build_collector",
    "build_components",
    "build_env",
    "compose_config",
    "load_train_config",
    "evaluate_policy",
    "policy_spec",
    "train",
    "train_seeds",
    "variant_defaults",
]
