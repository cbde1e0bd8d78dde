# @package _global_
# A linear residual actor around the tuned constant searched by the cross-entropy method
# (torchrl_ctfde.training.actor_search); search.gradient_fraction=0.5 moves half of each
# population by the critic's gradient (CEM-RL)
search:
  method: cem
model:
  actor_head: residual
  actor_cells: []
  # the center when model.actor_center is not given (the grid search of actor_init=tuned): with 8
  # instances seeds 0-4 found five different constants, with 32 (about 30 s) seeds 0 and 4 still
  # differ; give model.actor_center=[...] for a fixed one (the benchmarks: [0.825,3.0,3.0])
  tune_instances: 32
