"""Agent y's policies, one TensorDict-module interface: read the state and theta_t, write the action."""

from .base import TypeConditionedPolicy
from .baselines import BestResponsePolicy, FixedChoice, fixed_candidate, fixed_policy, j_regret_table
from .pool import PoolPolicy, nearest_grid_index
from .risk import (MinimaxPoolPolicy, PosteriorPoolPolicy, RiskPoolPolicy, credible_order, credible_set,
                   credible_worst_regret, expected_regret, g_regret_table, pick_min_rows)
from .dqn import AdaptDQNPolicy, make_exploration_policy, make_q_network, make_qvalue_actor

__all__ = ["BestResponsePolicy", "FixedChoice", "PoolPolicy", "TypeConditionedPolicy", "fixed_candidate",
           "fixed_policy", "j_regret_table", "nearest_grid_index",
           "MinimaxPoolPolicy", "PosteriorPoolPolicy", "RiskPoolPolicy", "credible_order", "credible_set",
           "credible_worst_regret", "expected_regret", "g_regret_table", "pick_min_rows",
           "AdaptDQNPolicy", "make_exploration_policy", "make_q_network", "make_qvalue_actor"]
