"""Inference of the partner's type theta from x's cells and actions, behind one interface."""

from .base import FixedInference, OracleInference, RandomInference, TypeInference, check_trajectories
from .bayes import BayesInference
from .mce_irl import MCEIRLInference

__all__ = ["BayesInference", "FixedInference", "MCEIRLInference", "OracleInference", "RandomInference",
           "TypeInference", "check_trajectories"]
