# Soft-Bellman x whose type changes once within a run, to another grid point drawn uniformly: at a fixed
# episode, or after a geometric time (hazard per episode). Give exactly one of the two (docs/partners.md).
# Scored per segment: each episode against the best response to the table x plays then.
_target_: rp_torchrl.game.partners.SwitchingPartner
switch_episode: 50   # the first episode of the new type (an integer >= 2), or null with a hazard
hazard: null         # in (0, 1): the switch comes after each episode with this probability
seed: 0              # the draws' seed (the new types and the switch times)
tau: null            # null: env.tau
