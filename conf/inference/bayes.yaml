# Exact Bayesian posterior over a grid of types from x's observed actions (not in the paper).
_target_: rp_torchrl.inference.BayesInference
grid_step: 0.1          # the grid Theta_grid_step; or give grid_points: [[t1, t2], ...]
grid_points: null
update_every: episode   # episode | step (step needs eval.mode=rollout)
emit: mean              # mean | map
