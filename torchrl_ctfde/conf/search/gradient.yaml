# @package _global_
# The actor follows the critic's action gradient (MADDPG, the paper): search.method null
search:
  method: null
