"""The model contract: one test class every model's test module subclasses (gpytorch's BaseKernelTestCase).

A subclass names the model and how to feed it; the contract then checks the protocol of
``torchprim/_state.py`` on it:

* fit, then the batched call (``condition`` or the model's batched read-out) at batch shapes
  ``()``, ``(3,)``, ``(2, 3)`` equals a loop over the members;
* ``state_dict`` round trip into a freshly constructed model (batched state included);
* ``.to(float32)`` / ``.to(float64)`` convert every tensor, and the read-out follows;
* a default-constructed model fitted on float64 data is float64 end to end, and on float32 float32;
* ``torch.autograd.gradcheck`` of the differentiable read-out (float64);
* ``pickle`` and ``copy.deepcopy``;
* a failing fit leaves the model unchanged; complex / half data are refused with ``TypeError``;
* ``torch.func.functional_call`` with perturbed parameters and buffers equals the model holding
  those values (through the batched call, which may be any method, and through ``forward``).

Subclass hooks (all take a ``torch.Generator`` where they draw data):

* ``make(dtype=None)`` -> a fresh, unfitted model (``dtype=None``: the constructor's default);
* ``fit_data(gen, dtype)`` -> ``(args, kwargs)`` for ``fit``;
* ``batched_input(model, gen, batch_shape)`` -> an input tensor with leading ``batch_shape``;
* ``call(model, x)`` -> the model's batched result for input ``x``: a model (``condition``) or a tensor;
* ``readout(result)`` -> a tensor of the result that must be differentiable w.r.t. ``x``
  (default: ``result.mean`` for a model, else the tensor itself);
* ``make_for_result(dtype)`` -> the fresh model a conditioned result's ``state_dict`` loads into
  (default ``make``; a learnable model's conditioned copy is a plain model);
* ``forward_input(model, gen)`` (optional) -> ``(args, kwargs)`` for ``model(...)``;
* ``perturb(name, tensor)`` -> the perturbed value used by the ``functional_call`` test (default:
  floating tensors times 1.05, so Cholesky factors stay factors).
"""

from __future__ import annotations

import copy
import pickle

import pytest
import torch
from torch import nn

BATCH_SHAPES = [(), (3,), (2, 3)]


def _tensors(model: torch.nn.Module):
    return list(model.parameters()) + list(model.buffers())


def _state_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[k].shape == b[k].shape and a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a
    )


class ModelContract:
    """Mix into a test class (``class TestProMPContract(ModelContract)``) and fill in the hooks."""

    #: gradcheck tolerances of the read-out (float64)
    grad_atol = 1e-6
    #: batch-vs-loop tolerance (float64)
    loop_rtol = 1e-9

    # ------------------------------------------------------------------ hooks (make, fit_data, batched_input, call: see the module docstring)

    def readout(self, result):
        return result.mean if isinstance(result, torch.nn.Module) else result

    def make_for_result(self, dtype=None):
        return self.make(dtype)

    def perturb(self, name, t):
        return t * 1.05 if t.is_floating_point() else t

    # ------------------------------------------------------------------ helpers

    def fitted(self, dtype=torch.float64, seed=0):
        gen = torch.Generator().manual_seed(seed)
        args, kwargs = self.fit_data(gen, dtype)
        return self.make(dtype).fit(*args, **kwargs)

    def out(self, model, x):
        return self.readout(self.call(model, x))

    # ------------------------------------------------------------------ the contract

    @pytest.mark.parametrize("batch_shape", BATCH_SHAPES)
    def test_batched_equals_loop(self, batch_shape):
        model = self.fitted()
        x = self.batched_input(model, torch.Generator().manual_seed(1), batch_shape)
        y = self.out(model, x)
        assert torch.isfinite(y).all()
        if not batch_shape:
            return
        flat_x = x.reshape((-1,) + x.shape[len(batch_shape):])
        flat_y = y.reshape((-1,) + y.shape[len(batch_shape):])
        for i in range(flat_x.shape[0]):
            torch.testing.assert_close(flat_y[i], self.out(model, flat_x[i]), rtol=self.loop_rtol, atol=1e-10)

    @pytest.mark.parametrize("batch_shape", BATCH_SHAPES)
    def test_state_dict_round_trip(self, batch_shape):
        model = self.fitted()
        x = self.batched_input(model, torch.Generator().manual_seed(2), batch_shape)
        result = self.call(model, x)
        fresh = self.make(torch.float64)
        fresh.load_state_dict(model.state_dict())
        torch.testing.assert_close(self.out(fresh, x), self.out(model, x), rtol=0, atol=0)
        if isinstance(result, torch.nn.Module):  # a batched (conditioned) model round-trips too
            again = self.make_for_result(torch.float64)
            again.load_state_dict(result.state_dict())
            assert _state_equal(again.state_dict(), result.state_dict())

    def test_to_dtype(self):
        model = self.fitted()
        x = self.batched_input(model, torch.Generator().manual_seed(3), (2,))
        ref = self.out(model, x)
        m32 = copy.deepcopy(model).to(torch.float32)
        assert all(t.dtype == torch.float32 for t in _tensors(m32) if t.is_floating_point())
        y32 = self.out(m32, x.float())
        assert y32.dtype == torch.float32
        torch.testing.assert_close(y32.double(), ref, rtol=2e-2, atol=2e-3)
        m64 = m32.to(torch.float64)
        assert all(t.dtype == torch.float64 for t in _tensors(m64) if t.is_floating_point())
        assert self.out(m64, x).dtype == torch.float64

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_default_constructed_follows_data_dtype(self, dtype):
        gen = torch.Generator().manual_seed(4)
        args, kwargs = self.fit_data(gen, dtype)
        model = self.make(None).fit(*args, **kwargs)
        floats = [t for t in _tensors(model) if t.is_floating_point()]
        assert floats and all(t.dtype == dtype for t in floats)
        x = self.batched_input(model, gen, (2,))
        y = self.out(model, x.to(dtype))
        assert y.dtype == dtype and torch.isfinite(y).all()

    def test_gradcheck_readout(self):
        model = self.fitted()
        x = self.batched_input(model, torch.Generator().manual_seed(5), (2,)).clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: self.out(model, v), (x,), atol=self.grad_atol, fast_mode=True)

    def test_pickle_and_deepcopy(self):
        model = self.fitted()
        x = self.batched_input(model, torch.Generator().manual_seed(6), (3,))
        ref = self.out(model, x)
        for other in (pickle.loads(pickle.dumps(model)), copy.deepcopy(model)):
            torch.testing.assert_close(self.out(other, x), ref, rtol=0, atol=0)

    def test_failing_fit_leaves_model_unchanged(self):
        model = self.fitted()
        before = copy.deepcopy(model.state_dict())
        args, kwargs = self.fit_data(torch.Generator().manual_seed(7), torch.float64)
        bad = list(args)
        first = bad[0]
        if isinstance(first, (list, tuple)):
            first = [t.clone() for t in first]
            first[0][1, 0] = float("nan")
        else:
            first = first.clone()
            first.view(-1)[1] = float("nan")
        bad[0] = first
        with pytest.raises(ValueError, match="NaN"):
            model.fit(*bad, **kwargs)
        assert _state_equal(model.state_dict(), before)

    @pytest.mark.parametrize("dtype", [torch.complex128, torch.float16, torch.bfloat16])
    def test_refuses_complex_and_half_data(self, dtype):
        model = self.make(torch.float64)
        args, kwargs = self.fit_data(torch.Generator().manual_seed(8), torch.float64)
        first = args[0]
        first = [t.to(dtype) for t in first] if isinstance(first, (list, tuple)) else first.to(dtype)
        with pytest.raises(TypeError, match="complex|float32 or float64"):
            model.fit(first, *args[1:], **kwargs)

    def test_functional_call(self):
        model = self.fitted()
        x = self.batched_input(model, torch.Generator().manual_seed(9), (2,))
        persistent = model.state_dict(keep_vars=True)
        tensors = dict(model.named_parameters(remove_duplicate=False)) | dict(model.named_buffers(remove_duplicate=False))
        once = {}  # a tensor shared by two names (a tied submodule) gets one perturbed value
        values = {k: (once.setdefault(id(v), self.perturb(k, v.detach())) if k in persistent else v)
                  for k, v in tensors.items()}
        ref = copy.deepcopy(model)
        ref.load_state_dict({k: values[k] for k in persistent})  # the model holding the perturbed values
        wrapper = _Call(model, lambda m, v: self.out(m, v))
        got = torch.func.functional_call(wrapper, {f"model.{k}": v for k, v in values.items()}, (x,))
        torch.testing.assert_close(got, self.out(ref, x), rtol=1e-10, atol=1e-12)
        assert not torch.allclose(got, self.out(model, x))  # the perturbation shows
        # the model itself is left as it was
        torch.testing.assert_close(self.out(model, x), self.out(self.fitted(), x), rtol=0, atol=0)
        if hasattr(self, "forward_input"):
            args, kwargs = self.forward_input(model, torch.Generator().manual_seed(10))
            got = torch.func.functional_call(model, values, args, kwargs)
            torch.testing.assert_close(got, ref(*args, **kwargs), rtol=1e-10, atol=1e-12)


class _Call(nn.Module):
    """``forward(x) = fn(model, x)``: functional_call swaps the model's tensors for any of its methods."""

    def __init__(self, model, fn):
        super().__init__()
        self.model = model
        self.fn = fn

    def forward(self, x):
        return self.fn(self.model, x)
