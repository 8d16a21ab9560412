# The paper's protocol: 441 test types (Theta_0.1) x 10 runs x 1000 episodes.
_target_: rp_torchrl.evaluation.EvalConfig
type_step: 0.1
runs: 10
episodes: 1000
mode: exact      # exact | rollout
score_episodes: all  # all | log (~50 log-spaced episodes incl. 1, 10, 100, 1000) | [1, 10, ...]; exact mode
shard: null         # I/N: only the I-th of N slices of the test types (a sweep over shards: report merges them)
checkpoint_every: 100  # the exact mode's scoring saves its state (test_phase.pt) every this many episodes
