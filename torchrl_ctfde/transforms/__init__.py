"""Transforms of torchrl_ctfde."""

from torchrl_ctfde.transforms.mean_field import MeanFieldTransform
from torchrl_ctfde.transforms.neighbour_set import NeighbourSetTransform

__all__ = ["MeanFieldTransform", "NeighbourSetTransform"]
