"""Inference of the partner's type theta from x's cells and actions, behind one interface."""

from .base import FixedInference, OracleInference, RandomInference, TypeInference, check_trajectories
from .bayes import BayesInference
from .bayes_tau import BayesTauInference
from .mce_irl import MCEIRLInference
from .run import given_episodes, inference_pass, sampled_episodes

__all__ = ["BayesInference", "BayesTauInference", "FixedInference", "MCEIRLInference", "OracleInference",
           "RandomInference",
           "TypeInference", "check_trajectories", "given_episodes", "inference_pass", "sampled_episodes"]
