"""The calibration's log-posterior for a batch of walkers, fast and exact.

Same density as :func:`vpcalib.calibrate.log_posterior` (same whitened
misfit, priors and gauge); only the way the inner minima are found differs.
For W walkers × N chords at once:

1. :func:`vpcalib.continuation.near_minima` from the calibration optimum's
   anchor (predictor + a few chord-Newton steps, fixed cost, vectorises);
2. the chords it could not certify (``ok`` False: far from θ̂, or a joint
   left or reached a bound) are re-solved with the core minimiser
   (:data:`vpcalib.solve.POLISHED`) from θ̂'s minima, ``FALLBACK_BLOCK`` at a
   time, so a few stragglers cost a few solves, not a whole-batch solve.

One compiled program per batch shape; ``stats`` counts the fallbacks.
"""
from __future__ import annotations

from typing import NamedTuple

from ._jax import jax, jnp
from .continuation import Anchor, make_anchor, near_minima
from .solve import POLISHED, solve_y

#: Chords re-solved per fallback round (fixed, so the program has one shape).
FALLBACK_BLOCK = 4


class LogProb(NamedTuple):
    """Log-posterior of a batch and how it was computed."""

    value: jax.Array        # (W,) log-posterior (-inf outside the prior support)
    n_fallback: jax.Array   # () chords re-solved by the core minimiser


def sampling_anchor(problem) -> Anchor:
    """The anchor at the problem's θ̂, from its minima ``y_warm`` re-polished
    (the anchor must be a minimum to rounding; the polish is the calibration's
    own compiled solve, warm-started, so it costs a few steps)."""
    import dataclasses

    from .calibrate import solve_minima

    polished = problem.replace(info=dataclasses.replace(problem.info, solver=POLISHED))
    y = solve_minima(problem.theta_hat, polished)
    return _anchor(problem.theta_hat, y, problem)


@jax.jit
def _anchor(theta, y, problem):
    from .calibrate import WEIGHT_FIELDS, minima_sensitivity, unpack_theta

    log_weight = sum(jnp.any(problem.s[f] != 0, axis=0) for f in WEIGHT_FIELDS) > 0
    return make_anchor(theta, y, lambda th: unpack_theta(th, problem), problem.targets, problem.hand,
                       minima_sensitivity(theta, y, problem), log_weight)


def _fallback(theta, y, ok, problem, anchor: Anchor):
    """Re-solve the chords with ``ok`` False, FALLBACK_BLOCK at a time."""
    from .calibrate import unpack_theta

    W, N = ok.shape
    K = min(FALLBACK_BLOCK, W * N)
    flat_y = y.reshape(W * N, -1)

    def cond(state):
        return jnp.any(state[1])

    def body(state):
        fy, todo = state
        idx = jnp.argsort(~todo, stable=True)[:K]          # first K still to do
        take = todo[idx]
        w, n = idx // N, idx % N

        def solve(wi, ni):
            tc = jax.tree_util.tree_map(lambda x: x[ni], problem.targets)
            return solve_y(unpack_theta(theta[wi], problem), tc, problem.hand, POLISHED, anchor.y[ni])

        ys = jax.vmap(solve)(w, n)
        fy = fy.at[idx].set(jnp.where(take[:, None], ys, fy[idx]))
        return fy, todo.at[idx].set(False)

    flat_y, _ = jax.lax.while_loop(cond, body, (flat_y, ~ok.ravel()))
    return flat_y.reshape(y.shape)


@jax.jit
def log_posterior_batch(theta, problem, anchor: Anchor) -> LogProb:
    """Log-posterior (W,) of walkers ``theta`` (W, P); see the module doc."""
    from .calibrate import _split_residuals, log_prior, unpack_theta

    theta = jnp.asarray(theta)
    th = jnp.clip(theta, problem.lower, problem.upper)  # keep the solve finite outside the support

    def near(t):
        r = near_minima(t, unpack_theta(t, problem), problem.targets, problem.hand, anchor)
        return r.y, r.ok

    y, ok = jax.vmap(near)(th)                             # (W, N, 26), (W, N)
    y = _fallback(th, y, ok, problem, anchor)

    def loglik(t, yw):
        ra, rp, _ = _split_residuals(t, yw, problem)
        return -0.5 * (jnp.sum(ra ** 2) + jnp.sum(rp ** 2))

    out = jax.vmap(loglik)(th, y) + jax.vmap(lambda t: log_prior(t, problem))(theta)
    return LogProb(value=jnp.where(jnp.isfinite(out), out, -jnp.inf), n_fallback=jnp.sum(~ok))
