# @package _global_
# A SLURM cluster (hydra-submitit-launcher): python train.py -m launcher=submitit_slurm hydra.launcher.partition=...
defaults:
  - override /hydra/launcher: submitit_slurm
hydra:
  launcher:
    timeout_min: 600
    cpus_per_task: 4
    tasks_per_node: 1
    nodes: 1
    mem_gb: 16
