"""numba kernels of :mod:`torchprim.dtw` for CPU tensors (private).

:mod:`torchprim.dtw` imports this module on the first DTW / soft-DTW call of a CPU tensor (so
``import torchprim`` does not import numba) and falls back to its torch sweeps where numba cannot
be imported.  The kernels work on C-contiguous NumPy arrays with the batch *outermost* and handle
the pairs ``lo <= n < hi``: :func:`launch` splits a batch into one range per thread.

Why Python threads and not ``parallel=True`` / ``prange``: the kernels release the GIL
(``nogil``), so a few threads over ranges of pairs are the same static schedule as a ``prange``
over pairs, without numba's threading layer: (1) a ``parallel=True`` kernel compiles ~2.5 s
longer (per kernel and dtype: 3.0 s against 0.6 s for the same loop here); (2) the layer numba
picks here is GNU OpenMP, and numba terminates a forked child that launches a parallel region
after its parent did ("fork() called from a process already using GNU OpenMP") -- e.g. a
DataLoader worker computing soft-DTW -- while its fallback layer (workqueue) is documented as
not thread-safe (two Python threads launching at once); (3) the thread count is the caller's (``torch.get_num_threads()``)
per call, with no process-wide numba setting to change and restore.

Bitwise contract (hard DTW, paper 004 eq. 9): the cell cost is ``sum_k (a_k - b_k)^2`` summed in
the order ``k = 0 .. D - 1`` (then an IEEE ``sqrt`` unless squared), the accumulated cost
``c + min(D[i-1, j], D[i, j-1], D[i-1, j-1])`` with NumPy's ``minimum`` rule (NaN if either is
NaN), the open end NumPy's ``argmin`` (the first minimum, or the first NaN), and the
backtracking's ties go diagonal, then up, then left: the operations of the NumPy and torch sweeps
in :mod:`torchprim.dtw`, hence their values bit for bit.  Three facts make this hold although the
kernels do not copy the sweeps' order of operations literally:

* ``min`` is exactly associative and commutative on these values (no ``-0.0`` arises: every cost
  is a square or the square root of a sum of squares, ``D[0, 0] = +0``), also with NaN under
  NumPy's rule, so ``min(left, min(up, diag))`` (the loop-carried ``left`` last: one ``min`` and
  one add on the row's dependency chain) equals ``min(min(up, left), diag)``;
* numba compiles without ``fastmath``: no ``a * b + c`` is contracted into an FMA and no sum is
  reassociated (the tests compare with the torch sweep bit for bit, float32 and float64);
* the order in which cells are computed does not change any cell's value.

Soft-DTW (Cuturi & Blondel 2017) uses the stable forms of :class:`torchprim.dtw._SoftDTW`:
``R = C + m - gamma log sum exp(-(b - m) / gamma)`` with ``m`` the smallest predecessor, and the
backward's softmin weights recomputed from ``R`` as a normalised softmax; its values equal the
torch recursion's to rounding (``exp`` / ``log`` are libm's here, SLEEF's / MKL's in torch, and
the minimum's ``exp(0) = 1`` is not computed, which puts it first in the sum).
"""

from __future__ import annotations

import threading

import numpy as np
from numba import njit

# error_model="numpy": IEEE division (no ZeroDivisionError branches: gamma > 0 anyway), and less
# code to compile; nogil: several threads run kernels at once (see launch)
_OPTS = dict(cache=True, nogil=True, error_model="numpy")

# soft-DTW's forward is latency bound along a row (every cell waits for its left neighbour's exp
# and log); a strip of this many rows swept as a wavefront gives the CPU independent cells
_STRIP = 4


@njit(**_OPTS)
def dtw_pairs(a, b, squared, open_end, mode, dist, end, rho, cells, counts, lo, hi):
    """Hard DTW of the pairs ``a[n] (r, D)``, ``b[n] (v, D)`` for ``lo <= n < hi`` of ``a (B, r, D)``,
    ``b (B, v, D)``, into ``dist (B,)`` and the 1-based ``end (B,)``.

    ``mode`` 0: the distance only, from two rows of the accumulated costs (``O(v)`` memory);
    1: also the backtracking on the full ``(r + 1, v + 1)`` matrix, giving the largest matched
    reference index (1-based) of every observed sample in ``rho (B, v)`` (eq. 9); 2: also the
    path's 1-based cells from its start in ``cells[n, :counts[n]]`` (``cells (B, r + v - 1, 2)``)."""
    r, dim = a.shape[1], a.shape[2]
    v = b.shape[1]
    inf = np.inf
    full = mode > 0
    bT = np.empty((dim, v), dtype=a.dtype)  # (D, v): the cost rows vectorise over j
    c = np.empty(v, dtype=a.dtype)
    Dm = np.empty((r + 1 if full else 2, v + 1), dtype=a.dtype)  # all rows, or two used in turn
    for n in range(lo, hi):
        for j in range(v):
            for k in range(dim):
                bT[k, j] = b[n, j, k]
        for j in range(v + 1):
            Dm[0, j] = inf
        Dm[0, 0] = 0.0
        best = inf
        arg = r
        for i in range(1, r + 1):
            # costs of row i, coordinates summed in order (the torch sweep's d2 += (a_k - b_k)^2)
            a0 = a[n, i - 1, 0]
            for j in range(v):
                d = a0 - bT[0, j]
                c[j] = d * d
            for k in range(1, dim):
                ak = a[n, i - 1, k]
                for j in range(v):
                    d = ak - bT[k, j]
                    c[j] = c[j] + d * d
            if not squared:
                for j in range(v):
                    c[j] = np.sqrt(c[j])
            p = i - 1 if full else (i - 1) & 1
            q = i if full else i & 1
            Dm[q, 0] = inf
            x = Dm[q, 0]  # D[i, j - 1], typed like the data (a float64 inf would widen a float32 chain)
            for j in range(1, v + 1):
                u, g = Dm[p, j], Dm[p, j - 1]
                t = u if (u <= g or u != u) else g  # np.minimum: NaN if either is NaN
                t = x if (x <= t or x != x) else t
                x = c[j - 1] + t
                Dm[q, j] = x
            # open end: np.argmin of D[1:, v] (the first minimum, or the first NaN)
            if open_end and (i == 1 or (best == best and (x < best or x != x))):
                best = x
                arg = i
        if not full:
            dist[n] = best if open_end else Dm[r & 1, v]
            end[n] = arg
            continue
        i = arg if open_end else r
        dist[n] = Dm[i, v]
        end[n] = i
        # backtracking, ties diagonal, then up, then left (dtw._backtrack_one); i never grows, so
        # the first visit of a column holds its largest reference index
        j = v
        rho[n, j - 1] = i
        if mode == 2:
            cells[n, 0, 0] = i
            cells[n, 0, 1] = j
        L = 1
        while i > 1 or j > 1:
            dg = Dm[i - 1, j - 1] if (i > 1 and j > 1) else inf
            up = Dm[i - 1, j] if i > 1 else inf
            lf = Dm[i, j - 1] if j > 1 else inf
            if i > 1 and j > 1 and dg <= up and dg <= lf:
                i -= 1
                j -= 1
                rho[n, j - 1] = i
            elif i > 1 and (j == 1 or up <= lf):  # on the first column only up is possible (also with NaN costs)
                i -= 1
            else:
                j -= 1
                rho[n, j - 1] = i
            if mode == 2:
                cells[n, L, 0] = i
                cells[n, L, 1] = j
            L += 1
        counts[n] = L
        if mode == 2:  # from the start
            for t in range(L // 2):
                for k in range(2):
                    s = cells[n, t, k]
                    cells[n, t, k] = cells[n, L - 1 - t, k]
                    cells[n, L - 1 - t, k] = s


@njit(inline="always", **_OPTS)
def _min3(d, u, lf):
    """``(m, x, y)``: ``m = min(d, u, lf)`` (NumPy's NaN rule) and the two others in order (the
    first of equal minima is ``m``); ``exp(-(m - m) / gamma) = 1`` exactly, so soft-DTW needs the
    exponentials of ``x`` and ``y`` only."""
    if (d <= u and d <= lf) or d != d:
        return d, u, lf
    if u <= lf or u != u:
        return u, d, lf
    return lf, d, u


@njit(**_OPTS)
def soft_forward(C, gamma, R, lo, hi):
    """Soft-DTW's accumulated costs ``R[n] (r + 2, v + 2)`` (inf borders, ``R[0, 0] = 0``) of the
    squared costs ``C[n] (r, v)`` for ``lo <= n < hi``; ``R[n, r, v]`` is the value.  ``gamma`` is a
    scalar of the data's dtype."""
    r, v = C.shape[1], C.shape[2]
    inf = np.inf
    one = np.ones(1, dtype=R.dtype)[0]  # a float64 literal would widen float32 arithmetic
    for n in range(lo, hi):
        for j in range(v + 2):
            R[n, 0, j] = inf
            R[n, r + 1, j] = inf
        R[n, 0, 0] = 0.0
        for i in range(1, r + 1):
            R[n, i, 0] = inf
            R[n, i, v + 1] = inf
        for i0 in range(1, r + 1, _STRIP):
            h = min(_STRIP, r + 1 - i0)
            # wavefront over the strip's rows i0 .. i0 + h - 1: at step t, cell (i0 + s, t - s) of
            # every row s; each depends on cells of earlier steps only
            for t in range(1, v + h):
                for s in range(h):
                    j = t - s
                    if j < 1 or j > v:
                        continue
                    i = i0 + s
                    d, u, lf = R[n, i - 1, j - 1], R[n, i - 1, j], R[n, i, j - 1]
                    m, x, y = _min3(d, u, lf)  # m finite: every cell has a finite predecessor
                    # sum of exp(-(b - m) / gamma) in [0, 1] (inf borders -> 0), the minimum's is 1
                    sm = one + np.exp((m - x) / gamma) + np.exp((m - y) / gamma)
                    R[n, i, j] = (m - gamma * np.log(sm)) + C[n, i - 1, j - 1]


@njit(**_OPTS)
def soft_backward(R, gamma, E, lo, hi):
    """The expected alignments ``E[n] = d R[n, r, v] / d C[n]`` ``(r, v)`` from ``R (B, r + 2, v + 2)``
    for ``lo <= n < hi``, row by row from the end: ``E[i, j] = E[i+1, j] P_up[i+1, j] +
    E[i, j+1] P_left[i, j+1] + E[i+1, j+1] P_diag[i+1, j+1]`` (the torch backward's sum, in its
    order), with the softmin weights ``P`` of two rows at a time (``O(v)`` scratch)."""
    r, v = E.shape[1], E.shape[2]
    V = v + 2
    # flat scratch (faster to compile than 3-d arrays): weights (diag, up, left) of rows i + 1
    # and i at W[3 V t + V k + j], t the row's slot; E of rows i + 1 and i at Ea[V t + j]
    W = np.empty(6 * V, dtype=R.dtype)
    Ea = np.empty(2 * V, dtype=R.dtype)
    one = np.ones(1, dtype=R.dtype)[0]
    for n in range(lo, hi):
        for j in range(6 * V):
            W[j] = 0.0  # row r + 1 and the padding columns 0, v + 1: no weight
        for j in range(2 * V):
            Ea[j] = 0.0
        nx = 0  # slot of row i + 1
        for i in range(r, 0, -1):
            cu = 1 - nx
            wc, wn = 3 * V * cu, 3 * V * nx
            for j in range(1, v + 1):
                d, u, lf = R[n, i - 1, j - 1], R[n, i - 1, j], R[n, i, j - 1]
                m, x, y = _min3(d, u, lf)
                ex, ey = np.exp((m - x) / gamma), np.exp((m - y) / gamma)
                sm = one + ex + ey  # >= 1
                # the softmax weights: 1 / sm for the minimum (the first of equal minima: the
                # same sum), ex / sm, ey / sm for the others, in (diag, up, left) order
                wm, wx, wy = one / sm, ex / sm, ey / sm
                if m == d:
                    W[wc + j], W[wc + V + j], W[wc + 2 * V + j] = wm, wx, wy
                elif m == u:
                    W[wc + j], W[wc + V + j], W[wc + 2 * V + j] = wx, wm, wy
                else:
                    W[wc + j], W[wc + V + j], W[wc + 2 * V + j] = wx, wy, wm
            ec, en = V * cu, V * nx
            Ea[ec + v + 1] = 0.0
            for j in range(v, 0, -1):
                if i == r and j == v:
                    e = 1.0  # dR[r, v] / dR[r, v]
                else:
                    e = Ea[en + j] * W[wn + V + j] + Ea[ec + j + 1] * W[wc + 2 * V + j + 1] + Ea[en + j + 1] * W[wn + j + 1]
                Ea[ec + j] = e
                E[n, i - 1, j - 1] = e
            nx = cu


def launch(kernel, args, n_pairs: int, threads: int) -> None:
    """``kernel(*args, lo, hi)`` over the pairs ``0 <= n < n_pairs``: in this thread, or split into
    ``threads`` contiguous ranges of pairs, one per thread (this one runs the first).  Each pair is
    computed by the same code whatever the split, so results do not depend on ``threads``."""
    threads = max(1, min(int(threads), n_pairs))
    if threads == 1:
        kernel(*args, 0, n_pairs)
        return
    bounds = [n_pairs * t // threads for t in range(threads + 1)]
    errors = []

    def work(lo, hi):
        try:
            kernel(*args, lo, hi)
        except BaseException as e:  # pragma: no cover -- re-raised below; the kernels do not raise
            errors.append(e)

    pool = [threading.Thread(target=work, args=(bounds[t], bounds[t + 1]), daemon=True) for t in range(1, threads)]
    for th in pool:
        th.start()
    try:
        work(bounds[0], bounds[1])
    finally:
        for th in pool:
            th.join()
    if errors:  # pragma: no cover
        raise errors[0]
