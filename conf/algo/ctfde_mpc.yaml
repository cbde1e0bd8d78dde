# CTFDE-MPC: CTFDE + world model and multi-step value targets with the adaptive horizon of eq. (23)
# (horizon null: N = clamp(floor(n_base - eps2 F), 1, n_max), the constants in AlgoConfig)
name: ctfde_mpc
env_mode: ctfde
mean_field: true
critic: centralised
model_based: true
