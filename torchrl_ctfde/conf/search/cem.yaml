# @package _global_
# CEM-RL (torchrl_ctfde.training.actor_search): a linear residual actor around the tuned constant,
# searched by the cross-entropy method, half of each population moved by the critic's gradient
search:
  method: cem
model:
  actor_head: residual
  actor_cells: []
