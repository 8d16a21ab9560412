# The paper's sequential MCE-IRL: theta <- clip(theta + eta (mu_hat - mu(theta)), -1, 1) after each episode.
_target_: rp_torchrl.inference.MCEIRLInference
eta: 0.001
