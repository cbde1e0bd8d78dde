"""evaluation of torchrl_ctfde."""
