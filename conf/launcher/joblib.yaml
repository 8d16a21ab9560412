# @package _global_
# Parallel local sweeps (hydra-joblib-launcher): python train.py -m launcher=joblib algo=a,b
defaults:
  - override /hydra/launcher: joblib
hydra:
  launcher:
    n_jobs: 2
