# Fig. 5 ablation: CTFDE with the plain (uniform) mean field of Yang et al. (2018)
defaults:
  - ctfde
weighting: uniform
name: ctfde_uniform
