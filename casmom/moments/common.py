"""What every moment system shares: the covariance packing, `Equation`, the open
(unclosed) integrands of the invariant and derived-quadrature equations, and the transitive
exactness of the propagated values.

Open equations first, closure second: the integrands below are written once, from the
generator ``L`` of [`generator`][casmom.generator]; a system only decides how ``E[.]`` of each is
closed ([`MomentSystem`][casmom.moments.MomentSystem] through its closure,
[`CumulantSystem`][casmom.moments.CumulantSystem] by cumulant neglect).

Invariant integrands (``U`` declared in ``SDE.invariants``)::

    L U                     = U_x^T f + 1/2 tr(U_xx D)
    d/dt Var U integrand    = 2 (U - E[U]) L U + U_x^T D U_x

``U_x^T f`` is dropped only when [`check_invariance`][casmom.moments.invariants.check_invariance] shows it is zero
for every parameter value (a structural zero, or an identity over random states and
parameters moved away from their defaults); otherwise it stays, so that the moments are right
for whatever parameters a solve uses.  When ``L U`` is free of ``x`` (the rigid body's
``K``), ``E[2 (U - E U) L U] = 0`` for any distribution and that term is not shown to the
closure.

Exactness: the value of equation ``i`` is exact when its own right-hand side was closed
exactly, its initial value is exact, and so is every equation it depends on (the sparsity of
``d rhs / d m``), a fixed point computed by `equations_of`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from ..closures.base import Exactness
from ..generator import carre_du_champ, diffusion_part, drift_part
from ..sde import SDE
from .invariants import InvarianceReport, check_invariance

__all__ = [
    "Equation",
    "InvariantIntegrands",
    "equations_of",
    "invariant_integrands",
    "quadrature_integrands",
    "sym_from_triu",
    "triu_indices",
    "triu_of",
    "unpack_triu",
]


# -- packing ---------------------------------------------------------------------------------
def triu_indices(n: int) -> list[tuple[int, int]]:
    """Upper-triangle index pairs ``(i, j)``, ``i <= j``, column-major: the packing of Sigma."""
    return [(i, j) for j in range(n) for i in range(j + 1)]


def sym_from_triu(s: ca.SX, n: int) -> ca.SX:
    """The symmetric ``n x n`` matrix whose packed upper triangle is ``s``."""
    S = ca.SX.zeros(n, n)
    for k, (i, j) in enumerate(triu_indices(n)):
        S[i, j] = s[k]
        S[j, i] = s[k]
    return S


def triu_of(M: ca.SX) -> ca.SX:
    """The packed upper triangle of a square ``M`` (a column)."""
    return ca.vertcat(*[M[i, j] for i, j in triu_indices(M.shape[0])])


def unpack_triu(rows: np.ndarray, n: int) -> np.ndarray:
    """Packed upper triangles ``rows (n(n+1)/2, nt)`` -> symmetric ``(nt, n, n)`` (one gather)."""
    return np.ascontiguousarray(np.asarray(rows).T[:, _triu_gather(n)])


@cache
def _triu_gather(n: int) -> np.ndarray:
    """``(n, n)`` array: the packed index of entry ``(i, j)`` (either triangle)."""
    idx = np.empty((n, n), dtype=np.intp)
    for k, (i, j) in enumerate(triu_indices(n)):
        idx[i, j] = idx[j, i] = k
    idx.flags.writeable = False  # shared by every call (cached)
    return idx


# -- one scalar equation ---------------------------------------------------------------------
@dataclass(frozen=True)
class Equation:
    """One scalar moment equation.

    ``rhs_closure``: how this equation's own right-hand side was closed (``'exact'``,
    ``'exact_if_gaussian'``, ``'approximate'``), whatever its inputs; ``degree``: the
    integrand's polynomial degree in ``x`` (``None``: not a polynomial); ``value_exact``:
    whether the propagated value is exact -- its own closure exact, its initial value exact,
    and every moment it depends on (transitively) exact too; ``rule``: how the closure
    evaluated it (``'isserlis'``, a cubature rule's label, ...); ``initial``: how its initial
    value was computed (``'exact'`` or the rule that approximated it).
    """

    name: str
    rhs_closure: Exactness
    degree: int | None
    value_exact: bool
    depends_on: tuple[str, ...]
    rule: str = ""
    initial: str = "exact"

    def report(self) -> dict:
        """The row of `MomentSystem.exactness`."""
        return {
            "rhs_closure": self.rhs_closure, "degree": self.degree, "value_exact": self.value_exact,
            "rule": self.rule, "initial": self.initial,
        }


def equations_of(
    names, own, degrees, rules, rhs: ca.SX, m: ca.SX, initial: list[str] | None = None
) -> tuple[Equation, ...]:
    """`Equation` per entry of ``m``, with the transitive exact flag: exact iff the
    entry's own closure is ``'exact'``, its initial value is ``'exact'``, and every entry it
    depends on (through the sparsity of ``d rhs / d m``) is exact too -- a fixed point."""
    size = m.shape[0]
    initial = ["exact"] * size if initial is None else list(initial)
    # the sparsity alone: the symbolic Jacobian of a large system costs many times the build
    dep = np.array(ca.DM(ca.jacobian_sparsity(rhs, m), 1), dtype=bool).reshape(size, size)
    exact = np.array([o == "exact" and i == "exact" for o, i in zip(own, initial, strict=True)])
    changed = True
    while changed:
        new = exact & np.array([exact[dep[i]].all() for i in range(size)])
        changed = bool((new != exact).any())
        exact = new
    return tuple(
        Equation(
            names[i], own[i], degrees[i], bool(exact[i]), tuple(names[j] for j in np.flatnonzero(dep[i])),
            rules[i], initial[i],
        )
        for i in range(size)
    )


# -- open integrands ---------------------------------------------------------------------------
@dataclass(frozen=True)
class InvariantIntegrands:
    """The open integrands of one invariant's two equations: ``E[U]`` (symbol ``mean``),
    ``Var U`` (symbol ``var``); ``lu`` = ``L U`` (``U_x^T f`` dropped only when proven zero),
    ``var`` the ``d/dt Var U`` integrand; ``invariance`` the check's report (None if skipped)."""

    name: str
    mean: ca.SX
    var: ca.SX
    lu: ca.SX
    var_integrand: ca.SX
    invariance: InvarianceReport | None


def invariant_integrands(sde: SDE, name: str, u: ca.SX, *, check: bool = True) -> InvariantIntegrands:
    """``L U`` and the ``d/dt Var U`` integrand of invariant ``name`` (see the module docstring)."""
    eu = ca.SX.sym(f"E_{name}")
    vu = ca.SX.sym(f"Var_{name}")
    transport = drift_part(u, sde)
    rep = None
    if check:
        rep = check_invariance(sde, name, u)
        if rep.invariant:
            transport = ca.SX(0)  # U_x^T f == 0 for every parameter value: drop it before closing
    lu = transport + diffusion_part(u, sde)
    diffusive = carre_du_champ(u, sde)  # U_x^T D U_x; for a jump process sum_r a_r (U(x + s_r) - U(x))^2
    if ca.depends_on(lu, sde.state):
        var_integrand = 2 * (u - eu) * lu + diffusive
    else:
        # L U free of x (rigid-body K, two-body energy): E[2 (U - E U) L U] = 0 for any
        # distribution, so the closure must not see (and approximate) that term.
        var_integrand = diffusive
    return InvariantIntegrands(name, eu, vu, lu, var_integrand, rep)


def quadrature_integrands(sde: SDE) -> list[tuple[str, ca.SX, ca.SX]]:
    """``(name, symbol q, phi)`` per derived quadrature ``q = int_{t0}^t E[phi] ds`` of
    ``sde.derived`` ([`bounds`][casmom.bounds]), in declared order."""
    return [
        (qn, ca.SX.sym(f"q_{qn}"), phi) for item in sde.derived for qn, phi in item.quadratures().items()
    ]
