"""Inference of the partner's type theta from x's cells and actions, behind one interface."""

from .base import FixedInference, OracleInference, RandomInference, TypeInference, check_trajectories

__all__ = ["FixedInference", "OracleInference", "RandomInference", "TypeInference", "check_trajectories"]
