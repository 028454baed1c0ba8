"""The calibration's log-posterior for a batch of walkers, fast and exact.

Same density as :func:`vpcalib.calibration.objective.log_posterior` (same whitened
misfit, priors and gauge); only the way the inner minima are found differs.
For W walkers × N chords at once:

1. :func:`vpcalib.core.continuation.near_minima` from the calibration optimum's
   anchor (predictor + a few chord-Newton steps, fixed cost, vectorises);
2. the chords it could not certify (``ok`` False: far from θ̂, or a joint
   left or reached a bound) take NEWTON_STEPS exact projected-Newton steps
   (:func:`vpcalib.core.solve.newton_refine`) from the corrector's point, which
   is close, so Newton converges in 2-4 where the quasi-Newton corrector
   crawls along the flat palm valley; ``NEWTON_BLOCK`` chords at a time;
3. the few still not certified are re-solved with the core minimiser
   (:data:`vpcalib.core.solve.POLISHED`) from θ̂'s minima, ``FALLBACK_BLOCK`` at a
   time, so a few stragglers cost a few solves, not a whole-batch solve.

One compiled program per batch shape; :class:`LogProb` counts the chords
each stage took.
"""
from __future__ import annotations

from typing import NamedTuple

from vpcalib.calibration.objective import log_prior, minima_sensitivity, solve_minima, split_residuals
from vpcalib.calibration.problem import unpack_theta
from vpcalib.core._jax import jax, jnp
from vpcalib.core.continuation import Anchor, certified, make_anchor, near_minima
from vpcalib.core.energy import Args, energy
from vpcalib.core.implicit import make_at_solution
from vpcalib.core.solve import POLISHED, newton_refine, solve_y

#: Exact Newton steps for a chord the corrector could not certify.
NEWTON_STEPS = 6
#: Chords per Newton / full-solve round (fixed, so the program has one shape).
NEWTON_BLOCK = 8
FALLBACK_BLOCK = 4


class LogProb(NamedTuple):
    """Log-posterior of a batch and how it was computed."""

    value: jax.Array        # (W,) log-posterior (-inf outside the prior support)
    n_newton: jax.Array     # () chords the corrector left to the Newton stage
    n_fallback: jax.Array   # () chords re-solved by the core minimiser


def sampling_anchor(problem) -> Anchor:
    """The anchor at the problem's θ̂, from its minima ``y_warm`` re-polished
    (the anchor must be a minimum to rounding; the polish is the calibration's
    own compiled solve, warm-started, so it costs a few steps)."""
    import dataclasses

    polished = problem.replace(info=dataclasses.replace(problem.info, solver=POLISHED))
    y = solve_minima(problem.theta_hat, polished)
    return _anchor(problem.theta_hat, y, problem)


@jax.jit
def _anchor(theta, y, problem):
    log_weight = jnp.asarray(problem.layout.log_mask)
    return make_anchor(theta, y, lambda th: unpack_theta(th, problem), problem.targets, problem.hand,
                       minima_sensitivity(theta, y, problem), log_weight)


def _in_blocks(todo, flat_y, block: int, solve_block):
    """Apply ``solve_block`` to the flat chord indices with ``todo`` True,
    ``block`` at a time (one program shape; a few stragglers cost a few
    rounds). ``solve_block(idx (K,), y (K, 26)) -> (y (K, 26), ok (K,))``,
    given the chords' current minima; returns the
    updated ``flat_y`` and which chords are still not ok."""
    K = min(block, todo.shape[0])

    def body(state):
        fy, todo, bad = state
        idx = jnp.argsort(~todo, stable=True)[:K]          # first K still to do
        take = todo[idx]
        ys, ok = solve_block(idx, fy[idx])
        fy = fy.at[idx].set(jnp.where(take[:, None], ys, fy[idx]))
        return fy, todo.at[idx].set(False), bad.at[idx].set(take & ~ok)

    fy, _, bad = jax.lax.while_loop(lambda st: jnp.any(st[1]), body,
                                    (flat_y, todo, jnp.zeros_like(todo)))
    return fy, bad


def _refine(theta, y, ok, problem, anchor: Anchor):
    """Chords the corrector could not certify: NEWTON_STEPS exact Newton steps
    from the corrector's point (close, so Newton converges in 2-4), then, for
    those still not certified, the core minimiser from θ̂'s minima."""

    W, N = ok.shape
    flat_y = y.reshape(W * N, -1)

    def args_of(i):
        tc = jax.tree_util.tree_map(lambda x: x[i % N], problem.targets)
        return Args(unpack_theta(theta[i // N], problem), tc, problem.hand)

    def newton(idx, y0):
        def one(i, yi):
            a = args_of(i)
            r = newton_refine(yi, a, NEWTON_STEPS)
            g = jax.grad(energy)(r.y, a)
            return r.y, certified(r.y, g, r.free, r.step_max)
        return jax.vmap(one)(idx, y0)

    def full(idx, y0):
        # from θ̂'s minimum, as the reference density starts (far from θ̂ the
        # inner energy can have other minima, and the Newton point may lie
        # in another basin)
        ys = jax.vmap(lambda i: solve_y(args_of(i).params, args_of(i).targets, problem.hand, POLISHED,
                                        anchor.y[i % N]))(idx)
        return ys, jnp.ones(idx.shape, bool)

    flat_y, bad = _in_blocks(~ok.ravel(), flat_y, NEWTON_BLOCK, newton)
    flat_y, _ = _in_blocks(bad, flat_y, FALLBACK_BLOCK, full)
    return flat_y.reshape(y.shape), jnp.sum(bad)


def _minima(th, problem, anchor: Anchor):
    """Minima (W, N, 26) at walkers ``th`` (inside the support) and the
    chords each later stage took."""

    def near(t):
        r = near_minima(t, unpack_theta(t, problem), problem.targets, problem.hand, anchor,
                        batch_axes=("walker",))
        return r.y, r.ok

    y, ok = jax.vmap(near, axis_name="walker")(th)                             # (W, N, 26), (W, N)
    y, n_full = _refine(th, y, ok, problem, anchor)
    return y, jnp.sum(~ok), n_full


def _loglik(t, yw, problem):
    ra, rp, _ = split_residuals(t, yw, problem)
    return -0.5 * (jnp.sum(ra ** 2) + jnp.sum(rp ** 2))


@jax.jit
def log_posterior_batch(theta, problem, anchor: Anchor) -> LogProb:
    """Log-posterior (W,) of walkers ``theta`` (W, P); see the module doc."""

    theta = jnp.asarray(theta)
    th = jnp.clip(theta, problem.lower, problem.upper)  # keep the solve finite outside the support
    y, n_newton, n_full = _minima(th, problem, anchor)
    out = jax.vmap(lambda t, yw: _loglik(t, yw, problem))(th, y) + jax.vmap(lambda t: log_prior(t, problem))(theta)
    return LogProb(value=jnp.where(jnp.isfinite(out), out, -jnp.inf), n_newton=n_newton, n_fallback=n_full)


@jax.jit
def log_posterior_and_grad_batch(theta, problem, anchor: Anchor) -> tuple[LogProb, jax.Array]:
    """Log-posterior (W,) and its gradient (W, P) at walkers ``theta`` (W, P).

    The minima come from the same stages as :func:`log_posterior_batch`; the
    gradient differentiates the inner optimality condition at them
    (:func:`vpcalib.core.implicit.make_at_solution`), so no solver is unrolled.
    Outside the prior support the value is -inf and the gradient 0.
    """

    at = jax.vmap(make_at_solution(), in_axes=(0, None, 0, None))
    theta = jnp.asarray(theta)
    inside = jnp.all((theta >= problem.lower) & (theta <= problem.upper), axis=1)
    th = jnp.clip(theta, problem.lower, problem.upper)
    y, n_newton, n_full = _minima(th, problem, anchor)

    def total(t, yw):
        yd = at(yw, unpack_theta(t, problem), problem.targets, problem.hand)
        return _loglik(t, yd, problem) + log_prior(t, problem)

    v, g = jax.vmap(jax.value_and_grad(total))(th, y)
    ok = inside & jnp.isfinite(v) & jnp.all(jnp.isfinite(g), axis=1)
    return (LogProb(value=jnp.where(ok, v, -jnp.inf), n_newton=n_newton, n_fallback=n_full),
            jnp.where(ok[:, None], g, 0.0))
