# @package _global_
# A linear residual actor around the tuned constant searched by the cross-entropy method
# (torchrl_ctfde.training.actor_search); search.gradient_fraction=0.5 moves half of each
# population by the critic's gradient (CEM-RL)
search:
  method: cem
  # CMA-ES's log weights over the best half of 32 candidates, each flown on 32 instances (the env
  # steps of 16 x 64), drawn in mirrored pairs: five seeds of 60 generations without the IFDS
  # margin below, +3.8% +- 1.1% over the tuned constant, 3% or more in every seed; equal weights
  # over the best 4 of 16 x 64: +2.6% +- 0.8%, one seed at 3% (benchmarks/README,
  # "Recombination weights")
  weights: log
  population: 32
  instances: 32
  elite: 16
  mirrored: true
env:
  scenario:
    # the IFDS keeps 0.15 m beyond every contact radius: the margin by which the tuned constant
    # scores best on its 32 tuning instances (0 / 0.05 / 0.1 / 0.15 / 0.2: -57.04 / -56.25 /
    # -55.61 / -55.29 / -55.64), so the constant the actor is measured against plans with it too;
    # five seeds: no contact on the 100 held-out instances (0.10 per instance at 0), +3.0% over the
    # constant tuned at 0.15, three seeds at 3%; with search.population=64 search.elite=32 (twice
    # the env steps, so not the main job's): +4.5%, every seed at 3% or more, no contact, 100%
    # success (benchmarks/README, "ifds_margin.py")
    ifds_margin: 0.15
model:
  actor_head: residual
  actor_cells: []
  # the center when model.actor_center is not given (the grid search of actor_init=tuned): the top
  # of the grid is flat (its best 8 constants within 1 per UAV on 32 instances), so few instances
  # pick different constants (8: five in seeds 0-4; 32: seed 0 finds (1.55, 2.275, 0.1), around
  # which the search ends below the benchmarks' constant); 128 (about 2 min) find the benchmarks'
  # (0.825, 3, 3) in seed 0. model.actor_center=[...] fixes it (the benchmarks: [0.825,3.0,3.0])
  tune_instances: 128
