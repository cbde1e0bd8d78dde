# Dec-DDPG: independent DDPG per UAV (local critic), no mean field
name: dec_ddpg
env_mode: ctfde
mean_field: false
critic: local
model_based: false
