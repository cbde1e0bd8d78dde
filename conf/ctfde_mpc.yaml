# python examples/ctfde_mpc.py algo=<ctpde|ctfde|ctfde_mpc|dec_ddpg|ifds_residual_search> env.n_uavs=6 seed=0
defaults:
  - train_schema
  - env: default
  - algo: ctfde_mpc
  - collector: single
  - experiment: default
  - _self_
