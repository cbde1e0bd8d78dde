# CTFDE: each UAV plans from its neighbours, distance-weighted mean-field extended observation, MADDPG, TD(0)
name: ctfde
env_mode: ctfde
mean_field: true
critic: centralised
model_based: false
