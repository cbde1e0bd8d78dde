# CTFDE-MPC: CTFDE + world model and multi-step value targets with the adaptive horizon of eq. (23)
name: ctfde_mpc
env_mode: ctfde
mean_field: true
weighting: inverse_distance
critic: centralised
model_based: true
horizon: null      # null: adaptive N = clamp(floor(n_base - eps2 F), 1, n_max)
n_base: 6.0
n_max: 5
eps1: 0.25
eps2: 0.66
