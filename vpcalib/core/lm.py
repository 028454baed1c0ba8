"""Box-projected Levenberg-Marquardt: the one implementation.

Used by the energy minimiser (:mod:`vpcalib.core.solve`) and the per-photo fit
(:mod:`vpcalib.measure.fit`). The problem supplies ``linearise(y) -> (g, h)``, the
half-gradient J^T r and the Gauss-Newton matrix J^T J, and ``cost(y)``; the
box is ``lo <= y <= hi`` (infinite entries for unbounded unknowns).

Bounds are handled with an active set: a variable on a bound whose gradient
pushes outwards is frozen for the step (its row of the damped system is
replaced by the identity); then also those the step itself would cross (a
gradient test alone makes the set flip between steps and stalls the
iteration), with a re-solve; the trial point is clipped into the box.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

from vpcalib.core._jax import jax, jnp


class LMResult(NamedTuple):
    y: jax.Array          # (n,) final iterate
    cost: jax.Array       # () cost at y
    n_steps: jax.Array    # () iterations taken
    converged: jax.Array  # () bool, stopping test passed before max_steps
    grad_norm: jax.Array  # () largest projected half-gradient entry, last linearisation


def projected_step(h, g, y, lo, hi, damp, passes: int = 1):
    """Damped Gauss-Newton step with the active set of the module doc."""
    at_lo, at_hi = y <= lo, y >= hi

    def solve(active):
        free = ~active
        ff = free[:, None] & free[None, :]
        a_mat = jnp.where(ff, h, 0.0) + jnp.diag(jnp.where(free, damp, 1.0))
        chol = jnp.linalg.cholesky(a_mat)  # positive definite: damp > 0
        return jax.scipy.linalg.cho_solve((chol, True), -jnp.where(free, g, 0.0))

    active = (at_lo & (g > 0)) | (at_hi & (g < 0))
    step = solve(active)
    for _ in range(passes):
        active = active | (at_lo & (step < 0)) | (at_hi & (step > 0))
        step = solve(active)
    return step


def box_lm(linearise: Callable, cost: Callable, y0, lo, hi, *, max_steps: int, rtol: float,
           gtol: float, lambda_init: float, passes: int = 1) -> LMResult:
    """Minimise ``cost`` over the box by Levenberg-Marquardt (traceable; vmap it).

    Converged when an accepted step lowers the cost by less than
    ``rtol * cost``, or a rejected step's predicted decrease is below that,
    or the projected gradient's largest entry is below ``gtol``, or the
    damping has grown past 1e10 (no descent left). ``cost`` must be |r|^2
    for the ``(g, h)`` that ``linearise`` returns (the predicted decrease is
    -2 g.d - d.h.d).
    """

    def body(state):
        y, c, lam, k, _, _ = state
        g, h = linearise(y)
        d = jnp.abs(jnp.diag(h))
        damp = lam * jnp.maximum(d, 1e-9 * (1.0 + jnp.max(d)))
        step = projected_step(h, g, y, lo, hi, damp, passes)
        y_t = jnp.clip(y + step, lo, hi)
        c_t = cost(y_t)
        accept = jnp.isfinite(c_t) & (c_t < c)
        tol = rtol * jnp.maximum(c, 1e-300)
        small = accept & (c - c_t <= tol)
        # Near the optimum a rejected step means rounding, not a bad model:
        # stop when the model itself promises less than the tolerance, rather
        # than raising the damping tens of times (vmap would make every chord
        # of the batch wait for that).
        taken = y_t - y
        predicted = -(2.0 * jnp.dot(g, taken) + jnp.dot(taken, h @ taken))
        stalled = (~accept) & (predicted <= tol) & (lam >= 1.0)
        pg = jnp.max(jnp.abs(y - jnp.clip(y - g, lo, hi)))
        lam_new = jnp.where(accept, jnp.maximum(lam / 3.0, 1e-9), lam * 10.0)
        done = small | stalled | (pg < gtol) | (lam_new > 1e10)
        return (jnp.where(accept, y_t, y), jnp.where(accept, c_t, c), lam_new, k + 1, done, pg)

    def cond(state):
        return (~state[4]) & (state[3] < max_steps)

    init = (y0, cost(y0), jnp.asarray(lambda_init, dtype=float), jnp.asarray(0), jnp.asarray(False),
            jnp.asarray(jnp.inf))
    y, c, _, k, done, pg = jax.lax.while_loop(cond, body, init)
    return LMResult(y, c, k, done, pg)
