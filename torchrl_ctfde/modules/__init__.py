"""Neural modules: the shared-parameter actor, MADDPG/Dec-DDPG critics and the world model."""
from torchrl_ctfde.modules.actor_critic import ConcatLastDim, make_actor, make_critic
from torchrl_ctfde.modules.world_model import JointMLP, WorldModel, world_model_keys

__all__ = ["ConcatLastDim", "JointMLP", "WorldModel", "make_actor", "make_critic", "world_model_keys"]
