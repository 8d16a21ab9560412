# FixedMM: the best response (among those of Theta_0.1) with the least worst-case J-regret over Theta_0.1.
defaults:
  - override /inference@_global_.inference: fixed   # the policy ignores theta_t: no inference to run
name: fixedmm
train:
  _target_: rp_torchrl.algos.fixed
  criterion: minimax
  candidate_step: 0.1
  type_step: 0.1
