"""Implicit differentiation of the energy minimum y*(θ) — the one place it lives.

The inner problem of calibration is y*(params) = argmin over the box of
E(y; params, chord) (:func:`vpcalib.core.solve.solve_y`). Its derivative with
respect to the parameters comes from the optimality condition, not from
unrolling the solver: y* is a fixed point of the projected-gradient map

    T(y) = clip_box(y - s ∇_y E(y; params)),

(box = [0, 1] on the 20 normalised angles, the 6 palm unknowns unbounded).
The condition is right when angles sit on their bounds: for an angle held at
a bound by an outward gradient, clip has zero derivative, so dy*/dθ is 0
there; for the free unknowns it gives H_ff dy_f = -∂(∇_f E)/∂θ, the usual
implicit-function rule restricted to the free set. The step ``s`` only sets
which side of a bound counts as active and does not change the derivative
of a free unknown.

The reverse pass (:func:`fixed_point_vjp`) is jaxopt's
(``jaxopt.implicit_diff.custom_fixed_point``) written out: solve
(∂F/∂y)ᵀ u = -v for F(y) = T(y) - y, then pull u back through T to the
parameters. It is written out because jaxopt's linear solve sees only
products with that matrix, so materialising it costs 26 second-order
passes; here the matrix is built from :func:`vpcalib.core.energy.energy_hessian`
(10 passes), the 26 × 26 system solved densely. ``tests/test_implicit.py``
checks it against jaxopt's own and against finite differences. One VJP
serves both :func:`make_argmin` (solve, then differentiate) and
:func:`make_at_solution` (differentiate a given minimum).

jaxopt's own path stays selectable (``adjoint="jaxopt"``: its
``custom_fixed_point`` with a dense LU solve on the same map), so the written
-out pass can always be checked against the library it replaces; it gives
the same derivatives to ~1e-10 and is the slower one (26 second-order passes
against 10), so ``"structured"`` is the default.
"""
from __future__ import annotations

from functools import lru_cache

from vpcalib.core._jax import jax, jnp
from vpcalib.core._jaxopt import jaxopt
from vpcalib.core.chords import ChordTargets
from vpcalib.core.energy import Args, energy, energy_value_grad_hessian_chain
from vpcalib.core.hand import HandGeometry
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import POLISHED, LevenbergMarquardt, box_bounds, projected_gradient, solve_y

#: Step s of the fixed-point map (normalised angles, mm, rad). Any s > 0 gives
#: the same derivative on the free set; it only decides activeness at a bound.
FIXED_POINT_STEP = 1e-3
#: Reverse passes of the fixed point: the structured VJP written here, or jaxopt's.
ADJOINTS = ("structured", "jaxopt")
#: The inner solver for differentiation: the core LM with Newton polishing
#: (:func:`vpcalib.core.solve.newton_polish`), so y* is a fixed point to rounding.
ARGMIN_SOLVER = POLISHED


def fixed_point_map(y: jax.Array, params: EnergyParams, targets: ChordTargets,
                    hand: HandGeometry, step: float = FIXED_POINT_STEP) -> jax.Array:
    """T(y) = clip_box(y - s ∇E(y)); y* (26,) is a fixed point of T.

    Written via :func:`vpcalib.core.solve.projected_gradient` (y - clip(y - g)),
    so T(y) = y - projected_gradient(y, s g).
    """
    g = jax.grad(energy)(y, Args(params, targets, hand))
    return y - projected_gradient(y, step * g)


def fixed_point_vjp(y: jax.Array, params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
                    cotangent: jax.Array, step: float = FIXED_POINT_STEP):
    """Cotangents (params, targets, hand) of y*(...) given ``cotangent`` (26,) on y*.

    ``y`` (26,) must be the minimum (a fixed point of :func:`fixed_point_map`).
    """
    args = Args(params, targets, hand)
    lo, hi = box_bounds()
    # gradient and Hessian through the kinematic chain in closed form (docs/speed.md)
    _, g, h = energy_value_grad_hessian_chain(y, args)
    x = y - step * g
    # the clip's derivative as JAX takes it in T: 1 inside, 0 held on a bound
    d_clip = jax.jvp(lambda xx: jnp.clip(xx, lo, hi), (x,), (jnp.ones_like(x),))[1]
    eye = jnp.eye(y.shape[0], dtype=y.dtype)
    dF = d_clip[:, None] * (eye - step * h) - eye   # ∂F/∂y, F = T - y
    u = jnp.linalg.solve(dF.T, -cotangent)
    _, pull = jax.vjp(lambda p, t, h: fixed_point_map(y, p, t, h, step), params, targets, hand)
    return pull(u)


@lru_cache(maxsize=None)
def make_at_solution(step: float = FIXED_POINT_STEP, adjoint: str = "structured"):
    """``at_solution(y_star, params, targets, hand) -> y_star`` with the implicit VJP.

    The forward pass returns ``y_star`` unchanged (it must already be the
    minimum, e.g. from :func:`make_argmin`); the reverse pass is
    :func:`fixed_point_vjp` (``y_star`` itself gets no cotangent). Splitting
    the solve from the derivative keeps the solver loop out of gradient code
    (much smaller compiled programs) and reuses one solve for many
    derivatives.

    Parameters
    ----------
    step : float
        Step s of :func:`fixed_point_map`.
    adjoint : {"structured", "jaxopt"}
        ``"structured"``: :func:`fixed_point_vjp`. ``"jaxopt"``:
        ``jaxopt.implicit_diff.custom_fixed_point`` on the same map with a
        dense LU solve (the reference; same derivatives, slower).
    """
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint must be one of {ADJOINTS}, not {adjoint!r}")
    if adjoint == "jaxopt":
        @jaxopt.implicit_diff.custom_fixed_point(
            lambda y, params, targets, hand: fixed_point_map(y, params, targets, hand, step),
            solve=jaxopt.linear_solve.solve_lu)
        def at_solution_jaxopt(y_star, params, targets, hand):
            return jax.lax.stop_gradient(y_star)

        return at_solution_jaxopt

    @jax.custom_vjp
    def at_solution(y_star, params, targets, hand):
        return jax.lax.stop_gradient(y_star)

    def fwd(y_star, params, targets, hand):
        return jax.lax.stop_gradient(y_star), (y_star, params, targets, hand)

    def bwd(res, cotangent):
        y_star, params, targets, hand = res
        return (jnp.zeros_like(y_star),) + tuple(fixed_point_vjp(y_star, params, targets, hand, cotangent, step))

    at_solution.defvjp(fwd, bwd)
    return at_solution


@lru_cache(maxsize=None)
def make_argmin(solver: LevenbergMarquardt = None, step: float = FIXED_POINT_STEP):
    """A differentiable ``argmin(y0, params, targets, hand) -> y* (26,)``.

    Forward: the core minimiser :func:`vpcalib.core.solve.solve_y` started at
    ``y0`` (a warm start; it receives no derivative). Reverse: implicit
    differentiation of the projected-gradient fixed point w.r.t. ``params``,
    ``targets`` and ``hand`` (:func:`make_at_solution`). One chord;
    ``jax.vmap`` it for a batch.

    Parameters
    ----------
    solver : LevenbergMarquardt
        Inner solver hyperparameters (hashable; the result is cached per solver).
    step : float
        Step s of :func:`fixed_point_map`.
    """
    solver = ARGMIN_SOLVER if solver is None else solver
    at = make_at_solution(step)

    def argmin(y0, params, targets, hand):
        # the solver loop is never differentiated: the derivative is at's
        fixed = jax.lax.stop_gradient((y0, params, targets, hand))
        y_star = solve_y(fixed[1], fixed[2], fixed[3], solver, fixed[0])
        return at(y_star, params, targets, hand)

    return argmin


def argmin_batch(y0: jax.Array, params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
                 solver: LevenbergMarquardt = ARGMIN_SOLVER) -> jax.Array:
    """y* (N, 26) for a batch of chords (leading axis of ``y0`` and ``targets``).

    ``params`` and ``hand`` are shared by the batch. Differentiable (reverse
    mode) w.r.t. ``params`` through :func:`make_argmin`; traceable, not jitted.
    """
    f = make_argmin(solver)
    return jax.vmap(f, in_axes=(0, None, 0, None))(y0, params, targets, hand)


def fixed_point_residual(y: jax.Array, params: EnergyParams, targets: ChordTargets,
                         hand: HandGeometry) -> jax.Array:
    """max |T(y) - y| / s for one chord: 0 at an exact box-constrained minimum."""
    return jnp.max(jnp.abs(fixed_point_map(y, params, targets, hand) - y)) / FIXED_POINT_STEP
