"""Every energy term against a direct NumPy evaluation; gradients against finite differences."""
import dataclasses

import numpy as np
import pytest

from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import analyse, select
from vpcalib.core.energy import (
    Args,
    energy,
    energy_f,
    energy_hessian,
    energy_terms,
    grad_energy_f,
    pack,
    residuals,
)
from vpcalib.core.hand import forward_kinematics


def _numpy_terms(a, palm, p, t, hand):
    a = np.asarray(a)
    alpha, beta, gamma, a0 = (np.asarray(x) for x in (p.alpha, p.beta, p.gamma, p.a0))
    ef = 0.0
    for i in range(5):
        for j in range(4):
            if j >= 2:  # paper: alpha_ij (a_ij - a_i,j-1)^2 on flexion joints 2, 3
                ef += alpha[i, j] * (a[i, j] - a[i, j - 1]) ** 2
            if i >= 1:  # beta_ij (a_ij - a_i-1,j)^2
                ef += beta[i, j] * (a[i, j] - a[i - 1, j]) ** 2
            ef += gamma[i, j] * (a[i, j] - a0[i, j]) ** 2
    lm = np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), hand))
    tip_mm, press, eta = np.asarray(t.tip_mm), np.asarray(t.press), np.asarray(p.eta)
    ep = sum(eta[i] * press[i] * np.sum((lm[4 * i + 4] - tip_mm[i]) ** 2) for i in range(5))
    eb = 0.0
    for i in range(5):
        if t.barre[i] > 0:
            for k in (4 * i + 2, 4 * i + 3):  # PIP, DIP on the fret line (x and z)
                eb += eta[i] * ((lm[k, 0] - float(t.barre_x_mm[i])) ** 2 + (lm[k, 2] - tip_mm[i, 2]) ** 2)
    mean = np.asarray(p.palm_offset).copy()
    mean[0] += float(t.anchor_x_mm)
    epalm = np.sum(np.asarray(p.palm_kappa) * (palm - mean) ** 2)
    return ef, ep, eb, epalm


@pytest.fixture(scope="module")
def cases(builtin_library, neck, paper_params):
    rng = np.random.default_rng(7)
    out = []
    for cid in ["C", "F", "Dm7", "G"]:  # open, full barre, partial barre, open
        t = analyse(select(builtin_library, [cid])[0], neck).targets
        a = rng.uniform(0, 1, (5, 4))
        palm = np.array([60.0, 95.0, -90.0, 0.0, 0.0, 0.0]) + rng.normal(0, [5, 5, 5, .1, .1, .1])
        p = paper_params.replace(alpha=rng.uniform(1, 20, (5, 4)), beta=rng.uniform(1, 20, (5, 4)),
                                 gamma=rng.uniform(1, 100, (5, 4)))
        out.append((cid, a, palm, p, t))
    return out


def test_terms_match_numpy(cases, hand):
    for cid, a, palm, p, t in cases:
        got = energy_terms(pack(jnp.asarray(a), jnp.asarray(palm)), Args(p, t, hand))
        want = _numpy_terms(a, palm, p, t, hand)
        for g, w in zip(got, want):
            assert float(g) == pytest.approx(w, rel=1e-12, abs=1e-12), cid
        assert float(energy_f(jnp.asarray(a), p)) == pytest.approx(want[0], rel=1e-12)
        if cid in ("F", "Dm7"):
            assert want[2] > 0


def test_residuals_square_to_energy(cases, hand):
    for cid, a, palm, p, t in cases:
        y = pack(jnp.asarray(a), jnp.asarray(palm))
        r = residuals(y, Args(p, t, hand))
        assert float(jnp.dot(r, r)) == pytest.approx(float(energy(y, Args(p, t, hand))), rel=1e-12)


def _fd_grad(f, x, h=1e-6):
    g = np.zeros_like(x)
    for k in range(x.size):
        e = np.zeros_like(x)
        e.flat[k] = h
        g.flat[k] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def test_energy_gradient_matches_finite_differences(cases, hand):
    for cid, a, palm, p, t in cases:
        args = Args(p, t, hand)
        y = np.asarray(pack(jnp.asarray(a), jnp.asarray(palm)))
        f = jax.jit(lambda yy: energy(yy, args))
        g = np.asarray(jax.grad(lambda yy: energy(yy, args))(jnp.asarray(y)))
        fd = _fd_grad(lambda yy: float(f(jnp.asarray(yy))), y)
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-5 * (1 + np.abs(g).max()))


def test_energy_f_gradient_and_params_gradient(cases):
    cid, a, palm, p, t = cases[0]
    g = np.asarray(grad_energy_f(jnp.asarray(a), p))
    fd = _fd_grad(lambda aa: float(energy_f(jnp.asarray(aa), p)), a)
    np.testing.assert_allclose(g, fd, rtol=1e-7, atol=1e-7)
    # and with respect to a parameter (what calibration differentiates)
    ga0 = np.asarray(jax.grad(lambda a0: energy_f(jnp.asarray(a), p.replace(a0=a0)))(p.a0))
    fd0 = _fd_grad(lambda a0: float(energy_f(jnp.asarray(a), p.replace(a0=a0))), np.asarray(p.a0))
    np.testing.assert_allclose(ga0, fd0, rtol=1e-7, atol=1e-7)


def test_structured_hessian_equals_jax_hessian(cases, hand):
    # random angles, palm poses and weights on open, barre and partial-barre
    # chords (every term of the energy), thumb pressing or not; jitted once (run op by op,
    # jax.hessian of the energy took ~50 s of the suite)
    both = jax.jit(lambda y, args: (jax.hessian(energy)(y, args), energy_hessian(y, args)))
    for cid, a, palm, p, t in cases:
        for press_thumb in (0.0, 1.0):
            tt = dataclasses.replace(t, press=jnp.asarray(t.press).at[0].set(press_thumb))
            args = Args(p, tt, hand)
            y = pack(jnp.asarray(a), jnp.asarray(palm))
            ref, got = (np.asarray(m) for m in both(y, args))
            assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref)), cid
            # the cross-finger and palm blocks are not all zero: the structure is exercised
            assert np.any(ref[4:8, 8:12] != 0) and np.any(ref[4:20, 20:] != 0)
