# Rand: a type drawn uniformly from Theta per run, and its best response played throughout.
defaults:
  - override /inference: random
name: rand
train:
  _target_: rp_torchrl.algos.best_response
