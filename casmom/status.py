"""One status vocabulary for every result: [`Solution`][casmom.solution.Solution],
[`MonteCarloResult`][casmom.montecarlo.MonteCarloResult] and
[`SweepResult`][casmom.sweep.SweepResult] (per point).

A [`Status`][casmom.status.Status] is a `str` enum, so `sol.status == "success"` holds and
JSON carries the plain name; `Status.hint` is the one place each status's fix is written.

Examples
--------
>>> from casmom.status import Status
>>> Status("covariance_not_psd") is Status.COVARIANCE_NOT_PSD
True
>>> Status.SUCCESS == "success"
True
"""

from __future__ import annotations

from enum import StrEnum

__all__ = [
    "Status", "SWEEP_CODES", "IntegrationError", "CovarianceNotPSDWarning", "NotRealizableWarning",
    "ClosureErrorWarning",
]


class IntegrationError(RuntimeError):
    """CVODES failed; `solution` holds the moments up to the last time reached."""

    def __init__(self, message: str, solution):
        super().__init__(message)
        self.solution = solution


class CovarianceNotPSDWarning(UserWarning):
    """The propagated covariance lost positive semi-definiteness."""


class NotRealizableWarning(UserWarning):
    """The tracked moments of a closure stopped being those of any distribution."""


class ClosureErrorWarning(UserWarning):
    """The estimated error of the closure exceeds ``error_threshold`` (or cannot be estimated)."""


class Status(StrEnum):
    """How a propagation, a Monte Carlo run or a sweep point ended.

    Members: `SUCCESS`, `INTEGRATOR_FAILED` (CVODES stopped early), `COVARIANCE_NOT_PSD`
    (the closed covariance lost positive semi-definiteness), `NOT_REALIZABLE` (the tracked
    moments are those of no distribution), `INVALID_INPUT` (a sweep point rejected before
    integration), `NONFINITE_PATHS` (Monte Carlo paths that became non-finite), `NOT_CERTIFIED`
    (`closure='auto'` found no method whose certified error estimate meets the tolerance).
    """

    SUCCESS = "success"
    INTEGRATOR_FAILED = "integrator_failed"
    COVARIANCE_NOT_PSD = "covariance_not_psd"
    NOT_REALIZABLE = "not_realizable"
    INVALID_INPUT = "invalid_input"
    NONFINITE_PATHS = "nonfinite_paths"
    NOT_CERTIFIED = "not_certified"

    @property
    def hint(self) -> str:
        """What a user can do about this status (empty for success)."""
        return _HINTS[self]


_HINTS = {
    Status.SUCCESS: "",
    Status.INTEGRATOR_FAILED: (
        "CVODES stopped before the last output time; the message names the time reached and the likely cause"
    ),
    Status.COVARIANCE_NOT_PSD: (
        "the closed covariance lost positive semi-definiteness: the closure is failing here "
        "(try a mixture or a higher-order closure), or tighten rtol/atol if the violation is at their level"
    ),
    Status.NOT_REALIZABLE: (
        "the tracked moments are no longer those of any distribution: the closure is the cause, not the "
        "tolerances; use a lower cumulant order, the gaussian closure or a mixture"
    ),
    Status.INVALID_INPUT: "the inputs of this point were rejected before integration; the message names the input",
    Status.NONFINITE_PATHS: "some Monte Carlo paths became non-finite; reduce dt or check the model",
    Status.NOT_CERTIFIED: (
        "no method tried met the tolerance within the budget: the best one is returned with its estimate; "
        "meta['auto'] lists what was tried, and the message what meeting the tolerance would cost"
    ),
}

#: The order of the integer status codes a sweep stores per point (never reorder: checkpoints hold codes).
SWEEP_CODES: tuple[Status, ...] = (
    Status.SUCCESS,
    Status.INTEGRATOR_FAILED,
    Status.COVARIANCE_NOT_PSD,
    Status.INVALID_INPUT,
    Status.NOT_REALIZABLE,
)
"""The order of the integer status codes a sweep stores per point: code `k` is
`SWEEP_CODES[k]`. Never reorder it: checkpoints hold codes."""
