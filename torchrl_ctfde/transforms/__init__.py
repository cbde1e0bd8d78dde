"""Transforms of torchrl_ctfde."""

from torchrl_ctfde.transforms.mean_field import MeanFieldTransform

__all__ = ["MeanFieldTransform"]
