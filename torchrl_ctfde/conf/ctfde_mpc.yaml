# python examples/ctfde_mpc.py algo=<ctpde|ctfde|ctfde_mpc|dec_ddpg> env.n_uavs=6 env.change_interval=15 seed=0
defaults:
  - train_schema
  - env: default
  - algo: ctfde_mpc
  - collector: single
  - experiment: default
  - search: gradient
  - _self_
