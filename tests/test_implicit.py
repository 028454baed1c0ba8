"""Implicit differentiation of the energy minimum vs finite differences (float64)."""
import numpy as np
import pytest

from vpcalib.calibration.evaluate import minima
from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import analyse, load_library, select, stack_targets
from vpcalib.core.implicit import fixed_point_residual, make_at_solution
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.player import default_player

# C7 holds the index DIP on its bound, A two abductions (default player).
CHORDS = ["C7", "A", "G", "Em"]
N_DIR = 20 + 20 + 5 + 6


@pytest.fixture(scope="module")
def setup():
    pl = default_player()
    neck = NeckGeometry()
    targets = stack_targets([analyse(p, neck).targets for p in select(load_library("builtin"), CHORDS)])
    at = make_at_solution()

    def perturbed(d):
        # a0 shift, log-factors on gamma and eta, palm offset shift
        p = pl.params
        return p.replace(a0=p.a0 + d[:20].reshape(5, 4), gamma=p.gamma * jnp.exp(d[20:40].reshape(5, 4)),
                         eta=p.eta * jnp.exp(d[40:45]), palm_offset=p.palm_offset + d[45:51])

    # forward: the solver (core LM + polish, via the calibration's compiled
    # program, shared with its 4-chord predictions); reverse: implicit diff at y*
    def ys(d):
        return minima(perturbed(d), targets, pl.hand)

    def f_at(d, y, w):
        return jnp.sum(w * jax.vmap(at, in_axes=(0, None, 0, None))(y, perturbed(d), targets, pl.hand))

    grad = jax.jit(jax.grad(f_at))
    fpr = jax.jit(jax.vmap(fixed_point_residual, in_axes=(0, None, 0, None)))
    y_star = ys(jnp.zeros(N_DIR))
    return dict(pl=pl, targets=targets, ys=ys, grad=grad, fpr=fpr, y_star=y_star,
                w=jnp.asarray(np.random.default_rng(0).normal(size=(len(CHORDS), 26))))


def test_solution_is_fixed_point_with_active_bounds(setup):
    y = setup["y_star"]
    res = setup["fpr"](y, setup["pl"].params, setup["targets"], setup["pl"].hand)
    assert float(jnp.max(res)) < 1e-7
    a = np.asarray(y[:, :20])
    on_bound = (a <= 0.0) | (a >= 1.0)
    # the scenario this test is about: angles held on a bound in C7 and A
    assert on_bound[0].any() and on_bound[1].any()


def test_implicit_gradient_matches_finite_differences(setup):
    ys, w = setup["ys"], setup["w"]
    d0 = jnp.zeros(N_DIR)
    g = np.asarray(setup["grad"](d0, setup["y_star"], w))

    def f(d):
        return float(jnp.sum(w * ys(d)))

    rng = np.random.default_rng(1)
    eps = 1e-5
    for _ in range(3):
        v = rng.normal(size=N_DIR)
        v /= np.linalg.norm(v)
        fd = (f(d0 + eps * v) - f(d0 - eps * v)) / (2 * eps)
        assert abs(fd - g @ v) <= 1e-5 * max(1.0, abs(fd)), (fd, g @ v)
    # single coordinates: a0 and gamma of the index DIP (on its bound in C7),
    # eta of the thumb (presses nothing: exactly 0), a palm offset
    for k in (7, 27, 40, 45):
        e = np.zeros(N_DIR)
        e[k] = eps
        fd = (f(d0 + e) - f(d0 - e)) / (2 * eps)
        assert abs(fd - g[k]) <= 1e-5 * max(1.0, abs(fd)), (k, fd, g[k])


def test_bound_angles_have_zero_derivative(setup):
    y = setup["y_star"]
    a = np.asarray(y[:, :20])
    on_bound = (a <= 0.0) | (a >= 1.0)
    c, j = np.argwhere(on_bound)[0]
    w = np.zeros((len(CHORDS), 26))
    w[c, j] = 1.0
    g_bound = np.asarray(setup["grad"](jnp.zeros(N_DIR), y, jnp.asarray(w)))
    assert np.all(g_bound == 0.0)
    # a free angle of the same chord does move with the parameters
    free = np.argwhere(~on_bound[c])[:, 0]
    w[c, j] = 0.0
    w[c, free] = 1.0
    g_free = np.asarray(setup["grad"](jnp.zeros(N_DIR), y, jnp.asarray(w)))
    assert np.max(np.abs(g_free)) > 1e-3
    # and finite differences agree that the bound angle does not move
    e = np.zeros(N_DIR)
    e[20 + 4 * 1 + 3] = 1e-4  # gamma of the index DIP
    d = np.asarray(setup["ys"](jnp.asarray(e)) - y)
    assert abs(d[c, j]) == 0.0


def test_vjp_equals_jaxopt_custom_fixed_point(setup):
    # the reverse pass written out (vpcalib.core.implicit.fixed_point_vjp) against
    # jaxopt's own custom_fixed_point on the same fixed-point map, with bounds
    # active; the jaxopt path is the one `vpcalib calibrate --adjoint jaxopt` runs
    from vpcalib.core._jaxopt import jaxopt
    from vpcalib.core.implicit import fixed_point_map

    pl, targets, y, w = setup["pl"], setup["targets"], setup["y_star"], setup["w"]

    @jaxopt.implicit_diff.custom_fixed_point(fixed_point_map, solve=jaxopt.linear_solve.solve_lu)
    def independent(y_star, params, targets, hand):
        return jax.lax.stop_gradient(y_star)

    reference = make_at_solution(adjoint="jaxopt")
    at = make_at_solution()

    def loss(f, params):
        return jnp.sum(w * jax.vmap(f, in_axes=(0, None, 0, None))(y, params, targets, pl.hand))

    g_ind = jax.jit(jax.grad(lambda p: loss(independent, p)))(pl.params)
    g_ref = jax.jit(jax.grad(lambda p: loss(reference, p)))(pl.params)
    g_got = jax.jit(jax.grad(lambda p: loss(at, p)))(pl.params)
    for name in ("a0", "alpha", "beta", "gamma", "eta", "palm_offset", "palm_kappa"):
        r, g = np.asarray(getattr(g_ref, name)), np.asarray(getattr(g_got, name))
        assert np.any(r != 0), name
        assert np.max(np.abs(g - r)) <= 1e-9 * max(1.0, np.max(np.abs(r))), name
        np.testing.assert_array_equal(np.asarray(getattr(g_ind, name)), r)
    with pytest.raises(ValueError, match="adjoint"):
        make_at_solution(adjoint="unrolled")
