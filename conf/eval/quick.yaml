# A small protocol for a first look (about a minute here): 25 types (Theta_0.5) x 4 runs x 100 episodes.
_target_: rp_torchrl.evaluation.EvalConfig
type_step: 0.5
runs: 4
episodes: 100
mode: exact
score_episodes: all  # all | log | a list of episodes: where the exact mode computes G (inference runs throughout)
shard: null         # I/N: only the I-th of N slices of the test types (a sweep over shards: report merges them)
checkpoint_every: 100  # the exact mode's scoring saves its state (test_phase.pt) every this many episodes
