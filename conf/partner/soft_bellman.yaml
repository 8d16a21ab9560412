# Agent x as docs/game.md has it: the soft-Bellman policy of its type, temperature tau (docs/partners.md).
#   python train.py partner.tau=0.3      # a partner more rational than the inference assumes (10: less)
_target_: rp_torchrl.game.partners.SoftBellmanPartner
tau: null            # null: env.tau, the model the inference assumes (today's x, bit for bit); else a number > 0
