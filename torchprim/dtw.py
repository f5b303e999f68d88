"""Dynamic time warping (DTW), open-end DTW for partial observations, and soft-DTW.

Multi-dimensional DTW (paper 004 eq. 9, Shokoohi-Yekta et al.): the cost of matching reference
sample ``i`` with observed sample ``j`` is the Euclidean distance ``|R_i - v_j|``; the accumulated
cost ``D_ij = c_ij + min(D_{i-1,j}, D_{i,j-1}, D_{i-1,j-1})``.  The open-end variant aligns a
*partial* observation with the *start* of the reference: the path may end at any reference index
(``argmin_i D_{i,v}``).  The phase index vector (eq. 9) gives, for every observed sample, the
(last) reference index it is matched to, divided by ``r``.

Soft-DTW (Cuturi & Blondel 2017) replaces ``min`` by ``softmin_gamma`` on squared Euclidean costs;
it is differentiable in both inputs (a custom backward pass) and tends to DTW (on squared costs)
as ``gamma -> 0``.

All recursions run along anti-diagonals: one vectorised step per diagonal (``r + v - 1`` steps for
an ``r x v`` pair), batched over leading dims.  DTW's sweep works on strided views of a
batch-innermost layout (no index tensors per step).  On the CPU, up to 8 pairs, or pairs of
``r v >= 100,000`` cells, run pair by pair in NumPy with a scalar backtracking loop; other batches
and other devices run batched in torch.  Both give the textbook program's values bitwise (the same
operations in the same order).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np
import torch
from torch import Tensor

__all__ = ["dtw", "DTWResult", "soft_dtw", "soft_phase", "phase_from_path", "pairwise_cost"]


class DTWResult(NamedTuple):
    """``distance (...)``, ``end (...)`` (last reference index of the path), ``path`` a list (one per
    batch member, flattened order) of ``(L, 2)`` index pairs ``(reference, observed)`` (``None`` with
    ``return_path=False``), the phase index vector ``rho (..., v)`` of eq. 9 (``(i + 1) / r`` of the
    last matched reference sample ``i``, in ``(0, 1]``), and ``phase (..., v)``: the same match as
    a time fraction ``i / (r - 1)`` in ``[0, 1]`` (what a DMP or a resampled force profile is indexed by)."""

    distance: Tensor
    end: Tensor
    path: Optional[list]
    rho: Tensor
    phase: Tensor


def _check_pair(reference: Tensor, observed: Tensor):
    a = torch.as_tensor(reference)
    if not a.is_floating_point():
        a = a.to(torch.get_default_dtype())
    b = torch.as_tensor(observed, dtype=a.dtype, device=a.device)
    if a.dim() < 2 or b.dim() < 2 or a.shape[-1] != b.shape[-1]:
        raise ValueError(f"reference (..., r, D) and observed (..., v, D) need the same D; given {tuple(a.shape)}, {tuple(b.shape)}")
    if a.shape[-2] < 1 or b.shape[-2] < 1:
        raise ValueError("reference and observed must hold at least one sample each (empty observation)")
    if not bool(torch.isfinite(a).all()) or not bool(torch.isfinite(b).all()):
        raise ValueError("reference / observed contain NaN or inf")
    try:
        batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError:
        raise ValueError(f"batch dims {tuple(a.shape[:-2])} and {tuple(b.shape[:-2])} do not broadcast") from None
    return a.expand(batch + a.shape[-2:]), b.expand(batch + b.shape[-2:])


def pairwise_cost(reference: Tensor, observed: Tensor, squared: bool = False) -> Tensor:
    """``c_ij = |R_i - v_j|`` (or squared): ``(..., r, D), (..., v, D) -> (..., r, v)``.

    Accumulated one coordinate at a time, so the peak memory is a few ``(..., r, v)`` arrays, not
    the ``(..., r, v, D)`` differences (600 MB for 100 pairs of 500 x 3 samples); exact and
    differentiable (soft-DTW's gradient flows through it)."""
    d2 = None
    for k in range(reference.shape[-1]):
        term = (reference[..., :, None, k] - observed[..., None, :, k]) ** 2  # (..., r, v)
        d2 = term if d2 is None else d2 + term
    return d2 if squared else _safe_sqrt(d2)


def _safe_sqrt(d2: Tensor) -> Tensor:
    """``sqrt(d2)`` for ``d2 >= 0`` with a zero (sub)gradient at 0 instead of ``0 / 0 = NaN``:
    coincident samples (two movements that start at the same point) are common."""
    pos = d2 > 0
    return torch.where(pos, torch.where(pos, d2, torch.ones_like(d2)).sqrt(), torch.zeros_like(d2))


def _sweep(C, D, tmp, minimum, add) -> None:
    """Fill the accumulated costs ``D (r + 1, v + 1, B)`` from ``C (r, v, B)`` in place, one
    anti-diagonal ``i + j = k`` per step.

    With the batch innermost, the cells of a diagonal are rows ``v`` apart in the flattened ``D``
    (``D[i, k - i]`` is row ``i v + k``) and ``v - 1`` apart in the flattened ``C``, so every operand
    is a strided *view* (basic slicing, no index tensors, no copies).  Each cell is
    ``c + min(min(up, left), diag)``: the recursion's own operations, so the result is bitwise the
    textbook dynamic program.  ``minimum`` / ``add`` are NumPy's or torch's (same IEEE arithmetic)."""
    r, v = C.shape[0], C.shape[1]
    Df, Cf = D.reshape(-1, D.shape[-1]), C.reshape(-1, C.shape[-1])  # ((r+1)(v+1), B), (r v, B)
    cstep = max(v - 1, 1)  # v = 1: every diagonal holds one cell, any step works
    for k in range(2, r + v + 1):
        i0 = max(1, k - v)
        n = min(r, k - 1) - i0 + 1
        s = i0 * v + k  # row of D[i0, k - i0]
        e = s + (n - 1) * v + 1
        t = tmp[:n]
        minimum(Df[s - v - 1: e - v - 1: v], Df[s - 1: e - 1: v], out=t)  # D[i-1, j], D[i, j-1]
        minimum(t, Df[s - v - 2: e - v - 2: v], out=t)  # D[i-1, j-1]
        c0 = i0 * (v - 1) + k - v - 1  # row of C[i0 - 1, k - i0 - 1]
        add(Cf[c0: c0 + (n - 1) * cstep + 1: cstep], t, out=Df[s: e: v])


def _cost_layout(a: Tensor, b: Tensor, squared: bool) -> Tensor:
    """The costs of :func:`pairwise_cost` for the sweep, batch innermost and without autograd:
    ``(B, r, D), (B, v, D) -> (r, v, B)``.  In-place accumulation (2.5x faster than the
    differentiable form for 100 x 500 x 500, and no permuted copy); the same operations per
    element, so bitwise equal to it."""
    at, bt = a.detach().permute(1, 2, 0), b.detach().permute(1, 2, 0)  # (r, D, B), (v, D, B)
    d2 = torch.sub(at[:, None, 0], bt[None, :, 0]).square_()  # (r, v, B)
    tmp = torch.empty_like(d2) if a.shape[-1] > 1 else None
    for k in range(1, a.shape[-1]):
        torch.sub(at[:, None, k], bt[None, :, k], out=tmp).square_()
        d2.add_(tmp)
    return d2 if squared else d2.sqrt_()


# CPU batches run pair by pair in NumPy (see _dtw_numpy) up to this many pairs, or when each pair's
# matrices are large (r v >= _NUMPY_MIN_CELLS: the batched sweep is then memory bound; 100 pairs of
# 500 x 500 take 600 ms pair by pair and 780 ms batched here, with 4 instead of 390 MB)
_NUMPY_MAX_PAIRS = 8
_NUMPY_MIN_CELLS = 100_000


def _accumulate(Ct: Tensor) -> Tensor:
    """Accumulated costs ``(r, v, B) -> (r + 1, v + 1, B)`` (inf borders, ``D[0, 0] = 0``) in torch,
    no grad: the batched path (any device)."""
    r, v, Bn = Ct.shape
    D = Ct.new_full((r + 1, v + 1, Bn), float("inf"))
    D[0, 0] = 0.0
    _sweep(Ct, D, Ct.new_empty((min(r, v), Bn)), torch.minimum, torch.add)
    return D


def _dtw_numpy(a3: Tensor, b3: Tensor, squared: bool, open_end: bool):
    """Pair by pair on the CPU: the sweep in NumPy (per-operation overhead well below torch's: 6.0
    against 13.4 ms for 500 x 500 here) and a scalar backtracking loop (0.4 ms against 60 ms of
    batched tensor steps).  For a few pairs, or large ones, this beats the batched path, and it keeps
    one pair's matrices in memory at a time.  Returns ``dist (B,)``, 1-based ``end (B,)``,
    ``rho_idx (B, v)`` and the 1-based cells of every path."""
    r, v = a3.shape[-2], b3.shape[-2]
    dist, end, rho_idx, members = [], [], [], []
    for n in range(a3.shape[0]):
        Cn = _cost_layout(a3[n: n + 1], b3[n: n + 1], squared).numpy()  # (r, v, 1)
        D = np.full((r + 1, v + 1, 1), np.inf, dtype=Cn.dtype)
        D[0, 0] = 0.0
        _sweep(Cn, D, np.empty((min(r, v), 1), dtype=Cn.dtype), np.minimum, np.add)
        D = D[..., 0]  # (r + 1, v + 1)
        i = int(np.argmin(D[1:, v])) + 1 if open_end else r
        cells, ridx = _backtrack_one(D, i, v)
        dist.append(D[i, v])
        end.append(i)
        rho_idx.append(ridx)
        members.append(torch.from_numpy(cells))
    return (torch.tensor(np.array(dist), dtype=a3.dtype), torch.tensor(end), torch.from_numpy(np.stack(rho_idx)),
            members)


def _backtrack_one(D, i: int, v: int):
    """Warping path of one pair from its accumulated costs ``D (r + 1, v + 1)`` (NumPy), starting at
    the 1-based cell ``(i, v)``; ties go diagonal, then up, then left (the batched rule).  Returns the
    1-based cells from the start ``(L, 2)`` and the largest reference index per observed sample."""
    j = v
    cells = [(i, j)]
    inf = float("inf")
    while i > 1 or j > 1:
        dg = D[i - 1, j - 1] if (i > 1 and j > 1) else inf
        up = D[i - 1, j] if i > 1 else inf
        lf = D[i, j - 1] if j > 1 else inf
        if dg <= up and dg <= lf:
            i, j = i - 1, j - 1
        elif up <= lf:
            i -= 1
        else:
            j -= 1
        cells.append((i, j))
    cells = np.asarray(cells[::-1], dtype=np.int64)  # (L, 2), i and j non-decreasing
    rho_idx = np.zeros(v, dtype=np.int64)
    np.maximum.at(rho_idx, cells[:, 1] - 1, cells[:, 0])  # eq. 9: the largest i matched to each j
    return cells, rho_idx


def _backtrack_batch(D: Tensor, end: Tensor, v: int):
    """Batched backtracking with tensor ops (one step per path cell, all members at once): ``D
    (r + 1, v + 1, B)``, 1-based ``end (B,)``.  Returns the 1-based steps ``I, J (B, S)``, their
    validity ``A (B, S)`` (from the path's end backwards) and ``rho_idx (B, v)``."""
    Bn = D.shape[-1]
    Df = D.reshape(-1)  # cell (i, j) of member b at (i (v + 1) + j) B + b
    rows = torch.arange(Bn, device=D.device)
    inf = torch.tensor(float("inf"), dtype=D.dtype, device=D.device)
    ii, jj = end.clone(), torch.full((Bn,), v, dtype=torch.long, device=D.device)
    rho_idx = torch.zeros(Bn, v, dtype=torch.long, device=D.device)
    rho_idx[rows, jj - 1] = ii
    steps = [(ii, jj, torch.ones(Bn, dtype=torch.bool, device=D.device))]
    for s in range(D.shape[0] + v):  # a path has at most r + v - 1 cells
        active = (ii > 1) | (jj > 1)
        if s % 16 == 0 and not bool(active.any()):  # a host sync every 16 steps only
            break
        lin = ii * (v + 1) + jj  # (B,)
        cand = Df[(torch.stack([lin - v - 2, lin - v - 1, lin - 1], -1) * Bn + rows[:, None]).clamp_min(0)]
        cand = torch.where(torch.stack([(ii > 1) & (jj > 1), ii > 1, jj > 1], -1), cand, inf)  # diag, up, left
        move = cand.argmin(-1)  # ties: the first, as in _backtrack_one
        ii = torch.where(active, ii - (move <= 1).long(), ii)
        jj = torch.where(active, jj - (move != 1).long(), jj)
        cur = rho_idx[rows, jj - 1]
        rho_idx[rows, jj - 1] = torch.where(active, torch.maximum(cur, ii), cur)
        steps.append((ii, jj, active))
    I = torch.stack([t[0] for t in steps], -1)  # (B, S)
    J = torch.stack([t[1] for t in steps], -1)
    A = torch.stack([t[2] for t in steps], -1)
    return I, J, A, rho_idx


def dtw(reference: Tensor, observed: Tensor, *, open_end: bool = False, return_path: bool = True,
        squared: bool = False) -> DTWResult:
    """Multi-dimensional DTW of ``observed`` against ``reference`` with the warping path.

    Args:
        reference: ``(..., r, D)``; observed: ``(..., v, D)`` (batch dims broadcast).
        open_end: align the (partial) observation with the start of the reference only: the path
            ends at ``(argmin_i D_{i,v}, v)`` instead of ``(r, v)``.
        return_path: also return the paths (the phase vectors never need them).
        squared: match on squared Euclidean costs (the convention of e.g. dtaidistance, whose
            distance is the square root of this one's).

    Returns:
        :class:`DTWResult`.  ``distance`` is the accumulated (squared, with ``squared``) Euclidean
        cost along the path, bitwise the textbook dynamic program.  It is differentiable almost
        everywhere w.r.t. both sequences: its gradient is that of the costs summed along the optimal
        path (the path itself is piecewise constant); :func:`soft_dtw` is the smooth alternative.
    """
    a, b = _check_pair(reference, observed)
    batch, r, v = a.shape[:-2], a.shape[-2], b.shape[-2]
    dim = a.shape[-1]
    a3, b3 = a.reshape((-1, r, dim)), b.reshape((-1, v, dim))  # (B, r, D), (B, v, D)
    Bn = a3.shape[0]
    grad = torch.is_grad_enabled() and (a3.requires_grad or b3.requires_grad)
    pairwise = Bn <= _NUMPY_MAX_PAIRS or r * v >= _NUMPY_MIN_CELLS
    if a3.device.type == "cpu" and pairwise and a3.dtype in (torch.float32, torch.float64):
        dist, end, rho_idx, members = _dtw_numpy(a3, b3, squared, open_end)
    else:
        D = _accumulate(_cost_layout(a3, b3, squared))  # (r + 1, v + 1, B)
        if open_end:
            end = D[1:, v].argmin(0) + 1  # (B,) 1-based reference index
        else:
            end = torch.full((Bn,), r, dtype=torch.long, device=D.device)
        dist = D[end, v, torch.arange(Bn, device=D.device)]  # (B,)
        I, J, A, rho_idx = _backtrack_batch(D, end, v)
        members = None
        if return_path or grad:
            members = [torch.stack([I[n][A[n]], J[n][A[n]]], -1).flip(0) for n in range(Bn)]
    if grad:  # value bitwise from D, gradient of the costs along each optimal path (only its cells)
        cells = torch.nn.utils.rnn.pad_sequence([m.to(a3.device) for m in members], batch_first=True)  # (B, L, 2), 0 = pad
        valid = cells[..., 0] > 0  # (B, L)
        rows = torch.arange(Bn, device=a3.device)[:, None]
        idx = (cells - 1).clamp_min(0)
        d2 = (a3[rows, idx[..., 0]] - b3[rows, idx[..., 1]]).pow(2).sum(-1)  # (B, L) squared costs of the path cells
        cost = d2 if squared else _safe_sqrt(d2)
        on_path = torch.where(valid, cost, torch.zeros_like(cost)).sum(-1)  # (B,)
        dist = dist + (on_path - on_path.detach())
    paths = [(m - 1).cpu() for m in members] if return_path else None  # 0-based (L, 2)
    rho = rho_idx.to(a3.dtype) / r  # eq. 9
    phase = (rho_idx - 1).to(a3.dtype) / max(r - 1, 1)
    return DTWResult(dist.reshape(batch), end.reshape(batch) - 1, paths, rho.reshape(batch + (v,)), phase.reshape(batch + (v,)))


def phase_from_path(path: Tensor, v: int, r: int) -> Tensor:
    """Phase index vector (eq. 9) from one warping path ``(L, 2)``: ``rho_x = (max ref index for x + 1) / r``."""
    path = torch.as_tensor(path)
    rho = torch.zeros(v, dtype=torch.get_default_dtype())
    for i, j in path.tolist():
        rho[j] = max(float(rho[j]), (i + 1) / r)
    return rho


def _softmin(a: Tensor, b: Tensor, c: Tensor, gamma: float) -> Tensor:
    stack = torch.stack([a, b, c], -1)
    return -gamma * torch.logsumexp(-stack / gamma, -1)


def _soft_diagonals(r: int, v: int):
    """For every anti-diagonal ``k = i + j`` of the padded ``(r + 2, v + 2)`` soft-DTW matrices: the
    flat row of its first cell ``(i0, k - i0)``, one past its last, the step between its cells,
    and the flat row of the first cost ``C[i0 - 1, k - i0 - 1]`` with its step (see :func:`_sweep`)."""
    W = v + 2
    for k in range(2, r + v + 1):
        i0 = max(1, k - v)
        n = min(r, k - 1) - i0 + 1
        s = i0 * (W - 1) + k  # D[i, k - i] sits at row i (W - 1) + k
        c0 = i0 * (v - 1) + k - v - 1
        yield n, s, s + (n - 1) * (W - 1) + 1, W - 1, c0, max(v - 1, 1)


class _SoftDTW(torch.autograd.Function):
    """Soft-DTW value of a batch of cost matrices ``(B, r, v)`` with the Cuturi-Blondel backward.

    Both passes run one anti-diagonal per step on strided views of batch-innermost ``(r + 2,
    v + 2, B)`` matrices, as :func:`_sweep` does for DTW: no index tensors per step."""

    @staticmethod
    def forward(ctx, C: Tensor, gamma: float) -> Tensor:
        Bn, r, v = C.shape
        W = v + 2
        Ct = C.detach().permute(1, 2, 0).contiguous()  # (r, v, B)
        R = C.new_full((r + 2, W, Bn), float("inf"))  # (r + 2, v + 2, B), inf borders
        R[0, 0] = 0.0
        Rf, Cf = R.view(-1, Bn), Ct.view(-1, Bn)  # flat rows
        buf = C.new_empty((3, min(r, v), Bn))
        for n, s, e, st, c0, cs in _soft_diagonals(r, v):
            b = torch.stack([Rf[s - W - 1: e - W - 1: st], Rf[s - W: e - W: st], Rf[s - 1: e - 1: st]],
                            out=buf[:, :n])  # (3, n, B): R[i-1, j-1], R[i-1, j], R[i, j-1]
            lse = torch.logsumexp(b.div_(-gamma), 0)  # softmin_gamma = -gamma logsumexp(-x / gamma)
            torch.add(Cf[c0: c0 + (n - 1) * cs + 1: cs], lse, alpha=-gamma, out=Rf[s: e: st])
        ctx.save_for_backward(C, R)
        ctx.gamma = gamma
        return R[r, v].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable  # the hand-written backward is first order only
    def backward(ctx, grad_out: Tensor):
        C, R = ctx.saved_tensors
        gamma = ctx.gamma
        Bn, r, v = C.shape
        W = v + 2
        Cp = C.new_zeros((r + 2, W, Bn))  # (r + 2, v + 2, B) zero-padded costs
        Cp[1: r + 1, 1: v + 1] = C.permute(1, 2, 0)
        R = R.clone()
        R[:, v + 1] = -float("inf")
        R[r + 1, :] = -float("inf")
        R[r + 1, v + 1] = R[r, v]
        E = C.new_zeros((r + 2, W, Bn))  # expected alignment, E[r+1, v+1] = 1
        E[r + 1, v + 1] = 1.0
        Rf, Cf, Ef = R.view(-1, Bn), Cp.view(-1, Bn), E.view(-1, Bn)
        b1, b2 = C.new_empty((3, min(r, v), Bn)), C.new_empty((3, min(r, v), Bn))
        for n, s, e, st, _, _ in reversed(list(_soft_diagonals(r, v))):  # reverse anti-diagonals
            nb = [(s + W, e + W), (s + 1, e + 1), (s + W + 1, e + W + 1)]  # (i+1, j), (i, j+1), (i+1, j+1)
            x = torch.stack([Rf[a: z: st] for a, z in nb], out=b1[:, :n]).sub_(Rf[s: e: st])  # (3, n, B)
            x.sub_(torch.stack([Cf[a: z: st] for a, z in nb], out=b2[:, :n])).div_(gamma).exp_()
            out = torch.mul(Ef[nb[0][0]: nb[0][1]: st], x[0], out=Ef[s: e: st])
            out.addcmul_(Ef[nb[1][0]: nb[1][1]: st], x[1]).addcmul_(Ef[nb[2][0]: nb[2][1]: st], x[2])
        return grad_out[:, None, None] * E[1: r + 1, 1: v + 1].permute(2, 0, 1), None


def soft_dtw(reference: Tensor, observed: Tensor, gamma: float = 0.1) -> Tensor:
    """Soft-DTW discrepancy on squared Euclidean costs: ``(..., r, D), (..., v, D) -> (...)``.

    Differentiable w.r.t. both sequences (and anything upstream, e.g. a DMP rollout); tends to the
    DTW value on squared costs as ``gamma -> 0``.  Can be negative (it is not a distance).
    """
    if not isinstance(gamma, (int, float)) or not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"gamma must be a finite number > 0; given {gamma!r}")
    a, b = _check_pair(reference, observed)
    batch = a.shape[:-2]
    C = pairwise_cost(a, b, squared=True)  # (..., r, v)
    out = _SoftDTW.apply(C.reshape((-1,) + C.shape[-2:]), float(gamma))
    return out.reshape(batch)


def _soft_dtw_autograd(C: Tensor, gamma: float) -> Tensor:
    """Soft-DTW of cost matrices ``(B, r, v)`` with out-of-place torch ops only, so autograd can
    differentiate its gradient again (used by :func:`soft_phase`).  Diagonals are kept as vectors
    over the reference index ``i = 0..r`` (``R[i, k - i]``), padded with inf."""
    Bn, r, v = C.shape
    inf = torch.full((Bn, 1), float("inf"), dtype=C.dtype, device=C.device)
    i_all = torch.arange(r + 1, device=C.device)
    diag_prev2 = torch.cat([torch.zeros(Bn, 1, dtype=C.dtype, device=C.device), inf.expand(Bn, r)], -1)  # k = 0
    diag_prev = torch.full((Bn, r + 1), float("inf"), dtype=C.dtype, device=C.device)  # k = 1 (all border)
    for k in range(2, r + v + 1):
        j = k - i_all  # (r+1,)
        valid = (i_all >= 1) & (j >= 1) & (j <= v)
        up = torch.cat([inf, diag_prev[:, :-1]], -1)  # R[i-1, j] lives on diagonal k-1 at i-1
        left = diag_prev  # R[i, j-1] on diagonal k-1 at i
        diag = torch.cat([inf, diag_prev2[:, :-1]], -1)  # R[i-1, j-1] on diagonal k-2 at i-1
        cost = C[:, (i_all - 1).clamp(0, r - 1), (j - 1).clamp(0, v - 1)]  # (B, r+1)
        new = cost + _softmin(diag, up, left, gamma)
        cur = torch.where(valid, new, torch.full_like(new, float("inf")))
        diag_prev2, diag_prev = diag_prev, cur
    return diag_prev[:, r]  # R[r, v] is on diagonal r + v


def soft_phase(reference: Tensor, observed: Tensor, gamma: float = 0.1) -> Tensor:
    """Differentiable phase estimate: the soft-DTW expected alignment's mean reference time.

    ``E = d softDTW / d C`` is the expected alignment matrix (Cuturi & Blondel); for every observed
    sample ``j`` the phase is ``sum_i (i / (r - 1)) E_ij / sum_i E_ij``: ``(..., v)`` in ``[0, 1]``,
    differentiable w.r.t. both sequences: the soft counterpart of :attr:`DTWResult.phase` (which
    takes the *largest* matched reference index, eq. 9; the soft phase is the alignment's mean, so
    they differ where one observed sample matches many reference samples, e.g. at a closed end).
    """
    if not isinstance(gamma, (int, float)) or not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"gamma must be a finite number > 0; given {gamma!r}")
    a, b = _check_pair(reference, observed)
    batch, r, v = a.shape[:-2], a.shape[-2], b.shape[-2]
    C = pairwise_cost(a, b, squared=True).reshape((-1, r, v))
    with torch.enable_grad():
        Cg = C if C.requires_grad else C.detach().requires_grad_(True)
        val = _soft_dtw_autograd(Cg, float(gamma)).sum()
        (E,) = torch.autograd.grad(val, Cg, create_graph=C.requires_grad)
    t = torch.arange(r, dtype=C.dtype, device=C.device) / max(r - 1, 1)  # (r,)
    phase = (E * t[:, None]).sum(-2) / E.sum(-2).clamp_min(torch.finfo(C.dtype).tiny)
    return phase.reshape(batch + (v,))
