# rp_torchrl: train agent y's adaptive policy (training phase), then run the paper's test phase.
#   python train.py algo=adaptdqn
#   python train.py -m algo=adaptpool_1,adaptpool_0.25,adaptdqn,rand,fixedmm,fixedbest
# One group per swappable part; `python train.py --help` lists them.
defaults:
  - env: gathering
  # inference before algo: an algo config may replace it (oracle, rand, adaptpool_risk) with
  # `override /inference@_global_.inference: ...`, which Hydra honours only for a group listed earlier
  - inference: mce_irl
  - algo: adaptpool_0.25
  - eval: quick
  - logger: tensorboard
  - launcher: basic
  - _self_

seed: 0
device: cpu          # cpu | cuda
progress: true       # progress bars (stderr)
threads: null        # torch CPU threads (null: torch's default). On a busy machine 1 is far faster:
                     # the small batched ops spin against other jobs.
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
