# Oracle (the reference): the best response for the true type.
defaults:
  - override /eval@_global_.eval: paper   # one run takes under a minute here
  - override /inference@_global_.inference: oracle
name: oracle
train:
  _target_: rp_torchrl.algos.best_response
