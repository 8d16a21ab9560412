"""Training phases that learn agent y's policy: AdaptDQN's network (the paper's Algorithm 3).

The pools (AdaptPool) and the fixed baselines need no training loop: their policies are best
responses read from the exact tables (``rp_torchrl.game.tables``).
"""

from .adaptdqn import (TRAINING_TARGETS, AdaptDQNTrainer, FusedAdamStep, RegressionStep, grid_index, grid_q_star,
                       make_adam)

__all__ = ["TRAINING_TARGETS", "AdaptDQNTrainer", "FusedAdamStep", "RegressionStep", "grid_index", "grid_q_star",
           "make_adam"]
