"""The minimiser: same minimum as scipy, built-in chords on target, free fingers as E_f dictates."""
import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import analyse, random_positions, stack_targets
from vpcalib.core.energy import Args, energy, residuals
from vpcalib.core.params import ALPHA_MASK, BETA_MASK
from vpcalib.core.solve import LevenbergMarquardt, initial_guess, minimize_batch, projected_gradient

TIGHT = LevenbergMarquardt(max_steps=400, rtol=1e-14, gtol=1e-10)


@pytest.fixture(scope="module")
def random_solved(neck, paper_params, hand):
    ans = [analyse(p, neck) for p in random_positions(6, seed=3)]
    ts = [a.targets for a in ans if a.targets is not None]
    sol = minimize_batch(paper_params, stack_targets(ts), hand, TIGHT)
    return ts, sol


def test_same_minimum_as_scipy_on_random_chords(random_solved, paper_params, hand):
    """scipy's bounded least-squares solver (TRF) from the same start reaches
    the same energy (1e-6 relative) or a higher one; and L-BFGS-B started at
    our minimum cannot lower it (it is a local minimum)."""
    from scipy.optimize import least_squares

    ts, sol = random_solved
    lo = np.r_[np.zeros(20), np.full(6, -np.inf)]
    hi = np.r_[np.ones(20), np.full(6, np.inf)]
    same = 0
    for k, t in enumerate(ts):
        args = Args(paper_params, t, hand)
        r = jax.jit(lambda y: residuals(y, args))
        jr = jax.jit(jax.jacfwd(lambda y: residuals(y, args)))
        g = jax.jit(jax.grad(lambda y: energy(y, args)))
        ours = float(sol.energy[k])
        y0 = np.clip(np.asarray(initial_guess(paper_params, t, hand)), lo, hi)
        ref = least_squares(lambda y: np.asarray(r(y)), y0, jac=lambda y: np.asarray(jr(y)),
                            bounds=(lo, hi), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                            max_nfev=2000)
        e_ref = 2.0 * ref.cost  # least_squares' cost is |r|^2 / 2
        assert ours <= e_ref * (1 + 1e-6), (k, ours, e_ref)
        same += abs(ours - e_ref) <= 1e-6 * e_ref
        pol = scipy_minimize(lambda y: float(jnp.sum(r(y) ** 2)), np.asarray(sol.y[k]),
                             jac=lambda y: np.asarray(g(y)), method="L-BFGS-B",
                             bounds=list(zip(lo, [None if np.isinf(h) else h for h in hi])),
                             options=dict(maxiter=2000, ftol=1e-16, gtol=1e-12))
        assert pol.fun >= ours * (1 - 1e-6), (k, pol.fun, ours)
    # Non-convex: a different basin is allowed, but most chords agree exactly.
    assert same >= len(ts) - 1, same
    assert bool(np.all(np.asarray(sol.converged)))


@pytest.mark.slow  # its own compilation: ~80 s on the loaded 2-core machine
def test_exact_hessian_newton_reaches_the_tight_minimum(random_solved, paper_params, hand):
    """hessian="exact" (6 Gauss-Newton steps, then Newton-LM with the exact
    Hessian; and EXACT_NEWTON's 8 start steps without the re-solve): every
    chord converged, at the energy of the tight 400-step Gauss-Newton solve
    or lower, in far fewer steps."""
    ts, tight = random_solved
    for solver in (LevenbergMarquardt(hessian="exact", max_steps=40),
                   LevenbergMarquardt(hessian="exact", max_steps=40, gn_steps=8, gn_passes=0)):
        sol = minimize_batch(paper_params, stack_targets(ts), hand, solver)
        assert bool(np.all(np.asarray(sol.converged))), solver
        e, e_tight = np.asarray(sol.energy), np.asarray(tight.energy)
        assert np.all(e <= e_tight * (1 + 1e-9)), solver
        assert np.max(np.asarray(sol.n_steps)) < 40, solver


def test_projected_gradient_vanishes_at_solution(random_solved, paper_params, hand):
    ts, sol = random_solved
    grad = jax.jit(jax.vmap(jax.grad(lambda y, t: energy(y, Args(paper_params, t, hand)))))
    pg = projected_gradient(sol.y, grad(sol.y, stack_targets(ts)))
    scale = 1 + np.asarray(sol.energy)[:, None]
    assert np.all(np.abs(np.asarray(pg)) < 1e-5 * scale)


@pytest.fixture(scope="module")
def builtin_solved(builtin_library, neck, paper_params, hand):
    ans = [analyse(p, neck) for p in builtin_library]
    assert all(a.status == "ok" for a in ans), [(a.position.id, a.message) for a in ans if a.status != "ok"]
    sol = minimize_batch(paper_params, stack_targets([a.targets for a in ans]), hand, TIGHT)
    return ans, sol


def test_every_builtin_position_within_1mm(builtin_solved):
    ans, sol = builtin_solved
    assert len(ans) >= 40
    err = np.asarray(sol.tip_error_mm)
    assert err.max() < 1.0, [(a.position.id, float(e.max())) for a, e in zip(ans, err) if e.max() >= 1.0]
    assert np.all(np.isfinite(np.asarray(sol.y)))


def _free_finger_optimum(a, i, p):
    """Closed-form minimiser of E_f over finger i's row with all other rows fixed."""
    alpha = np.asarray(p.alpha) * ALPHA_MASK
    beta = np.asarray(p.beta) * BETA_MASK
    gamma, a0 = np.asarray(p.gamma), np.asarray(p.a0)
    h = np.zeros((4, 4))
    b = np.zeros(4)
    for j in range(4):
        h[j, j] += gamma[i, j]
        b[j] += gamma[i, j] * a0[i, j]
        if j >= 1 and alpha[i, j] > 0:
            w = alpha[i, j]
            h[j, j] += w; h[j - 1, j - 1] += w; h[j, j - 1] -= w; h[j - 1, j] -= w  # noqa: E702
        if i >= 1 and beta[i, j] > 0:
            h[j, j] += beta[i, j]
            b[j] += beta[i, j] * a[i - 1, j]
        if i <= 3 and beta[i + 1, j] > 0:
            h[j, j] += beta[i + 1, j]
            b[j] += beta[i + 1, j] * a[i + 1, j]
    return np.linalg.solve(h, b)


def test_fingers_that_press_nothing_follow_E_f(builtin_solved, paper_params):
    ans, sol = builtin_solved
    checked = 0
    for k, an in enumerate(ans):
        a = np.asarray(sol.a[k])
        for i in range(5):
            if an.targets.press[i] > 0:
                continue
            want = _free_finger_optimum(a, i, paper_params)
            if np.all((want > 1e-6) & (want < 1 - 1e-6)):
                np.testing.assert_allclose(a[i], want, atol=2e-5, err_msg=f"{an.position.id} finger {i}")
                checked += 1
    assert checked >= 40  # the thumb of every chord at least
