# CTPDE: centralised planner (every UAV's position), no mean field, MADDPG (centralised critic), TD(0)
name: ctpde
env_mode: ctpde
mean_field: false
critic: centralised
model_based: false
