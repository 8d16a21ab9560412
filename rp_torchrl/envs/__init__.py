"""TorchRL layers on the tabular model: the batched environment and the theta transform."""

from .gathering import GatheringEnv
from .samplers import GridTheta, ThetaSampler, UniformTheta
from .transforms import ThetaTransform

__all__ = ["GatheringEnv", "GridTheta", "ThetaSampler", "ThetaTransform", "UniformTheta"]
