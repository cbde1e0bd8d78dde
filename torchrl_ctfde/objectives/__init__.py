"""objectives of torchrl_ctfde."""
