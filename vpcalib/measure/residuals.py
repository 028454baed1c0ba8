"""The fit's cost: model landmarks in each view, pixel errors, robust loss, priors.

Cost (per photo), with ``e_k`` the pixel error of landmark k divided by
``sigma_px``, ``s_k = |e_k|^2`` and ``c = robust_scale_px / sigma_px``::

    C(y) = sum_k vis_k c^2 s_k / (c^2 + s_k)           (Geman-McClure: a wrong landmark
                                                         costs at most c^2, so it is dropped)
         + |(a - 0.5) / (prior_sigma prior_scale)|^2    (weak; keeps unseen DOFs finite)
         + sum_i ((a_i3 - a_i2) / coupling_sigma)^2     (distal joint follows, soft)
         + sum_i press_i ((z_tip,i - z_board) / contact_sigma_mm)^2   (hand fit only)

minimised by IRLS (weights ``rho'(s_k)``): :func:`weighted_residuals` is the
residual vector at fixed weights whose squared norm approximates the cost.
"""
from __future__ import annotations

from vpcalib.core._jax import jax, jnp
from vpcalib.core.energy import N_ANGLES, unpack
from vpcalib.core.hand import TIP_LANDMARKS, HandGeometry, forward_kinematics
from vpcalib.measure.inputs import PhotoObs
from vpcalib.measure.options import FitOptions
from vpcalib.photos.camera_model import project_px

_TIPS = jnp.asarray(TIP_LANDMARKS)


def landmarks_camera(y: jax.Array, hand: HandGeometry, obs: PhotoObs) -> tuple[jax.Array, jax.Array]:
    """Model landmarks (21, 3) in the neck frame and (V, 21, 3) in each view's camera frame, mm."""
    a, palm = unpack(y)
    lm = forward_kinematics(a, palm, hand)
    return lm, jnp.einsum("vij,kj->vki", obs.r_nc, lm) + obs.t_nc_mm[:, None, :]


def scaled_hand(hand0: HandGeometry, h: jax.Array) -> HandGeometry:
    """The hand ``hand0`` with global scale exp(h[0]) and per-finger segment factors exp(h[1:6])."""
    s = jnp.exp(h[0])
    f = jnp.exp(h[1:6])
    return HandGeometry(segments_mm=hand0.segments_mm * s * f[:, None], bases_mm=hand0.bases_mm * s,
                        rom_rad=hand0.rom_rad)


def pixel_errors(y, hand, obs, camera, opts: FitOptions):
    """Pixel error / sigma (V, 21, 2) of every landmark (garbage where not visible)."""
    _, cam = landmarks_camera(y, hand, obs)
    return (project_px(cam, camera) - obs.observed_px) / (opts.sigma_px * obs.noise_px)


def prior_residuals(y, opts: FitOptions, obs: PhotoObs | None = None):
    a = jnp.reshape(y[:N_ANGLES], (5, 4))
    weak = (y[:N_ANGLES] - 0.5) / opts.prior_sigma
    if obs is not None:             # the photo's own prior weight (data: 1 / its prior_scale)
        weak = weak * obs.prior_w
    # distal joint bends with its neighbour (fingers DIP~PIP, thumb IP~MCP)
    couple = (a[:, 3] - a[:, 2]) / opts.coupling_sigma
    return jnp.concatenate([weak, couple])


def contact_residuals(y, hand, obs, opts: FitOptions):
    a, palm = unpack(y)
    tips = forward_kinematics(a, palm, hand)[_TIPS]
    return obs.press * (tips[:, 2] - obs.board_z_mm) / opts.contact_sigma_mm


def loss_params(opts: FitOptions, warmup: bool = False):
    """(c^2 in sigma units, 1.0 for Cauchy / 0.0 for Geman-McClure) as arrays (traced, so
    both fit stages share one compiled loop)."""
    scale = opts.warmup_scale_px if warmup else opts.robust_scale_px
    cauchy = 1.0 if (warmup or opts.loss == "cauchy") else 0.0
    return jnp.asarray((scale / opts.sigma_px) ** 2), jnp.asarray(cauchy)


def robust_loss(e, vis, opts: FitOptions, loss=None):
    """Robust cost per landmark and IRLS weight, from errors e (V, 21, 2) in sigma units."""
    c2, cauchy = loss_params(opts) if loss is None else loss
    s = jnp.sum(jnp.where(vis[..., None] > 0, e, 0.0) ** 2, axis=-1)
    # Geman-McClure: bounded, so dropping a wrong landmark costs at most c^2
    rho = vis * jnp.where(cauchy > 0, c2 * jnp.log1p(s / c2), c2 * s / (c2 + s))
    w = vis * jnp.where(cauchy > 0, 1.0 / (1.0 + s / c2), (c2 / (c2 + s)) ** 2)
    return rho, w, s


def robust_cost(y, hand, obs, camera, opts, contact: bool, loss=None):
    e = pixel_errors(y, hand, obs, camera, opts)
    rho, _, _ = robust_loss(e, obs.visible, opts, loss)
    c = jnp.sum(rho) + jnp.sum(prior_residuals(y, opts, obs) ** 2)
    if contact:
        c = c + jnp.sum(contact_residuals(y, hand, obs, opts) ** 2)
    return c


def weighted_residuals(y, hand, obs, camera, opts, w, contact: bool):
    """IRLS residual vector at fixed weights w (V, 21): its squared norm approximates the cost."""
    e = pixel_errors(y, hand, obs, camera, opts)
    e = jnp.where(obs.visible[..., None] > 0, e, 0.0)
    parts = [jnp.ravel(jnp.sqrt(w)[..., None] * e), prior_residuals(y, opts, obs)]
    if contact:
        parts.append(contact_residuals(y, hand, obs, opts))
    return jnp.concatenate(parts)

