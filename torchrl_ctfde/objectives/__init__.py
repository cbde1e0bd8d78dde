"""objectives of torchrl_ctfde."""
from torchrl_ctfde.objectives.distillation import ActionDistillationLoss, teacher_labels
from torchrl_ctfde.objectives.multistep import (
    AdaptiveHorizon,
    MultiStepDDPGLoss,
    MultiStepModelValueEstimator,
)
from torchrl_ctfde.objectives.world_model_loss import ObservationRewardModelLoss, per_sample_model_error

__all__ = [
    "ActionDistillationLoss",
    "AdaptiveHorizon",
    "MultiStepDDPGLoss",
    "MultiStepModelValueEstimator",
    "ObservationRewardModelLoss",
    "per_sample_model_error",
    "teacher_labels",
]
