"""objectives of torchrl_ctfde."""
from torchrl_ctfde.objectives.multistep import (
    AdaptiveHorizon,
    MultiStepDDPGLoss,
    MultiStepModelValueEstimator,
)
from torchrl_ctfde.objectives.world_model_loss import WorldModelLoss, per_sample_model_error

__all__ = [
    "AdaptiveHorizon",
    "MultiStepDDPGLoss",
    "MultiStepModelValueEstimator",
    "WorldModelLoss",
    "per_sample_model_error",
]
