"""The numba kernels of torchprim.dtw against the torch and NumPy sweeps (bit for bit for hard DTW,
to rounding for soft-DTW), dtw_distance, the thread split, the fallback without numba, and the lazy
import."""

import importlib
import sys

import numpy as np
import pytest
import torch

import torchprim as tp
from conftest import needs_dynamo
from torchprim.dtw import DTWDistance, _soft_dtw_autograd, dtw, dtw_distance, pairwise_cost, soft_dtw

M = importlib.import_module("torchprim.dtw")  # the module (torchprim.dtw the name is the function)
D64 = torch.float64


def _without_kernels(monkeypatch, batched: bool):
    """The implementations that run without numba: NumPy pair by pair, or the batched torch sweep
    (the GPU path), by the batch-size threshold."""
    monkeypatch.setattr(M, "_kernels", lambda: None)
    monkeypatch.setattr(M, "_NUMPY_MAX_PAIRS", 0 if batched else 10**9)
    monkeypatch.setattr(M, "_NUMPY_MIN_CELLS", 10**12)


def _textbook(a, b, squared, open_end):
    """The O(r v) program with the kernels' stated operations: coordinates summed in order, an IEEE
    square root, min(min(up, left), diag); the open end's first minimum."""
    r, v = len(a), len(b)
    D = np.full((r + 1, v + 1), np.inf, dtype=a.dtype)
    D[0, 0] = 0.0
    for i in range(1, r + 1):
        for j in range(1, v + 1):
            c = (a[i - 1, 0] - b[j - 1, 0]) ** 2
            for k in range(1, a.shape[1]):
                c = c + (a[i - 1, k] - b[j - 1, k]) ** 2
            c = c if squared else np.sqrt(c)
            D[i, j] = c + min(min(D[i - 1, j], D[i, j - 1]), D[i - 1, j - 1])
    i = int(np.argmin(D[1:, v])) + 1 if open_end else r
    return D[i, v], i - 1


def _fields(res):
    return res.distance, res.end, res.rho, res.phase


SHAPES = [(23, 17, 3), (17, 23, 2), (1, 9, 2), (9, 1, 2), (1, 1, 1), (12, 12, 1), (30, 8, 4)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kernels_equal_the_torch_and_numpy_sweeps_bitwise(gen, monkeypatch, dtype):
    """distance, end, rho, phase and the paths of dtw, and dtw_distance (the O(v) two-row kernel),
    bit for bit the same from the kernels, the NumPy pairs and the batched torch sweep, float32 and
    float64, open end on / off, squared on / off, r != v, r = 1, v = 1, D = 1; with plateaus (a
    robot at rest repeats its samples) and integer data, whose exact ties test the tie rule."""
    cases = []
    for r, v, dim in SHAPES:
        a = torch.randn(3, r, dim, generator=gen, dtype=D64)
        b = torch.randn(3, v, dim, generator=gen, dtype=D64)
        a[0, : r // 2] = a[0, :1]  # a plateau
        a[1], b[1] = a[1].round(), b[1].round()  # many exact ties
        cases.append((a.to(dtype), b.to(dtype)))
    got = {}
    for name in ("numba", "numpy pairs", "torch batch"):
        with monkeypatch.context() as m:
            if name != "numba":
                _without_kernels(m, batched=name == "torch batch")
            got[name] = [(dtw(a, b, open_end=oe, squared=sq), dtw_distance(a, b, open_end=oe, squared=sq))
                         for a, b in cases for oe in (False, True) for sq in (False, True)]
    n = 0
    for a, b in cases:
        for oe in (False, True):
            for sq in (False, True):
                ref, ref_d = got["numba"][n]
                assert ref.distance.dtype == dtype and ref_d.distance.dtype == dtype
                for other in ("numpy pairs", "torch batch"):
                    res, res_d = got[other][n]
                    for x, y in zip(_fields(ref) + tuple(ref_d), _fields(res) + tuple(res_d)):
                        assert torch.equal(x, y), (other, a.shape, b.shape, oe, sq)
                    assert all(torch.equal(p, q) for p, q in zip(ref.path, res.path))
                assert torch.equal(ref_d.distance, ref.distance) and torch.equal(ref_d.end, ref.end)
                for k in range(3):  # and the textbook program's value (an independent oracle)
                    dist, end = _textbook(a[k].numpy(), b[k].numpy(), sq, oe)
                    assert ref.distance[k].item() == dist and ref.end[k].item() == end
                n += 1


def test_nan_with_validation_off_propagates_as_numpy(gen, monkeypatch):
    """With validation off a NaN propagates like np.minimum's: the distance is NaN, and the kernel's
    end, rho and path are those of the NumPy pairs (today's CPU path for a few pairs); the batched
    torch sweep's argmin prefers NaN candidates, so its path through NaN cells may differ."""
    a = torch.randn(2, 9, 2, generator=gen, dtype=D64)
    b = torch.randn(2, 7, 2, generator=gen, dtype=D64)
    a[0, 3, 1] = float("nan")
    b[1, 5, 0] = float("nan")
    with tp.validate_args(False):
        for oe in (False, True):
            ref = dtw(a, b, open_end=oe)
            d = dtw_distance(a, b, open_end=oe)
            with monkeypatch.context() as m:
                _without_kernels(m, batched=False)
                res = dtw(a, b, open_end=oe)
            assert bool(torch.isnan(ref.distance).all()) and bool(torch.isnan(d.distance).all())
            assert torch.equal(ref.end, res.end) and torch.equal(d.end, res.end)
            assert torch.equal(ref.rho, res.rho) and all(torch.equal(p, q) for p, q in zip(ref.path, res.path))


def test_soft_dtw_kernels_equal_the_torch_recursion_to_rounding(gen, monkeypatch):
    """Value and gradient of soft_dtw from the kernels against the torch sweeps (rtol 1e-12 in
    float64, r != v, r = 1, v = 1) and against autograd through the out-of-place recursion; float32
    close to float64."""
    for r, v in ((13, 9), (9, 13), (1, 6), (6, 1), (1, 1), (30, 30)):
        a = torch.randn(3, r, 2, generator=gen, dtype=D64, requires_grad=True)
        b = torch.randn(3, v, 2, generator=gen, dtype=D64, requires_grad=True)
        for gamma in (1.0, 0.1, 1e-3):
            val = soft_dtw(a, b, gamma)
            ga, gb = torch.autograd.grad(val.sum(), (a, b))
            with monkeypatch.context() as m:
                m.setattr(M, "_kernels", lambda: None)
                val_t = soft_dtw(a, b, gamma)
                ga_t, gb_t = torch.autograd.grad(val_t.sum(), (a, b))
            torch.testing.assert_close(val, val_t, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(ga, ga_t, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(gb, gb_t, rtol=1e-12, atol=1e-12)
        C = pairwise_cost(a, b, squared=True).reshape(3, r, v)
        (g_auto,) = torch.autograd.grad(_soft_dtw_autograd(C, 0.1).sum(), a)
        (g_k,) = torch.autograd.grad(soft_dtw(a, b, 0.1).sum(), a)
        torch.testing.assert_close(g_k, g_auto, rtol=1e-10, atol=1e-12)
        a32 = a.detach().float().requires_grad_(True)
        v32 = soft_dtw(a32, b.detach().float(), 0.1)
        (g32,) = torch.autograd.grad(v32.sum(), a32)
        assert v32.dtype == torch.float32 and g32.dtype == torch.float32
        torch.testing.assert_close(v32.double(), soft_dtw(a, b, 0.1).detach(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(g32.double(), g_k, rtol=1e-4, atol=1e-4)


def test_the_thread_split_gives_the_single_thread_results_bitwise(gen, monkeypatch):
    """Several threads over ranges of pairs (torch.get_num_threads() of them, at any size here)
    compute every pair with the same code: the same bits as one thread."""
    A = torch.randn(7, 20, 3, generator=gen, dtype=D64)
    B = torch.randn(7, 15, 3, generator=gen, dtype=D64)
    Ag = A.clone().requires_grad_(True)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = dtw(A, B, open_end=True), dtw_distance(A, B), soft_dtw(Ag, B, 0.2)
        (g_one,) = torch.autograd.grad(one[2].sum(), Ag)
        monkeypatch.setattr(M, "_PARALLEL_MIN_CELLS", 0)
        monkeypatch.setattr(M, "_SOFT_PARALLEL_MIN_CELLS", 0)
        seen = []
        real = M._kernels().launch
        monkeypatch.setattr(M._kernels(), "launch", lambda k, args, n, threads: (seen.append(threads), real(k, args, n, threads)))
        torch.set_num_threads(3)
        many = dtw(A, B, open_end=True), dtw_distance(A, B), soft_dtw(Ag, B, 0.2)
        (g_many,) = torch.autograd.grad(many[2].sum(), Ag)
    finally:
        torch.set_num_threads(before)
    assert seen and all(t == 3 for t in seen)
    for x, y in zip(_fields(one[0]) + tuple(one[1]) + (one[2],), _fields(many[0]) + tuple(many[1]) + (many[2],)):
        assert torch.equal(x, y)
    assert all(torch.equal(p, q) for p, q in zip(one[0].path, many[0].path))
    assert torch.equal(g_one, g_many)


def test_calls_from_several_python_threads_at_once(gen):
    """The kernels release the GIL and keep their scratch per call: concurrent calls from user
    threads give each call's own results."""
    import threading

    pairs = [(torch.randn(3, 30, 2, generator=gen, dtype=D64), torch.randn(3, 20, 2, generator=gen, dtype=D64))
             for _ in range(4)]
    want = [(dtw(a, b).distance, soft_dtw(a, b, 0.1)) for a, b in pairs]
    got = [None] * 4

    def work(k):
        a, b = pairs[k]
        got[k] = [(dtw(a, b).distance, soft_dtw(a, b, 0.1)) for _ in range(5)]

    pool = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for th in pool:
        th.start()
    for th in pool:
        th.join()
    for k in range(4):
        assert all(torch.equal(d, want[k][0]) and torch.equal(v, want[k][1]) for d, v in got[k])


def test_launch_splits_the_pairs_into_contiguous_ranges():
    K = M._kernels()
    ranges = []
    K.launch(lambda tag, lo, hi: ranges.append((lo, hi)), ("x",), 10, 4)
    assert sorted(ranges) == [(0, 2), (2, 5), (5, 7), (7, 10)]
    ranges.clear()
    K.launch(lambda tag, lo, hi: ranges.append((lo, hi)), ("x",), 2, 8)  # no more threads than pairs
    assert sorted(ranges) == [(0, 1), (1, 2)]


def test_without_numba_the_torch_and_numpy_sweeps_run(gen, monkeypatch):
    """Where numba cannot be imported the loader says so (None) and every function still works, with
    the same hard-DTW bits and soft-DTW values to rounding."""
    a = torch.randn(4, 11, 2, generator=gen, dtype=D64)
    b = torch.randn(4, 8, 2, generator=gen, dtype=D64)
    ref = dtw(a, b, open_end=True), dtw_distance(a, b), soft_dtw(a, b, 0.3)
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba raises ImportError
    monkeypatch.delitem(sys.modules, "torchprim._dtw_kernels", raising=False)
    monkeypatch.delattr(tp, "_dtw_kernels", raising=False)  # the package's attribute: not imported yet
    monkeypatch.setattr(M, "_KERNELS", None)  # not loaded yet
    assert M._kernels() is None and M._KERNELS is False
    got = dtw(a, b, open_end=True), dtw_distance(a, b), soft_dtw(a, b, 0.3)
    for x, y in zip(_fields(ref[0]) + tuple(ref[1]), _fields(got[0]) + tuple(got[1])):
        assert torch.equal(x, y)
    torch.testing.assert_close(got[2], ref[2], rtol=1e-12, atol=1e-12)
    for batched in (False, True):  # both fallbacks
        monkeypatch.setattr(M, "_NUMPY_MAX_PAIRS", 0 if batched else 10**9)
        assert torch.equal(dtw_distance(a, b, squared=True).distance, ref[0].distance.new_tensor(
            [dtw(a[n], b[n], squared=True).distance.item() for n in range(4)]))


def test_import_torchprim_does_not_import_numba():
    """numba is imported by the first DTW call of a CPU tensor (M._kernels), not by ``import
    torchprim``: re-run in this process on fresh torchprim modules with ``import numba`` made to
    fail (restored afterwards, as test_plot's matplotlib check: a subprocess would re-import torch)."""
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] == "torchprim"}
    numba = sys.modules.get("numba")
    try:
        for k in saved:
            del sys.modules[k]
        sys.modules["numba"] = None  # import numba raises ImportError
        fresh = importlib.import_module("torchprim")
        assert "torchprim._dtw_kernels" not in sys.modules
        assert sys.modules["torchprim.dtw"]._KERNELS is None  # not tried yet
        # and the fallback runs
        got = sys.modules["torchprim.dtw"].dtw_distance(torch.zeros(3, 2), torch.ones(2, 2)).distance
        assert float(got) == pytest.approx(3 * 2**0.5) and fresh.dtw is not M.dtw
    finally:
        for k in [k for k in sys.modules if k.split(".")[0] == "torchprim"]:
            del sys.modules[k]
        sys.modules.update(saved)
        if numba is None:
            del sys.modules["numba"]
        else:
            sys.modules["numba"] = numba
    assert sys.modules["torchprim.dtw"] is M


def test_dtw_distance_api_gradients_and_torch_func(gen):
    a = torch.randn(2, 14, 3, generator=gen, dtype=D64)
    b = torch.randn(2, 9, 3, generator=gen, dtype=D64)
    out = dtw_distance(a, b, open_end=True)
    assert isinstance(out, DTWDistance) and out.distance.shape == (2,) and out.end.shape == (2,)
    assert out.end.dtype == torch.long and bool((out.end >= 0).all()) and bool((out.end < 14).all())
    assert torch.equal(dtw_distance(a[0], b[0]).end, torch.tensor(13))  # closed end: r - 1
    # broadcasting like dtw: one reference against a batch
    assert torch.equal(dtw_distance(a[0], b).distance, dtw(a[0], b, return_path=False).distance)
    # the gradient along the optimal path, as dtw's
    ag = a.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(dtw_distance(ag, b, open_end=True).distance.sum(), ag)
    (g_ref,) = torch.autograd.grad(dtw(ag, b, open_end=True).distance.sum(), ag)
    assert torch.equal(g, g_ref)
    assert torch.autograd.gradcheck(lambda x: dtw_distance(x, b[:, :5]).distance, (a[:, :6].clone().requires_grad_(True),))
    assert torch.equal(torch.func.grad(lambda x: dtw_distance(x, b[0]).distance)(a[0]), torch.autograd.grad(
        dtw_distance(ag[0], b[0]).distance, ag)[0][0])
    with tp.validate_args(False):
        vm = torch.func.vmap(lambda x, y: tuple(dtw_distance(x, y, open_end=True)))(a, b)
        assert torch.equal(vm[0], out.distance) and torch.equal(vm[1], out.end)
    # range rescaling and its overflow error, as dtw
    big = 2.0**600
    assert dtw_distance(a * big, b * big).distance[0].item() == dtw_distance(a, b).distance[0].item() * big
    with pytest.raises(ValueError, match="overflows"):
        dtw_distance(a * big, b * big, squared=True)
    with pytest.raises(ValueError, match="same D"):
        dtw_distance(a, b[..., :2])
    with pytest.raises(TypeError, match="open_end"):
        dtw_distance(a, b, open_end="yes")
    with pytest.raises(ValueError, match="NaN"):
        dtw_distance(a, torch.full_like(b, float("nan")))


@needs_dynamo
# dynamo's own tracing of an autograd.Function instantiates it (torch's deprecation warning, also
# without the kernels)
@pytest.mark.filterwarnings("ignore:.*should not be instantiated:DeprecationWarning")
def test_dtw_and_soft_dtw_under_torch_compile(gen):
    """torch.compile traces around the kernels (a graph break at the host code: it must not trace
    into numba's dispatcher) and gives eager's values; the eager backend keeps this test fast."""
    torch._dynamo.reset()
    a = torch.randn(10, 2, generator=gen, dtype=D64)
    b = torch.randn(7, 2, generator=gen, dtype=D64)
    def f(x, y):
        return dtw(x, y, return_path=False).distance, dtw_distance(x, y).distance, soft_dtw(x, y, 0.1)

    try:
        got = torch.compile(f, backend="eager")(a, b)
        assert all(torch.equal(x, y) for x, y in zip(got, f(a, b)))
    finally:
        torch._dynamo.reset()


def test_kernels_run_for_cpu_float_tensors_only():
    assert M._cpu_kernels(torch.zeros(1, dtype=D64)) is M._kernels()
    assert M._cpu_kernels(torch.zeros(1, dtype=torch.float32)) is M._kernels()
    assert M._cpu_kernels(torch.zeros(1, device="meta")) is None  # other devices: the torch sweep
