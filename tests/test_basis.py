"""GaussianBasis: normalisation, analytic derivatives against autograd, numerics far from centres."""

import pytest
import torch

from torchprim.basis import GaussianBasis

D64 = torch.float64


@pytest.mark.parametrize("normalized", [True, False])
def test_values_match_definition(normalized):
    basis = GaussianBasis(5, width=0.02, margin=0.1, normalized=normalized, dtype=D64)
    z = torch.linspace(0, 1, 7, dtype=D64)
    c = torch.linspace(-0.1, 1.1, 5, dtype=D64)
    b = torch.exp(-((z[:, None] - c) ** 2) / (2 * 0.02))
    ref = b / b.sum(-1, keepdim=True) if normalized else b
    torch.testing.assert_close(basis(z), ref)


def test_normalised_rows_sum_to_one_and_batch_shape():
    basis = GaussianBasis(10, dtype=D64)
    z = torch.rand(3, 4, 50, dtype=D64, generator=torch.Generator().manual_seed(0))
    phi = basis(z)
    assert phi.shape == (3, 4, 50, 10)
    torch.testing.assert_close(phi.sum(-1), torch.ones(3, 4, 50, dtype=D64))


@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("order", [1, 2])
def test_analytic_derivatives_match_autograd(normalized, order):
    basis = GaussianBasis(6, width=0.03, normalized=normalized, dtype=D64)
    z = torch.linspace(-0.05, 1.05, 23, dtype=D64)
    ana = basis.derivative(z, order)
    ref = []
    for i in range(6):  # autograd per basis function: d^k phi_i / dz^k, elementwise in z
        zz = z.clone().requires_grad_(True)
        f = basis(zz)[:, i]
        (g,) = torch.autograd.grad(f.sum(), zz, create_graph=True)
        if order == 2:
            (g,) = torch.autograd.grad(g.sum(), zz)
        ref.append(g)
    torch.testing.assert_close(ana, torch.stack(ref, -1), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(basis.derivative(z, 0), basis(z))


def test_far_from_centres_is_finite():
    basis = GaussianBasis(20, width=1e-4, dtype=D64)
    z = torch.tensor([-3.0, 5.0], dtype=D64)
    phi = basis(z)
    assert torch.isfinite(phi).all() and torch.isfinite(basis.derivative(z, 2)).all()
    torch.testing.assert_close(phi.sum(-1), torch.ones(2, dtype=D64))
    assert phi[0, 0] == pytest.approx(1.0) and phi[1, -1] == pytest.approx(1.0)


def test_follows_input_dtype_and_gradients_reach_width():
    basis = GaussianBasis(4)
    assert basis(torch.linspace(0, 1, 3, dtype=D64)).dtype == D64
    basis.width = torch.nn.Parameter(torch.tensor(0.05))
    basis(torch.linspace(0, 1, 5))[:, 0].sum().backward()
    assert basis.width.grad is not None and basis.width.grad != 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_basis"):
        GaussianBasis(0)
    with pytest.raises(ValueError, match="width"):
        GaussianBasis(3, width=-1.0)
    with pytest.raises(ValueError, match="margin"):
        GaussianBasis(3, margin=-0.1)
    with pytest.raises(ValueError, match="order"):
        GaussianBasis(3).derivative(torch.zeros(2), 3)
    with pytest.raises(ValueError, match="NaN"):
        GaussianBasis(3)(torch.tensor([0.1, float("nan")]))


def test_basis_under_vmap_and_compile_with_validation_off():
    import torchprim as tp

    basis = GaussianBasis(6, dtype=D64)
    z = torch.rand(4, 9, generator=torch.Generator().manual_seed(0), dtype=D64)
    with tp.validate_args(False):
        torch.testing.assert_close(torch.func.vmap(basis)(z), basis(z))
        assert bool(torch.isnan(basis(torch.tensor([0.1, float("nan")], dtype=D64))[1]).all())  # not checked
        if torch._dynamo.is_dynamo_supported():
            torch._dynamo.reset()
            try:
                got = torch.compile(basis.derivative, fullgraph=True, backend="eager")(z, 2)
            finally:
                torch._dynamo.reset()
            torch.testing.assert_close(got, basis.derivative(z, 2))
    with pytest.raises(ValueError, match="NaN"):
        basis(torch.tensor([0.1, float("nan")], dtype=D64))
