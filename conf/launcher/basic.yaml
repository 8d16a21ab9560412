# @package _global_
# Hydra's basic launcher: sweep jobs run one after another in this process.
defaults:
  - override /hydra/launcher: basic
