"""torchprim._numba.load: the kernel modules load lazily and never fatally (missing numba, no cache folder)."""

import types

import pytest

import torchprim._numba as N


class _Importer:
    """Stands in for importlib: raises the given errors in turn, then returns a module."""

    def __init__(self, *errors):
        self.errors, self.calls = list(errors), []

    def import_module(self, name):
        self.calls.append(name)
        if self.errors:
            raise self.errors.pop(0)
        return types.ModuleType(name)


def test_missing_numba_falls_back_silently(monkeypatch, recwarn):
    imp = _Importer(ImportError("No module named 'numba'"))
    monkeypatch.setattr(N, "importlib", imp)
    assert N.load("_dtw_kernels") is None
    assert imp.calls == ["torchprim._dtw_kernels"] and not recwarn.list


def test_no_cache_folder_retries_with_a_temporary_cache(monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)  # restored after the test
    imp = _Importer(RuntimeError("cannot cache function 'dtw_pairs': no locator available"))
    monkeypatch.setattr(N, "importlib", imp)
    with pytest.warns(RuntimeWarning, match="for this process only"):
        mod = N.load("_kmeans_kernels")
    assert mod is not None and mod.__name__ == "torchprim._kmeans_kernels" and len(imp.calls) == 2
    assert "torchprim-numba-" in numba.config.CACHE_DIR


def test_kernels_that_cannot_load_at_all_fall_back_with_a_warning(monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)
    imp = _Importer(RuntimeError("no locator available"), RuntimeError("still no locator"))
    monkeypatch.setattr(N, "importlib", imp)
    with pytest.warns(RuntimeWarning, match="slower torch code"):
        assert N.load("_dtw_kernels") is None


def test_the_callers_use_their_torch_code_when_loading_fails(monkeypatch, gen):
    """A fit and a DTW with the kernels unavailable give the kernels' results (the torch paths)."""
    import sys

    import torch

    import torchprim as tp
    import torchprim.mixture as M

    D = sys.modules["torchprim.dtw"]  # (the package's `dtw` attribute is the function)

    x = torch.randn(200, 2, generator=gen, dtype=torch.float64)
    a, b = torch.randn(30, 2, generator=gen, dtype=torch.float64), torch.randn(25, 2, generator=gen, dtype=torch.float64)
    fit = tp.GaussianMixture(2, 2, dtype=torch.float64).fit(x, generator=torch.Generator().manual_seed(0))
    dist = tp.dtw(a, b, squared=True).distance
    monkeypatch.setattr(N, "importlib", _Importer(ImportError("no numba"), ImportError("no numba")))
    monkeypatch.setattr(M, "_KMEANS_KERNELS", None)
    monkeypatch.setattr(D, "_KERNELS", None)
    fit2 = tp.GaussianMixture(2, 2, dtype=torch.float64).fit(x, generator=torch.Generator().manual_seed(0))
    assert M._KMEANS_KERNELS is False and torch.equal(tp.dtw(a, b, squared=True).distance, dist) and D._KERNELS is False
    torch.testing.assert_close(fit2.means, fit.means, rtol=1e-10, atol=1e-12)
