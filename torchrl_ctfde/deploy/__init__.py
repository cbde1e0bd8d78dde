"""deploy of torchrl_ctfde."""
