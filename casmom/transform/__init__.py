r"""Propagate moments in other coordinates, where the distribution stays closer to Gaussian.

A change of coordinates $y = \phi(x)$ with inverse $x = \phi^{-1}(y)$ (both CasADi `SX`)
turns the Itô SDE $dx = f\,dt + g\,dB$ ($\mathbb{E}[dB\,dB^\top] = Q\,dt$, $D = gQg^\top$) into
the SDE of $y$ by Itô's lemma, applied symbolically with
[`casmom.generator`][casmom.generator.generator]:

$$
\begin{aligned}
dy &= (L\phi)(x)\,dt + \phi_x(x)\,g(x)\,dB, \qquad x = \phi^{-1}(y), \quad \text{same } Q,\\
(L\phi)_k &= (\phi_k)_x^\top f + \tfrac12 \operatorname{tr}\big((\phi_k)_{xx} D\big)
\end{aligned}
$$

(the generator, per component), and every invariant $U(x)$ becomes $U(\phi^{-1}(y))$ (or a
simpler form declared by the coordinates, checked numerically against it). The moments of
$y$ are closed and propagated there like those of any SDE; the moments of $x$ are then
recovered by a stated cubature rule ([`BackMap`][casmom.transform.backmap.BackMap]): for
$Y \sim N(m, S)$, $S = L L^\top$, and the rule's nodes $\xi_i$ and weights $w_i$
([`casmom.closures.sigma_points`][casmom.closures.sigma_points]),

$$
\begin{aligned}
x_i &= \phi^{-1}(m + L\xi_i),\\
\mathbb{E}[x] &\approx \sum_i w_i x_i, \qquad
\operatorname{Cov} x \approx \sum_i w_i\,(x_i - \mathbb{E}[x])(x_i - \mathbb{E}[x])^\top,\\
\mathbb{E}[U] &\approx \sum_i w_i\,U(x_i), \qquad
\operatorname{Var} U \approx \sum_i w_i\,\big(U(x_i) - \mathbb{E}[U]\big)^2 .
\end{aligned}
$$

The initial moments of $y$ come from $X_0 \sim N(\mu_0, \Sigma_0)$ the same way, through
$\phi$. A Gaussian mixture in $y$ maps back componentwise, then by the laws of total
expectation and covariance ([`BackMap.mixture`][casmom.transform.backmap.BackMap.mixture]).

Modules: `casmom.transform.coordinates` (the change of coordinates), `casmom.transform.ito`
(the SDE of $y$ by Itô's lemma), `casmom.transform.backmap` (moments of $y$ to moments of
$x$), `casmom.transform.propagate` (the three together).
"""

from __future__ import annotations

from .backmap import DEFAULT_BACK_RULE as DEFAULT_BACK_RULE
from .backmap import BackMap as BackMap
from .coordinates import Coordinates as Coordinates
from .ito import Transformed as Transformed
from .ito import transform as transform
from .propagate import propagate as propagate

__all__ = ["Coordinates", "Transformed", "BackMap", "transform", "propagate", "DEFAULT_BACK_RULE"]
