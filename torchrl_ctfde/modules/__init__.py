"""Neural modules: the shared-parameter actor, MADDPG/Dec-DDPG critics and the world model."""
from torchrl_ctfde.modules.actor_critic import AgentCentricMLP, make_actor, make_critic
from torchrl_ctfde.modules.set_actor import (
    FlatNeighbourSetNet,
    NeighbourSetActor,
    NeighbourSetNet,
    flatten_neighbour_set_input,
    make_neighbour_set_actor,
)
from torchrl_ctfde.modules.shield import ProximityShield
from torchrl_ctfde.modules.world_model import JointMLP, ObservationRewardModel, world_model_keys

__all__ = [
    "AgentCentricMLP", "FlatNeighbourSetNet", "JointMLP", "NeighbourSetActor", "NeighbourSetNet", "ObservationRewardModel",
    "ProximityShield", "flatten_neighbour_set_input", "make_actor", "make_critic", "make_neighbour_set_actor", "world_model_keys",
]
