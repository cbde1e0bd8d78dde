"""planners of torchrl_ctfde."""
