# Robust Bayesian posterior over a joint grid of (theta, tau) from x's actions (docs/partners.md): emits the
# posterior mean of theta (its marginal over tau); the marginal over theta is the posterior that
# posterior-reading policies (adaptpool_risk) act on. Optional forgetting for partners that switch type.
_target_: rp_torchrl.inference.bayes_tau.BayesTauInference
grid_step: 0.1          # the theta grid Theta_grid_step; or give grid_points: [[t1, t2], ...]
grid_points: null
taus: null              # the tau grid as a list; null: tau_count values log-spaced from tau_min to tau_max
tau_min: 0.1
tau_max: 10.0
tau_count: 9
hazard: 0.0             # in [0, 1): after each episode the posterior is mixed toward the prior by this much
update_every: episode   # episode | step (step needs eval.mode=rollout)
emit: mean              # mean | map (of the marginal over theta)
posterior: theta        # theta | joint: what posterior-reading policies act on (joint: adaptpool_risk's regrets
                        # are then measured against x at each (theta, tau) of the grid)
