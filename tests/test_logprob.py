"""The fast batched log-posterior (vpcalib.posterior.density, vpcalib.core.continuation)
equals the calibration's own log_posterior, which solves every chord with
the core minimiser; the corrector's certificate is honest (fallbacks happen
where it cannot converge, and the result is still exact)."""
import numpy as np
import pytest

from vpcalib.calibration.config import DEFAULT_CONFIG
from vpcalib.calibration.objective import log_posterior
from vpcalib.calibration.problem import unpack_theta
from vpcalib.core._jax import jax, jnp
from vpcalib.core.continuation import near_minima
from vpcalib.core.player import default_player
from vpcalib.posterior.batched import BatchedLogPosterior
from vpcalib.posterior.density import sampling_anchor
from vpcalib.posterior.run import initial_walkers
from vpcalib.posterior.synthetic import synthetic_calibration

CHORDS = ["C", "G", "Am", "E"]


W = 8  # one batch shape for every call: one compilation


@pytest.fixture(scope="module")
def cal():
    # the default sharing: a0 entries and log-weights, as the demo samples
    res = synthetic_calibration(default_player(), CHORDS, sharing=DEFAULT_CONFIG["sharing"], seed=4).fit
    return res, sampling_anchor(res.problem)


def _fast(cal) -> BatchedLogPosterior:
    """The fast density (``density.log_posterior_batch`` and its gradient) as the sampler calls
    it (through ``core.aot``, blocks of W): every test here shares its two programs."""
    res, anchor = cal
    return BatchedLogPosterior(res.problem, chunk=W, anchor=anchor)


_plain = jax.jit(jax.vmap(log_posterior, in_axes=(0, None)))


def test_equals_core_minimiser_density(cal):
    res, _ = cal
    prob = res.problem
    walkers = np.concatenate([
        initial_walkers(res.theta, res.cov, prob.lower, prob.upper, 6, seed=1, scale=1.0),
        initial_walkers(res.theta, res.cov, prob.lower, prob.upper, 2, seed=2, scale=4.0)])
    fast = _fast(cal)(walkers)
    ref = np.asarray(_plain(jnp.asarray(walkers), prob))
    assert np.all(np.isfinite(ref))
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-5)


def test_corrector_is_exact_at_the_anchor_and_certifies_nearby(cal):
    res, anchor = cal
    prob = res.problem
    f = jax.jit(lambda t: near_minima(t, unpack_theta(t, prob), prob.targets, prob.hand, anchor))
    at = f(jnp.asarray(res.theta))
    assert bool(jnp.all(at.ok))
    np.testing.assert_allclose(np.asarray(at.y), np.asarray(anchor.y), atol=1e-9)
    near = res.theta + 0.1 * np.sqrt(np.clip(np.diag(res.cov), 0, None))
    assert bool(jnp.all(f(jnp.asarray(near)).ok))


def test_far_walkers_fall_back_and_stay_exact(cal):
    res, _ = cal
    prob = res.problem
    lo, hi = np.asarray(prob.lower), np.asarray(prob.upper)
    # half-way to the prior bounds: far outside the posterior
    far = np.stack([res.theta + 0.5 * (hi - res.theta), res.theta + 0.5 * (lo - res.theta)] * (W // 2))
    f = _fast(cal)
    fast = f(far)
    # the corrector fails there; the Newton stage and the core minimiser take over
    assert f.n_newton > 0 and f.n_fallback > 0
    ref = np.asarray(_plain(jnp.asarray(far), prob))
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-5)


def test_outside_support_is_minus_inf_and_chunking_is_transparent(cal):
    res, _ = cal
    prob = res.problem
    f = _fast(cal)
    x = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, 2 * W - 3, seed=3)
    x[1] = np.asarray(prob.upper) + 1.0
    v = f(x)   # two chunks, the last padded
    assert v.shape == (2 * W - 3,) and v[1] == -np.inf and np.all(np.isfinite(np.delete(v, 1)))
    np.testing.assert_allclose(v[:W], f(x[:W]), atol=0)
    assert f.n_evals == 3 * W - 3


def test_gradient_matches_finite_differences_of_the_reference_density(cal):
    res, _ = cal
    prob = res.problem
    x = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, W, seed=5, scale=1.5)
    f = _fast(cal)
    value, grad = f.value_and_grad(x)
    np.testing.assert_allclose(value, f(x), atol=1e-9)
    # central differences of the core minimiser's density, float64, every θ entry of two walkers
    P = x.shape[1]
    for w in (0, 3):
        h = 1e-5 * np.maximum(1.0, np.abs(x[w]))
        pts = np.concatenate([x[w] + np.diag(h), x[w] - np.diag(h)])
        for s in range(0, 2 * P, W):        # the same batch shape as the other tests
            blk = pts[s:s + W]
            pad = np.concatenate([blk, np.repeat(blk[-1:], W - blk.shape[0], 0)])
            pts[s:s + W, 0] = np.asarray(_plain(jnp.asarray(pad), prob))[:blk.shape[0]]
        fd = (pts[:P, 0] - pts[P:, 0]) / (2 * h)
        np.testing.assert_allclose(np.asarray(grad[w]), fd, rtol=1e-5, atol=1e-4 * np.max(np.abs(fd)))


def test_gradient_is_zero_and_value_minus_inf_outside_the_support(cal):
    res, _ = cal
    prob = res.problem
    x = np.tile(res.theta, (W, 1))
    x[2] = np.asarray(prob.upper) + 0.5
    value, grad = _fast(cal).value_and_grad(x)
    assert value[2] == -np.inf and np.all(grad[2] == 0)
    assert np.all(np.isfinite(value[[0, 1, 3]]))
    # at θ̂ the posterior's gradient is (close to) zero: θ̂ is its mode up to the fit tolerance
    se = np.sqrt(np.clip(np.diag(res.cov), 1e-30, None))
    assert np.max(np.abs(np.asarray(grad[0]) * se)) < 0.05
