# Soft-Bellman x whose test type k is drawn uniformly from the square [-1, 1]^2, not grid point k:
# one draw per test type from the stream of (seed, k), the same for every algo and run seed (docs/partners.md).
_target_: rp_torchrl.game.partners.OffGridPartner
seed: 0              # the draws' seed (not ${seed}: every run seed meets the same partners)
tau: null            # null: env.tau
