"""Propagate moments in other coordinates, where the distribution stays closer to Gaussian.

A change of coordinates ``y = phi(x)`` with inverse ``x = phi^-1(y)`` (both CasADi ``SX``)
turns the Ito SDE ``dx = f dt + g dB`` (``E[dB dB^T] = Q dt``, ``D = g Q g^T``) into the
SDE of ``y`` by Ito's lemma, applied symbolically with :func:`casmom.generator`::

    dy = (L phi)(x) dt + phi_x(x) g(x) dB,   x = phi^-1(y),   same Q,
    (L phi)_k = (phi_k)_x^T f + 1/2 tr((phi_k)_xx D)          (the generator, per component)

and every invariant ``U(x)`` becomes ``U(phi^-1(y))`` (or a simpler form declared by the
coordinates, checked numerically against it).  The moments of ``y`` are closed and
propagated there like those of any SDE; the moments of ``x`` are then recovered by a
stated cubature rule (:class:`BackMap`): for ``Y ~ N(m, S)``, ``S = L L^T``, and the
rule's nodes ``xi_i`` and weights ``w_i`` (:mod:`casmom.closures.sigma_points`)::

    x_i = phi^-1(m + L xi_i),  E[x] ~= sum_i w_i x_i,
    Cov x ~= sum_i w_i (x_i - E[x]) (x_i - E[x])^T,
    E[U] ~= sum_i w_i U(x_i),  Var U ~= sum_i w_i (U(x_i) - E[U])^2.

The initial moments of ``y`` come from ``X0 ~ N(mean0, cov0)`` the same way, through
``phi``.  A Gaussian mixture in ``y`` maps back componentwise, then by the laws of total
expectation and covariance (:meth:`BackMap.mixture`).

Modules: :mod:`~casmom.transform.coordinates` (the change of coordinates),
:mod:`~casmom.transform.ito` (the SDE of ``y`` by Ito's lemma), :mod:`~casmom.transform.backmap`
(moments of ``y`` to moments of ``x``), :mod:`~casmom.transform.propagate` (the three together).
"""

from __future__ import annotations

from .backmap import DEFAULT_BACK_RULE as DEFAULT_BACK_RULE
from .backmap import BackMap as BackMap
from .coordinates import Coordinates as Coordinates
from .ito import Transformed as Transformed
from .ito import transform as transform
from .propagate import propagate as propagate

__all__ = ["Coordinates", "Transformed", "BackMap", "transform", "propagate", "DEFAULT_BACK_RULE"]
