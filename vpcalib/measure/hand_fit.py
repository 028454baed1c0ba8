"""Segment lengths: the hand fitted jointly with every photo's pose (:func:`fit_hand`).

One reprojection cannot tell a big hand far away from a small one near; the
pressed fingertips touching the string plane give the scale. :func:`fit_hand`
fits ``h = (log s, log f_0..f_4)`` (global scale of the hand and a factor per
finger on its three segments) jointly with every photo's pose, by LM on the
block-arrow normal equations (Schur complement onto ``h``).

Without a neck (or without a pressing finger) the scale is not observable
from 2D landmarks, the proportions are: ``scale_weight`` > 0 pins ``log s``
to its start (the hand length the user gives, *assumed*), while the finger
factors are still fitted from the landmarks alone, regularised towards the
Buryanov-Kotiuk proportions of the starting hand by their prior.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from vpcalib.core._jax import jax, jnp
from vpcalib.core.hand import HandGeometry
from vpcalib.core.lm import JOINT, accept, marquardt_diag, next_damping, projected_step, schur_solver
from vpcalib.core.solve import box_bounds
from vpcalib.measure.inputs import PhotoObs
from vpcalib.measure.options import FitOptions
from vpcalib.measure.residuals import pixel_errors as _pixel_errors
from vpcalib.measure.residuals import robust_cost as _cost
from vpcalib.measure.residuals import robust_loss as _robust
from vpcalib.measure.residuals import scaled_hand
from vpcalib.measure.residuals import weighted_residuals as _weighted_residuals
from vpcalib.photos.camera_model import CameraModel

#: Hand-shape unknowns of :func:`fit_hand`: log global scale, log factor per finger.
N_HAND = 6


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class HandFit:
    """Result of :func:`fit_hand`.

    Attributes
    ----------
    hand : HandGeometry        the fitted hand
    log_scale : ()             log of the global scale against the starting hand
    log_finger : (5,)          log per-finger segment factors (thumb..little)
    y : (N, 26)                every photo's unknowns at the joint optimum
    cost : ()                  final total cost
    n_steps : () int
    converged : () bool
    """

    hand: HandGeometry
    log_scale: jax.Array
    log_finger: jax.Array
    y: jax.Array
    cost: jax.Array
    n_steps: jax.Array
    converged: jax.Array


#: ``scale_weight`` that pins the global scale (log s off by 1e-4 costs 1): no neck contact.
PIN_SCALE = 1e4


def _hand_prior(h, opts: FitOptions, scale_weight=0.0):
    # the finger factors' prior (towards the starting hand's proportions), and the optional pin of log s
    return jnp.concatenate([jnp.reshape(scale_weight * h[0], (1,)), h[1:] / opts.finger_factor_sigma])


def _lin_joint(y, h, hand0, obs, camera, opts):
    """Per-photo pieces of the joint normal equations at (y, h)."""
    hand = scaled_hand(hand0, h)
    e = _pixel_errors(y, hand, obs, camera, opts)
    _, w, _ = _robust(e, obs.visible, opts)
    w = jax.lax.stop_gradient(w)

    def res(yy, hh):
        return _weighted_residuals(yy, scaled_hand(hand0, hh), obs, camera, opts, w, True)

    r = res(y, h)
    jy, jh = jax.jacfwd(res, argnums=(0, 1))(y, h)
    return jy.T @ r, jh.T @ r, jy.T @ jy, jy.T @ jh, jh.T @ jh


@partial(jax.jit, static_argnames=("opts",))
def fit_hand(y0: jax.Array, obs: PhotoObs, hand0: HandGeometry, camera: CameraModel,
             opts: FitOptions = FitOptions(), h0=None, scale_weight=0.0) -> HandFit:
    """Fit the segment lengths jointly with every photo's angles and palm pose.

    Parameters
    ----------
    y0 : (N, 26) array
        Per-photo starting points (the per-photo fits with ``hand0``).
    obs : PhotoObs
        Leading axis N; ``press`` and ``board_z_mm`` must be set (the scale
        of the hand comes from pressed fingertips lying on the string plane,
        so at least one photo needs a pressing finger and a known neck).
    hand0 : HandGeometry
        Starting hand; the result is ``scaled_hand(hand0, h)``.
    camera : CameraModel
    opts : FitOptions
    h0 : (6,) array, optional
        Starting (log scale, log finger factors); default zeros.
    scale_weight : float
        Weight of a prior pinning log s to ``h0[0]`` (data, not a shape: no recompile);
        :data:`PIN_SCALE` where nothing gives the scale (no pressed fingertip on a known
        neck), 0 (default) where the contacts do.

    Returns
    -------
    HandFit
    """
    lo, hi = box_bounds()
    h0 = jnp.zeros(N_HAND) if h0 is None else jnp.asarray(h0)
    hs = h0[0]

    def prior(h):
        return _hand_prior(h - jnp.zeros(N_HAND).at[0].set(hs), opts, scale_weight)

    def total_cost(y, h):
        hand = scaled_hand(hand0, h)
        per = jax.vmap(lambda yy, o: _cost(yy, hand, o, camera, opts, True))(y, obs)
        return jnp.sum(per) + jnp.sum(prior(h) ** 2)

    def body(state):
        y, h, c, lam, k, _ = state
        gy, gh, hyy, hyh, hhh = jax.vmap(lambda yy, o: _lin_joint(yy, h, hand0, o, camera, opts))(y, obs)
        jp = jax.jacfwd(prior)(h)
        gh_t = jnp.sum(gh, axis=0) + jp.T @ prior(h)
        hhh_t = jnp.sum(hhh, axis=0) + jp.T @ jp
        # the kernel (vpcalib.core.lm): the damped step by blocks (Schur
        # complement on the 6 hand unknowns), the active set on the photos'
        # unknowns, the JOINT damping rule
        damp_y = marquardt_diag(jnp.diagonal(hyy, axis1=1, axis2=2), lam, JOINT)
        damp_h = marquardt_diag(jnp.diag(hhh_t), lam, JOINT)
        solve = schur_solver(hyy, hyh, hhh_t, gy, gh_t, damp_y, damp_h)
        (dy, dh), _ = projected_step(solve, y, gy, lo, hi, passes=1, box_part=lambda s: s[0])
        y_t = jnp.clip(y + dy, lo, hi)
        h_t = h + dh
        c_t = total_cost(y_t, h_t)
        ok = accept(c_t, c)
        small = ok & (c - c_t <= opts.rtol * jnp.maximum(c, 1e-300))
        lam_new = next_damping(lam, ok, JOINT)
        done = small | (lam_new > JOINT.lam_max)
        return (jnp.where(ok, y_t, y), jnp.where(ok, h_t, h), jnp.where(ok, c_t, c),
                lam_new, k + 1, done)

    def cond(state):
        return (~state[5]) & (state[4] < opts.max_steps_hand)

    c0 = total_cost(y0, h0)
    init = (y0, h0, c0, jnp.asarray(opts.lambda_init), jnp.asarray(0), jnp.asarray(False))
    y, h, c, _, k, done = jax.lax.while_loop(cond, body, init)
    return HandFit(hand=scaled_hand(hand0, h), log_scale=h[0], log_finger=h[1:], y=y, cost=c,
                   n_steps=k, converged=done)
