"""The energy minimum (paper eq. 3): a* = argmin E over the box, batched.

The energy is a sum of squares of ~100 residuals in 26 unknowns, so a
Levenberg-Marquardt solver with the exact Gauss-Newton linearisation
(:func:`vpcalib.core.energy.energy_gauss_newton`) converges in a handful of
steps where a quasi-Newton method needs hundreds. The box
[0, 1] on the 20 normalised angles is handled by a projected step with an
active set: an angle on a bound whose gradient pushes outwards is held fixed
for that step (its row of the Gauss-Newton system is frozen), the others take
the damped step, and the result is clipped into the box. The palm pose is
unbounded.

Use :func:`minimize` for one chord and :func:`minimize_batch` for many in
one compiled call (``vmap`` over chords, optionally over parameters too).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

from vpcalib.core import ik, lm
from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import ChordTargets
from vpcalib.core.energy import (
    N_ANGLES,
    N_UNKNOWNS,
    Args,
    EnergyTerms,
    energy,
    energy_gauss_newton,
    energy_terms,
    energy_value_grad_hessian_chain,
    unpack,
)
from vpcalib.core.hand import TIP_LANDMARKS, HandGeometry, forward_kinematics
from vpcalib.core.params import EnergyParams


@dataclass(frozen=True)
class LevenbergMarquardt:
    """Box-projected Levenberg-Marquardt; hyperparameters only (hashable).

    Attributes
    ----------
    max_steps : int
        Iteration cap; a run that hits it reports ``converged=False``.
    rtol : float
        Converged when an accepted step lowers E by less than ``rtol * E``
        (and at least one step has been accepted) ...
    gtol : float
        ... or when the projected gradient's largest entry is below ``gtol``.
    lambda_init : float
        Initial damping (relative to the Gauss-Newton diagonal).
    active_passes : int
        Re-solves after adding the bounds the step would cross to the
        active set.
    newton_steps : int
        Projected-Newton steps with the exact Hessian after the
        Gauss-Newton iteration (:func:`newton_polish`). Gauss-Newton's tail
        is linear where the palm placement trades against the fingers; a few
        Newton steps make y* a fixed point to rounding, which implicit
        differentiation needs (calibration uses 4). Each costs several
        Gauss-Newton steps.
    hessian : str
        ``"gauss-newton"`` (default): the iteration above. ``"exact"``: at
        most ``gn_steps`` Gauss-Newton steps from the start (robust far from
        the minimum), then projected Newton steps with the exact structured
        Hessian (:func:`vpcalib.core.energy.energy_hessian`), Levenberg-damped
        after a refused step (:func:`vpcalib.core.lm.box_newton`), up to
        ``max_steps`` in all; converged when an undamped step is below
        ``xtol``. Quadratic convergence where Gauss-Newton's tail is linear.
    gn_steps : int
        See ``hessian``.
    gn_passes : int
        ``active_passes`` of those Gauss-Newton start steps (``hessian="exact"``).
    xtol : float
        See ``hessian``.
    newton_damping : Damping
        The damping rule of the Newton phase.
    shrink : tuple of int
        :func:`minimize_batch` with ``hessian="exact"``: the batch divisors
        of :func:`vpcalib.core.lm.box_newton_batch` (each iteration steps the
        first N/8 chords still running, gathered; once at most N/64 run, a
        batch of N/64; so the slowest chord does not hold the whole batch; no
        effect on any chord's result). (8, 64): 12-15 % less time than
        (4, 32) on 256 random chords (docs/speed.md). Each level is a copy
        of the Newton step in the program: one level, ``(32,)``, compiles
        in about 2/3 of the time and runs about 5 % slower.
    """

    max_steps: int = 60
    rtol: float = 1e-10
    gtol: float = 1e-9
    lambda_init: float = 1e-3
    active_passes: int = 1
    newton_steps: int = 0
    hessian: str = "gauss-newton"
    gn_steps: int = 6
    gn_passes: int = 1
    xtol: float = 1e-9
    newton_damping: lm.Damping = lm.NEWTON_LM
    shrink: tuple = (8, 64)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Solution:
    """A minimum of the energy, for one chord (a batch adds a leading axis).

    Attributes
    ----------
    y : (26,) array            flat unknowns (see :func:`vpcalib.core.energy.pack`)
    a : (5, 4) array           normalised angles in [0, 1]
    palm : (6,) array          wrist position (mm) and rotation vector (rad)
    landmarks_mm : (21, 3)     the 21 landmarks in the neck frame
    terms : EnergyTerms        E_f, E_p, E_barre, E_palm at the minimum
    energy : ()                total energy
    tip_error_mm : (5,)        |p_i - P_i| per finger (0 for non-pressing)
    converged : () bool        the stopping test passed before ``max_steps``
    n_steps : () int           iterations taken
    grad_norm : ()             largest entry of the projected half-gradient J^T r
                               at the last linearisation point
    """

    y: jax.Array
    a: jax.Array
    palm: jax.Array
    landmarks_mm: jax.Array
    terms: EnergyTerms
    energy: jax.Array
    tip_error_mm: jax.Array
    converged: jax.Array
    n_steps: jax.Array
    grad_norm: jax.Array


#: Gauss-Newton start, then Newton on the exact Hessian (issue 20, opt-in):
#: every one of 256 random chords converged, none at a higher energy than the
#: default, at about 40 % of its time (docs/speed.md). 8 Gauss-Newton steps:
#: 7 % less time than 6 (fewer Newton steps, each dearer), 4 or 10 more;
#: without their re-solve (gn_passes=0): 4-5 % less on 256 random chords,
#: the same on the built-in library (docs/speed.md, fourth stop).
EXACT_NEWTON = LevenbergMarquardt(hessian="exact", gn_steps=8, gn_passes=0)

#: The solver for minima that are differentiated implicitly (calibration,
#: sampling): Newton-polished so y* is a fixed point to rounding.
POLISHED = LevenbergMarquardt(newton_steps=4)


def box_bounds():
    """(lo, hi) of the 26 unknowns: [0, 1] on the angles, unbounded palm."""
    lo = jnp.concatenate([jnp.zeros(N_ANGLES), jnp.full(N_UNKNOWNS - N_ANGLES, -jnp.inf)])
    hi = jnp.concatenate([jnp.ones(N_ANGLES), jnp.full(N_UNKNOWNS - N_ANGLES, jnp.inf)])
    return lo, hi


def projected_gradient(y, g):
    """y - clip(y - g) (26,): zero exactly at a box-constrained stationary point."""
    return lm.projected_gradient(y, g, *box_bounds())


def initial_guess(params: EnergyParams, targets: ChordTargets, hand: HandGeometry) -> jax.Array:
    """Default start: palm at its prior mean, pressing fingers aimed by IK."""
    return ik.initial_guess(params, targets, hand)


def _check(solver: LevenbergMarquardt) -> bool:
    if solver.hessian not in ("gauss-newton", "exact"):
        raise ValueError(f"hessian must be 'gauss-newton' or 'exact', got {solver.hessian!r}")
    return solver.hessian == "exact"


def _cost_terms(y, args: Args):
    """(E, (landmarks, terms)) at y: the loop's cost with what :func:`_finish` needs
    (``energy`` is ``energy_terms(...).total``: the same numbers)."""
    a, palm = unpack(y)
    marks = forward_kinematics(a, palm, args.hand)
    terms = energy_terms(y, args, marks)
    return terms.total, (marks, terms)


def _gauss_newton(y0, args: Args, solver: LevenbergMarquardt, max_steps: int, with_terms: bool = False,
                  passes: int | None = None):
    """The Gauss-Newton loop; with ``with_terms`` also (landmarks, terms) at its y;
    ``passes``: its active-set re-solves (default ``solver.active_passes``)."""
    lo, hi = box_bounds()

    def linearise(y):
        return energy_gauss_newton(y, args)  # J^T r (half the gradient of |r|^2), J^T J

    cost = (lambda y: _cost_terms(y, args)) if with_terms else (lambda y: energy(y, args))
    return lm.box_lm(linearise, cost, y0, lo, hi, max_steps=max_steps,
                     rtol=solver.rtol, gtol=solver.gtol, lambda_init=solver.lambda_init,
                     passes=solver.active_passes if passes is None else passes, has_aux=with_terms)


def _newton_settings(solver: LevenbergMarquardt) -> dict:
    return dict(max_steps=max(solver.max_steps - solver.gn_steps, 1), xtol=solver.xtol, rtol=solver.rtol,
                gtol=solver.gtol, passes=solver.active_passes, rule=solver.newton_damping)


def _lm(y0, args: Args, solver: LevenbergMarquardt):
    if _check(solver):
        gn = _gauss_newton(y0, args, solver, solver.gn_steps, passes=solver.gn_passes)
        nt = lm.box_newton(None, None, gn.y, *box_bounds(), **_newton_settings(solver),
                           value_grad_hessian=lambda y: energy_value_grad_hessian_chain(y, args))
        res = lm.LMResult(nt.y, nt.cost, gn.n_steps + nt.n_steps, nt.converged, nt.grad_norm)
    else:
        res = _gauss_newton(y0, args, solver, solver.max_steps)
    y = newton_polish(res.y, args, solver.newton_steps) if solver.newton_steps else res.y
    return y, res.n_steps, res.converged, res.grad_norm


class NewtonResult(NamedTuple):
    """Projected-Newton refinement of one chord (a batch adds a leading axis)."""

    y: jax.Array          # (26,) refined unknowns
    step_max: jax.Array   # () largest entry of the last step if undamped (accepted or not), else inf
    free: jax.Array       # (26,) bool: the free set that step took


def newton_refine(y: jax.Array, args: Args, n_steps: int) -> NewtonResult:
    """``n_steps`` safeguarded projected-Newton steps on y (26,) (exact Hessian).

    Active set: bounds the gradient pushes against. A step is kept unless it
    raises the energy beyond rounding, so this never makes y worse; after a
    refused step the next is Levenberg-damped until steps are accepted. The last
    step's size and free set let a caller certify convergence
    (:func:`vpcalib.core.continuation.certified`).
    """
    lo, hi = box_bounds()
    e_fn = lambda yy: energy(yy, args)  # noqa: E731

    def step(carry, _):
        y, _, _, lam = carry
        e, g, h = energy_value_grad_hessian_chain(y, args)  # closed-form chain: half the time
        # Levenberg damping only after a refused step (lm.NEWTON): otherwise
        # the same refused step would be retried from the same y for ever
        diag = lm.marquardt_diag(jnp.diag(h), lam, lm.NEWTON) + lm.ridge(h)
        d, free = lm.projected_step(lm.dense_solver(h, g, diag, "lu"), y, g, lo, hi, passes=0)
        y_t = jnp.clip(y + d, lo, hi)
        ok = lm.accept(e_fn(y_t), e, slack=1e-12) & jnp.all(jnp.isfinite(y_t))
        dmax = jnp.where(lam == 0.0, jnp.max(jnp.abs(d)), jnp.inf)
        return (jnp.where(ok, y_t, y), dmax, free, lm.next_damping(lam, ok, lm.NEWTON)), None

    init = (y, jnp.asarray(jnp.inf, y.dtype), jnp.ones(y.shape, bool), jnp.asarray(0.0, y.dtype))
    return NewtonResult(*jax.lax.scan(step, init, None, length=n_steps)[0][:3])


def newton_polish(y: jax.Array, args: Args, n_steps: int) -> jax.Array:
    """Only the refined y (26,) of :func:`newton_refine`."""
    return newton_refine(y, args, n_steps).y


def _finish(y, k, done, pg, args: Args, at_y=None) -> Solution:
    """The Solution at y; ``at_y``: its (landmarks, terms) if the loop kept them."""
    a, palm = unpack(y)
    marks, terms = _cost_terms(y, args)[1] if at_y is None else at_y
    tips = marks[jnp.asarray(TIP_LANDMARKS)]
    err = jnp.linalg.norm(tips - args.targets.tip_mm, axis=-1) * args.targets.press
    return Solution(y=y, a=a, palm=palm, landmarks_mm=marks, terms=terms, energy=terms.total,
                    tip_error_mm=err, converged=done, n_steps=k, grad_norm=pg)


def solve_y(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
            solver: LevenbergMarquardt = LevenbergMarquardt(), y0=None) -> jax.Array:
    """Only the minimiser y* (26,) for one chord; traceable, not jitted."""
    args = Args(params, targets, hand)
    y0 = initial_guess(params, targets, hand) if y0 is None else y0
    return _lm(y0, args, solver)[0]


@partial(jax.jit, static_argnames=("solver",))
def minimize(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
             solver: LevenbergMarquardt = LevenbergMarquardt(), y0=None) -> Solution:
    """Minimise the energy for one chord.

    Parameters
    ----------
    params : EnergyParams
    targets : ChordTargets
        One chord (no batch axis), from :func:`vpcalib.core.chords.analyse`.
    hand : HandGeometry
    solver : LevenbergMarquardt
    y0 : (26,) array, optional
        Starting point; default :func:`initial_guess`.
    """
    args = Args(params, targets, hand)
    y0 = initial_guess(params, targets, hand) if y0 is None else y0
    if not _check(solver) and not solver.newton_steps:
        # the plain Gauss-Newton loop keeps the kinematics and terms of its
        # iterate: the finish does not evaluate (or compile) them again
        res, at_y = _gauss_newton(y0, args, solver, solver.max_steps, with_terms=True)
        return _finish(res.y, res.n_steps, res.converged, res.grad_norm, args, at_y)
    y, k, done, pg = _lm(y0, args, solver)
    return _finish(y, k, done, pg, args)


@partial(jax.jit, static_argnames=("solver", "params_batched"))
def minimize_batch(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
                   solver: LevenbergMarquardt = LevenbergMarquardt(),
                   params_batched: bool = False) -> Solution:
    """Minimise for a batch of chords in one compiled call.

    ``targets`` has a leading chord axis (:func:`vpcalib.core.chords.stack_targets`);
    ``params`` is shared unless ``params_batched`` (then it has the same
    leading axis, e.g. one parameter draw per chord).
    """
    p_axis = 0 if params_batched else None
    if not _check(solver):
        return jax.vmap(lambda p, t: minimize.__wrapped__(p, t, hand, solver), in_axes=(p_axis, 0))(
            params, targets)
    # exact: the Gauss-Newton start chord by chord, then the Newton phase on
    # the batch (lm.box_newton_batch: the slow tail does not hold the batch)
    args = jax.vmap(lambda p, t: Args(p, t, hand), in_axes=(p_axis, 0))(params, targets)
    one = lambda a: _gauss_newton(initial_guess(a.params, a.targets, hand), a, solver,  # noqa: E731
                                  solver.gn_steps, passes=solver.gn_passes)
    gn = jax.vmap(one)(args)
    nt = lm.box_newton_batch(energy_value_grad_hessian_chain, gn.y, args, *box_bounds(), **_newton_settings(solver),
                             shrink=solver.shrink)

    def finish(y, k, done, pg, a):
        y = newton_polish(y, a, solver.newton_steps) if solver.newton_steps else y
        return _finish(y, k, done, pg, a)

    return jax.vmap(finish)(nt.y, gn.n_steps + nt.k, nt.conv, nt.pg, args)
