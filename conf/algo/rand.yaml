# Rand: a type drawn uniformly from Theta per run, and its best response played throughout.
defaults:
  - override /eval@_global_.eval: paper   # one run takes under a minute here
  - override /inference@_global_.inference: random
name: rand
train:
  _target_: rp_torchrl.algos.best_response
