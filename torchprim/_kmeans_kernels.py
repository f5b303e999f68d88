"""numba kernels of the k-means++ seeding and the Lloyd iterations of :mod:`torchprim.mixture` (private).

:mod:`torchprim.mixture` imports this module on the first fit of a CPU tensor (``import
torchprim`` does not import numba) and keeps its torch code for other devices and where numba
cannot be imported.  Why compiled code here: the initialisation is ``O(n K F)`` per step, far less
arithmetic than an EM iteration (``O(n K F^2)``), but in torch each step is a dozen passes over
``(n, R, K)`` arrays (the distances, a minimum over the small last dim, the assignment, the sums),
so at 50,000 x 4 it took 80 % of a fit (96 of 127 ms; 6 ms per Lloyd step).  Here one pass over the
data per step does the assignment and the sums, and each restart stops at its own fixed point.

Conventions: C-contiguous NumPy arrays, batch outermost; distances are direct sums of squared
differences (no ``|x|^2 - 2 x.c + |c|^2`` cancellation); the draws come from the caller as
uniforms in ``[0, 1)`` (drawn from the user's ``torch.Generator``, so seeds stay repeatable) and are
turned into picks by inverse-CDF search, as the torch path does.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_OPTS = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_OPTS)
def _pick(p, total, u):
    """The index ``j`` with ``cumsum(p)[j - 1] <= u total < cumsum(p)[j]`` (inverse-CDF draw of one
    sample with probability ``p_j / total``); uniform over all samples when ``total`` is 0."""
    n = p.shape[0]
    if not total > 0.0:
        return min(int(u * n), n - 1)
    target = u * total
    acc = 0.0
    last = 0
    for j in range(n):
        if p[j] > 0.0:
            acc += p[j]
            last = j
            if acc > target:
                return j
    return last  # rounding: the cumulative sum fell short of total by an ulp


@njit(**_OPTS)
def _sq_dist(xT, b, c, out):
    """``out[j] = sum_f (xT[b, f, j] - c[f])^2``: the sample index innermost and contiguous, so the
    loop vectorises (each ``out[j]`` still sums its coordinates in order ``f = 0 .. F - 1``)."""
    F, n = xT.shape[1], xT.shape[2]
    for j in range(n):
        out[j] = 0.0
    for f in range(F):
        cf = c[f]
        for j in range(n):
            t = xT[b, f, j] - cf
            out[j] += t * t


@njit(**_OPTS)
def seed_plusplus(xT, sw, u, picks):
    """k-means++ seedings: ``xT (B, F, n)`` unit-box data as columns, ``sw (B, n)`` weights,
    ``u (R, B, K)`` uniforms -> ``picks (R, B, K)`` sample indices (each next pick with probability
    proportional to ``sw_j`` times its squared distance to the nearest pick so far)."""
    R, B, K = u.shape
    F, n = xT.shape[1], xT.shape[2]
    d2 = np.empty(n, dtype=xT.dtype)
    new = np.empty(n, dtype=xT.dtype)
    p = np.empty(n, dtype=xT.dtype)
    c = np.empty(F, dtype=xT.dtype)
    for r in range(R):
        for b in range(B):
            for k in range(K):  # the first pick by weight alone, the next ones by weight x d2
                total = 0.0
                for j in range(n):
                    p[j] = sw[b, j] if k == 0 else d2[j] * sw[b, j]
                    total += p[j]
                idx = _pick(p, total, u[r, b, k])
                picks[r, b, k] = idx
                for f in range(F):
                    c[f] = xT[b, f, idx]
                _sq_dist(xT, b, c, new)
                for j in range(n):
                    d2[j] = new[j] if k == 0 else min(d2[j], new[j])


@njit(**_OPTS)
def lloyd(xT, sw, cs, n_iter, labels, d2):
    """Lloyd iterations in place: ``xT (B, F, n)`` data as columns, ``sw (B, n)``, centres
    ``cs (B, R, K, F)`` -> ``labels (B, R, n)`` (nearest centre, the first on ties), ``d2 (B, R, n)``
    (its squared distance).  Each clustering stops at its fixed point (labels unchanged: the
    centres, a function of the labels, would not move) or after ``n_iter`` updates; empty clusters
    keep their centre."""
    B, R, K, F = cs.shape
    n = xT.shape[2]
    sums = np.empty((K, F), dtype=xT.dtype)
    count = np.empty(K, dtype=xT.dtype)
    dist = np.empty(n, dtype=xT.dtype)
    best = np.empty(n, dtype=xT.dtype)
    lab = np.empty(n, dtype=np.int64)
    for b in range(B):
        for r in range(R):
            for j in range(n):
                labels[b, r, j] = -1
            for it in range(n_iter + 1):
                for j in range(n):
                    best[j] = np.inf
                    lab[j] = 0
                for k in range(K):  # all samples against one centre at a time (vectorised)
                    _sq_dist(xT, b, cs[b, r, k], dist)
                    for j in range(n):
                        if dist[j] < best[j]:
                            best[j] = dist[j]
                            lab[j] = k
                changed = False
                for j in range(n):
                    if lab[j] != labels[b, r, j]:
                        changed = True
                        labels[b, r, j] = lab[j]
                    d2[b, r, j] = best[j]
                if it == n_iter or not changed:
                    break
                sums[:] = 0.0
                count[:] = 0.0
                for j in range(n):
                    w = sw[b, j]
                    count[lab[j]] += w
                for f in range(F):
                    for j in range(n):
                        sums[lab[j], f] += sw[b, j] * xT[b, f, j]
                for k in range(K):
                    if count[k] > 0.0:
                        for f in range(F):
                            cs[b, r, k, f] = sums[k, f] / count[k]
