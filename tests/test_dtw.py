"""DTW against an independent O(r v) NumPy dynamic program; open-end phase; soft-DTW."""

import importlib
import math

import numpy as np
import pytest
import torch

import torchprim as tp
from torchprim.dtw import _soft_dtw_autograd, dtw, pairwise_cost, phase_from_path, soft_dtw, soft_phase

D64 = torch.float64


def numpy_dtw(a, b, open_end=False, squared=False):
    r, v = len(a), len(b)
    D = np.full((r + 1, v + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, r + 1):
        for j in range(1, v + 1):
            c = np.sum((a[i - 1] - b[j - 1]) ** 2) if squared else np.linalg.norm(a[i - 1] - b[j - 1])
            D[i, j] = c + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    i = int(np.argmin(D[1:, v])) + 1 if open_end else r
    dist = D[i, v]
    path, j = [(i - 1, v - 1)], v
    while i > 1 or j > 1:
        opts = []
        if i > 1 and j > 1:
            opts.append((D[i - 1, j - 1], 0))
        if i > 1:
            opts.append((D[i - 1, j], 1))
        if j > 1:
            opts.append((D[i, j - 1], 2))
        _, mv = min(opts, key=lambda t: (t[0], t[1]))
        i, j = (i - 1, j - 1) if mv == 0 else ((i - 1, j) if mv == 1 else (i, j - 1))
        path.append((i - 1, j - 1))
    return dist, np.array(path[::-1])


def numpy_soft_dtw(a, b, gamma):
    r, v = len(a), len(b)
    R = np.full((r + 1, v + 1), np.inf)
    R[0, 0] = 0.0
    for i in range(1, r + 1):
        for j in range(1, v + 1):
            c = np.sum((a[i - 1] - b[j - 1]) ** 2)
            prev = np.array([R[i - 1, j - 1], R[i - 1, j], R[i, j - 1]])
            m = prev.min()
            R[i, j] = c + (m - gamma * np.log(np.exp(-(prev - m) / gamma).sum()) if np.isfinite(m) else np.inf)
    return R[r, v]


@pytest.mark.parametrize("open_end", [False, True])
def test_dtw_matches_numpy_dynamic_program(gen, open_end):
    a = torch.randn(23, 3, generator=gen, dtype=D64).cumsum(0)
    b = torch.randn(17, 3, generator=gen, dtype=D64).cumsum(0)
    res = dtw(a, b, open_end=open_end)
    dist, path = numpy_dtw(a.numpy(), b.numpy(), open_end)
    assert float(res.distance) == pytest.approx(dist, rel=1e-12)
    np.testing.assert_array_equal(res.path[0].numpy(), path)
    # rho: the largest reference index matched to each observed sample, over r
    rho = np.zeros(17)
    for i, j in path:
        rho[j] = max(rho[j], (i + 1) / 23)
    np.testing.assert_allclose(res.rho.numpy(), rho)


def test_squared_costs_match_numpy_and_dtaidistance(gen):
    """squared=True: the dynamic program on squared Euclidean costs; dtaidistance (a test oracle from
    the bench extra) reports the square root of the same accumulated cost."""
    a = torch.randn(31, 3, generator=gen, dtype=D64).cumsum(0)
    b = torch.randn(26, 3, generator=gen, dtype=D64).cumsum(0)
    res = dtw(a, b, squared=True)
    dist, path = numpy_dtw(a.numpy(), b.numpy(), squared=True)
    assert float(res.distance) == pytest.approx(dist, rel=1e-12)
    np.testing.assert_array_equal(res.path[0].numpy(), path)
    dtai = pytest.importorskip("dtaidistance.dtw_ndim", reason="dtaidistance (the bench extra) is not installed")
    assert math.sqrt(float(res.distance)) == pytest.approx(dtai.distance(a.numpy(), b.numpy()), rel=1e-12)


def test_batched_dtw_equals_loop(gen, dtw_path):
    """12 pairs in one call against one call per pair."""
    a = torch.randn(12, 15, 2, generator=gen, dtype=D64)
    b = torch.randn(12, 9, 2, generator=gen, dtype=D64)
    res = dtw(a, b, open_end=True)
    for n in range(12):
        single = dtw(a[n], b[n], open_end=True)
        torch.testing.assert_close(res.distance[n], single.distance)
        torch.testing.assert_close(res.rho[n], single.rho)
        assert torch.equal(res.path[n], single.path[0])


@pytest.fixture(params=["numba", "numpy pairs", "torch batch"])
def dtw_path(request, monkeypatch):
    """Run a test through every implementation: the numba kernels (CPU tensors), and without them
    (numba unavailable) CPU pair-by-pair NumPy (small batches) and the batched torch path (large
    batches, other devices), by moving the batch-size threshold."""
    mod = importlib.import_module("torchprim.dtw")  # the module (torchprim.dtw the name is the function)
    if request.param == "numba":
        assert mod._kernels() is not None  # numba is a dependency: its kernels must load here
    else:
        monkeypatch.setattr(mod, "_kernels", lambda: None)
    monkeypatch.setattr(mod, "_NUMPY_MAX_PAIRS", 10**9 if request.param == "numpy pairs" else 0)
    monkeypatch.setattr(mod, "_NUMPY_MIN_CELLS", 10**12)
    return request.param


@pytest.mark.parametrize("shape", [(1, 1), (1, 6), (7, 1), (2, 9), (13, 13), (40, 25)])
def test_both_paths_equal_numpy_on_ties_and_edges(gen, shape, dtw_path):
    """Both implementations equal the textbook program bitwise, including its tie rule (diagonal,
    up, left) on plateaus: a robot at rest repeats its samples, which makes ties common."""
    r, v = shape
    a = torch.randn(r, 2, generator=gen, dtype=D64).round()  # integer grid: many exact ties
    b = torch.randn(v, 2, generator=gen, dtype=D64).round()
    a[: r // 2] = a[0]  # a plateau at the start
    for open_end in (False, True):
        dist, path = numpy_dtw(a.numpy(), b.numpy(), open_end, squared=True)
        single = dtw(a, b, open_end=open_end, squared=True)
        batch = dtw(torch.stack([a, a + 1.0]), torch.stack([b, b + 1.0]), open_end=open_end, squared=True)
        for res, n in ((single, None), (batch, 0), (batch, 1)):
            d = res.distance if n is None else res.distance[n]
            assert float(d) == dist  # bitwise: the same operations in the same order
            np.testing.assert_array_equal(res.path[0 if n is None else n].numpy(), path)
        rho = np.zeros(v)
        for i, j in path:
            rho[j] = max(rho[j], (i + 1) / r)
        np.testing.assert_array_equal(single.rho.numpy(), rho)


def test_float32_and_distance_gradient_along_the_path(gen, dtw_path):
    a = torch.randn(11, 3, generator=gen, dtype=D64)
    b = torch.randn(8, 3, generator=gen, dtype=D64)
    res32 = dtw(a.float(), b.float())
    assert res32.distance.dtype == torch.float32
    assert float(res32.distance) == pytest.approx(numpy_dtw(a.numpy(), b.numpy())[0], rel=1e-5)
    with pytest.raises(TypeError, match="bfloat16"):  # half precision is refused (the _checks rule)
        dtw(a.to(torch.bfloat16), b.to(torch.bfloat16))
    # the distance is the cost summed along the optimal path: gradcheck (the path is locally constant)
    ag, bg = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, y: dtw(x, y).distance, (ag, bg))
    ab = torch.randn(3, 9, 2, generator=gen, dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: dtw(x, b[:, :2], open_end=True).distance, (ab,))
    # the gradient is the cost's, summed along the optimal path (brute force: mask of the path cells)
    res = dtw(ag, bg)
    (grad_a,) = torch.autograd.grad(res.distance, ag)
    mask = torch.zeros(11, 8, dtype=D64)
    mask[res.path[0][:, 0], res.path[0][:, 1]] = 1.0
    diff = a[:, None] - b[None]  # (11, 8, 3)
    expected = (mask[..., None] * diff / diff.norm(dim=-1, keepdim=True)).sum(1)
    torch.testing.assert_close(grad_a, expected)
    # coincident samples (a shared start point, a cell off the path at distance 0): finite gradients,
    # zero at the coincident cell, instead of sqrt's 0 / 0
    x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]], dtype=D64, requires_grad=True)
    y = torch.tensor([[0.0, 0.0], [10.0, 1.0], [3.0, 0.0], [10.0, 2.0]], dtype=D64, requires_grad=True)
    gx, gy = torch.autograd.grad(dtw(x, y).distance, (x, y))
    assert bool(torch.isfinite(gx).all()) and bool(torch.isfinite(gy).all())
    assert torch.isfinite(torch.autograd.grad(pairwise_cost(x, y).sum(), x)[0]).all()
    # and its value is bitwise the one without autograd
    assert float(dtw(ag, bg).distance.detach()) == float(dtw(a, b).distance)


def test_open_end_recovers_the_phase_of_a_partial_warped_copy():
    r = 200
    t = torch.linspace(0, 1, r, dtype=D64)
    ref = torch.stack([torch.sin(2 * math.pi * t), torch.cos(3 * math.pi * t), t], -1)
    warp = lambda u: u**1.3  # a time-warped execution of the same movement
    n_obs = 150
    u = torch.linspace(0, 1, n_obs, dtype=D64)
    obs_full = torch.stack([torch.sin(2 * math.pi * warp(u)), torch.cos(3 * math.pi * warp(u)), warp(u)], -1)
    k = int(0.3 * n_obs)  # the first 30 %
    res = dtw(ref, obs_full[:k], open_end=True)
    true_phase = warp(u[:k])  # the reference phase each observed sample corresponds to
    assert float((res.rho - true_phase).abs().max()) < 0.03
    assert float(res.rho[-1]) == pytest.approx(float(true_phase[-1]), abs=0.02)


def test_soft_dtw_matches_numpy_tends_to_dtw_and_gradcheck(gen):
    a = torch.randn(12, 2, generator=gen, dtype=D64)
    b = torch.randn(9, 2, generator=gen, dtype=D64)
    for g in (1.0, 0.1):
        assert float(soft_dtw(a, b, g)) == pytest.approx(numpy_soft_dtw(a.numpy(), b.numpy(), g), rel=1e-10)
    # gamma -> 0: DTW on squared costs
    hard = numpy_soft_dtw(a.numpy(), b.numpy(), 1e-10)
    assert float(soft_dtw(a, b, 1e-3)) == pytest.approx(hard, abs=0.05)
    assert torch.autograd.gradcheck(lambda x, y: soft_dtw(x, y, 0.5), (a[:6].clone().requires_grad_(True),
                                                                      b[:5].clone().requires_grad_(True)))
    ab = torch.randn(3, 8, 2, generator=gen, dtype=D64, requires_grad=True)
    bb = torch.randn(3, 6, 2, generator=gen, dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: soft_dtw(x, y, 0.3), (ab, bb))


@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (6, 1), (9, 4)])
def test_soft_dtw_edge_shapes_match_numpy_with_gradients(gen, shape):
    r, v = shape
    a = torch.randn(2, r, 2, generator=gen, dtype=D64, requires_grad=True)
    b = torch.randn(2, v, 2, generator=gen, dtype=D64)
    val = soft_dtw(a, b, 0.4)
    for n in range(2):
        assert float(val[n].detach()) == pytest.approx(numpy_soft_dtw(a[n].detach().numpy(), b[n].numpy(), 0.4), rel=1e-12)
    # the custom backward against autograd through the out-of-place recursion
    (g1,) = torch.autograd.grad(val.sum(), a)
    (g2,) = torch.autograd.grad(_soft_dtw_autograd(pairwise_cost(a, b, squared=True), 0.4).sum(), a)
    torch.testing.assert_close(g1, g2, rtol=1e-10, atol=1e-12)


def test_anti_diagonal_vectorisation_handles_500_by_500(gen):
    a = torch.randn(500, 2, generator=gen, dtype=D64).cumsum(0)
    b = a[::2] + 0.01 * torch.randn(250, 2, generator=gen, dtype=D64)
    res = dtw(a, b)
    assert res.path[0].shape[1] == 2 and int(res.path[0][-1, 0]) == 499
    assert float(soft_dtw(a[:200], b[:100], 0.1)) > -1e9


def test_bad_inputs():
    with pytest.raises(ValueError, match="same D"):
        dtw(torch.zeros(5, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="empty"):
        dtw(torch.zeros(5, 2), torch.zeros(0, 2))
    with pytest.raises(ValueError, match="NaN"):
        dtw(torch.zeros(5, 2), torch.full((3, 2), float("nan")))
    with pytest.raises(ValueError, match="gamma"):
        soft_dtw(torch.zeros(5, 2), torch.zeros(3, 2), gamma=0.0)



def test_soft_phase_is_a_differentiable_phase_estimate(gen):
    t = torch.linspace(0, 1, 60, dtype=D64)
    ref = torch.stack([torch.sin(3 * t), torch.cos(2 * t)], -1)
    u = torch.linspace(0, 1, 40, dtype=D64)[:15]
    obs = torch.stack([torch.sin(3 * u**1.2), torch.cos(2 * u**1.2)], -1)
    hard = dtw(ref, obs, open_end=False).phase
    # the autograd soft-DTW equals the custom-backward one
    C = pairwise_cost(ref, obs, squared=True)[None]
    torch.testing.assert_close(_soft_dtw_autograd(C, 0.1), soft_dtw(ref, obs, 0.1)[None])
    ph = soft_phase(ref[:25], obs, gamma=1e-3)
    hard_oe = dtw(ref[:25], obs).phase  # same reference span, closed end
    # (the last sample differs by definition: eq. 9 takes the largest matched reference index, the
    # soft phase the mean of the alignment, and the closed end maps the last sample to the rest)
    assert float((ph[:-1] - hard_oe[:-1]).abs().max()) < 0.05
    a = obs[:6].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: soft_phase(ref[:10], x, gamma=0.5), (a,))
    assert hard.shape == (15,)


@pytest.mark.parametrize("scale", [1e30, 1e-30])
def test_float32_extreme_scales_do_not_overflow(gen, scale, dtw_path):
    """Reproducer: float32 data at 1e30 gave an inf distance (the squared cost 1e60 overflows although
    the distance 1e31 is representable); now both scales match float64 NumPy."""
    a = torch.randn(9, 2, generator=gen, dtype=D64).cumsum(0)
    b = torch.randn(7, 2, generator=gen, dtype=D64).cumsum(0)
    res = dtw((a * scale).float(), (b * scale).float())
    dist, path = numpy_dtw(a.numpy() * scale, b.numpy() * scale)
    assert res.distance.dtype == torch.float32 and math.isfinite(float(res.distance))
    assert float(res.distance) == pytest.approx(dist, rel=1e-5)
    np.testing.assert_array_equal(res.path[0].numpy(), path)
    C = pairwise_cost((a * scale).float(), (b * scale).float())
    assert bool(torch.isfinite(C).all())
    np.testing.assert_allclose(C.double().numpy() / scale, pairwise_cost(a, b).numpy(), rtol=1e-5)


def test_rescaling_is_exact_and_true_overflow_is_refused(gen, dtw_path):
    a = torch.randn(8, 3, generator=gen, dtype=D64)
    b = torch.randn(6, 3, generator=gen, dtype=D64)
    big = 2.0**600  # squared costs ~2^1200 overflow float64: the rescaled path, bitwise the unscaled one
    assert float(dtw(a * big, b * big).distance) == float(dtw(a, b).distance) * big
    ag = (a * big).requires_grad_(True)
    (g,) = torch.autograd.grad(dtw(ag, b * big).distance, ag)
    ref = a.clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(dtw(ref, b).distance, ref)
    torch.testing.assert_close(g, g_ref)  # the gradient of |a - b| is scale free
    with pytest.raises(ValueError, match="overflows"):  # squared: 2^1200 is not a float64
        dtw(a * big, b * big, squared=True)
    with pytest.raises(ValueError, match="overflows"):
        dtw(torch.full((3, 2), 3e38), torch.full((3, 2), -3e38))  # |a - b| = 6e38 > float32 max
    with pytest.raises(ValueError, match="overflows"):
        pairwise_cost(a.float() * 1e30, b.float() * 1e30, squared=True)


def test_soft_dtw_tiny_gamma_is_hard_dtw_with_its_gradient(gen):
    """Reproducer: soft_dtw(a, b, gamma=1e-30) had a NaN gradient (exp((R' - R - C) / gamma) of a
    rounded difference overflowed); the limit is hard DTW on squared costs and its path gradient."""
    a = torch.randn(12, 2, generator=gen, dtype=D64)
    b = torch.randn(9, 2, generator=gen, dtype=D64)
    ag = a.clone().requires_grad_(True)
    val = soft_dtw(ag, b, gamma=1e-30)
    (g,) = torch.autograd.grad(val, ag)
    hard = dtw(ag, b, squared=True)
    (g_hard,) = torch.autograd.grad(hard.distance, ag)
    assert bool(torch.isfinite(g).all())
    assert float(val.detach()) == pytest.approx(float(hard.distance.detach()), rel=1e-12)
    torch.testing.assert_close(g, g_hard, rtol=1e-9, atol=1e-9)
    for gamma in (1e-300, 5e-324, 1e-8):  # down to the smallest subnormal
        (gg,) = torch.autograd.grad(soft_dtw(ag, b, gamma), ag)
        torch.testing.assert_close(gg, g_hard, rtol=1e-6, atol=1e-6)
    # batched, float32, and the double-backward path of soft_phase
    ab = torch.randn(3, 7, 2, generator=gen, requires_grad=True)
    bb = torch.randn(3, 5, 2, generator=gen)
    (gb,) = torch.autograd.grad(soft_dtw(ab, bb, 1e-30).sum(), ab)
    (gh,) = torch.autograd.grad(dtw(ab, bb, squared=True).distance.sum(), ab)
    torch.testing.assert_close(gb, gh, rtol=1e-4, atol=1e-4)
    ph = soft_phase(a, b, gamma=1e-30)
    assert bool(torch.isfinite(ph).all())
    # soft_phase is the alignment's mean reference time, the hard phase its last: on a unique path with
    # one reference sample per observed one they agree
    x = torch.linspace(0, 1, 9, dtype=D64)[:, None]
    torch.testing.assert_close(soft_phase(x, x, 1e-30), dtw(x, x).phase)


def test_soft_dtw_scaled_data_and_gamma_checks(gen):
    a = torch.randn(6, 2, generator=gen, dtype=D64)
    b = torch.randn(5, 2, generator=gen, dtype=D64)
    ref = soft_dtw(a, b, 0.1)
    s = 2.0**60  # max |x| beyond sqrt(float32 max / (4 D (r + v))): rescaled; sdtw(s a, s b, s^2 g) = s^2 sdtw
    got = soft_dtw((a * s).float(), (b * s).float(), 0.1 * s * s)
    assert float(got) == pytest.approx(float(ref) * s * s, rel=1e-5)
    with pytest.raises(ValueError, match="overflows"):
        soft_dtw(a * 1e200, b * 1e200, 0.1)  # squared costs of 1e400: not a float64
    with pytest.raises(TypeError, match="gamma"):
        soft_dtw(a, b, "0.1")
    with pytest.raises(TypeError, match="gamma"):
        soft_dtw(a, b, True)
    with pytest.raises(ValueError, match="gamma"):
        soft_dtw(a, b, -1.0)
    with pytest.raises(ValueError, match="gamma"):
        soft_phase(a, b, float("inf"))
    assert float(soft_dtw(a, b, torch.tensor(0.1, dtype=D64))) == float(ref)  # a 0-d tensor is a number


BAD_DTW = [
    (lambda a, b: dtw("a", b), TypeError, "reference"),
    (lambda a, b: dtw(a, None), TypeError, "observed"),
    (lambda a, b: dtw(a.to(torch.complex128), b), TypeError, "complex"),
    (lambda a, b: dtw(a.half(), b.half()), TypeError, "float16"),
    (lambda a, b: dtw([[1.0, 2.0], [3.0]], b), TypeError, "reference"),
    (lambda a, b: dtw(torch.zeros(5, 0), torch.zeros(4, 0)), ValueError, "D >= 1"),
    (lambda a, b: dtw(torch.zeros(5), torch.zeros(4)), ValueError, "same D"),
    (lambda a, b: dtw(torch.zeros(0, 5, 2), torch.zeros(0, 4, 2)), ValueError, "empty"),
    (lambda a, b: dtw(torch.zeros(2, 5, 2), torch.zeros(3, 4, 2)), ValueError, "broadcast"),
    (lambda a, b: dtw(a, b, open_end="yes"), TypeError, "open_end"),
    (lambda a, b: dtw(a, b, squared=1), TypeError, "squared"),
    (lambda a, b: dtw(a, torch.full((4, 2), float("inf"), dtype=D64)), ValueError, "NaN or inf"),
    (lambda a, b: pairwise_cost("a", b), TypeError, "reference"),
    (lambda a, b: pairwise_cost(a, torch.zeros(4, 3, dtype=D64)), ValueError, "same D"),
    (lambda a, b: pairwise_cost(a, torch.full((4, 2), float("nan"), dtype=D64)), ValueError, "NaN"),
    (lambda a, b: soft_dtw(a, b, None), TypeError, "gamma"),
    (lambda a, b: soft_dtw(a.to(torch.complex128), b, 0.1), TypeError, "complex"),
    (lambda a, b: soft_dtw(a, torch.zeros(0, 2), 0.1), ValueError, "empty"),
    (lambda a, b: soft_phase(a, b, "a"), TypeError, "gamma"),
    (lambda a, b: soft_phase(a.to(torch.bfloat16), b, 0.1), TypeError, "bfloat16"),
    (lambda a, b: phase_from_path(torch.zeros(3, 2, dtype=torch.long), "a", 3), TypeError, "v must be"),
    (lambda a, b: phase_from_path(torch.zeros(3, 2, dtype=torch.long), 0, 3), ValueError, "v must be"),
    (lambda a, b: phase_from_path(torch.tensor([[0, 5]]), 3, 3), ValueError, "0 <= j < v"),
    (lambda a, b: phase_from_path(torch.tensor([[0, -1]]), 3, 3), ValueError, "path indices"),
    (lambda a, b: phase_from_path(torch.zeros(3, dtype=torch.long), 3, 3), ValueError, r"\(L, 2\)"),
    (lambda a, b: phase_from_path(torch.full((1, 2), 0.5), 3, 3), TypeError, "integer"),
    (lambda a, b: phase_from_path("a", 3, 3), TypeError, "path"),
]


@pytest.mark.parametrize("call,exc,word", BAD_DTW)
def test_bad_inputs_raise_named_errors(gen, call, exc, word):
    a = torch.randn(5, 2, generator=gen, dtype=D64)
    b = torch.randn(4, 2, generator=gen, dtype=D64)
    with pytest.raises(exc, match=word):
        call(a, b)


def test_phase_from_path_matches_dtw():
    a = torch.linspace(0, 1, 6, dtype=D64)[:, None]
    b = torch.linspace(0, 1, 4, dtype=D64)[:, None] ** 2
    res = dtw(a, b)
    from torchprim.dtw import phase_from_path

    torch.testing.assert_close(phase_from_path(res.path[0], 4, 6), res.rho.to(torch.get_default_dtype()))


# ------------------------------------------------------------------------------------- torch.func


def test_soft_dtw_under_torch_func_equals_autograd_and_the_batched_call(gen):
    """grad / jacrev (validation on or off) equal autograd; vmap over pairs equals the batched call,
    per-sample gradients (vmap of grad) equal autograd of the batched sum, bitwise; a second
    derivative raises instead of silently dropping the alignment's derivative."""
    a = torch.randn(9, 2, generator=gen, dtype=D64)
    b = torch.randn(6, 2, generator=gen, dtype=D64)
    A = torch.randn(5, 9, 2, generator=gen, dtype=D64)
    B = torch.randn(5, 6, 2, generator=gen, dtype=D64)
    ag, Ag = a.clone().requires_grad_(True), A.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(soft_dtw(ag, b, 0.3), ag)
    (ref_b,) = torch.autograd.grad(soft_dtw(Ag, B, 0.3).sum(), Ag)
    for on in (True, False):
        with tp.validate_args(on):
            assert torch.equal(torch.func.grad(lambda x: soft_dtw(x, b, 0.3))(a), ref)
            jac = torch.func.jacrev(lambda x: soft_dtw(x, B, 0.3))(A)  # (5, 5, 9, 2): pair n depends on A[n] only
            torch.testing.assert_close(jac.sum(0), ref_b, rtol=0, atol=0)
    with tp.validate_args(False):
        assert torch.equal(torch.func.vmap(lambda x, y: soft_dtw(x, y, 0.3))(A, B), soft_dtw(A, B, 0.3))
        assert torch.equal(torch.func.vmap(torch.func.grad(lambda x, y: soft_dtw(x, y, 0.3)))(A, B), ref_b)
        assert torch.equal(torch.func.vmap(lambda x: soft_dtw(x, b, 0.3), in_dims=0)(A), soft_dtw(A, b, 0.3))
    with pytest.raises(RuntimeError, match="differentiable once"):
        torch.func.grad(lambda x: torch.func.grad(lambda y: soft_dtw(y, b, 0.3))(x).sum())(a)
    (g,) = torch.autograd.grad(soft_dtw(ag, b, 0.3), ag, create_graph=True)
    with pytest.raises(RuntimeError, match="differentiable once"):
        g.sum().backward()


def test_dtw_distance_under_torch_func(gen, dtw_path):
    """The path search is a non-differentiable step: grad / jacrev of the distance equal autograd (the
    gradient along the optimal path), and with validation off vmap over pairs (return_path=False)
    equals the batched call."""
    a = torch.randn(11, 3, generator=gen, dtype=D64)
    b = torch.randn(8, 3, generator=gen, dtype=D64)
    A = torch.randn(4, 11, 3, generator=gen, dtype=D64)
    B = torch.randn(4, 8, 3, generator=gen, dtype=D64)
    ag, Ag = a.clone().requires_grad_(True), A.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(dtw(ag, b).distance, ag)
    assert torch.equal(torch.func.grad(lambda x: dtw(x, b).distance)(a), ref)
    (ref_b,) = torch.autograd.grad(dtw(Ag, B, open_end=True).distance.sum(), Ag)
    jac = torch.func.jacrev(lambda x: dtw(x, B, open_end=True, return_path=False).distance)(A)
    assert torch.equal(jac.sum(0), ref_b)
    with tp.validate_args(False):
        def fields(x, y):  # a DTWResult without its path (None: vmap returns tensors only)
            r = dtw(x, y, open_end=True, return_path=False)
            return r.distance, r.end, r.rho, r.phase

        res = torch.func.vmap(fields)(A, B)
        full = dtw(A, B, open_end=True)
        for got, want in zip(res, (full.distance, full.end, full.rho, full.phase)):
            assert torch.equal(got, want)
        per_sample = torch.func.vmap(torch.func.grad(lambda x, y: dtw(x, y, open_end=True, return_path=False).distance))(A, B)
        assert torch.equal(per_sample, ref_b)


def test_value_checks_are_skipped_with_validation_off():
    nan = torch.full((3, 2), float("nan"), dtype=D64)
    with tp.validate_args(False):
        assert bool(torch.isnan(dtw(torch.zeros(5, 2, dtype=D64), nan).distance))  # propagates instead of raising
        assert bool(torch.isnan(soft_dtw(torch.zeros(5, 2, dtype=D64), nan, 0.1)))
        rho = phase_from_path(torch.tensor([[0, 0], [1, 1]]), 2, 4)  # structural checks still run
        with pytest.raises(ValueError, match="path must be"):
            phase_from_path(torch.zeros(3, dtype=torch.long), 3, 3)
    torch.testing.assert_close(rho, torch.tensor([0.25, 0.5]))
    with pytest.raises(ValueError, match="NaN"):
        dtw(torch.zeros(5, 2, dtype=D64), nan)
