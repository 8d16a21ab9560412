"""Distributions over Theta = [-1, 1]^2 from which partner types are drawn."""

from __future__ import annotations

import torch

from .spec import THETA_HIGH, THETA_LOW, theta_grid


class ThetaSampler:
    """Draws ``n`` types, shape (n, 2), float64, with the given generator.

    Examples:
        >>> isinstance(UniformTheta(), ThetaSampler), isinstance(GridTheta(step=1.0), ThetaSampler)
        (True, True)
        >>> class Corner(ThetaSampler):  # a sampler of its own: every type at (1, 1)
        ...     def __call__(self, n, generator=None, device=None):
        ...         return torch.ones(n, 2, dtype=torch.float64, device=device)
        >>> theta = Corner()(3, torch.Generator().manual_seed(0))
        >>> theta.shape, theta.dtype
        (torch.Size([3, 2]), torch.float64)
    """

    def __call__(self, n: int, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
        raise NotImplementedError


class UniformTheta(ThetaSampler):
    """Uniform on the box ``[low, high]^2`` (default: all of Theta).

    Examples:
        >>> sampler = UniformTheta(low=-0.5, high=0.5)
        >>> theta = sampler(4, torch.Generator().manual_seed(0))
        >>> theta.shape, theta.dtype, bool((theta.abs() <= 0.5).all())
        (torch.Size([4, 2]), torch.float64, True)
    """

    def __init__(self, low: float = THETA_LOW, high: float = THETA_HIGH):
        if not (THETA_LOW <= low < high <= THETA_HIGH):
            raise ValueError(f"UniformTheta needs -1 <= low < high <= 1; got low={low!r}, high={high!r}")
        self.low, self.high = float(low), float(high)

    def __call__(self, n, generator=None, device=None):
        u = torch.rand(n, 2, generator=generator, dtype=torch.float64, device=device)
        return self.low + (self.high - self.low) * u

    def __repr__(self):
        return f"UniformTheta(low={self.low}, high={self.high})"


class GridTheta(ThetaSampler):
    """Uniform over the points of the grid Theta_step (e.g. Theta_0.25 for AdaptDQN training).

    Examples:
        >>> sampler = GridTheta(step=1.0)  # the 9 points of Theta_1.0
        >>> theta = sampler(5, torch.Generator().manual_seed(0))
        >>> theta.shape, set(theta.flatten().tolist()) <= {-1.0, 0.0, 1.0}
        (torch.Size([5, 2]), True)
        >>> sampler
        GridTheta(step=1.0)
    """

    def __init__(self, step: float = 0.25):
        self.step = step
        self.points = theta_grid(step, name="theta_sampler.step")

    def __call__(self, n, generator=None, device=None):
        idx = torch.randint(len(self.points), (n,), generator=generator, device=device)
        return self.points.to(device)[idx]

    def __repr__(self):
        return f"GridTheta(step={self.step})"
