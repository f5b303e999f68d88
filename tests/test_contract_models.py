"""Every model runs the model contract (tests/model_contract.py)."""

from __future__ import annotations

import torch

import torchprim as tp
from model_contract import ModelContract

D64 = torch.float64


def _walks(gen, b, t, d, dtype):
    return (torch.randn(b, t, d, generator=gen, dtype=D64).cumsum(1) * 0.1).to(dtype)


class TestProMPContract(ModelContract):
    def make(self, dtype=None):
        return tp.ProMP(2, 6, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_walks(gen, 8, 25, 2, dtype),), {}

    def batched_input(self, model, gen, batch_shape):
        return torch.randn(batch_shape + (2, 2), generator=gen, dtype=D64).to(model.mean.dtype)

    def call(self, model, x):
        return model.condition(torch.tensor([0.3, 0.8]), x, noise=1e-3)

    def forward_input(self, model, gen):
        return (torch.linspace(0, 1, 7, dtype=model.mean.dtype),), {}


class TestLearnableProMPContract(TestProMPContract):
    """The same contract with the weight Gaussian held as (parametrised) parameters."""

    def make(self, dtype=None):
        return tp.ProMP(2, 6, dtype=dtype, learnable=True)

    def make_for_result(self, dtype=None):
        return tp.ProMP(2, 6, dtype=dtype)  # a conditioned copy is a plain ProMP


class TestInteractionProMPContract(ModelContract):
    def make(self, dtype=None):
        return tp.InteractionProMP(2, 3, 5, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_walks(gen, 8, 20, 2, dtype), _walks(gen, 8, 20, 3, dtype)), {"dt": 0.01}

    def batched_input(self, model, gen, batch_shape):
        return torch.randn(batch_shape + (2, 2), generator=gen, dtype=D64).to(model.mean.dtype)

    def call(self, model, x):
        return model.condition(torch.tensor([0.2, 0.5]), x, noise=1e-3)

    def forward_input(self, model, gen):
        return (torch.linspace(0, 1, 7, dtype=model.mean.dtype),), {"agent": "controlled"}


class TestModelFreeProMPContract(ModelContract):
    def make(self, dtype=None):
        return tp.ModelFreeProMP(2, 5, n_force=1, dtype=dtype)

    def fit_data(self, gen, dtype):
        q = _walks(gen, 8, 20, 2, dtype)
        return (q, _walks(gen, 8, 20, 2, dtype), _walks(gen, 8, 20, 2, dtype), _walks(gen, 8, 20, 1, dtype)), {"dt": 0.01}

    def batched_input(self, model, gen, batch_shape):
        return torch.rand(batch_shape, generator=gen, dtype=D64).to(model.mean.dtype)

    def call(self, model, z):
        g = model.gains(z)
        return torch.cat([g.K.flatten(-2), g.k], -1)


class TestDMPContract(ModelContract):
    def make(self, dtype=None):
        return tp.DMP(2, 8, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_walks(gen, 3, 40, 2, dtype),), {"dt": 0.01}

    def batched_input(self, model, gen, batch_shape):
        return (model.goal + torch.randn(batch_shape + (2,), generator=gen, dtype=D64).to(model.goal)).detach()

    def call(self, model, goal):
        return model.rollout(goal=goal, steps=20, dt=0.01)[0]


class TestInteractionPrimitiveContract(ModelContract):
    def make(self, dtype=None):
        return tp.InteractionPrimitive(2, 6, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_walks(gen, 8, 30, 2, dtype),), {"dt": 0.01}

    def batched_input(self, model, gen, batch_shape):
        return (torch.randn(batch_shape + (6, 2), generator=gen, dtype=D64).cumsum(-2) * 0.1).to(model.mean.dtype)

    def call(self, model, x):
        rho = torch.linspace(0.0, 0.2, 6, dtype=model.mean.dtype)
        return model.condition(x, dt=0.01, rho=rho, noise=1e-2)


class TestPHRIPContract(ModelContract):
    def make(self, dtype=None):
        return tp.PHRIP(2, 2, n_basis=6, force_samples=10, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_walks(gen, 8, 30, 2, dtype), _walks(gen, 8, 30, 2, dtype)), {"dt": 0.01}

    def batched_input(self, model, gen, batch_shape):
        return torch.randn(batch_shape + (4, 2), generator=gen, dtype=D64).to(model.mean.dtype)

    def call(self, model, f):
        rho = torch.linspace(0.0, 0.3, 4, dtype=model.mean.dtype)
        return model.condition(f, rho=rho, noise=1e-2)


def _blobs(gen, n, d, dtype):
    centres = torch.tensor([[-2.0] * d, [2.0] * d], dtype=D64)
    lab = torch.arange(n) % 2
    return (centres[lab] + 0.5 * torch.randn(n, d, generator=gen, dtype=D64)).to(dtype)


class TestGaussianMixtureContract(ModelContract):
    def make(self, dtype=None):
        return tp.GaussianMixture(2, 2, n_init=1, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_blobs(gen, 120, 2, dtype),), {"generator": torch.Generator().manual_seed(0)}

    def batched_input(self, model, gen, batch_shape):
        return torch.randn(batch_shape + (3, 1), generator=gen, dtype=D64).to(model.loc.dtype)  # (..., Q, 1)

    def call(self, model, x):
        return model.regress(x, in_dims=[0])[0]


class TestTPGMMContract(ModelContract):
    def make(self, dtype=None):
        return tp.TPGMM(2, n_frames=2, dim=2, n_init=1, dtype=dtype)

    def fit_data(self, gen, dtype):
        x = _blobs(gen, 120, 2, dtype)
        return (torch.stack([x, x * 0.5 + 1.0], -2),), {"generator": torch.Generator().manual_seed(0)}

    def batched_input(self, model, gen, batch_shape):
        return torch.randn(batch_shape + (2, 2), generator=gen, dtype=D64).to(model.loc.dtype)

    def call(self, model, b):
        A = torch.eye(2, dtype=b.dtype).expand(2, 2, 2)
        return model.in_frames(A, b).means


class TestMixtureInteractionProMPContract(ModelContract):
    def make(self, dtype=None):
        return tp.MixtureInteractionProMP(2, 2, 2, 4, n_init=1, dtype=dtype)

    def fit_data(self, gen, dtype):
        return (_walks(gen, 10, 20, 2, dtype), _walks(gen, 10, 20, 2, dtype)), {
            "dt": 0.01, "generator": torch.Generator().manual_seed(0)}

    def batched_input(self, model, gen, batch_shape):
        return torch.randn(batch_shape + (2, 2), generator=gen, dtype=D64).to(model.gmm.loc.dtype)

    def call(self, model, x):
        return model.condition(torch.tensor([0.2, 0.6]), x, noise=1e-2)

    def readout(self, result):
        return result.mean_trajectory(torch.linspace(0, 1, 5))


class TestCoupledDMPContract(ModelContract):
    def make(self, dtype=None):
        return tp.CoupledDMP(tp.DMP(2, 8, dtype=dtype), tp.DMP(1, 8, alpha=150.0, beta=25.0, dtype=dtype))

    def fit_data(self, gen, dtype):
        return (_walks(gen, 2, 40, 2, dtype), _walks(gen, 2, 40, 1, dtype)), {"dt": 0.01}

    def batched_input(self, model, gen, batch_shape):
        g = model.motion.goal
        return (g + torch.randn(batch_shape + (2,), generator=gen, dtype=D64).to(g)).detach()

    def call(self, model, goal):
        (x, _, _), (f, _, _) = model.rollout(steps=20, dt=0.01, goal=goal)
        return torch.cat([x, f.expand(x.shape[:-1] + (1,))], -1)
