"""Implicit differentiation of the energy minimum vs finite differences (float64)."""
import numpy as np
import pytest

from vpcalib._jax import jax, jnp
from vpcalib.chords import analyse, load_library, select, stack_targets
from vpcalib.implicit import argmin_batch, fixed_point_residual
from vpcalib.neck import NeckGeometry
from vpcalib.player import default_player
from vpcalib.solve import initial_guess

# C7 holds the index DIP on its bound, A two abductions (default player).
CHORDS = ["C7", "A", "G"]
N_DIR = 20 + 20 + 5 + 6


@pytest.fixture(scope="module")
def setup():
    pl = default_player()
    neck = NeckGeometry()
    targets = stack_targets([analyse(p, neck).targets for p in select(load_library("builtin"), CHORDS)])
    y0 = jax.vmap(initial_guess, in_axes=(None, 0, None))(pl.params, targets, pl.hand)
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(len(CHORDS), 26)))

    def perturbed(d):
        # a0 shift, log-factors on gamma and eta, palm offset shift
        p = pl.params
        return p.replace(a0=p.a0 + d[:20].reshape(5, 4), gamma=p.gamma * jnp.exp(d[20:40].reshape(5, 4)),
                         eta=p.eta * jnp.exp(d[40:45]), palm_offset=p.palm_offset + d[45:51])

    def ys(d):
        return argmin_batch(y0, perturbed(d), targets, pl.hand)

    def f(d):
        return jnp.sum(weights * ys(d))

    def ys_aux(d):
        y = ys(d)
        return y, y

    jac, y_star = jax.jit(jax.jacrev(ys_aux, has_aux=True))(jnp.zeros(N_DIR))
    return dict(pl=pl, targets=targets, vg=jax.jit(jax.value_and_grad(f)), y_star=y_star, jac=jac)


def test_solution_is_fixed_point_with_active_bounds(setup):
    y = setup["y_star"]
    res = jax.vmap(fixed_point_residual, in_axes=(0, None, 0, None))(
        y, setup["pl"].params, setup["targets"], setup["pl"].hand)
    assert float(jnp.max(res)) < 1e-7
    a = np.asarray(y[:, :20])
    on_bound = (a <= 0.0) | (a >= 1.0)
    # the scenario this test is about: angles held on a bound in C7 and A
    assert on_bound[0].any() and on_bound[1].any()


def test_implicit_gradient_matches_finite_differences(setup):
    vg = setup["vg"]
    d0 = jnp.zeros(N_DIR)
    _, g = vg(d0)
    g = np.asarray(g)
    rng = np.random.default_rng(1)
    eps = 1e-5
    for _ in range(4):
        v = rng.normal(size=N_DIR)
        v /= np.linalg.norm(v)
        fp, _ = vg(d0 + eps * v)
        fm, _ = vg(d0 - eps * v)
        fd = (float(fp) - float(fm)) / (2 * eps)
        an = float(g @ v)
        assert abs(fd - an) <= 1e-5 * max(1.0, abs(fd)), (fd, an)
    # single coordinates too: a0 of the index DIP (on its bound in C7) and gamma there
    for k in (7, 27, 40, 45):
        e = np.zeros(N_DIR)
        e[k] = eps
        fd = (float(vg(d0 + e)[0]) - float(vg(d0 - e)[0])) / (2 * eps)
        assert abs(fd - g[k]) <= 1e-5 * max(1.0, abs(fd)), (k, fd, g[k])


def test_bound_angles_have_zero_derivative(setup):
    jac = np.asarray(setup["jac"])  # (chords, 26, N_DIR)
    a = np.asarray(setup["y_star"][:, :20])
    on_bound = (a <= 0.0) | (a >= 1.0)
    assert np.all(jac[:, :20][on_bound] == 0.0)
    # and the free angles do move with the parameters
    assert np.max(np.abs(jac[:, :20][~on_bound])) > 1e-3
