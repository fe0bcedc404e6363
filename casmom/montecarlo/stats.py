"""Streaming sample moments with an exact, order-fixed pairwise merge.

The Monte Carlo engine reduces each fixed block of paths (two-pass, so the central sums
are accurate) and folds the blocks together in block order with the exact merge of
central co-moments (Chan, Golub & LeVeque 1979 for ``M2``; Pebay 2008 for higher
orders).  For two sets ``A``, ``B`` with counts ``n_A``, ``n_B``, ``n = n_A + n_B``, means
``a``, ``b`` and ``delta = b - a``, the central co-moment sums
``M_pq = sum (x_i - mean_i)^p (x_j - mean_j)^q`` of the union are

    M_pq = sum_{k<=p, l<=q} C(p,k) C(q,l) [ M^A_kl alpha_i^(p-k) alpha_j^(q-l)
                                          + M^B_kl beta_i^(p-k)  beta_j^(q-l) ]

with ``alpha = -(n_B/n) delta``, ``beta = (n_A/n) delta`` (each point's deviation from
the union mean is its deviation from its own set's mean plus that set's mean offset),
``M_00 = count`` and ``M_10 = M_01 = 0``.

Per variable pair ``(i, j)`` we keep ``M_11, M_21, M_12, M_22``; the univariate
``M_2, M_3, M_4`` of variable ``i`` are ``M_11, M_21, M_22`` of the pair ``(i, i)``.
Because the blocks are fixed (independent of the user's chunk size) and folded in a
fixed order, the result is bitwise the same for any chunking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PairSet", "Moments", "block_moments", "merge", "fold"]

#: (p, q) orders kept per pair, in storage order.
ORDERS = ((1, 1), (2, 1), (1, 2), (2, 2))


@dataclass(frozen=True)
class PairSet:
    """Variable pairs whose co-moments are tracked: ``I[k], J[k]`` index the variables;
    ``diag[v]`` is the pair index of ``(v, v)`` for every variable ``v``."""

    I: np.ndarray
    J: np.ndarray
    diag: np.ndarray

    @classmethod
    def build(cls, n_state: int, n_extra: int) -> PairSet:
        """All state pairs ``i <= j`` (column-major upper triangle) and the diagonal
        pairs of the ``n_extra`` further variables (the invariants)."""
        pairs = [(i, j) for j in range(n_state) for i in range(j + 1)]
        pairs += [(n_state + u, n_state + u) for u in range(n_extra)]
        I = np.array([p[0] for p in pairs], dtype=np.int64)
        J = np.array([p[1] for p in pairs], dtype=np.int64)
        diag = np.array([pairs.index((v, v)) for v in range(n_state + n_extra)], dtype=np.int64)
        return cls(I, J, diag)


@dataclass
class Moments:
    """Counts ``(..., )``, means ``(..., d)`` and co-moment sums ``M (4, ..., npairs)``
    (orders `ORDERS`) for any leading shape ``...`` (time, or time x block)."""

    count: np.ndarray
    mean: np.ndarray
    M: np.ndarray

    @classmethod
    def zeros(cls, lead: tuple[int, ...], d: int, npairs: int) -> Moments:
        return cls(np.zeros(lead), np.zeros(lead + (d,)), np.zeros((len(ORDERS),) + lead + (npairs,)))


def block_moments(V: np.ndarray, valid: np.ndarray, pairs: PairSet):
    """Per-block count, mean and central co-moment sums of the values ``V (d, nb, L)``
    (variable, block, path in block) where ``valid (nb, L)`` is True.

    Two-pass: the mean first, then sums of products of deviations.  Every reduction
    runs along the contiguous last axis of one block, so a block's numbers do not
    depend on how many blocks share the array.  Returns ``count (nb,)``,
    ``mean (nb, d)``, ``M (4, nb, npairs)``.
    """
    count = valid.sum(axis=-1).astype(float)
    safe = np.maximum(count, 1.0)
    Vz = np.where(valid, V, 0.0)
    mean = Vz.sum(axis=-1) / safe  # (d, nb); 0 for an empty block
    D = np.where(valid, V - mean[:, :, None], 0.0)
    Di = D[pairs.I]
    Dj = D[pairs.J]
    z11 = Di * Dj
    z21 = z11 * Di
    M = np.stack(
        [z11.sum(axis=-1), z21.sum(axis=-1), (z11 * Dj).sum(axis=-1), (z21 * Dj).sum(axis=-1)]
    )  # (4, npairs, nb)
    return count, mean.T, np.moveaxis(M, 2, 1)


def merge(A: Moments, B: Moments, pairs: PairSet) -> Moments:
    """The co-moments of the union of ``A`` and ``B`` (element-wise over leading axes).

    Empty sets (count 0, mean 0) merge as the identity.
    """
    na, nb = A.count, B.count
    n = na + nb
    safe = np.where(n > 0, n, 1.0)
    fa = (na / safe)[..., None]
    fb = (nb / safe)[..., None]
    delta = B.mean - A.mean
    mean = A.mean + fb * delta
    alpha = -fb * delta  # A's mean minus the union mean
    beta = fa * delta  # B's mean minus the union mean
    ai, aj = alpha[..., pairs.I], alpha[..., pairs.J]
    bi, bj = beta[..., pairs.I], beta[..., pairs.J]

    def parts(S: Moments, ci, cj):
        m11, m21, m12, m22 = S.M
        m20 = m11[..., pairs.diag][..., pairs.I]
        m02 = m11[..., pairs.diag][..., pairs.J]
        c = S.count[..., None]
        # k,l sums written out for (p,q) = (1,1), (2,1), (1,2), (2,2); M_10 = M_01 = 0.
        r11 = m11 + c * ci * cj
        r21 = m21 + 2 * ci * m11 + cj * m20 + c * ci * ci * cj
        r12 = m12 + 2 * cj * m11 + ci * m02 + c * ci * cj * cj
        r22 = (
            m22
            + 2 * cj * m21
            + 2 * ci * m12
            + cj * cj * m20
            + ci * ci * m02
            + 4 * ci * cj * m11
            + c * ci * ci * cj * cj
        )
        return np.stack([r11, r21, r12, r22])

    M = parts(A, ai, aj) + parts(B, bi, bj)
    return Moments(n, mean, M)


def fold(acc: Moments, count: np.ndarray, mean: np.ndarray, M: np.ndarray, pairs: PairSet) -> Moments:
    """Merge blocks one by one, in block order, into ``acc`` (leading shape ``(nt,)``).

    ``count (nt, nb)``, ``mean (nt, nb, d)``, ``M (4, nt, nb, npairs)``.
    """
    for b in range(count.shape[1]):
        acc = merge(acc, Moments(count[:, b], mean[:, b], M[:, :, b]), pairs)
    return acc
