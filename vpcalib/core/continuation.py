"""Energy minima of nearby parameters: predictor-corrector from a solved anchor.

The posterior (DESIGN §6) evaluates the inner minima y*(θ) (N chords × 26
unknowns) at hundreds of thousands of θ, all close to the calibration optimum
θ̂ where y*(θ̂) is already known to rounding. Re-running Levenberg-Marquardt
from y*(θ̂) costs ~25 Gauss-Newton steps a chord (its tail is linear where
the palm trades against the fingers). Here instead:

* **predictor**: y₀ = y*(θ̂) + S (θ − θ̂), with S = dy*/dθ at θ̂ (implicit
  differentiation, computed once);
* **corrector**: a few chord-Newton steps y ← y − H⁻¹ ∇E(y; θ) on the free
  set, with H the energy Hessian at the anchor's y*(θ̂) but for the new θ:
  H(θ) = H̄ + Σ_p c_p(θ) G_p, G_p = ∂H/∂θ_p at θ̂. The energy is linear in
  its weights, so with c_p = exp(θ_p − θ̂_p) − 1 for a log-weight this is
  exact at y*(θ̂) (the anchor records which θ are log-weights). Its inverse is then
  refined by BFGS updates, since a fixed matrix leaves a slow linear tail
  where the palm trades against the fingers. Each step costs one gradient
  and a 26×26 factorisation (an exact Hessian per step would cost ~60
  gradients). A step that raises the energy is refused and the next one
  shortened, so a poor start cannot run away.

The result is *checked*, not trusted: a chord is ``ok`` only if the last
corrector step moved it by less than ``xtol`` (free unknowns) and every
unknown held on a bound still has its gradient pushing outwards (the active
set did not change). Callers re-solve the chords that are not ok with the
core minimiser (:func:`vpcalib.posterior.density.log_posterior_batch` does), so the minima are exact
either way; the corrector only makes the common case cheap.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import ChordTargets
from vpcalib.core.energy import Args, energy, energy_hessian
from vpcalib.core.hand import HandGeometry
from vpcalib.core.lm import (
    CORRECTOR,
    accept,
    dense_solver,
    free_set,
    freeze_crossing,
    marquardt_diag,
    next_damping,
    ridge,
)
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import box_bounds

#: Corrector steps after the predictor (each: one gradient + a BFGS update).
CORRECTOR_STEPS = 12
#: A chord is converged when its last corrector step is below this (normalised
#: angles, mm, rad): well below 1e-4 in the log-likelihood at typical weights.
XTOL = 1e-7
#: A bound unknown whose gradient is below this (energy per unit) counts as
#: held whichever way the gradient points (rounding at a degenerate bound).
GTOL = 1e-9


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Anchor:
    """A solved point (θ̂, y*(θ̂)) and what the corrector needs there.

    Attributes
    ----------
    theta : (P,) float64               θ̂
    y : (N, 26) float64                y*(θ̂) per chord
    sensitivity : (N, 26, P)           dy*/dθ at θ̂ (0 on the active bounds)
    hessian : (N, 26, 26)              ∇²E at y*(θ̂), θ̂
    hessian_sensitivity : (N, P, 26, 26)  ∂(∇²E)/∂θ_p at y*(θ̂), θ̂
    log_weight : (P,) bool             θ entries that scale energy weights as exp(θ_p)
    """

    theta: jax.Array
    y: jax.Array
    sensitivity: jax.Array
    hessian: jax.Array
    hessian_sensitivity: jax.Array
    log_weight: jax.Array


class NearMinima(NamedTuple):
    """Corrector output for a batch of chords."""

    y: jax.Array          # (N, 26) minima
    ok: jax.Array         # (N,) bool: converged with the anchor's active set
    step_max: jax.Array   # (N,) size of the last corrector step (free unknowns)


def certified(y: jax.Array, g: jax.Array, free: jax.Array, step_max: jax.Array,
              xtol: float = XTOL) -> jax.Array:
    """() bool: y (26,) is a minimum, judged by the last (undamped) step.

    The step's largest entry ``step_max`` must be below ``xtol``, and the
    active set it took (``free`` False) must be the one the gradient ``g`` at
    y confirms: every held unknown still pushes outwards, or its gradient is
    below GTOL. Free unknowns are checked by the step size (a clipped step is
    not small).
    """
    held = jnp.all(free | ~free_set(y, g, *box_bounds()) | (jnp.abs(g) <= GTOL))
    return jnp.isfinite(step_max) & (step_max <= xtol) & held & jnp.all(jnp.isfinite(y))


def make_anchor(theta: jax.Array, y: jax.Array, unpack: Callable[[jax.Array], EnergyParams],
                targets: ChordTargets, hand: HandGeometry, sensitivity: jax.Array,
                log_weight: jax.Array) -> Anchor:
    """The anchor at θ̂ (traceable; batched over the chords of ``targets``).

    Parameters
    ----------
    theta : (P,)           θ̂
    y : (N, 26)            the minima at θ̂ (converged: a Newton-polished solve)
    unpack : callable      θ (P,) -> EnergyParams, shared by the chords
    targets : ChordTargets with a leading chord axis N
    hand : HandGeometry
    sensitivity : (N, 26, P)  dy*/dθ at θ̂
    log_weight : (P,) bool    θ entries that multiply energy weights as exp(θ_p)
    """
    theta = jnp.asarray(theta)

    def one(yc, tc):
        def hess(th):
            return energy_hessian(yc, Args(unpack(th), tc, hand))

        dh = jnp.moveaxis(jax.jacfwd(hess)(theta), -1, 0)      # (P, 26, 26)
        return hess(theta), dh

    h, dh = jax.vmap(one)(y, targets)
    return Anchor(theta=theta, y=y, sensitivity=sensitivity, hessian=h,
                  hessian_sensitivity=dh, log_weight=jnp.asarray(log_weight, bool))


def near_minima(theta: jax.Array, params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
                anchor: Anchor, n_steps: int = CORRECTOR_STEPS, xtol: float = XTOL,
                batch_axes: tuple[str, ...] = ()) -> NearMinima:
    """Minima (N, 26) at θ by predictor + ``n_steps`` corrector steps (traceable).

    ``params`` is θ unpacked; ``targets`` and ``anchor`` have the chord axis
    N. Chords with ``ok`` False need a full solve. ``batch_axes`` names the
    ``jax.vmap`` axes this call is mapped over (e.g. walkers), so that a
    decision taken for the whole batch sees all of it.
    """
    lo, hi = box_bounds()
    dtheta = jnp.asarray(theta) - anchor.theta
    # c_p(θ) of the module doc: exact for log-weights; first order otherwise
    # (a⁰ and the palm offset do not enter the Hessian at all)
    coef = jnp.where(anchor.log_weight, jnp.expm1(dtheta), dtheta)
    y0 = jnp.clip(anchor.y + jnp.einsum("nip,p->ni", anchor.sensitivity, dtheta), lo, hi)

    def one(y, tc, h, dh):
        e_g = jax.value_and_grad(lambda yy: energy(yy, Args(params, tc, hand)))

        def step(carry, _):
            y, e, g, hk, lam, _, _ = carry

            # Levenberg damping (lam > 0 only after a refused step): far
            # from the anchor the model Hessian can be badly wrong, and a
            # damped step turns towards the scaled gradient, where merely
            # shortening the same step would stall
            solve = dense_solver(hk, g, marquardt_diag(jnp.diag(hk), lam, CORRECTOR) + ridge(hk), "lu")
            # active set re-decided each step (joints reach or leave bounds),
            # then, as in the core LM, bounds the step would cross are frozen
            # and the step re-solved; otherwise a joint on a bound cycles
            free = free_set(y, g, lo, hi)
            d = solve(free)
            frozen = freeze_crossing(free, y, d, lo, hi)
            # re-solve only if some chord of the whole batch froze a bound
            # (rare after the first steps); decided per chord it would be a
            # select that always pays both solves. A chord that froze nothing
            # keeps its first solve either way, so its result does not depend
            # on the rest of the batch, to the bit (a resumed chain re-evaluates
            # walkers in other batches)
            changed = jnp.any(frozen != free)
            redo = jax.lax.pmax(changed, ("chord",) + tuple(batch_axes))
            free = frozen
            d = jax.lax.cond(redo, lambda: jnp.where(changed, solve(frozen), d), lambda: d)
            y_new = jnp.clip(y + d, lo, hi)
            e_new, g_new = e_g(y_new)
            # safeguard: a step that raises E is refused and the damping raised
            ok = accept(e_new, e, slack=1e-12)
            # BFGS update: the anchor Hessian is close, and the update removes
            # the slow linear tail a fixed matrix leaves; a refused step's
            # secant pair is as valid as an accepted one's, so it updates too
            sv, u = y_new - y, g_new - g
            hs = hk @ sv
            shs, su = jnp.dot(sv, hs), jnp.dot(sv, u)
            good = jnp.isfinite(e_new) & (su > 1e-12 * jnp.linalg.norm(sv) * jnp.linalg.norm(u)) & (shs > 0)
            hk = jnp.where(good, hk - jnp.outer(hs, hs) / jnp.where(good, shs, 1.0)
                           + jnp.outer(u, u) / jnp.where(good, su, 1.0), hk)
            y, e, g = jnp.where(ok, y_new, y), jnp.where(ok, e_new, e), jnp.where(ok, g_new, g)
            # convergence is judged on an undamped step, accepted or not: at
            # the optimum rounding may refuse a step of 1e-12
            dmax = jnp.where(lam == 0.0, jnp.max(jnp.abs(d)), jnp.inf)
            return (y, e, g, hk, next_damping(lam, ok, CORRECTOR), dmax, free), None

        h0 = h + jnp.einsum("p,pij->ij", coef, dh)
        e0, g0 = e_g(y)
        init = (y, e0, g0, h0, jnp.asarray(0.0), jnp.asarray(jnp.inf), jnp.ones(y.shape, bool))
        (y, _, g, _, _, dmax, free), _ = jax.lax.scan(step, init, None, length=n_steps)
        return y, certified(y, g, free, dmax, xtol), dmax

    y, ok, dmax = jax.vmap(one, axis_name="chord")(y0, targets, anchor.hessian, anchor.hessian_sensitivity)
    return NearMinima(y=y, ok=ok, step_max=dmax)
