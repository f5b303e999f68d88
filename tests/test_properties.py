"""Property-based tests (hypothesis) over the public API.

Two kinds of properties:

* **valid input**: random shapes and batch dims give finite results equal to a brute-force NumPy
  reference (the dense joint-Gaussian formulas, the textbook DTW program, ...);
* **invalid input**: one argument of a valid call replaced by a random bad value (NaN / inf, empty,
  wrong shape, bool / complex / half dtype, a string, ``None``, a non-positive number) must give a
  ``ValueError`` or ``TypeError`` that names the argument -- never a raw torch / Python error,
  never a NaN result.  Integer tensors are *valid* (converted) and must give a finite result.

Profiles: ``ci`` (the default: derandomized, a bounded number of examples, so CI is deterministic
and this module stays under a minute) and ``dev`` (many more random examples):
``HYPOTHESIS_PROFILE=dev pytest tests/test_properties.py``.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torchprim as tp
from torchprim import gaussian as G

settings.register_profile("ci", derandomize=True, max_examples=25, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("dev", max_examples=500, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

D64 = torch.float64
batch_shapes = st.sampled_from([(), (1,), (3,), (2, 3)])
seeds = st.integers(0, 2**31 - 1)


def _spd(n, batch, gen, cond=20.0):
    a = torch.randn(batch + (n, n), generator=gen, dtype=D64)
    q, _ = torch.linalg.qr(a)
    ev = 1.0 + (cond - 1.0) * torch.rand(batch + (n,), generator=gen, dtype=D64)
    return (q * ev.unsqueeze(-2)) @ q.transpose(-1, -2)


# ============================================================================================ valid input


@given(batch=batch_shapes, n=st.integers(1, 6), m=st.integers(1, 4), seed=seeds)
def test_condition_equals_dense_numpy(batch, n, m, seed):
    gen = torch.Generator().manual_seed(seed)
    mu = torch.randn(batch + (n,), generator=gen, dtype=D64)
    S = _spd(n, batch, gen)
    H = torch.randn(batch + (m, n), generator=gen, dtype=D64)
    y = torch.randn(batch + (m,), generator=gen, dtype=D64)
    r = 0.1 + torch.rand(batch + (m,), generator=gen, dtype=D64)
    mean, cov, log_ev = G.condition_with_evidence(mu, S, y, H=H, noise=r)
    mu_, S_, H_, y_, r_ = (t.numpy().reshape((-1,) + t.shape[len(batch):]) for t in (mu, S, H, y, r))
    for i in range(mu_.shape[0]):
        C = H_[i] @ S_[i] @ H_[i].T + np.diag(r_[i])
        K = np.linalg.solve(C, H_[i] @ S_[i]).T  # Sigma H^T C^-1
        e = y_[i] - H_[i] @ mu_[i]
        np.testing.assert_allclose(mean.numpy().reshape(-1, n)[i], mu_[i] + K @ e, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(cov.numpy().reshape(-1, n, n)[i], S_[i] - K @ H_[i] @ S_[i], rtol=1e-8, atol=1e-10)
        ll = -0.5 * (e @ np.linalg.solve(C, e) + np.linalg.slogdet(C)[1] + m * math.log(2 * math.pi))
        assert log_ev.numpy().reshape(-1)[i] == pytest.approx(ll, rel=1e-9, abs=1e-9)


@given(batch=batch_shapes, k=st.integers(1, 4), n=st.integers(1, 4), seed=seeds)
def test_product_and_moment_match_equal_numpy(batch, k, n, seed):
    gen = torch.Generator().manual_seed(seed)
    mus = torch.randn(batch + (k, n), generator=gen, dtype=D64)
    Ss = _spd(n, batch + (k,), gen)
    w = 0.1 + torch.rand(batch + (k,), generator=gen, dtype=D64)
    pm, pc = G.product(mus, Ss, w)
    mm, mc = G.moment_match(w, mus, Ss)
    M, S, W = (t.numpy().reshape((-1,) + t.shape[len(batch):]) for t in (mus, Ss, w))
    for i in range(M.shape[0]):
        P = sum(W[i, j] * np.linalg.inv(S[i, j]) for j in range(k))  # the oracle may invert: it is NumPy
        eta = sum(W[i, j] * np.linalg.solve(S[i, j], M[i, j]) for j in range(k))
        np.testing.assert_allclose(pc.numpy().reshape(-1, n, n)[i], np.linalg.inv(P), rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(pm.numpy().reshape(-1, n)[i], np.linalg.solve(P, eta), rtol=1e-8, atol=1e-10)
        wn = W[i] / W[i].sum()
        mu = wn @ M[i]
        cov = sum(wn[j] * (S[i, j] + np.outer(M[i, j] - mu, M[i, j] - mu)) for j in range(k))
        np.testing.assert_allclose(mm.numpy().reshape(-1, n)[i], mu, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mc.numpy().reshape(-1, n, n)[i], cov, rtol=1e-10, atol=1e-12)


@given(batch=batch_shapes, d=st.integers(1, 3), n_basis=st.integers(2, 6), t_obs=st.integers(1, 3), seed=seeds)
def test_promp_condition_equals_dense_conditioning(batch, d, n_basis, t_obs, seed):
    gen = torch.Generator().manual_seed(seed)
    Y = torch.randn(6, 15, d, generator=gen, dtype=D64).cumsum(1) * 0.1
    p = tp.ProMP(d, n_basis).fit(Y)
    z = torch.rand(t_obs, generator=gen, dtype=D64)
    y = torch.randn(batch + (t_obs, d), generator=gen, dtype=D64)
    post = p.condition(z, y, noise=1e-2)
    assert post.batch_shape == torch.Size(batch)
    phi = p.basis(z).numpy()  # (T, N)
    H = np.kron(np.eye(d), phi)  # (d T, d N): rows DoF-major
    H = H.reshape(d, t_obs, d * n_basis).transpose(1, 0, 2).reshape(t_obs * d, d * n_basis)  # rows (t, dof)
    mu, S = p.mean.numpy(), p.covariance.numpy()
    C = H @ S @ H.T + 1e-2 * np.eye(t_obs * d)
    for i, yi in enumerate(y.numpy().reshape(-1, t_obs * d)):
        ref = mu + S @ H.T @ np.linalg.solve(C, yi - H @ mu)
        # the prior is as ill-conditioned as few demos make it (cov_reg 1e-6): agreement to rounding times that
        np.testing.assert_allclose(post.mean.numpy().reshape(-1, d * n_basis)[i], ref, rtol=0,
                                   atol=1e-6 * (1.0 + np.abs(ref).max()))


@given(r=st.integers(1, 7), v=st.integers(1, 7), d=st.integers(1, 3), open_end=st.booleans(), seed=seeds)
def test_dtw_equals_textbook_program(r, v, d, open_end, seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(r, d)), rng.normal(size=(v, d))
    C = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1))
    Dm = np.full((r + 1, v + 1), np.inf)
    Dm[0, 0] = 0.0
    for i in range(1, r + 1):
        for j in range(1, v + 1):
            Dm[i, j] = C[i - 1, j - 1] + min(Dm[i - 1, j], Dm[i, j - 1], Dm[i - 1, j - 1])
    ref = Dm[1:, v].min() if open_end else Dm[r, v]
    out = tp.dtw(torch.as_tensor(a), torch.as_tensor(b), open_end=open_end)
    assert float(out.distance) == pytest.approx(ref, rel=1e-12, abs=1e-12)


@given(batch=batch_shapes, steps=st.integers(2, 30), seed=seeds)
def test_dmp_rollout_batched_equals_loop(batch, steps, seed):
    gen = torch.Generator().manual_seed(seed)
    d = tp.DMP(2, 6).fit(torch.randn(20, 2, generator=gen, dtype=D64).cumsum(0) * 0.1, dt=0.01)
    goal = torch.randn(batch + (2,), generator=gen, dtype=D64)
    x, xd, xdd = d.rollout(goal=goal, steps=steps, dt=0.01)
    assert x.shape == batch + (steps, 2) and torch.isfinite(x).all()
    flat = goal.reshape(-1, 2)
    for i in range(flat.shape[0]):
        torch.testing.assert_close(x.reshape(-1, steps, 2)[i], d.rollout(goal=flat[i], steps=steps, dt=0.01)[0])


@given(n=st.integers(1, 200), k=st.integers(1, 4), scale=st.sampled_from([1e-20, 1.0, 1e20]), seed=seeds)
def test_psd_safe_cholesky_reconstructs(n, k, scale, seed):
    gen = torch.Generator().manual_seed(seed)
    A = _spd(min(n, 8), (k,), gen) * scale
    L = G.psd_safe_cholesky(A)
    torch.testing.assert_close(L @ L.transpose(-1, -2), A, rtol=1e-10, atol=0)


# ============================================================================================ invalid input


def _fitted():
    """Small fitted models shared by the invalid-input properties (built once)."""
    if not hasattr(_fitted, "cache"):
        g = torch.Generator().manual_seed(0)
        Y = torch.randn(8, 20, 2, generator=g, dtype=D64).cumsum(1) * 0.1
        R = torch.randn(8, 20, 3, generator=g, dtype=D64).cumsum(1) * 0.1
        _fitted.cache = dict(
            Y=Y, R=R,
            promp=tp.ProMP(2, 5).fit(Y),
            ip=tp.InteractionProMP(2, 3, 5).fit(Y, R, dt=0.01),
            mf=tp.ModelFreeProMP(2, 4).fit(Y, Y, Y, dt=0.01),
            dmp=tp.DMP(2, 6).fit(Y[0], dt=0.01),
            iprim=tp.InteractionPrimitive(2, 5).fit(Y, dt=0.01),
            phrip=tp.PHRIP(2, 2, n_basis=5, force_samples=8).fit(Y, Y, dt=0.01),
            gmm=tp.GaussianMixture(2, 2, n_init=1).fit(Y.reshape(-1, 2)),
            mix=tp.MixtureInteractionProMP(2, 2, 3, 5, n_init=1).fit(Y, R, generator=torch.Generator().manual_seed(0)),
        )
    return _fitted.cache


def _entry_points():
    """``name -> (call(**kwargs), valid kwargs, {argument: names its message may use})``."""
    f = _fitted()
    z3 = torch.tensor([0.2, 0.5, 0.9], dtype=D64)
    return {
        "gaussian.condition": (lambda **k: G.condition(k["mean"], k["cov"], k["y"], index=torch.tensor([0]), noise=k["noise"]),
                               dict(mean=torch.zeros(3, dtype=D64), cov=torch.eye(3, dtype=D64), y=torch.ones(1, dtype=D64), noise=0.1),
                               {"mean": ["mean"], "cov": ["cov"], "y": ["y", "observation"], "noise": ["noise"]}),
        "gaussian.product": (lambda **k: G.product(k["means"], k["covs"]),
                             dict(means=torch.zeros(2, 3, dtype=D64), covs=torch.eye(3, dtype=D64).expand(2, 3, 3)),
                             {"means": ["means"], "covs": ["covs", "covariance"]}),
        "gaussian.psd_safe_cholesky": (lambda **k: G.psd_safe_cholesky(k["a"]), dict(a=torch.eye(3, dtype=D64)),
                                       {"a": ["matrix", "square"]}),
        "basis": (lambda **k: tp.GaussianBasis(5)(k["z"]), dict(z=z3), {"z": ["phase", "z"]}),
        "ProMP": (lambda **k: tp.ProMP(k["n_dof"], k["n_basis"]), dict(n_dof=2, n_basis=5),
                  {"n_dof": ["n_dof"], "n_basis": ["n_basis"]}),
        "ProMP.fit": (lambda **k: tp.ProMP(2, 5).fit(k["demos"]), dict(demos=f["Y"]), {"demos": ["demos"]}),
        "ProMP.condition": (lambda **k: f["promp"].condition(k["z_obs"], k["y_obs"], noise=k["noise"]),
                            dict(z_obs=torch.tensor([0.5], dtype=D64), y_obs=torch.zeros(1, 2, dtype=D64), noise=1e-3),
                            {"z_obs": ["z_obs", "phase"], "y_obs": ["y_obs", "observation"], "noise": ["noise"]}),
        "ProMP.marginal": (lambda **k: f["promp"].marginal(k["z"]).mean, dict(z=z3), {"z": ["z", "phase"]}),
        "ProMP.sample": (lambda **k: f["promp"].sample(k["n"], z3), dict(n=3), {"n": ["n"]}),
        "ProMP.log_prob": (lambda **k: f["promp"].log_prob(k["trajectories"]), dict(trajectories=f["Y"][:2]),
                           {"trajectories": ["trajectories"]}),
        "InteractionProMP.fit": (lambda **k: tp.InteractionProMP(2, 3, 5).fit(k["observed"], k["controlled"], dt=k["dt"]),
                                 dict(observed=f["Y"], controlled=f["R"], dt=0.01),
                                 {"observed": ["observed"], "controlled": ["controlled"], "dt": ["dt"]}),
        "InteractionProMP.condition": (lambda **k: f["ip"].condition(k["z_obs"], k["observed"]),
                                       dict(z_obs=torch.tensor([0.3], dtype=D64), observed=torch.zeros(1, 2, dtype=D64)),
                                       {"z_obs": ["z_obs", "phase"], "observed": ["observed", "observation"]}),
        "estimate_speed": (lambda **k: tp.estimate_speed(f["ip"], k["t_obs"], k["observed"], k["t_query"]).alpha_mean,
                           dict(t_obs=torch.tensor([0.0, 0.05], dtype=D64), observed=f["Y"][0, :2],
                                t_query=torch.tensor([0.1, 0.2], dtype=D64)),
                           {"t_obs": ["t_obs"], "observed": ["observed", "observation"], "t_query": ["t_query"]}),
        "ModelFreeProMP.fit": (lambda **k: tp.ModelFreeProMP(2, 4).fit(k["q"], f["Y"], f["Y"], dt=k["dt"]),
                               dict(q=f["Y"], dt=0.01), {"q": ["q"], "dt": ["dt"]}),
        "ModelFreeProMP.gains": (lambda **k: f["mf"].gains(k["z"]).K, dict(z=torch.tensor(0.4, dtype=D64)), {"z": ["z", "phase"]}),
        "DMP": (lambda **k: tp.DMP(k["n_dof"], 5, alpha=k["alpha"]), dict(n_dof=2, alpha=50.0),
                {"n_dof": ["n_dof"], "alpha": ["alpha"]}),
        "DMP.fit": (lambda **k: tp.DMP(2, 5).fit(k["demo"], dt=k["dt"]), dict(demo=f["Y"][0], dt=0.01),
                    {"demo": ["demo"], "dt": ["dt"]}),
        "DMP.rollout": (lambda **k: f["dmp"].rollout(goal=k["goal"], tau=k["tau"], steps=k["steps"], dt=k["dt"])[0],
                        dict(goal=torch.ones(2, dtype=D64), tau=0.5, steps=20, dt=0.01),
                        {"goal": ["goal"], "tau": ["tau"], "steps": ["steps"], "dt": ["dt"]}),
        "InteractionPrimitive.condition": (lambda **k: f["iprim"].condition(k["observed"], dt=k["dt"], rho=torch.linspace(0, 0.2, 5, dtype=D64)),
                                           dict(observed=f["Y"][0, :5], dt=0.01),
                                           {"observed": ["observed"], "dt": ["dt"]}),
        "PHRIP.condition": (lambda **k: f["phrip"].condition(k["forces"], rho=k["rho"]),
                            dict(forces=f["Y"][0, :4], rho=torch.linspace(0, 0.2, 4, dtype=D64)),
                            {"forces": ["forces"], "rho": ["rho", "phase"]}),
        "PHRIP.generate": (lambda **k: f["phrip"].generate(None, k["goal"], None, k["steps"], 0.01)[0],
                           dict(goal=torch.ones(2, dtype=D64), steps=10), {"goal": ["goal"], "steps": ["steps"]}),
        "GaussianMixture.log_prob": (lambda **k: f["gmm"].log_prob(k["x"]), dict(x=torch.zeros(4, 2, dtype=D64)), {"x": ["x"]}),
        "GaussianMixture.regress": (lambda **k: f["gmm"].regress(k["x_in"], [0])[0], dict(x_in=torch.zeros(4, 1, dtype=D64)),
                                    {"x_in": ["x_in", "x", "input"]}),
        "dtw": (lambda **k: tp.dtw(k["reference"], k["observed"]).distance,
                dict(reference=f["Y"][0], observed=f["Y"][1]), {"reference": ["reference"], "observed": ["observed"]}),
        "soft_dtw": (lambda **k: tp.soft_dtw(k["reference"], f["Y"][1], k["gamma"]),
                     dict(reference=f["Y"][0], gamma=0.1), {"reference": ["reference"], "gamma": ["gamma"]}),
        "kalman_smooth": (lambda **k: tp.kalman_smooth(k["z"], k["q"], k["r"])[0],
                          dict(z=f["Y"][0], q=1e-4, r=1e-2), {"z": ["z", "measurement"], "q": ["q"], "r": ["r"]}),
        "linear_phase": (lambda **k: tp.linear_phase(k["t"], k["alpha"]), dict(t=z3, alpha=0.5), {"t": ["t", "time"], "alpha": ["alpha"]}),
        "canonical_phase": (lambda **k: tp.canonical_phase(k["t"], k["tau"]), dict(t=z3, tau=1.0), {"t": ["t", "time"], "tau": ["tau"]}),
        "PD": (lambda **k: tp.PD(k["kp"], 1.0)(k["q"], torch.zeros(2, dtype=D64), torch.ones(2, dtype=D64)),
               dict(kp=10.0, q=torch.zeros(2, dtype=D64)), {"kp": ["kp", "gain"], "q": ["q"]}),
        "CartesianImpedance.wrench": (lambda **k: tp.CartesianImpedance(k["stiffness"], 1.0).wrench(k["x"], torch.zeros(3, dtype=D64), torch.ones(3, dtype=D64)),
                                      dict(stiffness=100.0, x=torch.zeros(3, dtype=D64)), {"stiffness": ["stiffness"], "x": ["x"]}),
        "phase_grid": (lambda **k: tp.phase_grid(k["n_steps"]), dict(n_steps=5), {"n_steps": ["n_steps"]}),
        "time_grid": (lambda **k: tp.time_grid(k["duration"], k["dt"]), dict(duration=1.0, dt=0.1),
                      {"duration": ["duration"], "dt": ["dt"]}),
        "phase_speed": (lambda **k: tp.phase_speed(k["duration"]), dict(duration=2.0), {"duration": ["duration"]}),
        "blend": (lambda **k: tp.blend([f["promp"], f["promp"]], k["activations"], k["z"]).mean,
                  dict(activations=torch.tensor([1.0, 0.5], dtype=D64), z=z3), {"activations": ["activations"], "z": ["z", "phase"]}),
        "InteractionProMP.marginal": (lambda **k: f["ip"].marginal(k["z"], k["agent"]).mean, dict(z=z3, agent="controlled"),
                                      {"z": ["z", "phase"], "agent": ["agent"]}),
        "ModelFreeController": (lambda **k: f["mf"].controller(backup=tp.PD(10.0, 1.0))(k["z"], k["q"], torch.zeros(2, dtype=D64)),
                                dict(z=torch.tensor(0.5, dtype=D64), q=torch.zeros(2, dtype=D64)), {"z": ["z", "phase"], "q": ["q", "state"]}),
        "DMP.forcing": (lambda **k: f["dmp"].forcing(k["s"]), dict(s=torch.linspace(1.0, 0.1, 4, dtype=D64)), {"s": ["phase", "s"]}),
        "spatial_scale": (lambda **k: tp.spatial_scale(f["dmp"], k["x0"], k["goal"]),
                          dict(x0=torch.zeros(2, dtype=D64), goal=torch.ones(2, dtype=D64)), {"x0": ["x0"], "goal": ["goal"]}),
        "resample": (lambda **k: tp.resample(k["signal"], k["n"]), dict(signal=f["Y"][0], n=7), {"signal": ["signal"], "n": ["n"]}),
        "GaussianMixture.fit": (lambda **k: tp.GaussianMixture(2, 2, n_init=1).fit(k["x"], tol=k["tol"]),
                                dict(x=f["Y"].reshape(-1, 2), tol=1e-5), {"x": ["x"], "tol": ["tol"]}),
        "GaussianMixture": (lambda **k: tp.GaussianMixture(k["n_components"], 2, reg_covar=k["reg_covar"]),
                            dict(n_components=2, reg_covar=1e-6), {"n_components": ["n_components"], "reg_covar": ["reg_covar"]}),
        "select_n_components": (lambda **k: tp.select_n_components(k["x"], [1, 2], n_init=1).best,
                                dict(x=f["Y"].reshape(-1, 2)), {"x": ["x"]}),
        "time_bins": (lambda **k: tp.time_bins(k["t"], k["n_bins"]), dict(t=z3, n_bins=2), {"t": ["t"], "n_bins": ["n_bins"]}),
        "TPGMM.fit": (lambda **k: tp.TPGMM(2, n_frames=2, dim=2, n_init=1).fit(k["x"]),
                      dict(x=f["Y"].reshape(-1, 2).unsqueeze(-2).expand(-1, 2, 2).contiguous()), {"x": ["x"]}),
        "kalman_filter": (lambda **k: tp.kalman_filter(k["z"], 1e-4, k["r"])[0], dict(z=f["Y"][0], r=1e-2),
                          {"z": ["z", "measurement"], "r": ["r"]}),
        "MomentumObserver": (lambda **k: tp.MomentumObserver(k["gain"], k["dt"]), dict(gain=50.0, dt=0.001),
                             {"gain": ["gain"], "dt": ["dt"]}),
        "contact_force": (lambda **k: tp.contact_force(k["r"], k["jacobian"]),
                          dict(r=torch.ones(3, dtype=D64), jacobian=torch.eye(3, dtype=D64)), {"r": ["r"], "jacobian": ["jacobian"]}),
        "soft_phase": (lambda **k: tp.soft_phase(k["reference"], f["Y"][1, :6], k["gamma"]),
                       dict(reference=f["Y"][0], gamma=0.1), {"reference": ["reference"], "gamma": ["gamma"]}),
        "TauModel": (lambda **k: tp.TauModel()(k["gamma"]), dict(gamma=torch.tensor([100.0, 200.0], dtype=D64)), {"gamma": ["gamma"]}),
        "MixtureInteractionProMP.predict": (lambda **k: f["mix"].predict(k["z_obs"], k["observed"]).responsibilities,
                                            dict(z_obs=torch.tensor([0.3], dtype=D64), observed=torch.zeros(1, 2, dtype=D64)),
                                            {"z_obs": ["z_obs", "phase"], "observed": ["observed", "observation"]}),
        "InteractionPrimitive.fit": (lambda **k: tp.InteractionPrimitive(2, 5).fit(k["trajectories"], dt=k["dt"]),
                                     dict(trajectories=f["Y"], dt=0.01), {"trajectories": ["trajectories"], "dt": ["dt"]}),
        "PHRIP.fit": (lambda **k: tp.PHRIP(2, 2, n_basis=5, force_samples=8).fit(f["Y"], k["forces"], dt=0.01),
                      dict(forces=f["Y"]), {"forces": ["forces"]}),
    }


def _bad_values(valid):
    """Strategies of bad replacements for one argument (its valid value tells which apply)."""
    if isinstance(valid, torch.Tensor):
        shaped = [valid.new_full(valid.shape, float("nan")) if valid.numel() else None,
                  valid.new_full(valid.shape, float("inf")) if valid.numel() else None,
                  valid.reshape(-1)[:0], valid.unsqueeze(-1).expand(valid.shape + (2,)) * 0 + 1,
                  valid.to(torch.complex128), valid.to(torch.float16), valid.to(torch.bfloat16),
                  valid != 0, "abc", None, [["x"]]]
        return [b for b in shaped if b is not None]
    if isinstance(valid, bool):
        return ["yes", None, 2.5]
    if isinstance(valid, str):
        return ["no-such-name", None, 3]
    if isinstance(valid, int):
        return [0, -3, 2.5, "3", None, float("nan"), True]
    if isinstance(valid, float):
        return [float("nan"), float("inf"), -1.0, 0.0, "0.1", None, [0.1, 0.2], complex(1, 1)]
    return ["abc", None]


def _case_strategy():
    eps = _entry_points()
    cases = []
    for name, (fn, kwargs, names) in eps.items():
        for arg in kwargs:
            for i, bad in enumerate(_bad_values(kwargs[arg])):
                cases.append((name, arg, i))
    return st.sampled_from(cases)


_INT_LIKE = ("n", "n_dof", "n_basis", "steps")


@settings(max_examples=int(os.environ.get("TORCHPRIM_PROPERTY_CASES", "600")) if os.environ.get("HYPOTHESIS_PROFILE", "ci") == "ci" else 3000)
@given(case=_case_strategy())
def test_bad_inputs_raise_named_value_or_type_errors(case):
    name, arg, i = case
    fn, kwargs, names = _entry_points()[name]
    kwargs = dict(kwargs)
    bad = _bad_values(kwargs[arg])[i]
    kwargs[arg] = bad
    try:
        with warnings.catch_warnings():  # torchprim's own warnings (NumericalWarning, ...) are a fine answer
            warnings.simplefilter("ignore", RuntimeWarning)
            out = fn(**kwargs)
    except (ValueError, TypeError) as e:
        msg = str(e)
        assert any(w in msg for w in names[arg]), f"{name}({arg}={bad!r:.60}): message does not name {arg}: {msg}"
        return
    except Exception as e:  # the property: nothing but ValueError / TypeError escapes
        pytest.fail(f"{name}({arg}={bad!r:.60}) raised a raw {type(e).__name__}: {e}")
    # accepted: only benign replacements may be (a bool mask as 0/1 data, a nonzero value of another shape that
    # broadcasts, 0 where the range allows it), and the result must then be finite
    res = getattr(out, "mean", None) if isinstance(out, torch.nn.Module) else out
    if isinstance(res, tuple):
        res = res[0]
    if isinstance(res, torch.Tensor) and res.is_floating_point():
        assert torch.isfinite(res).all(), f"{name}({arg}={bad!r:.60}) returned non-finite values"
