# adaptpool_risk: the pool policy (best responses of Theta_eps) of least posterior-expected G-regret,
# sum_k p(theta_k | O) (G_k(pi*_k) - G_k(pi_j)) over the Bayesian posterior's grid.
#   python train.py algo=adaptpool_risk inference=bayes
# The regret table's grid is the inference module's (read from it below); the table is computed
# exactly once and cached in cache_dir, for every run of a sweep.
defaults:
  - override /inference@_global_.inference: bayes
name: adaptpool_risk
rule: risk
eps: 0.25            # candidates: best responses of Theta_eps (0.1: all those of Theta_0.1)
level: 0.99          # minimax: mass of the credible set, in (0, 1]
update_every: episode  # episode | step (step: for a posterior that changes every step, eval.mode=rollout)
train:
  _target_: rp_torchrl.algos.adaptpool_posterior
  rule: ${..rule}
  eps: ${..eps}
  level: ${..level}
  update_every: ${..update_every}
  grid_step: ${oc.select:inference.grid_step,null}
  grid_points: ${oc.select:inference.grid_points,null}
  # inference=bayes_tau inference.posterior=joint: regrets over the (theta, tau) grid (docs/partners.md)
  posterior: ${oc.select:inference.posterior,theta}
  taus: ${oc.select:inference.taus,null}
  tau_min: ${oc.select:inference.tau_min,0.1}
  tau_max: ${oc.select:inference.tau_max,10.0}
  tau_count: ${oc.select:inference.tau_count,9}
