# Fig. 5 ablation: CTFDE-MPC with a fixed prediction horizon instead of the adaptive one
defaults:
  - ctfde_mpc
horizon: 5
name: ctfde_mpc_fixed
