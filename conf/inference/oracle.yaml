# The true type (perfect inference).
_target_: rp_torchrl.inference.OracleInference
