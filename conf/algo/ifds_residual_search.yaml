# IFDS residual search: a linear residual around the tuned constant IFDS action, searched by the
# cross-entropy method (settings under search.*); no critic, no world model
name: ifds_residual_search
trainer: residual_search
env_mode: ctfde
mean_field: true
