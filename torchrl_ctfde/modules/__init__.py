"""modules of torchrl_ctfde."""
