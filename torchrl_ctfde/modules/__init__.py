"""Neural modules: the shared-parameter actor, MADDPG/Dec-DDPG critics and the world model."""
from torchrl_ctfde.modules.actor_critic import AgentCentricMLP, make_actor, make_critic
from torchrl_ctfde.modules.shield import ProximityShield
from torchrl_ctfde.modules.world_model import JointMLP, ObservationRewardModel, world_model_keys

__all__ = [
    "AgentCentricMLP", "JointMLP", "ObservationRewardModel", "ProximityShield", "make_actor", "make_critic",
    "world_model_keys",
]
