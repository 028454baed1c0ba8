"""Per-photo fit: joint angles and palm pose from 2D landmarks (DESIGN §5).

For one photo, the unknowns are ``y = pack(a, palm)`` (26,): the 20 normalised
angles (box [0, 1]) and the core palm pose. The model landmarks are the core's
:func:`vpcalib.core.hand.forward_kinematics` in the *neck* frame, moved to the
camera by the photo's known neck->camera pose (``X_cam = R X_neck + t``) and
projected through an OpenCV pinhole with distortion. Where no neck is in view,
pass the identity pose: the "neck frame" is then the camera frame and the palm
pose is in camera coordinates. A photo may also be several views of one hand
pose (a camera rig), each with its own neck->camera pose: the residuals of all
views are summed, with one ``y``.

Cost (per photo), with ``e_k`` the pixel error of landmark k divided by
``sigma_px``, ``s_k = |e_k|^2`` and ``c = robust_scale_px / sigma_px``::

    C(y) = sum_k vis_k c^2 s_k / (c^2 + s_k)           (Geman-McClure: a wrong landmark
                                                         costs at most c^2, so it is dropped)
         + |(a - 0.5) / prior_sigma|^2                  (weak; keeps unseen DOFs finite)
         + sum_i ((a_i3 - a_i2) / coupling_sigma)^2     (distal joint follows, soft)
         + sum_i press_i ((z_tip,i - z_board) / contact_sigma_mm)^2   (hand fit only)

minimised by a box-projected Levenberg-Marquardt with iteratively re-weighted
Gauss-Newton steps (weights ``rho'(s_k)``), after a warm-up with the convex-ish
Cauchy loss ``c^2 log(1 + s/c^2)`` at a wider scale; the same active-set
scheme as :mod:`vpcalib.core.solve` (whose solver is specific to the energy, so a
reprojection version lives here). Batched over photos and starting points with
``vmap``: one compiled call.

Segment lengths: one reprojection cannot tell a big hand far away from a small
one near; the pressed fingertips touching the string plane give the scale.
:func:`fit_hand` fits ``h = (log s, log f_0..f_4)`` (global scale of the hand
and a factor per finger on its three segments) jointly with every photo's
pose, by LM on the block-arrow normal equations (Schur complement onto ``h``).

Pixel coordinates are OpenCV (x, y): x to the right, y down, origin at the
centre of the top-left pixel.

Covariance: ``cov(y) = s^2 H^-1`` with ``H`` the Gauss-Newton matrix at the
optimum (robust weights included, prior included) and ``s^2 = max(1,
chi^2 / dof)`` so that a fit worse than ``sigma_px`` widens its own errors.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import bucket_size, pad_rows
from vpcalib.core.energy import N_ANGLES, N_UNKNOWNS, pack, unpack
from vpcalib.core.hand import (
    N_LANDMARKS,
    R_NOMINAL,
    TIP_LANDMARKS,
    HandGeometry,
    forward_kinematics,
    landmarks_palm,
)
from vpcalib.core.lm import (
    JOINT,
    accept,
    box_lm,
    marquardt_diag,
    next_damping,
    projected_step,
    schur_solver,
)
from vpcalib.core.solve import box_bounds

#: Hand-shape unknowns of :func:`fit_hand`: log global scale, log factor per finger.
N_HAND = 6
#: Fewest landmarks a photo needs.
MIN_LANDMARKS = 6
#: Landmarks fixed in the palm frame (wrist and the four finger MCPs are
#: coplanar, p = 0): the pose initialisation uses them.
PALM_PLANE_LANDMARKS = (0, 5, 9, 13, 17)
_TIPS = jnp.asarray(TIP_LANDMARKS)


@dataclass(frozen=True)
class FitOptions:
    """Hyperparameters of the reprojection fit (hashable, static under jit).

    Attributes
    ----------
    sigma_px : float
        Assumed landmark noise (px, 1 sigma): the unit of the residuals and
        the floor of the reported uncertainty.
    loss : str
        ``"geman_mcclure"`` (default: rho = c^2 s / (c^2 + s), bounded, so a
        wrong landmark is dropped rather than bent towards) or ``"cauchy"``.
    robust_scale_px : float
        Scale c (px) of the loss: a landmark off by much more than this
        counts little.
    warmup_scale_px : float
        Each photo is first fitted with a Cauchy loss of this scale (convex
        enough to pull in from the PnP start), then with ``loss``.
    prior_sigma : float
        Weak Gaussian prior on each normalised angle around 0.5 (normalised
        units); it only matters for DOFs the photo does not show.
    coupling_sigma : float
        Sigma of the soft coupling of each finger's distal flexion to the one
        before it (a_i3 - a_i2, normalised): anatomically DIP follows PIP
        (thumb IP follows MCP). Negligible when the fingertip is seen (a
        tip pins a_i3 to ~0.02); it keeps a_i3 sensible when the tip is
        hidden or rejected, and the covariance then says so.
    contact_sigma_mm : float
        How closely a pressing fingertip lies on the string plane (mm), used
        by :func:`fit_hand` to fix the scale of the hand.
    finger_factor_sigma : float
        Prior sigma of log per-finger length factors in :func:`fit_hand`.
    max_steps : int
        LM iteration cap per photo and stage (warm-up, final); a vmapped
        batch runs until its slowest start stops, so a poor start is cut
        off here rather than holding up the batch.
    max_steps_hand : int
        LM iteration cap of the joint hand fit.
    rtol, gtol, lambda_init : float
        Stopping tests and initial damping, as in :class:`vpcalib.core.solve.LevenbergMarquardt`.
    """

    sigma_px: float = 1.0
    loss: str = "geman_mcclure"
    robust_scale_px: float = 2.5
    warmup_scale_px: float = 8.0
    prior_sigma: float = 1.0
    coupling_sigma: float = 0.25
    contact_sigma_mm: float = 1.5
    finger_factor_sigma: float = 0.1
    max_steps: int = 40
    max_steps_hand: int = 60
    rtol: float = 1e-9
    gtol: float = 1e-8
    lambda_init: float = 1e-3


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CameraModel:
    """OpenCV pinhole intrinsics as arrays (a pytree).

    Attributes
    ----------
    k_matrix : (3, 3) array  camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], px
    dist : (8,) array        (k1, k2, p1, p2, k3, k4, k5, k6), OpenCV order; zeros pad
    """

    k_matrix: jax.Array
    dist: jax.Array

    @classmethod
    def from_arrays(cls, k_matrix, dist=None) -> "CameraModel":
        """From a (3, 3) camera matrix and 0..8 OpenCV distortion coefficients.

        Raises ValueError for more than 8 coefficients (thin-prism and tilt
        models are not supported) or a malformed matrix.
        """
        k = np.asarray(k_matrix, dtype=float)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"camera matrix must be a finite (3, 3) with fx, fy > 0, got {k.tolist()}")
        d = np.zeros(8)
        if dist is not None:
            dd = np.ravel(np.asarray(dist, dtype=float))
            if dd.size > 8 and np.any(dd[8:] != 0):
                raise ValueError(f"{dd.size} distortion coefficients: only OpenCV's first 8 "
                                 "(k1 k2 p1 p2 k3 k4 k5 k6) are supported")
            d[:min(dd.size, 8)] = dd[:8]
        return cls(k_matrix=jnp.asarray(k), dist=jnp.asarray(d))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PhotoObs:
    """What one photo (one hand pose, seen in V views) says (a pytree; a batch adds a
    leading axis).

    Attributes
    ----------
    observed_px : (V, 21, 2) array  landmark positions per view, OpenCV (x, y) px (anything where
                                    not visible)
    visible : (V, 21) array         fit weight, > 0 where the landmark was seen/marked, else 0.0
    r_nc : (V, 3, 3) array          neck->camera rotation per view (identity when no neck)
    t_nc_mm : (V, 3) array          neck->camera translation, mm: X_cam = r_nc X_neck + t_nc
    press : (5,) array            1.0 for fingers the labelled chord presses with (hand fit only)
    board_z_mm : () array         z of the string plane in the neck frame, mm
    """

    observed_px: jax.Array
    visible: jax.Array
    r_nc: jax.Array
    t_nc_mm: jax.Array
    press: jax.Array
    board_z_mm: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PhotoFit:
    """Result of the fit of one photo (a batch adds a leading axis).

    Attributes
    ----------
    y : (26,) array                 pack(a, palm)
    a : (5, 4) array                normalised angles
    palm : (6,) array               palm pose (neck frame, or camera frame without neck)
    landmarks_mm : (21, 3) array    fitted landmarks in the neck (or camera) frame, mm
    landmarks_cam_mm : (V, 21, 3)   the same in each view's camera frame, mm
    landmarks_px : (V, 21, 2)       their projections, OpenCV (x, y) px
    residuals_px : (V, 21)          |projection - observed| per landmark, px (0 where not visible)
    weights : (V, 21)               final robust weight per landmark (0 where not visible)
    reproj_rms_px : ()              RMS of residuals over visible landmarks of all views, px

    :func:`fit_many` drops the view axis V for a single-view :class:`PhotoInput`.
    cov : (26, 26)                  covariance of y (normalised angles, mm, rad)
    cost : ()                       final robust cost
    converged : () bool
    n_steps : () int
    """

    y: jax.Array
    a: jax.Array
    palm: jax.Array
    landmarks_mm: jax.Array
    landmarks_cam_mm: jax.Array
    landmarks_px: jax.Array
    residuals_px: jax.Array
    weights: jax.Array
    reproj_rms_px: jax.Array
    cov: jax.Array
    cost: jax.Array
    converged: jax.Array
    n_steps: jax.Array

    @property
    def a_cov(self):
        """(20, 20) covariance of a.ravel() (normalised units)."""
        return self.cov[..., :N_ANGLES, :N_ANGLES]

    @property
    def palm_cov(self):
        """(6, 6) covariance of the palm pose (mm, rad)."""
        return self.cov[..., N_ANGLES:, N_ANGLES:]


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


# --------------------------------------------------------------------------- model

def project_px(points_cam_mm: jax.Array, camera: CameraModel) -> jax.Array:
    """Project camera-frame points through the OpenCV pinhole + distortion model.

    Parameters
    ----------
    points_cam_mm : (..., 3) array
        Points in the camera frame (x right, y down, z forward), mm.
    camera : CameraModel

    Returns
    -------
    (..., 2) array
        OpenCV (x, y) pixel coordinates. Points at or behind the camera are
        clamped to z = 1e-3 mm (they then land far off and count little).

    Notes
    -----
    Same formula as ``cv2.projectPoints`` with the rational model (k4..k6
    zero gives the 5-coefficient model); kept here in JAX so the fit can be
    differentiated and batched.
    """
    z = jnp.maximum(points_cam_mm[..., 2], 1e-3)
    x = points_cam_mm[..., 0] / z
    y = points_cam_mm[..., 1] / z
    k1, k2, p1, p2, k3, k4, k5, k6 = [camera.dist[i] for i in range(8)]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    k = camera.k_matrix
    u = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
    v = k[1, 1] * yd + k[1, 2]
    return jnp.stack([u, v], axis=-1)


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


def _pixel_errors(y, hand, obs, camera, opts: FitOptions):
    """Pixel error / sigma (V, 21, 2) of every landmark (garbage where not visible)."""
    _, cam = landmarks_camera(y, hand, obs)
    return (project_px(cam, camera) - obs.observed_px) / opts.sigma_px


def _prior_res(y, opts: FitOptions):
    a = jnp.reshape(y[:N_ANGLES], (5, 4))
    weak = (y[:N_ANGLES] - 0.5) / opts.prior_sigma
    # distal joint bends with its neighbour (fingers DIP~PIP, thumb IP~MCP)
    couple = (a[:, 3] - a[:, 2]) / opts.coupling_sigma
    return jnp.concatenate([weak, couple])


def _contact_res(y, hand, obs, opts: FitOptions):
    a, palm = unpack(y)
    tips = forward_kinematics(a, palm, hand)[_TIPS]
    return obs.press * (tips[:, 2] - obs.board_z_mm) / opts.contact_sigma_mm


def _loss_of(opts: FitOptions, warmup: bool = False):
    """(c^2 in sigma units, 1.0 for Cauchy / 0.0 for Geman-McClure) as arrays (traced, so
    both fit stages share one compiled loop)."""
    scale = opts.warmup_scale_px if warmup else opts.robust_scale_px
    cauchy = 1.0 if (warmup or opts.loss == "cauchy") else 0.0
    return jnp.asarray((scale / opts.sigma_px) ** 2), jnp.asarray(cauchy)


def _robust(e, vis, opts: FitOptions, loss=None):
    """Robust cost per landmark and IRLS weight, from errors e (V, 21, 2) in sigma units."""
    c2, cauchy = _loss_of(opts) if loss is None else loss
    s = jnp.sum(jnp.where(vis[..., None] > 0, e, 0.0) ** 2, axis=-1)
    # Geman-McClure: bounded, so dropping a wrong landmark costs at most c^2
    rho = vis * jnp.where(cauchy > 0, c2 * jnp.log1p(s / c2), c2 * s / (c2 + s))
    w = vis * jnp.where(cauchy > 0, 1.0 / (1.0 + s / c2), (c2 / (c2 + s)) ** 2)
    return rho, w, s


def _cost(y, hand, obs, camera, opts, contact: bool, loss=None):
    e = _pixel_errors(y, hand, obs, camera, opts)
    rho, _, _ = _robust(e, obs.visible, opts, loss)
    c = jnp.sum(rho) + jnp.sum(_prior_res(y, opts) ** 2)
    if contact:
        c = c + jnp.sum(_contact_res(y, hand, obs, opts) ** 2)
    return c


def _weighted_residuals(y, hand, obs, camera, opts, w, contact: bool):
    """IRLS residual vector at fixed weights w (V, 21): its squared norm approximates the cost."""
    e = _pixel_errors(y, hand, obs, camera, opts)
    e = jnp.where(obs.visible[..., None] > 0, e, 0.0)
    parts = [jnp.ravel(jnp.sqrt(w)[..., None] * e), _prior_res(y, opts)]
    if contact:
        parts.append(_contact_res(y, hand, obs, opts))
    return jnp.concatenate(parts)


# --------------------------------------------------------------------------- one photo

def _lm_photo(y0, hand, obs, camera, opts: FitOptions, contact: bool, loss=None):
    lo, hi = box_bounds()
    loss = _loss_of(opts) if loss is None else loss

    def linearise(y):
        # IRLS: robust weights from the current errors, held fixed for the step.
        e = _pixel_errors(y, hand, obs, camera, opts)
        _, w, _ = _robust(e, obs.visible, opts, loss)
        w = jax.lax.stop_gradient(w)
        jac = jax.jacfwd(lambda yy: _weighted_residuals(yy, hand, obs, camera, opts, w, contact))(y)
        r = _weighted_residuals(y, hand, obs, camera, opts, w, contact)
        return jac.T @ r, jac.T @ jac

    res = box_lm(linearise, lambda y: _cost(y, hand, obs, camera, opts, contact, loss), y0, lo, hi,
                 max_steps=opts.max_steps, rtol=opts.rtol, gtol=opts.gtol,
                 lambda_init=opts.lambda_init)
    return res.y, res.cost, res.n_steps, res.converged


def _finish(y, c, k, done, hand, obs, camera, opts: FitOptions) -> PhotoFit:
    lm, cam = landmarks_camera(y, hand, obs)
    px = project_px(cam, camera)
    vis = obs.visible
    err = jnp.linalg.norm(px - obs.observed_px, axis=-1) * (vis > 0)
    n_vis = jnp.sum(vis > 0)
    rms = jnp.sqrt(jnp.sum(err ** 2) / jnp.maximum(n_vis, 1))
    e = _pixel_errors(y, hand, obs, camera, opts)
    _, w, s = _robust(e, vis, opts)
    jac = jax.jacfwd(lambda yy: _weighted_residuals(yy, hand, obs, camera, opts, w, False))(y)
    h = jac.T @ jac
    chi2 = jnp.sum(w * s)
    dof = 2.0 * jnp.sum(w) - N_UNKNOWNS
    scale = jnp.where(dof > 0, jnp.maximum(1.0, chi2 / jnp.maximum(dof, 1.0)), 1.0)
    cov = scale * jnp.linalg.inv(h)
    cov = 0.5 * (cov + cov.T)
    a, palm = unpack(y)
    return PhotoFit(y=y, a=a, palm=palm, landmarks_mm=lm, landmarks_cam_mm=cam, landmarks_px=px,
                    residuals_px=err, weights=w, reproj_rms_px=rms, cov=cov, cost=c,
                    converged=done, n_steps=k)


@partial(jax.jit, static_argnames=("opts", "contact", "warmup"))
def fit_photos(y0: jax.Array, obs: PhotoObs, hand: HandGeometry, camera: CameraModel,
               opts: FitOptions = FitOptions(), contact: bool = False,
               warmup_visible=None, warmup: bool = True) -> PhotoFit:
    """Fit a batch of photos (one compiled call).

    Parameters
    ----------
    y0 : (N, 26) array
        Starting points (e.g. from :func:`initial_guesses`); N may hold several
        starts per photo (then repeat the photo's ``obs`` rows).
    obs : PhotoObs
        With a leading axis N.
    hand : HandGeometry
        Shared segment lengths.
    camera : CameraModel
    opts : FitOptions
    contact : bool
        Also pull pressing fingertips onto the string plane (default off: the
        measured fingertip positions then come from the image alone).
    warmup_visible : (N, V, 21) array, optional
        Landmark weights for the warm-up stage only (default ``obs.visible``):
        leaving a suspect landmark out of the warm-up lets the final robust
        stage drop it instead of bending the finger towards it.
    warmup : bool
        Run the warm-up stage (default). Off for warm starts already at a
        nearby optimum (the refit after the hand fit), where it only costs time.

    Returns
    -------
    PhotoFit with a leading axis N.
    """
    (c2w, cw), (c2f, cf) = _loss_of(opts, warmup=True), _loss_of(opts)
    stages = (jnp.stack([c2w, c2f]), jnp.stack([cw, cf])) if warmup else (c2f[None], cf[None])

    def one(y_init, o, vis1):
        def stage(carry, x):
            y, k = carry
            c2, cauchy, vis = x
            y, c, kk, done = _lm_photo(y, hand, replace(o, visible=vis), camera, opts, contact,
                                       (c2, cauchy))
            return (y, k + kk), (c, done)

        vis = jnp.stack([vis1, o.visible]) if warmup else o.visible[None]
        (y, k), (c, done) = jax.lax.scan(stage, (y_init, jnp.asarray(0)), (stages[0], stages[1], vis))
        return _finish(y, c[-1], k, done[-1], hand, o, camera, opts)

    vis1 = obs.visible if warmup_visible is None else warmup_visible
    return jax.vmap(one)(y0, obs, vis1)


# --------------------------------------------------------------------------- hand fit

def _hand_prior(h, opts: FitOptions):
    return h[1:] / opts.finger_factor_sigma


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
             opts: FitOptions = FitOptions(), h0=None) -> HandFit:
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

    Returns
    -------
    HandFit
    """
    lo, hi = box_bounds()
    h0 = jnp.zeros(N_HAND) if h0 is None else jnp.asarray(h0)

    def total_cost(y, h):
        hand = scaled_hand(hand0, h)
        per = jax.vmap(lambda yy, o: _cost(yy, hand, o, camera, opts, True))(y, obs)
        return jnp.sum(per) + jnp.sum(_hand_prior(h, opts) ** 2)

    def body(state):
        y, h, c, lam, k, _ = state
        gy, gh, hyy, hyh, hhh = jax.vmap(lambda yy, o: _lin_joint(yy, h, hand0, o, camera, opts))(y, obs)
        jp = jax.jacfwd(lambda hh: _hand_prior(hh, opts))(h)
        gh_t = jnp.sum(gh, axis=0) + jp.T @ _hand_prior(h, opts)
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


# --------------------------------------------------------------------------- starting points

#: Starting angles (normalised) of the multi-start: each PnP palm pose (IPPE
#: gives two, mirror images) is combined with each. One moderately flexed
#: hand was enough on the synthetic sets; add e.g. 0.2 (nearly straight) for
#: hands far from fretting shapes.
START_ANGLES = (0.5,)


#: Palm-frame landmarks of a shape (one compiled call, not a dozen eager ops per start).
_palm_points = jax.jit(landmarks_palm)


def palm_pose_from_camera(r_cp: np.ndarray, t_cp_mm: np.ndarray, r_nc: np.ndarray,
                          t_nc_mm: np.ndarray) -> np.ndarray:
    """Core palm pose (6,) in the neck frame from a palm->camera pose.

    ``X_cam = r_cp X_palm + t_cp``; ``X_cam = r_nc X_neck + t_nc``.
    """
    import cv2

    r_np = r_nc.T @ r_cp
    t_np = r_nc.T @ (np.ravel(t_cp_mm) - np.ravel(t_nc_mm))
    rv, _ = cv2.Rodrigues(r_np @ R_NOMINAL.T)
    return np.concatenate([t_np, np.ravel(rv)])


def initial_guesses(observed_px, visible, hand: HandGeometry, camera: CameraModel,
                    r_nc=None, t_nc_mm=None, start_angles=START_ANGLES) -> list[np.ndarray]:
    """Starting points y (26,) for one photo: palm pose by PnP on the palm landmarks.

    The wrist and the four finger MCPs are rigid and coplanar in the palm
    frame, so ``cv2.solvePnPGeneric`` (IPPE) gives the palm pose and its
    mirror ambiguity; each pose is combined with each of ``start_angles``.

    Parameters
    ----------
    observed_px : (21, 2) array   OpenCV (x, y) px
    visible : (21,) array         1 where seen
    hand : HandGeometry
    camera : CameraModel
    r_nc, t_nc_mm : neck->camera pose; None for the identity (no neck)
    start_angles : tuple of float

    Returns
    -------
    list of (26,) arrays (empty when no pose in front of the camera is found).
    With fewer than 4 palm landmarks, ``cv2.solvePnP`` (SQPNP) on every
    landmark seen, the hand in each starting shape, gives the pose.
    """
    import cv2

    r_nc = np.eye(3) if r_nc is None else np.asarray(r_nc, float)
    t_nc_mm = np.zeros(3) if t_nc_mm is None else np.asarray(t_nc_mm, float)
    def start_a(s):
        a = np.full((5, 4), s)
        a[1:, 0] = 0.5   # abduction: start at the neutral splay
        a[0, :2] = 0.5
        return a

    k = np.asarray(camera.k_matrix)
    d = np.asarray(camera.dist)
    idx = [i for i in PALM_PLANE_LANDMARKS if visible[i] > 0]
    poses = []
    if len(idx) >= 4:
        obj = np.asarray(_palm_points(jnp.full((5, 4), 0.5), hand))[idx]
        img = np.asarray(observed_px, float)[idx]
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, k, d, flags=cv2.SOLVEPNP_IPPE)
            poses = list(zip(rvecs[:n], tvecs[:n]))
        except cv2.error:
            poses = []
    else:
        # Too few palm points: a rough pose from every landmark seen, on the
        # hand in its starting shape (the fit then corrects shape and pose).
        vis = [i for i in range(N_LANDMARKS) if visible[i] > 0]
        if len(vis) >= MIN_LANDMARKS:
            img = np.asarray(observed_px, float)[vis]
            for s in start_angles:
                obj = np.asarray(_palm_points(jnp.asarray(start_a(s)), hand))[vis]
                try:
                    ok, rv, tv = cv2.solvePnP(obj, img, k, d, flags=cv2.SOLVEPNP_SQPNP)
                except cv2.error:
                    ok = False
                if ok:
                    poses.append((rv, tv))
    out = []
    for rv, tv in poses:
        if not np.all(np.isfinite(rv)) or tv.ravel()[2] <= 0:
            continue
        r_cp, _ = cv2.Rodrigues(rv)
        palm = palm_pose_from_camera(r_cp, tv, r_nc, t_nc_mm)
        for s in start_angles:
            out.append(np.asarray(pack(jnp.asarray(start_a(s)), jnp.asarray(palm))))
    return out


# --------------------------------------------------------------------------- many photos

#: Batches are padded to this times a power of two, so that a few more or
#: fewer photos reuse the compiled fit.
BATCH_QUANTUM = 16


@dataclass(frozen=True)
class PhotoInput:
    """One photo's data for :func:`fit_many` (numpy; pixel coordinates OpenCV (x, y)).

    One hand pose seen in one view, or in V views at once (a camera rig: each
    view with its own neck->camera pose, all fitted with the same angles and
    palm pose): then every array below gains a leading view axis V.

    Attributes
    ----------
    observed_px : (21, 2) or (V, 21, 2) ndarray   landmark positions, px (NaN where missing)
    weight : (21,) or (V, 21) ndarray             fit weight per landmark, 0 where missing
    r_nc : (3, 3) or (V, 3, 3) ndarray or None    neck->camera rotation; None when no neck is
                                                  known (single view only)
    t_nc_mm : (3,) or (V, 3) ndarray or None      neck->camera translation, mm
    press : (5,) ndarray            fingers the labelled chord presses with (1.0), for the hand fit
    board_z_mm : float              string-plane height in the neck frame, mm
    """

    observed_px: np.ndarray
    weight: np.ndarray
    r_nc: np.ndarray | None = None
    t_nc_mm: np.ndarray | None = None
    press: np.ndarray = None
    board_z_mm: float = 0.0

    @property
    def neck_known(self) -> bool:
        return self.r_nc is not None

    @property
    def n_views(self) -> int:
        return 1 if np.ndim(self.weight) == 1 else int(np.shape(self.weight)[0])

    def view(self, v: int) -> PhotoInput:
        """View ``v`` alone, as a single-view input."""
        if np.ndim(self.weight) == 1:
            return self
        return replace(self, observed_px=np.asarray(self.observed_px)[v], weight=np.asarray(self.weight)[v],
                       r_nc=None if self.r_nc is None else np.asarray(self.r_nc)[v],
                       t_nc_mm=None if self.t_nc_mm is None else np.asarray(self.t_nc_mm)[v])

    def obs(self, n_views: int | None = None) -> PhotoObs:
        """As a :class:`PhotoObs` with ``n_views`` views (default its own; extra views
        are padding: nothing visible)."""
        v_own = self.n_views
        n_views = v_own if n_views is None else int(n_views)
        w = np.zeros((n_views, N_LANDMARKS))
        w[:v_own] = np.reshape(np.asarray(self.weight, float), (v_own, N_LANDMARKS))
        xy = np.zeros((n_views, N_LANDMARKS, 2))
        xy[:v_own] = np.reshape(np.nan_to_num(np.asarray(self.observed_px, float)), (v_own, N_LANDMARKS, 2))
        xy = np.where(w[..., None] > 0, xy, 0.0)
        r = np.broadcast_to(np.eye(3), (n_views, 3, 3)).copy()
        t = np.broadcast_to(np.array([0.0, 0.0, 1000.0]), (n_views, 3)).copy()   # padding: in front
        if self.r_nc is not None:
            r[:v_own] = np.reshape(np.asarray(self.r_nc, float), (v_own, 3, 3))
            t[:v_own] = np.reshape(np.asarray(self.t_nc_mm, float), (v_own, 3))
        else:
            t[:v_own] = 0.0
        return PhotoObs(observed_px=jnp.asarray(xy), visible=jnp.asarray(w), r_nc=jnp.asarray(r),
                        t_nc_mm=jnp.asarray(t),
                        press=jnp.asarray(np.zeros(5) if self.press is None else self.press, dtype=float),
                        board_z_mm=jnp.asarray(float(self.board_z_mm)))


def check_input(p: PhotoInput) -> str:
    """Why a photo cannot be fitted ('' when it can)."""
    w = np.asarray(p.weight)
    n = int(np.sum(w > 0))
    if n == 0:
        return "no hand landmarks found (no hand in the photo, or no markers on it)"
    if n < MIN_LANDMARKS:
        return f"only {n} hand landmarks found (need at least {MIN_LANDMARKS})"
    return ""


def _stack(items):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def _pad(n: int) -> int:
    return bucket_size(n, BATCH_QUANTUM)


def fit_many(inputs: list, hand: HandGeometry, camera: CameraModel, opts: FitOptions = FitOptions(),
             y_start: list | None = None, n_starts: int = 2, recheck: bool = True,
             warmup: bool = True) -> list:
    """Fit photos in one batched call, several starts each; keep each photo's best.

    Parameters
    ----------
    inputs : list of PhotoInput
    hand : HandGeometry
    camera : CameraModel
    opts : FitOptions
    y_start : list of (26,) or (n, 26) arrays or None, optional
        Per photo, warm starts used instead of the PnP starts (None
        entries: PnP starts).
    n_starts : int
        At most this many PnP starts per photo (PnP poses x :data:`START_ANGLES`).
    recheck : bool
        Second round against a wrong landmark that the finger bent towards:
        refit from the best fit with each moving landmark of the worst
        finger left out of the warm-up (3 more fits for a photo where that
        finger has a residual above ``opts.robust_scale_px``).
    warmup : bool
        Warm-up stage of :func:`fit_photos` (off: warm starts near the optimum).

    Returns
    -------
    list
        Per photo, a :class:`PhotoFit` of numpy arrays, or a str saying why
        the photo could not be fitted.
    """
    rows, ys, owner, out = [], [], [], [None] * len(inputs)
    n_views = max([p.n_views for p in inputs], default=1)
    for k, p in enumerate(inputs):
        why = check_input(p)
        if why:
            out[k] = why
            continue
        if y_start is not None and y_start[k] is not None:
            starts = [np.asarray(y, float) for y in np.reshape(y_start[k], (-1, N_UNKNOWNS))]
        else:
            starts = multiview_guesses(p, hand, camera)[:n_starts]
        if not starts:
            out[k] = "the palm landmarks admit no pose in front of the camera (PnP failed)"
            continue
        o = p.obs(n_views)
        for y in starts:
            rows.append(o)
            ys.append(y)
            owner.append(k)
    if not rows:
        return out
    _best_of(rows, ys, [np.asarray(o.visible) for o in rows], owner, out, hand, camera, opts, warmup)
    out = _recheck(inputs, out, owner, n_views, hand, camera, opts) if recheck else out
    # a single-view input gets single-view results (no view axis)
    return [_single_view(f) if isinstance(f, PhotoFit) and p.n_views == 1 and np.ndim(p.weight) == 1
            else f for p, f in zip(inputs, out)]


def _single_view(f: PhotoFit) -> PhotoFit:
    return replace(f, landmarks_cam_mm=f.landmarks_cam_mm[0], landmarks_px=f.landmarks_px[0],
                   residuals_px=f.residuals_px[0], weights=f.weights[0])


def multiview_guesses(p: PhotoInput, hand: HandGeometry, camera: CameraModel) -> list[np.ndarray]:
    """Starting points (26,) of a photo: :func:`initial_guesses` of its views, the view
    with the most palm landmarks first."""
    views = [p.view(v) for v in range(p.n_views)]
    order = sorted(range(len(views)), key=lambda v: -int(np.sum(np.asarray(views[v].weight)[
        list(PALM_PLANE_LANDMARKS)] > 0)))
    out = []
    for v in order:
        q = views[v]
        if np.sum(np.asarray(q.weight) > 0) >= MIN_LANDMARKS:
            out += initial_guesses(q.observed_px, q.weight, hand, camera, q.r_nc, q.t_nc_mm)
    return out


def _recheck(inputs, out, owner, n_views, hand, camera, opts):
    """Second round of :func:`fit_many` (see ``recheck`` there)."""
    # A wrong landmark on a finger can be absorbed by bending the finger.
    # Second round: from the best fit, warm up again without each moving
    # landmark of the worst-fitting finger in turn (in every view); keep
    # what costs less.
    rows2, ys2, vis2, owner2 = [], [], [], []
    for k in sorted(set(owner)):
        f = out[k]
        o = inputs[k].obs(n_views)
        res = np.max(f.residuals_px, axis=0)            # worst view per landmark
        chain_err = [np.sum(res[list(_CHAIN[i])] ** 2) for i in range(5)]
        worst = int(np.argmax(chain_err))
        if np.max(res[list(_CHAIN[worst])]) < opts.robust_scale_px:
            continue     # nothing suspicious on any finger
        for lm in _CHAIN[worst]:
            if np.any(f.weights[:, lm] > 0):
                v = np.asarray(o.visible).copy()
                v[:, lm] = 0.0
                rows2.append(o)
                ys2.append(f.y)
                vis2.append(v)
                owner2.append(k)
    if rows2:
        _best_of(rows2, ys2, vis2, owner2, out, hand, camera, opts)
    return out


#: The landmarks each finger's angles move (thumb MCP..tip; finger PIP..tip).
_CHAIN = ((2, 3, 4), (6, 7, 8), (10, 11, 12), (14, 15, 16), (18, 19, 20))


def _best_of(rows, ys, vis1, owner, out, hand, camera, opts, warmup=True):
    """Run the batch; per photo keep the lowest cost (also against ``out``)."""
    n = len(rows)
    rows, ys, vis1 = (pad_rows(x, _pad(n)) for x in (rows, ys, vis1))
    res = fit_photos(jnp.asarray(np.stack(ys)), _stack(rows), hand, camera, opts,
                     warmup_visible=jnp.asarray(np.stack(vis1)), warmup=warmup)
    res = jax.tree_util.tree_map(np.asarray, res)
    cost = np.where(np.isfinite(res.cost), res.cost, np.inf)
    owner = np.asarray(owner)
    for k in set(owner.tolist()):
        idx = np.flatnonzero(owner == k)
        b = idx[np.argmin(cost[idx])]
        if isinstance(out[k], PhotoFit) and not cost[b] < out[k].cost:
            continue
        out[k] = jax.tree_util.tree_map(lambda x: x[b], res)


def inlier_rms_px(f: PhotoFit) -> float:
    """RMS residual (px) over the landmarks the fit kept (robust weight >= 0.1 of
    the largest): a dropped wrong landmark does not make a fit look poor."""
    w, r = np.ravel(f.weights), np.ravel(f.residuals_px)
    keep = w >= 0.1 * max(float(np.max(w)), 1e-12)
    return float(np.sqrt(np.mean(r[keep] ** 2))) if np.any(keep) else np.inf


#: A photo whose fit is worse than this many robust scales (inlier RMS) tries
#: the other photos' poses as starts.
POOR_FIT = 3.0
#: How many of the other photos' poses such a photo tries.
N_BORROWED = 4


def _borrow_starts(inputs, fits, hand, camera, opts: FitOptions) -> None:
    """Refit failed or poor photos from the poses of the well-fitted ones (in place).

    Neck-frame palm poses of one player's photos are alike (the hand sits on
    the same neck), so where PnP had too little to go on (palm hidden) the
    others' fits are good starts. Only photos with a known neck take part.
    """
    good = [k for k, f in enumerate(fits) if isinstance(f, PhotoFit) and inputs[k].neck_known
            and inlier_rms_px(f) < POOR_FIT * opts.robust_scale_px]
    if not good:
        return
    good.sort(key=lambda k: inlier_rms_px(fits[k]))
    redo = [k for k, (p, f) in enumerate(zip(inputs, fits)) if p.neck_known and not check_input(p)
            and (not isinstance(f, PhotoFit) or inlier_rms_px(f) >= POOR_FIT * opts.robust_scale_px)]
    if not redo:
        return
    starts = [None] * len(inputs)
    for k in redo:
        starts[k] = np.stack([fits[j].y for j in good if j != k][:N_BORROWED])
    sub = [inputs[k] for k in redo]
    again = fit_many(sub, hand, camera, opts, y_start=[starts[k] for k in redo])
    for k, f in zip(redo, again):
        if isinstance(f, PhotoFit) and (not isinstance(fits[k], PhotoFit) or f.cost < fits[k].cost):
            fits[k] = f


@dataclass(frozen=True)
class PlayerFit:
    """Result of :func:`fit_player`.

    Attributes
    ----------
    hand : HandGeometry
        The hand used for the final fits (fitted, or the given one).
    fits : list
        Per photo, a PhotoFit (numpy) or a str (why it failed).
    hand_fit : HandFit or None
        The joint segment-length fit, when one was made.
    message : str
        Why the segment lengths were not fitted, if they were not.
    chosen : list
        Per photo, the index of the alternative input used (-1: the input itself).
    """

    hand: HandGeometry
    fits: list
    hand_fit: HandFit | None
    message: str = ""
    chosen: list = None


#: An alternative landmark set must lower the cost by this many c^2 (c the
#: robust scale in sigma units: the cost of one dropped landmark).
ALT_MARGIN = 0.5
#: ... and is tried only where a point it moves is this many robust scales off.
ALT_MIN_RESIDUAL = 4.0


def _alt_may_help(p: PhotoInput, alt: PhotoInput, f: PhotoFit, opts: FitOptions) -> bool:
    """Whether a re-labelled landmark set can beat the fit: only if a point it moves
    off a landmark disagrees with the fit there by :data:`ALT_MIN_RESIDUAL` robust
    scales at least (a well-fitted point moved away would only add an outlier; a
    wrong joint level is a segment off, tens of px, while a partly hidden
    marker's off-centre blob is a few px off)."""
    w0 = np.reshape(np.asarray(p.weight, float), (-1, N_LANDMARKS))
    xy0 = np.reshape(np.asarray(p.observed_px, float), (-1, N_LANDMARKS, 2))
    xy1 = np.reshape(np.asarray(alt.observed_px, float), (-1, N_LANDMARKS, 2))
    res = np.reshape(np.asarray(f.residuals_px), (-1, N_LANDMARKS))
    moved = (w0 > 0) & ~np.all(np.isclose(xy0, xy1, equal_nan=True), axis=-1)
    return bool(np.any(res[moved] > ALT_MIN_RESIDUAL * opts.robust_scale_px))


def _moves_palm(p: PhotoInput, alt: PhotoInput) -> bool:
    xy0 = np.reshape(np.asarray(p.observed_px, float), (-1, N_LANDMARKS, 2))[:, list(PALM_PLANE_LANDMARKS)]
    xy1 = np.reshape(np.asarray(alt.observed_px, float), (-1, N_LANDMARKS, 2))[:, list(PALM_PLANE_LANDMARKS)]
    return not np.allclose(xy0, xy1, equal_nan=True)


def _choose_alternatives(inputs, fits, alternatives, hand, camera, opts) -> list:
    """Per photo, which alternative landmark set (or -1 for none) fits with the lowest cost.

    Tried only where a landmark it moves has a residual above
    ``opts.robust_scale_px`` (:func:`_alt_may_help`); taken only when it lowers
    the cost by :data:`ALT_MARGIN` c^2 at least.
    """
    chosen = [-1] * len(inputs)
    if not alternatives:
        return chosen
    rows, starts, owner = [], [], []
    for k, alts in enumerate(alternatives):
        # only where some landmark disagrees with the fit: a clean photo keeps its labels
        if alts and isinstance(fits[k], PhotoFit) and np.max(fits[k].residuals_px) > opts.robust_scale_px:
            for j, alt in enumerate(alts):
                if not _alt_may_help(inputs[k], alt, fits[k], opts):
                    continue
                rows.append(alt)
                # the current fit (same pose, only a finger's labels differ), and a fresh
                # PnP start where the swap moves a palm landmark (an MCP)
                pnp = multiview_guesses(alt, hand, camera)[:1] if _moves_palm(inputs[k], alt) else []
                starts.append(np.stack([fits[k].y] + pnp))
                owner.append((k, j))
    if not rows:
        return chosen
    # (no re-check: the current fit, their start, had its own)
    res = fit_many(rows, hand, camera, opts, y_start=starts, recheck=False)
    # A right swap turns a dropped landmark (cost ~c^2) into a fitted one; a
    # smaller gain is the refit finding a slightly better optimum, not a reason
    # to re-label.
    margin = ALT_MARGIN * (opts.robust_scale_px / opts.sigma_px) ** 2
    for (k, j), f in zip(owner, res):
        if isinstance(f, PhotoFit) and f.cost < fits[k].cost - margin:
            fits[k], chosen[k] = f, j
    return chosen


def fit_player(inputs: list, hand0: HandGeometry, camera: CameraModel, opts: FitOptions = FitOptions(),
               fit_segments: bool = True, alternatives: list | None = None) -> PlayerFit:
    """All photos of one player: segment lengths jointly, then each photo.

    1. every photo is fitted with ``hand0`` (multi-start); a photo that
       failed to start or fits poorly tries the good photos' poses; where
       ``alternatives[k]`` lists other landmark sets for photo k (e.g. a
       marker whose joint level is ambiguous), the one with the lowest cost
       replaces the input (``PlayerFit.chosen``);
    2. if ``fit_segments``, :func:`fit_hand` refines the hand on the photos
       whose neck is known and whose chord presses a string (their fingertips
       on the string plane give the scale), jointly with their poses;
    3. every photo is refitted with that hand (no contact term: fingertip
       positions, and so strings and frets, come from the image alone).
    """
    first = fit_many(inputs, hand0, camera, opts)
    _borrow_starts(inputs, first, hand0, camera, opts)
    chosen = _choose_alternatives(inputs, first, alternatives, hand0, camera, opts)
    inputs = [p if c < 0 else alternatives[k][c] for k, (p, c) in enumerate(zip(inputs, chosen))]
    use = [k for k, (p, f) in enumerate(zip(inputs, first))
           if not isinstance(f, str) and p.neck_known and p.press is not None and np.sum(p.press) > 0]
    if not fit_segments:
        return PlayerFit(hand0, first, None, "segment lengths not fitted (given hand used)", chosen)
    if not use:
        return PlayerFit(hand0, first, None,
                         "segment lengths not fitted: no photo with a known neck and a pressing finger", chosen)
    n = len(use)
    pad = _pad(n) - n
    idx = pad_rows(use, n + pad)
    n_views = max(p.n_views for p in inputs)
    obs = _stack([inputs[k].obs(n_views) for k in idx])
    y0 = jnp.asarray(np.stack([first[k].y for k in idx]))
    # Padding repeats a photo: that would count it twice; give copies zero weight.
    if pad:
        vis = np.asarray(obs.visible).copy()
        prs = np.asarray(obs.press).copy()
        vis[n:] = 0.0
        prs[n:] = 0.0
        obs = PhotoObs(obs.observed_px, jnp.asarray(vis), obs.r_nc, obs.t_nc_mm, jnp.asarray(prs),
                       obs.board_z_mm)
    hf = fit_hand(y0, obs, hand0, camera, opts)
    hf = jax.tree_util.tree_map(np.asarray, hf)
    hand = HandGeometry(segments_mm=jnp.asarray(hf.hand.segments_mm), bases_mm=jnp.asarray(hf.hand.bases_mm),
                        rom_rad=jnp.asarray(hf.hand.rom_rad))
    # warm starts: the joint optimum, or (photos not in the hand fit) round 1
    warm = [f.y if isinstance(f, PhotoFit) else None for f in first]
    for j, k in enumerate(use):
        warm[k] = hf.y[j]
    # No re-check (round 1 did it, and the warm start carries its outcome) and no
    # warm-up: every start is already an optimum for a hand within a few %.
    final = fit_many(inputs, hand, camera, opts, y_start=warm, recheck=False, warmup=False)
    return PlayerFit(hand, final, hf, "", chosen)
