# A constant theta.
_target_: rp_torchrl.inference.FixedInference
theta: [0.0, 0.0]
