# FixedBest: the best response (among those of Theta_0.1) with the least mean J-regret over Theta_0.1.
defaults:
  - override /inference@_global_.inference: fixed   # the policy ignores theta_t: no inference to run
name: fixedbest
train:
  _target_: rp_torchrl.algos.fixed
  criterion: mean
  candidate_step: 0.1
  type_step: 0.1
