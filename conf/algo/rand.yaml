# Rand: a type drawn uniformly from Theta per run, and its best response played throughout.
defaults:
  - override /inference@_global_.inference: random
name: rand
train:
  _target_: rp_torchrl.algos.best_response
