# Oracle (the reference): the best response for the true type.
defaults:
  - override /inference@_global_.inference: oracle
name: oracle
train:
  _target_: rp_torchrl.algos.best_response
