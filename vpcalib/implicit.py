"""Implicit differentiation of the energy minimum y*(θ) — the one place it lives.

The inner problem of calibration is y*(params) = argmin over the box of
E(y; params, chord) (:func:`vpcalib.solve.solve_y`). Its derivative with
respect to the parameters comes from the optimality condition, not from
unrolling the solver: y* is a fixed point of the projected-gradient map

    T(y) = clip_box(y - s ∇_y E(y; params)),

(box = [0, 1] on the 20 normalised angles, the 6 palm unknowns unbounded).
The condition is right when angles sit on their bounds: for an angle held at
a bound by an outward gradient, clip has zero derivative, so dy*/dθ is 0
there; for the free unknowns it gives H_ff dy_f = -∂(∇_f E)/∂θ, the usual
implicit-function rule restricted to the free set. The step ``s`` only sets
which side of a bound counts as active and does not change the derivative
of a free unknown. The linear system (26 unknowns) is solved densely.

jaxopt provides the custom VJP (:func:`jaxopt.implicit_diff.custom_fixed_point`),
so the derivative is available in reverse mode (``jax.grad``, ``jax.jacrev``,
``jax.vjp``), under ``jit`` and ``vmap``.
"""
from __future__ import annotations

from functools import lru_cache

from ._jax import jax, jnp
from ._jaxopt import jaxopt
from .chords import ChordTargets
from .energy import Args, energy
from .hand import HandGeometry
from .params import EnergyParams
from .solve import POLISHED, LevenbergMarquardt, projected_gradient, solve_y

#: Step s of the fixed-point map (normalised angles, mm, rad). Any s > 0 gives
#: the same derivative on the free set; it only decides activeness at a bound.
FIXED_POINT_STEP = 1e-3
#: The inner solver for differentiation: the core LM with Newton polishing
#: (:func:`vpcalib.solve.newton_polish`), so y* is a fixed point to rounding.
ARGMIN_SOLVER = POLISHED


def fixed_point_map(y: jax.Array, params: EnergyParams, targets: ChordTargets,
                    hand: HandGeometry, step: float = FIXED_POINT_STEP) -> jax.Array:
    """T(y) = clip_box(y - s ∇E(y)); y* (26,) is a fixed point of T.

    Written via :func:`vpcalib.solve.projected_gradient` (y - clip(y - g)),
    so T(y) = y - projected_gradient(y, s g).
    """
    g = jax.grad(energy)(y, Args(params, targets, hand))
    return y - projected_gradient(y, step * g)


def _dense_solve(matvec, b):
    # 26 unknowns: materialise the matrix and LU-solve it; exact and cheap.
    return jaxopt.linear_solve.solve_lu(matvec, b)


@lru_cache(maxsize=None)
def make_argmin(solver: LevenbergMarquardt = None, step: float = FIXED_POINT_STEP):
    """A differentiable ``argmin(y0, params, targets, hand) -> y* (26,)``.

    Forward: the core minimiser :func:`vpcalib.solve.solve_y` started at
    ``y0`` (a warm start; it receives no derivative). Reverse: implicit
    differentiation of the projected-gradient fixed point w.r.t. ``params``,
    ``targets`` and ``hand``. One chord; ``jax.vmap`` it for a batch.

    Parameters
    ----------
    solver : LevenbergMarquardt
        Inner solver hyperparameters (hashable; the result is cached per solver).
    step : float
        Step s of :func:`fixed_point_map`.
    """
    solver = ARGMIN_SOLVER if solver is None else solver

    def T(y, params, targets, hand):
        return fixed_point_map(y, params, targets, hand, step)

    @jaxopt.implicit_diff.custom_fixed_point(T, solve=_dense_solve)
    def argmin(y0, params, targets, hand):
        return solve_y(params, targets, hand, solver, jax.lax.stop_gradient(y0))

    return argmin


@lru_cache(maxsize=None)
def make_at_solution(step: float = FIXED_POINT_STEP):
    """``at_solution(y_star, params, targets, hand) -> y_star`` with the implicit VJP.

    The forward pass returns ``y_star`` unchanged (it must already be the
    minimum, e.g. from :func:`make_argmin`); the reverse pass is the same
    implicit derivative as :func:`make_argmin`'s. Splitting the solve from
    the derivative keeps the solver loop out of gradient code (much smaller
    compiled programs) and reuses one solve for many derivatives.
    """
    def T(y, params, targets, hand):
        return fixed_point_map(y, params, targets, hand, step)

    @jaxopt.implicit_diff.custom_fixed_point(T, solve=_dense_solve)
    def at_solution(y_star, params, targets, hand):
        return jax.lax.stop_gradient(y_star)

    return at_solution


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
