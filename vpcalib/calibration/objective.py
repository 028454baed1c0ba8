"""The outer objective: inner minima, whitened residuals, log-prior and log-posterior,
and their exact Jacobian by implicit differentiation."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpcalib.calibration.problem import CalibrationProblem, unpack_theta
from vpcalib.core import aot
from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.chords import ChordTargets
from vpcalib.core.energy import N_ANGLES, N_UNKNOWNS
from vpcalib.core.hand import HandGeometry
from vpcalib.core.implicit import argmin_batch, make_at_solution
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import POLISHED, LevenbergMarquardt


def _inner(theta, y0, problem: CalibrationProblem):
    # through the shared jitted program: eager callers reuse its compilation,
    # traced callers inline it (it stays differentiable: implicit VJP)
    return solve_batch(unpack_theta(theta, problem), problem.targets, problem.hand, y0,
                        SolverStatic(problem.info.solver))


def split_residuals(theta, y, problem: CalibrationProblem):
    """Whitened residuals: angles (N, 20), palm (N, 6), prior (P,)."""
    a = y[:, :N_ANGLES]
    palm = y[:, N_ANGLES:]
    ra = jnp.einsum("nij,nj->ni", problem.w_a, a - problem.a_hat)
    rp = jnp.einsum("nij,nj->ni", problem.w_palm, palm - problem.palm_hat)
    rprior = jnp.sqrt(problem.prior_scale) * (theta - problem.prior_mean) / problem.prior_sd
    return ra, rp, rprior


def outer_residuals(theta, problem: CalibrationProblem, y0=None):
    """Whitened outer residual vector R(θ) (N*26 + P,) and the inner minima y* (N, 26).

    |R|² is the outer loss; traceable and differentiable (implicitly).
    """
    y0 = problem.y_warm if y0 is None else y0
    y = _inner(theta, y0, problem)
    ra, rp, rprior = split_residuals(theta, y, problem)
    return jnp.concatenate([ra.ravel(), rp.ravel(), rprior]), y


def log_prior(theta, problem: CalibrationProblem) -> jax.Array:
    """Weakly informative prior (Gaussian, up to a constant) on its support; -inf outside."""
    theta = jnp.asarray(theta)
    inside = jnp.all((theta >= problem.lower) & (theta <= problem.upper))
    lp = -0.5 * problem.prior_scale * jnp.sum(((theta - problem.prior_mean) / problem.prior_sd) ** 2)
    return jnp.where(inside, lp, -jnp.inf)


def log_posterior(theta, problem: CalibrationProblem) -> jax.Array:
    """Log posterior density of θ (P,) given the measurements, up to a constant.

    ``-½ [Σ_photos (a*−â)ᵀΣ⁻¹(a*−â) + (palm*−palm̂)ᵀΣ_p⁻¹(palm*−palm̂)] + log_prior(θ)``,
    the same misfit as :func:`outer_loss` and the same gauge. Pure and
    jittable (``jax.jit(log_posterior)(theta, problem)``); vmap over θ with
    ``jax.vmap(log_posterior, in_axes=(0, None))`` for a batch of walkers.
    The inner minimiser starts at ``problem.y_warm`` (the minima at θ̂ after
    calibration). Returns -inf outside the prior support or when the inner
    solve gives a non-finite result.
    """
    theta = jnp.asarray(theta)
    lp = log_prior(theta, problem)
    th = jnp.clip(theta, problem.lower, problem.upper)  # keep the solve finite outside the support
    # Newton-polished minima: the plain solver's linear tail leaves errors
    # of ~0.05 in the log-density. (Sampling uses the faster, equal
    # :func:`vpcalib.posterior.density.log_posterior_batch`.)
    y = solve_batch(unpack_theta(th, problem), problem.targets, problem.hand, problem.y_warm,
                     SolverStatic(POLISHED))
    ra, rp, _ = split_residuals(th, y, problem)
    ll = -0.5 * (jnp.sum(ra ** 2) + jnp.sum(rp ** 2))
    out = ll + lp
    return jnp.where(jnp.isfinite(out), out, -jnp.inf)


@jax.tree_util.register_static
@dataclass(frozen=True)
class SolverStatic:
    solver: LevenbergMarquardt


@jax.jit
def solve_batch(params: EnergyParams, targets: ChordTargets, hand: HandGeometry, y0, static: SolverStatic):
    # The one compiled solve program (per batch size): calibration, prediction
    # and the synthetic generator all go through it.

    return argmin_batch(y0, params, targets, hand, static.solver)


def solve_minima(theta, problem: CalibrationProblem, y0=None) -> jax.Array:
    """y* (N, 26) of the problem's photos at θ, warm-started at ``y0``
    (default ``problem.y_warm``); one compiled call."""
    y0 = problem.y_warm if y0 is None else y0
    if not isinstance(y0, jax.core.Tracer):
        # uncommitted, as the first call's: a solve's output is a committed array,
        # and argument shardings are part of the compiled program (two programs)
        y0 = host_array(np.asarray(y0))
    # aot: a warm start reads the traced solver (inside another trace: the plain call)
    theta = theta if isinstance(theta, jax.Array) else host_array(theta)  # jax.Array: tracers too
    return aot.call(solve_batch, unpack_theta(theta, problem), problem.targets, problem.hand, y0,
                    SolverStatic(problem.info.solver))


@jax.jit
def residuals_at(theta, y, problem: CalibrationProblem):
    ra, rp, rprior = split_residuals(theta, y, problem)
    return jnp.concatenate([ra.ravel(), rp.ravel(), rprior])


def minima_sensitivity(theta, y, problem: CalibrationProblem) -> jax.Array:
    """dy*/dθ (N, 26, P) at the minima ``y`` (N, 26) of θ, by implicit
    differentiation (traceable).

    No solver runs here: :func:`vpcalib.core.implicit.make_at_solution` returns y
    and differentiates the fixed-point condition at it.
    """
    at = make_at_solution(adjoint=problem.info.adjoint)

    def one(yc, tc):
        _, vjp = jax.vjp(lambda th: at(yc, unpack_theta(th, problem), tc, problem.hand), theta)
        return jax.vmap(vjp)(jnp.eye(N_UNKNOWNS))[0]          # (26, P)

    return jax.vmap(one)(y, problem.targets)


@jax.jit
def jacobian_at(theta, y, problem: CalibrationProblem):
    """dR/dθ (N*26 + P, P) at the minima ``y`` (N, 26) of θ."""
    dy = minima_sensitivity(theta, y, problem)                 # (N, 26, P)
    ja = jnp.einsum("nij,njp->nip", problem.w_a, dy[:, :N_ANGLES])
    jp = jnp.einsum("nij,njp->nip", problem.w_palm, dy[:, N_ANGLES:])
    jprior = jnp.sqrt(problem.prior_scale) * jnp.diag(1.0 / problem.prior_sd)
    P = theta.shape[0]
    return jnp.concatenate([ja.reshape(-1, P), jp.reshape(-1, P), jprior])


def residuals_and_minima(theta, problem: CalibrationProblem, y0=None):
    """(R (N*26 + P,), y* (N, 26)) at θ: solve, then whitened residuals."""
    theta = theta if isinstance(theta, jax.Array) else host_array(theta, dtype=float)
    y = solve_minima(theta, problem, y0)
    return residuals_at(theta, y, problem), y
