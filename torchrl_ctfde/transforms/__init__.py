"""transforms of torchrl_ctfde."""
