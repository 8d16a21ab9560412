"""Distributions over Theta from which the env draws partner types: defined with the game
(:mod:`rp_torchrl.game.theta_samplers`, so that inference modules can use them without importing the env)."""

from ..game.theta_samplers import GridTheta, ThetaSampler, UniformTheta

__all__ = ["GridTheta", "ThetaSampler", "UniformTheta"]
