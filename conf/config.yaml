# rp_torchrl: train agent y's adaptive policy (training phase), then run the paper's test phase.
#   python train.py algo=adaptdqn
#   python train.py -m algo=adaptpool_1,adaptpool_0.25,adaptdqn,rand,fixedmm,fixedbest
# One group per swappable part; `python train.py --help` lists them.
defaults:
  - env: gathering
  - algo: adaptpool_0.25
  - inference: mce_irl
  - eval: quick
  - logger: tensorboard
  - launcher: basic
  - _self_

seed: 0
device: cpu          # cpu | cuda
progress: true       # progress bars (stderr)
# Tables reused by every run of a sweep (best responses, J/G regret tables) live here.
cache_dir: ${oc.env:RP_TORCHRL_CACHE,${oc.env:HOME}/.cache/rp_torchrl}

hydra:
  run:
    dir: outputs/${algo.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}
  job:
    chdir: false
