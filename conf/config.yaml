# rp_torchrl: train agent y's adaptive policy (training phase), then run the paper's test phase.
#   python train.py algo=adaptdqn
#   python train.py -m algo=adaptpool_1,adaptpool_0.25,adaptdqn,rand,fixedmm,fixedbest
# One group per swappable part; `python train.py --help` lists them.
defaults:
  - env: gathering
  # inference and eval before algo: an algo config may replace them (oracle, rand, adaptpool_risk)
  # with `override /inference@_global_.inference: ...`, which Hydra honours only for a group
  # listed earlier. The command line still wins.
  - inference: mce_irl
  # eval: the paper's protocol where one run of the algo takes under 5 minutes here from an
  # empty cache (oracle, rand: their algo configs select it), else quick (see the README)
  - eval: quick
  - algo: adaptpool_0.25
  - logger: tensorboard
  - launcher: basic
  - _self_

seed: 0
device: cpu          # cpu | cuda
progress: true       # progress bars (stderr)
rerun: false         # false: a run folder that already holds a finished run of this config is kept as it is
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
