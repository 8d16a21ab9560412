# Agent x replayed from a file: JSON lines, one record per episode (docs/partners.md), scored against the
# best response to x's empirical policy. Exact mode only. The packaged example (path: null) holds the 4
# types of Theta_2 x 1 run x 3 episodes:
#   python train.py partner=replay eval.type_step=2 eval.runs=1 eval.episodes=3
_target_: rp_torchrl.game.partners.ReplayPartner
path: null           # a replay file; null: rp_torchrl/data/replay_example.jsonl
