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
  # partner: what agent x really is (docs/partners.md); soft_bellman = docs/game.md's x, the model the
  # inference assumes
  - partner: soft_bellman
  - algo: adaptpool_0.25
  - logger: tensorboard
  - launcher: basic
  - _self_

seed: 0
device: cpu          # cpu | cuda
progress: true       # progress bars (stderr)
rerun: false         # false: a run folder that already holds a finished run of this config is kept as it is
resume: false        # true: continue the killed run in this run folder (hydra.run.dir=<its folder>, or a
                     # sweep's hydra.sweep.dir) from its checkpoints, to the results an uninterrupted run gives
threads: null        # torch CPU threads (null: torch's default). On a busy machine 1 is far faster:
                     # the small batched ops spin against other jobs.
# Tables reused by every run of a sweep (best responses, J/G regret tables) live here.
cache_dir: ${oc.env:RP_TORCHRL_CACHE,${oc.env:HOME}/.cache/rp_torchrl}

hydra:
  callbacks:  # a sweep whose jobs failed ends with exit status 1 and lists them (the others still run)
    failed_jobs:
      _target_: rp_torchrl.run.FailedJobs
  help:  # train.py --help: the groups' options and the main fields' allowed values (rp_torchrl/cli.py)
    template: |
      ${hydra.help.app_name}: train agent y's adaptive policy, then run the paper's test phase.
        python train.py [group=option ...] [key=value ...]      one run -> outputs/<algo>/<time>/
        python train.py -m algo=a,b [key=v1,v2 ...]             a sweep -> outputs/multirun/<time>/

      ${rp_torchrl_help:}

      == The config these choices give (any key can be set: key=value) ==
      $CONFIG
      ${hydra.help.footer}
  run:
    dir: outputs/${algo.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}
  job:
    chdir: false
