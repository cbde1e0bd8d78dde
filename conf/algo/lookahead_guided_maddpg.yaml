# Planner-guided MADDPG: the lookahead_distillation rounds (distill.*), then MADDPG fine-tuning of the
# distilled neighbour-set actor (finetune.*) with one per-UAV critic over the UAV's own observation and
# neighbour set, the paper's multi-step model-based targets (adaptive N) and Q-filtered cloning
# toward the teacher's labels
name: lookahead_guided_maddpg
trainer: lookahead_guided_maddpg
env_mode: ctfde
mean_field: true
neighbours: 4
critic: local
model_based: true
