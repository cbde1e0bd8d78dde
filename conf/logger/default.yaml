# TorchRL CSVLogger in the run directory; evaluation on eval_instances fixed held-out instances
exp_name: train
eval_every: 5
eval_instances: 32
eval_seed: 10000
checkpoint_every: 5
progress: true
plots: true
