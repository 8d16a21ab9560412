# A theta drawn uniformly from Theta for each partner, kept for all its episodes (Rand).
_target_: rp_torchrl.inference.RandomInference
seed: ${seed}
