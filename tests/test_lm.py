"""The LM kernel's primitives (vpcalib.core.lm) on small problems with known answers."""
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from vpcalib.core import lm
from vpcalib.core._jax import jax, jnp

INF = np.inf


def _run(res_fn, y0, lo, hi, **kw):
    lo, hi = jnp.asarray(lo, float), jnp.asarray(hi, float)

    def linearise(y):
        jac = jax.jacfwd(res_fn)(y)
        return jac.T @ res_fn(y), jac.T @ jac

    opts = dict(max_steps=200, rtol=1e-15, gtol=1e-12, lambda_init=1e-3) | kw
    f = jax.jit(lambda y: lm.box_lm(linearise, lambda yy: jnp.sum(res_fn(yy) ** 2), y, lo, hi, **opts))
    return f(jnp.asarray(y0, float))


def test_box_quadratic_solution_on_a_bound():
    """Bounded linear least squares: the same minimum as scipy's lsq_linear,
    with the bound it sits on held exactly."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 3))
    b = a @ np.array([1.6, -0.4, 0.3]) + 0.01 * rng.normal(size=8)  # unconstrained optimum outside
    lo, hi = np.array([0.0, 0.0, -INF]), np.array([1.0, 1.0, INF])
    ref = lsq_linear(a, b, bounds=(lo, hi), tol=1e-14, method="bvls")
    res = _run(lambda y: jnp.asarray(a) @ y - jnp.asarray(b), [0.5, 0.5, 0.0], lo, hi)
    assert bool(res.converged)
    np.testing.assert_allclose(np.asarray(res.y), ref.x, atol=1e-9)
    on_bound = (ref.x <= lo + 1e-12) | (ref.x >= hi - 1e-12)
    assert on_bound.any()
    y = np.asarray(res.y)
    assert np.all((y[on_bound] == lo[on_bound]) | (y[on_bound] == hi[on_bound]))


def _rosenbrock(y):
    return jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0]])


def test_rosenbrock_unconstrained_and_on_a_bound():
    """From the classic start (-1.2, 1): the minimum (1, 1); with y0 <= 0.5 the
    constrained minimum (0.5, 0.25) (y1 = y0^2 makes the first residual vanish)."""
    free = _run(_rosenbrock, [-1.2, 1.0], [-INF, -INF], [INF, INF])
    assert bool(free.converged)
    np.testing.assert_allclose(np.asarray(free.y), [1.0, 1.0], atol=1e-8)
    boxed = _run(_rosenbrock, [-1.2, 1.0], [-INF, -INF], [0.5, INF])
    assert bool(boxed.converged)
    np.testing.assert_allclose(np.asarray(boxed.y), [0.5, 0.25], atol=1e-8)
    assert float(boxed.y[0]) == 0.5


def test_box_newton_on_rosenbrock_free_and_boxed():
    """The exact-Hessian loop: the same two minima as Gauss-Newton above,
    from (0, 1) where the Hessian is indefinite (a plain Newton step heads
    for the wrong place there)."""
    cost = lambda y: jnp.sum(_rosenbrock(y) ** 2)  # noqa: E731
    start = jnp.array([0.0, 1.0])
    assert np.linalg.eigvalsh(np.asarray(jax.hessian(cost)(start)))[0] < 0

    def run(hi):
        f = jax.jit(lambda y: lm.box_newton(jax.value_and_grad(cost), jax.hessian(cost), y,
                                            jnp.full(2, -INF), jnp.asarray(hi, float), max_steps=200,
                                            xtol=1e-12, rtol=1e-15, gtol=1e-12))
        return f(start)

    free, boxed = run([INF, INF]), run([0.5, INF])
    assert bool(free.converged) and bool(boxed.converged)
    np.testing.assert_allclose(np.asarray(free.y), [1.0, 1.0], atol=1e-8)
    np.testing.assert_allclose(np.asarray(boxed.y), [0.5, 0.25], atol=1e-8)


def test_box_newton_refuses_a_failed_factorisation_instead_of_stopping():
    """c = y^4 - y^2 from 0.1, where the Hessian is negative: the undamped
    Cholesky fails (NaN step). That must count as a refused step (damping up),
    not as a zero step that looks converged; the minimum is 1/sqrt(2)."""
    cost = lambda y: jnp.sum(y ** 4 - y ** 2)  # noqa: E731
    f = jax.jit(lambda y: lm.box_newton(jax.value_and_grad(cost), jax.hessian(cost), y, jnp.full(1, -INF),
                                        jnp.full(1, INF), max_steps=100, xtol=1e-12, rtol=1e-15, gtol=1e-12))
    res = f(jnp.asarray([0.1]))
    assert bool(res.converged) and int(res.n_steps) > 1
    np.testing.assert_allclose(np.asarray(res.y), [2 ** -0.5], atol=1e-8)


def test_box_newton_stops_on_a_quadratic_after_one_evaluated_step():
    """A convex quadratic: one Newton step reaches the minimum, and the next
    step (zero) is tested before it is evaluated, so the run counts one step,
    not two; the unknown held on its bound (the gradient pushes it out) stays there."""
    a_mat = jnp.asarray([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    b = jnp.asarray([1.0, -2.0, 3.0])
    cost = lambda y: y @ a_mat @ y - 2.0 * b @ y  # noqa: E731
    lo, hi = jnp.full(3, -INF), jnp.asarray([INF, INF, 0.5])
    f = jax.jit(lambda y: lm.box_newton(jax.value_and_grad(cost), jax.hessian(cost), y, lo, hi, max_steps=50,
                                        xtol=1e-12, rtol=1e-15, gtol=1e-14))
    res = f(jnp.asarray([0.0, 0.0, 0.5]))
    # the minimum with y2 on its bound 0.5: the first two rows of a y = b
    y01 = np.linalg.solve(np.asarray(a_mat)[:2, :2], np.asarray(b)[:2] - np.asarray(a_mat)[:2, 2] * 0.5)
    assert float(res.y[2]) == 0.5
    np.testing.assert_allclose(np.asarray(res.y[:2]), y01, atol=1e-12)
    assert bool(res.converged) and int(res.n_steps) == 1


def test_box_newton_batch_equals_each_problem_alone():
    """The compacted batch loop (the running problems gathered into smaller
    batches) gives each problem the steps it takes alone: scaled Rosenbrock
    problems from starts that need very different step counts; levels of
    N/4 then N/16 from the start, and the whole batch first (divisor 1)."""
    n = 40
    starts = jnp.stack([jnp.linspace(-1.5, 1.5, n), jnp.linspace(1.5, -0.5, n)], axis=1)
    scales = jnp.linspace(1.0, 10.0, n)
    lo, hi = jnp.full(2, -INF), jnp.asarray([INF, INF])
    cost = lambda y, a: jnp.sum((_rosenbrock(y) * jnp.asarray([a, 1.0])) ** 2)  # noqa: E731
    vgh = lambda y, a: (cost(y, a), jax.grad(cost)(y, a), jax.hessian(cost)(y, a))  # noqa: E731
    opts = dict(max_steps=200, xtol=1e-12, rtol=1e-15, gtol=1e-12)
    alone = jax.jit(jax.vmap(lambda y0, a: lm.box_newton(None, None, y0, lo, hi, value_grad_hessian=lambda y: vgh(y, a),
                                                         **opts)))(starts, scales)
    k_alone = np.asarray(alone.n_steps)
    # problems still running at the level switches (N/4, then N/16)
    assert np.sort(k_alone)[-2] > np.sort(k_alone)[-n // 4] and k_alone.max() > np.sort(k_alone)[-n // 16]
    for shrink in ((4, 16), (1, 4, 16)):
        batch = jax.jit(lambda y0, a, shrink=shrink: lm.box_newton_batch(vgh, y0, a, lo, hi, shrink=shrink,
                                                                         min_size=2, **opts))(starts, scales)
        np.testing.assert_array_equal(np.asarray(batch.k), k_alone)
        np.testing.assert_allclose(np.asarray(batch.y), np.asarray(alone.y), rtol=0, atol=1e-12)
        assert bool(np.all(np.asarray(batch.conv)))
        np.testing.assert_allclose(np.asarray(batch.y), 1.0, atol=1e-8)


def test_schur_solve_equals_dense_solve():
    """Three blocks of 4 unknowns coupled through 2 shared ones, some block
    unknowns held: the block (Schur) solve equals the dense masked solve."""
    rng = np.random.default_rng(1)
    nb, n, m, nr = 3, 4, 2, 7
    jy = rng.normal(size=(nb, nr, n))
    jh = rng.normal(size=(nb, nr, m))
    r = rng.normal(size=(nb, nr))
    hyy = np.einsum("bri,brj->bij", jy, jy)
    hyh = np.einsum("bri,brj->bij", jy, jh)
    hhh = np.einsum("bri,brj->ij", jh, jh)
    gy, gh = np.einsum("bri,br->bi", jy, r), np.einsum("bri,br->i", jh, r)
    damp_y = np.asarray(lm.marquardt_diag(np.diagonal(hyy, axis1=1, axis2=2), 0.1))
    damp_h = np.asarray(lm.marquardt_diag(np.diag(hhh), 0.1))
    free = np.ones((nb, n), bool)
    free[0, 1] = free[2, 3] = False
    dy, dh = lm.schur_solver(hyy, hyh, hhh, gy, gh, damp_y, damp_h)(jnp.asarray(free))

    full = np.zeros((nb * n + m, nb * n + m))
    for k in range(nb):
        s = slice(k * n, (k + 1) * n)
        full[s, s] = hyy[k]
        full[s, nb * n:] = hyh[k]
        full[nb * n:, s] = hyh[k].T
    full[nb * n:, nb * n:] = hhh
    g = np.r_[gy.ravel(), gh]
    diag = np.r_[damp_y.ravel(), damp_h]
    ref = lm.dense_solver(full, g, diag)(jnp.asarray(np.r_[free.ravel(), np.ones(m, bool)]))
    np.testing.assert_allclose(np.asarray(dy).ravel(), np.asarray(ref)[:nb * n], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(dh), np.asarray(ref)[nb * n:], rtol=1e-10, atol=1e-12)
    assert np.all(np.asarray(dy)[~free] == 0.0)


def test_projected_step_freezes_a_bound_the_step_would_cross():
    """y0 on its lower bound with the gradient pointing inwards stays free by
    the gradient test, but the coupled step would push it out: it is frozen
    and the other unknown takes the 1-D Newton step."""
    h = jnp.array([[1.0, 0.9], [0.9, 1.0]])
    g = jnp.array([-0.1, -1.0])
    y = jnp.zeros(2)
    lo, hi = jnp.array([0.0, -INF]), jnp.array([1.0, INF])
    solve = lm.dense_solver(h, g, jnp.zeros(2), "lu")
    assert float(solve(lm.free_set(y, g, lo, hi))[0]) < 0  # the unfrozen step crosses
    step, free = lm.projected_step(solve, y, g, lo, hi, passes=1)
    assert list(np.asarray(free)) == [False, True]
    np.testing.assert_allclose(np.asarray(step), [0.0, 1.0], atol=1e-14)


def test_free_set_holds_bounds_pushed_outwards():
    y = jnp.array([0.0, 0.0, 1.0, 1.0, 0.5])
    g = jnp.array([1.0, -1.0, -1.0, 1.0, 3.0])
    free = lm.free_set(y, g, 0.0, 1.0)
    assert list(np.asarray(free)) == [False, True, False, True, True]


def test_predicted_decrease_is_exact_for_linear_residuals():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(6, 3)), rng.normal(size=6)
    y, d = rng.normal(size=3), rng.normal(size=3)
    r = a @ y - b
    pred = float(lm.predicted_decrease(a.T @ r, a.T @ a, d))
    np.testing.assert_allclose(pred, r @ r - np.sum((a @ (y + d) - b) ** 2), rtol=1e-12)


def test_accept_rules():
    assert bool(lm.accept(1.0, 2.0)) and not bool(lm.accept(2.0, 2.0))
    assert not bool(lm.accept(jnp.nan, 2.0)) and not bool(lm.accept(jnp.inf, 2.0))
    assert bool(lm.accept(2.0 * (1 + 1e-13), 2.0, slack=1e-12))
    assert not bool(lm.accept(2.0 * (1 + 1e-11), 2.0, slack=1e-12))


@pytest.mark.parametrize("rule, accepted, lam, want", [
    (lm.GAUSS_NEWTON, True, 3e-3, 1e-3),
    (lm.GAUSS_NEWTON, True, 1e-9, 1e-9),       # floor
    (lm.GAUSS_NEWTON, False, 1e-3, 1e-2),
    (lm.JOINT, False, 1e-3, 4e-3),
    (lm.OUTER, True, 1e-2, 2e-3),
    (lm.OUTER, False, 1e-2, 8e-2),
    (lm.NEWTON, False, 0.0, 1e-3),             # first refusal: restart
    (lm.NEWTON, True, 1e-3, 1e-4),
    (lm.NEWTON, True, 1e-4, 0.0),              # then undamped
    (lm.CORRECTOR, False, 0.0, 1e-2),
])
def test_damping_rules(rule, accepted, lam, want):
    np.testing.assert_allclose(float(lm.next_damping(lam, accepted, rule)), want, rtol=1e-12)
