# @package _global_
# The README's main job: the IFDS residual search on U6/V15, about 6 minutes on a 2-core machine
env:
  max_steps: 300
  scenario:
    # the IFDS keeps 0.15 m beyond every contact radius, the margin the tuned constant picks on its
    # own tuning instances, so the constant it is measured against plans with it too
    ifds_margin: 0.15
model:
  # the grid search of the residual's center: a flat top of the grid needs many instances
  tune_instances: 128
search:
  generations: 30
logger:
  eval_instances: 100
