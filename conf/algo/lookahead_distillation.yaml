# Planner-guided learning: the lookahead (an onboard MPC over the IFDS actions) distilled into the
# CTFDE observation and its 4 nearest neighbours, read by a size-free set actor, by DAgger rounds
# (settings under distill.*); no critic, no world model
name: lookahead_distillation
trainer: lookahead_distillation
env_mode: ctfde
mean_field: true
neighbours: 4
