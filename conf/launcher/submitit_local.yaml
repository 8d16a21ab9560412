# @package _global_
# Each job in its own process through submitit, on this machine (hydra-submitit-launcher).
defaults:
  - override /hydra/launcher: submitit_local
hydra:
  launcher:
    timeout_min: 600
    cpus_per_task: 2
    tasks_per_node: 1
    nodes: 1
