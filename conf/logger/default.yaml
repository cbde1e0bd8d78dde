# TorchRL CSVLogger in the run directory; evaluation on eval_instances fixed validation instances
# (seeds eval_seed...), which also select the actor saved as actor.pt (select_best)
eval_every: 5
eval_instances: 32
eval_seed: 40000
select_best: true
progress: true
plots: true
