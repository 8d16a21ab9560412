# Agent x plays the optimal action of its own MDP M^x(theta) (ties: the lowest action), and with
# probability epsilon a uniformly random one (docs/partners.md).
_target_: rp_torchrl.game.partners.EpsilonOptimalPartner
epsilon: 0.1         # in [0, 1]
