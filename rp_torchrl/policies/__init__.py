"""Agent y's policies, one TensorDict-module interface: read the state and theta_t, write the action."""

from .base import TypeConditionedPolicy
from .pool import PoolPolicy, nearest_grid_index

__all__ = ["PoolPolicy", "TypeConditionedPolicy", "nearest_grid_index"]
