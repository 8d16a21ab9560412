"""The tabular model of the gathering game: pure, batched torch functions (float64)."""

from .kernels import (cell_features, joint_reward, manhattan_distances, partner_reward, single_agent_kernel,
                      start_distribution)
from .mdp import DenseMDP, FactoredMDP, TabularMDP, gathering_mdp
from .soft_bellman import SoftBellmanSolution, expected_feature_counts, soft_bellman_policy, solve_soft_bellman
from .solvers import (TIE_TOL, BestResponse, bellman_optimality_residual, best_response, discounted_return,
                      episode_optimum, episode_return, evaluate_policy, first_argmin, greedy_policy, policy_probs)
from .spec import ACTIONS, NUM_ACTIONS, GameSpec, check_theta, grid_points_per_side, theta_grid

__all__ = [
    "ACTIONS", "NUM_ACTIONS", "GameSpec", "check_theta", "grid_points_per_side", "theta_grid",
    "cell_features", "joint_reward", "manhattan_distances", "partner_reward", "single_agent_kernel",
    "start_distribution",
    "SoftBellmanSolution", "expected_feature_counts", "soft_bellman_policy", "solve_soft_bellman",
    "DenseMDP", "FactoredMDP", "TabularMDP", "gathering_mdp",
    "TIE_TOL", "BestResponse", "bellman_optimality_residual", "best_response", "discounted_return",
    "episode_optimum", "episode_return", "evaluate_policy", "first_argmin", "greedy_policy", "policy_probs",
]
