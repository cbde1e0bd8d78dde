# @package _global_
# A linear residual actor around the tuned constant searched by the cross-entropy method
# (torchrl_ctfde.training.actor_search); search.gradient_fraction=0.5 moves half of each
# population by the critic's gradient (CEM-RL)
search:
  method: cem
model:
  actor_head: residual
  actor_cells: []
  # the center, when model.actor_center is not given: 8 tuning instances gave five different
  # constants for seeds 0-4 (benchmarks/README); 32 is what the benchmarks' tuned constant uses
  tune_instances: 32
