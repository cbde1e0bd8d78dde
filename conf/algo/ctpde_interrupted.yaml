# @package _global_
# Fig. 5 ablation: CTPDE whose planner link is down on half of the steps (the UAV then falls back
# to the UAVs it senses itself), to compare against CTFDE
defaults:
  - /algo/ctpde@algo   # the group's package (this file is global: it also sets env)
algo:
  name: ctpde_interrupted
env:
  planner_dropout: 0.5
