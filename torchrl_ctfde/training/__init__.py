"""Training: builders of the CTPDE / CTFDE / CTFDE-MPC / Dec-DDPG variants and the training loop."""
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
from torchrl_ctfde.training.trainer import ACTOR_FILE, CHECKPOINT, evaluate_policy, train, train_seeds

__all__ = [
    "ACTOR_FILE",
    "CHECKPOINT",
    "Components",
    "CONF_DIR",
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
