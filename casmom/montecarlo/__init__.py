"""Seeded, streaming Monte Carlo of a casmom SDE: sample moments with standard errors.

``sampler`` drives the run; ``schemes`` writes one step of each SDE scheme as CasADi SX;
``ckernel`` compiles it to C (``lower``: to numpy where no compiler is found); ``rng`` holds
the random streams, ``stats`` the streaming sample moments, ``result`` the result type.
"""

from __future__ import annotations

from .result import InvariantStats as InvariantStats
from .result import MonteCarloResult as MonteCarloResult
from .sampler import BLOCK_SIZE as BLOCK_SIZE
from .sampler import automatic_steps as automatic_steps
from .sampler import monte_carlo as monte_carlo

__all__ = ['monte_carlo', 'automatic_steps', 'BLOCK_SIZE', 'MonteCarloResult', 'InvariantStats']
