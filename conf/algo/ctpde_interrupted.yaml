# @package _global_
# Fig. 5 ablation: CTPDE whose planner link is down on half of the steps (the UAV then falls back
# to the UAVs it senses itself), to compare against CTFDE
defaults:
  - ctpde
env:
  planner_dropout: 0.5
