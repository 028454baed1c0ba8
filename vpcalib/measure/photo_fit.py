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

The cost is :mod:`vpcalib.measure.residuals`'s, minimised by a box-projected Levenberg-Marquardt with iteratively re-weighted
Gauss-Newton steps (weights ``rho'(s_k)``), after a warm-up with the convex-ish
Cauchy loss ``c^2 log(1 + s/c^2)`` at a wider scale; the same active-set
scheme as :mod:`vpcalib.core.solve` (whose solver is specific to the energy, so a
reprojection version lives here). Batched over photos and starting points with
``vmap``; each stage in rounds, the rows still going gathered into smaller
batches (:data:`ROUND_STEPS`).

Segment lengths: :mod:`vpcalib.measure.hand_fit`; starting points:
:mod:`vpcalib.measure.starts`; a player's photos: :mod:`vpcalib.measure.player`.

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

from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.batch import bucket_size, pad_array, pad_rows
from vpcalib.core.energy import N_ANGLES, N_UNKNOWNS, unpack
from vpcalib.core.hand import HandGeometry
from vpcalib.core.lm import box_lm
from vpcalib.core.solve import box_bounds
from vpcalib.measure.contact import PadContact, contact_residuals
from vpcalib.measure.inputs import PhotoInput, PhotoObs, box_diagonal_px, check_input, stack_obs
from vpcalib.measure.options import FitOptions
from vpcalib.measure.residuals import (
    landmarks_camera,
    loss_params,
    pixel_errors,
    robust_cost,
    robust_loss,
    weighted_residuals,
)
from vpcalib.measure.starts import multiview_guesses, palm_plane_poses, palm_pose_from_camera
from vpcalib.photos.camera_model import CameraModel, project_px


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


#: The final stage's robust scale is at least this times the median landmark
#: residual at its start: 4 sigma with sigma estimated robustly (the median of
#: a 2D Gaussian residual's norm is 1.1774 sigma). 4, not 2.5: a real hand's
#: misfit to the model is heavy-tailed (a thumb CMC annotated elsewhere), and
#: a fitted photo's residuals are smaller than its noise (26 unknowns), so on
#: exact synthetic landmarks the scale stays at 2.5 sigma.
ADAPTIVE_SCALE = 4.0 / 1.1774


def _lm_photo(y0, hand, obs, camera, opts: FitOptions, contact: bool, loss=None,
              pads: PadContact | None = None, lam0=None, max_steps=None):
    """One LM stage of one photo (``lam0``, ``max_steps``: traced where given, to resume a stage)."""
    lo, hi = box_bounds()
    loss = loss_params(opts) if loss is None else loss

    def resid(yy, w):
        r = weighted_residuals(yy, hand, obs, camera, opts, w, contact)
        return r if pads is None else jnp.concatenate([r, contact_residuals(yy, hand, obs, pads)])

    def cost(yy):
        c = robust_cost(yy, hand, obs, camera, opts, contact, loss)
        return c if pads is None else c + jnp.sum(contact_residuals(yy, hand, obs, pads) ** 2)

    def linearise(y):
        # IRLS: robust weights from the current errors, held fixed for the step.
        e = pixel_errors(y, hand, obs, camera, opts)
        _, w, _ = robust_loss(e, obs.visible, opts, loss)
        w = jax.lax.stop_gradient(w)
        jac = jax.jacfwd(lambda yy: resid(yy, w))(y)
        r = resid(y, w)
        return jac.T @ r, jac.T @ jac

    return box_lm(linearise, cost, y0, lo, hi,
                  max_steps=opts.max_steps if max_steps is None else max_steps, rtol=opts.rtol,
                  gtol=opts.gtol, lambda_init=opts.lambda_init if lam0 is None else lam0)


def _finish(y, c, k, done, hand, obs, camera, opts: FitOptions, loss=None) -> PhotoFit:
    lm, cam = landmarks_camera(y, hand, obs)
    px = project_px(cam, camera)
    vis = obs.visible
    err = jnp.linalg.norm(px - obs.observed_px, axis=-1) * (vis > 0)
    n_vis = jnp.sum(vis > 0)
    rms = jnp.sqrt(jnp.sum(err ** 2) / jnp.maximum(n_vis, 1))
    e = pixel_errors(y, hand, obs, camera, opts)
    _, w, s = robust_loss(e, vis, opts, loss)
    jac = jax.jacfwd(lambda yy: weighted_residuals(yy, hand, obs, camera, opts, w, False))(y)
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


@partial(jax.jit, static_argnames=("opts",))
def _stage_scale(y, obs: PhotoObs, vis, hand, camera, c2, adapt, opts: FitOptions):
    """(N,) each row's c^2 for a stage starting at ``y``: the photo's own robust scale (data: a
    new scale does not recompile), and where ``adapt`` at least :data:`ADAPTIVE_SCALE` x the
    median residual at the start (a hand the model fits only to a few px keeps its landmarks,
    while a lone wrong landmark does not move the median)."""
    def one(y, o, vis, cam):
        r = jnp.linalg.norm(pixel_errors(y, hand, replace(o, visible=vis), cam, opts), axis=-1)
        med = jnp.nanmedian(jnp.where(vis > 0, r, jnp.nan))
        c2r = c2 * o.robust_px ** 2
        return jnp.where((adapt > 0) & jnp.isfinite(med), jnp.maximum(c2r, (ADAPTIVE_SCALE * med) ** 2), c2r)

    return jax.vmap(one)(y, obs, vis, camera)


@partial(jax.jit, static_argnames=("opts", "contact", "contact_pads"))
def _lm_rows(y, lam, cap, c2, cauchy, vis, obs: PhotoObs, hand, camera, opts: FitOptions,
             contact: bool = False, contact_pads: PadContact | None = None):
    """One stage of LM for every row, at most ``cap`` (N,) steps each, from damping ``lam`` (N,):
    (y, cost, steps, converged, damping), each with a leading axis N."""
    def one(y, lam, cap, c2, vis, o, cam):
        r = _lm_photo(y, hand, replace(o, visible=vis), cam, opts, contact, (c2, cauchy), contact_pads,
                      lam0=lam, max_steps=cap)
        return r.y, r.cost, r.n_steps, r.converged, r.damping

    return jax.vmap(one)(y, lam, cap, c2, vis, obs, camera)


@partial(jax.jit, static_argnames=("opts",))
def _finish_rows(y, c, k, done, obs: PhotoObs, hand, camera, c2, cauchy, opts: FitOptions) -> PhotoFit:
    return jax.vmap(lambda y, c, k, d, o, cam, c2: _finish(y, c, k, d, hand, o, cam, opts, (c2, cauchy)))(
        y, c, k, done, obs, camera, c2)


#: A stage's LM runs in rounds: every row up to the first of these step counts in one call,
#: then the rows still going, gathered into a smaller batch (padded to a bucket size), up
#: to the next, and so on to ``FitOptions.max_steps``. A vmapped loop runs until its slowest
#: row stops, so in one call every row paid for the steps of the batch's slowest start (on
#: the 60 real guitar photos a stage takes a median 16 steps, 14 % of the rows all 40).
ROUND_STEPS = (12, 24)


def programs_compiled() -> int:
    """How many programs the per-photo fit has compiled in this process (its jitted parts)."""
    return sum(f._cache_size() for f in (_stage_scale, _lm_rows, _finish_rows))


def _rows(tree, idx, size: int):
    """Rows ``idx`` of a host pytree (leading axis), padded to ``size`` by repeating the last."""
    return jax.tree_util.tree_map(lambda x: host_array(pad_array(np.asarray(x)[idx], size)), tree)


def fit_photos(y0, obs: PhotoObs, hand: HandGeometry, camera: CameraModel,
               opts: FitOptions = FitOptions(), contact: bool = False,
               warmup_visible=None, warmup: bool = True, contact_pads: PadContact | None = None) -> PhotoFit:
    """Fit a batch of photos: a warm-up stage, then the final stage, each in rounds.

    Parameters
    ----------
    y0 : (N, 26) array
        Starting points (e.g. from :func:`initial_guesses`); N may hold several
        starts per photo (then repeat the photo's ``obs`` rows). N is the
        compiled batch size: pad it (:func:`vpcalib.core.batch.bucket_size`).
    obs : PhotoObs
        With a leading axis N.
    hand : HandGeometry
        Shared segment lengths.
    camera : CameraModel
        Shared, or with a leading axis N (one per row).
    opts : FitOptions
        Static (hashed); each row's noise and robust scale are ``obs.noise_px``
        and ``obs.robust_px`` times ``opts.sigma_px`` and ``opts.robust_scale_px``.
    contact : bool
        Also pull pressing fingertips onto the string plane (default off: the
        measured fingertip positions then come from the image alone).
    warmup_visible : (N, V, 21) array, optional
        Landmark weights for the warm-up stage only (default ``obs.visible``):
        leaving a suspect landmark out of the warm-up lets the final robust
        stage drop it instead of bending the finger towards it.
    warmup : bool or (N,) bool array
        Run the warm-up stage (default), for every row or for the rows marked.
        Off for warm starts already at a nearby optimum (the refit after the
        hand fit), where it only costs time (:data:`RESTART_WARMUP`: not for
        the second round's restarts).
    contact_pads : PadContact, optional
        Also pull the pads of the fingers ``obs.press[1:]`` onto the string plane
        ``obs.board_z_mm`` (:mod:`vpcalib.measure.contact`; default off). It is in the
        returned cost; the covariance leaves it out (landmarks and priors only).

    Returns
    -------
    PhotoFit with a leading axis N.

    Notes
    -----
    Each stage runs in rounds (:data:`ROUND_STEPS`): the rows not yet stopped after
    one, gathered into a batch of their own (padded to a bucket size), resume where
    they stopped (same iterate and damping): the same steps as one uninterrupted
    loop of ``opts.max_steps``, paid only by the rows that need them.
    """
    y = np.array(y0, float)
    n = y.shape[0]
    # host copies, for gathering the rows of the later rounds; the first round takes obs as given
    obs_h = jax.tree_util.tree_map(np.asarray, obs)
    cam_h = jax.tree_util.tree_map(np.asarray, camera)
    cam_d = camera
    if np.ndim(cam_h.k_matrix) == 2:           # one camera for the batch: one per row
        cam_h = jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (n, *np.shape(x))), cam_h)
        cam_d = jax.tree_util.tree_map(host_array, cam_h)
    (c2w, cw), (c2f, cf) = loss_params(opts, warmup=True), loss_params(opts)
    vis_final = obs_h.visible
    vis_warm = vis_final if warmup_visible is None else np.asarray(warmup_visible)
    warm_rows = np.broadcast_to(np.asarray(warmup, bool), (n,))
    stages = ([(c2w, cw, 0.0, vis_warm, np.flatnonzero(warm_rows))] if warm_rows.any() else []) + \
        [(c2f, cf, 1.0, vis_final, np.arange(n))]
    steps = np.zeros(n, int)
    for c2, cauchy, adapt, vis, rows in stages:
        vis_d = host_array(vis)
        c2_row = np.asarray(_stage_scale(host_array(y), obs, vis_d, hand, cam_d, c2, adapt, opts))
        lam = np.full(n, float(opts.lambda_init))
        k = np.zeros(n, int)
        cost, conv = np.zeros(n), np.zeros(n, bool)
        todo = rows
        for limit in [m for m in ROUND_STEPS if m < opts.max_steps] + [opts.max_steps]:
            if not todo.size:
                break
            if todo.size == n:           # every row: the batch as it came (its compiled size)
                args = (host_array(y), host_array(lam), host_array(limit - k), host_array(c2_row), cauchy,
                        vis_d, obs, hand, cam_d)
            else:
                size = bucket_size(todo.size)
                args = (*(_rows(x, todo, size) for x in (y, lam, limit - k, c2_row)), cauchy,
                        _rows(vis, todo, size), _rows(obs_h, todo, size), hand, _rows(cam_h, todo, size))
            yy, cc, kk, ok, ll = (np.asarray(a)[:todo.size] for a in
                                  _lm_rows(*args, opts, contact=contact, contact_pads=contact_pads))
            y[todo], cost[todo], lam[todo], conv[todo] = yy, cc, ll, ok
            k[todo] += kk
            todo = todo[~ok & (k[todo] < opts.max_steps)]
        steps += k
    return _finish_rows(host_array(y), host_array(cost), host_array(steps), host_array(conv), obs, hand,
                        cam_d, host_array(c2_row), cf, opts)


def fit_many(inputs: list, hand: HandGeometry, camera: CameraModel, opts: FitOptions = FitOptions(),
             y_start: list | None = None, n_starts: int = 2, recheck: bool = True,
             warmup: bool = True, contact_pads: PadContact | None = None,
             restarts: bool = True) -> list:
    """Fit photos in one batch (:func:`fit_photos`), several starts each; keep each photo's best.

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
    contact_pads : PadContact, optional
        The contact term of :mod:`vpcalib.measure.contact` (the pads of the fingers
        ``PhotoInput.press[1:]`` on the plane ``board_z_mm``); default None: off.
    restarts : bool
        With ``recheck``, in the same second-round batch: restarts from each
        photo's best fit (:func:`restart_points`: the palm nearer and farther
        along its line of sight, the fingers nearly straight, the palm in its
        mirror pose); the cheapest end is kept, as for every start.

    Returns
    -------
    list
        Per photo, a :class:`PhotoFit` of numpy arrays, or a str saying why
        the photo could not be fitted.
    """
    rows, ys, cams, owner, out = [], [], [], [], [None] * len(inputs)
    n_views = max([p.n_views for p in inputs], default=1)
    for k, p in enumerate(inputs):
        why = check_input(p)
        if why:
            out[k] = why
            continue
        cam = camera_of(p, camera)
        if y_start is not None and y_start[k] is not None:
            starts = [np.asarray(y, float) for y in np.reshape(y_start[k], (-1, N_UNKNOWNS))]
        else:
            starts = multiview_guesses(p, hand, cam)[:n_starts]
        if not starts:
            out[k] = "the palm landmarks admit no pose in front of the camera (PnP failed)"
            continue
        o = row_obs(p, n_views, opts)
        for y in starts:
            rows.append(o)
            ys.append(y)
            cams.append(cam)
            owner.append(k)
    if not rows:
        return out
    _best_of(rows, ys, [np.asarray(o.visible) for o in rows], owner, out, hand, cams, opts, warmup, contact_pads)
    for k in set(owner):
        if out[k] is None:
            out[k] = ("every start ended with the hand behind the camera or mirrored (palm seen from "
                      "the wrong side): right hand fitted as a left one, or landmarks in the wrong order?")
    out = (_recheck(inputs, out, owner, n_views, hand, camera, opts, contact_pads, restarts)
           if recheck else out)
    # a single-view input gets single-view results (no view axis)
    return [_single_view(f) if isinstance(f, PhotoFit) and p.n_views == 1 and np.ndim(p.weight) == 1
            else f for p, f in zip(inputs, out)]


def camera_of(p: PhotoInput, camera: CameraModel) -> CameraModel:
    """The photo's own camera, else the shared one."""
    return camera if p.camera is None else p.camera


def robust_scale_px_of(p: PhotoInput, opts: FitOptions) -> float:
    """The photo's robust scale (px): ``opts.robust_scale_px`` times its ``noise_scale``, or the
    hand model's own misfit (``opts.model_error_frac`` of the landmarks' box diagonal) where
    larger."""
    return max(float(opts.robust_scale_px) * float(p.noise_scale),
               float(opts.model_error_frac) * box_diagonal_px(p))


def row_obs(p: PhotoInput, n_views: int, opts: FitOptions) -> PhotoObs:
    """The photo as a :class:`PhotoObs` for :func:`fit_photos` called with :func:`static_options`
    (its noise and robust scale as data)."""
    # the errors are in units of the photo's own noise, so is its robust scale
    noise = float(p.noise_scale)
    return p.obs(n_views, noise_px=opts.sigma_px * noise,
                 robust_px=robust_scale_px_of(p, opts) / (opts.robust_scale_px * noise))


def static_options(opts: FitOptions) -> FitOptions:
    """``opts`` with the noise scale 1 (robust and warm-up scales in sigma units): the static part
    of the compiled fit, the same for every ``sigma_px``."""
    return replace(opts, sigma_px=1.0, robust_scale_px=opts.robust_scale_px / opts.sigma_px,
                   warmup_scale_px=opts.warmup_scale_px / opts.sigma_px)


def _single_view(f: PhotoFit) -> PhotoFit:
    return replace(f, landmarks_cam_mm=f.landmarks_cam_mm[0], landmarks_px=f.landmarks_px[0],
                   residuals_px=f.residuals_px[0], weights=f.weights[0])


def _recheck(inputs, out, owner, n_views, hand, camera, opts, contact_pads=None,
             restarts: bool = True):
    """Second round of :func:`fit_many` (see ``recheck`` and ``restarts`` there): one batch."""
    # A wrong landmark on a finger can be absorbed by bending the finger.
    # Second round: from the best fit, warm up again without each moving
    # landmark of the worst-fitting finger in turn (in every view); keep
    # what costs less.
    rows2, ys2, vis2, cams2, owner2, warm2 = [], [], [], [], [], []
    for k in sorted(set(owner)):
        f = out[k]
        if not isinstance(f, PhotoFit):
            continue
        o = row_obs(inputs[k], n_views, opts)
        for y in (restart_points(f.y, inputs[k], hand, camera_of(inputs[k], camera)) if restarts else []):
            rows2.append(o)
            ys2.append(y)
            vis2.append(np.asarray(o.visible))
            cams2.append(camera_of(inputs[k], camera))
            owner2.append(k)
            warm2.append(RESTART_WARMUP)
        res = np.max(f.residuals_px, axis=0)            # worst view per landmark
        chain_err = [np.sum(res[list(_CHAIN[i])] ** 2) for i in range(5)]
        worst = int(np.argmax(chain_err))
        if np.max(res[list(_CHAIN[worst])]) < robust_scale_px_of(inputs[k], opts):
            continue     # nothing suspicious on any finger
        for lm in _CHAIN[worst]:
            if np.any(f.weights[:, lm] > 0):
                v = np.asarray(o.visible).copy()
                v[:, lm] = 0.0
                rows2.append(o)
                ys2.append(f.y)
                vis2.append(v)
                cams2.append(camera_of(inputs[k], camera))
                owner2.append(k)
                warm2.append(True)          # its warm-up leaves the landmark out
    if rows2:
        _best_of(rows2, ys2, vis2, owner2, out, hand, cams2, opts, warmup=np.array(warm2), contact_pads=contact_pads)
    return out


#: Restarts of the second round (:func:`restart_points`): the palm's distance from the
#: camera times these, and every flexion (all fingers and the thumb) at this value.
#: From one view the hand's depth is pinned only by its perspective: a fit started at
#: the wrong depth ends there with its fingers bent to make up for it, or with one
#: finger bent the wrong way in depth. On 96 synthetic one-view hands with the
#: detector's noise (4.6 % of the box diagonal), 13 ended in such a costlier minimum,
#: 6-16 mm PA-MPJPE worse than the fit started at the truth; these three restarts,
#: the cheapest end kept, took the median PA-MPJPE from 9.0 to 8.2 mm (7.9 from the
#: truth). The palm's mirror pose (:func:`mirror_palm_pose`, the palm plane tilted the
#: other way about the line of sight) frees hands whose palm ended in the wrong tilt, the
#: fingers bent to make up for it (2D noise of a mean 4.6 % of the box diagonal,
#: ``bench_real.py --only-3d --hands-3d 96``): seed 0 median 8.5 -> 8.3 mm, mean 9.9 -> 9.4
#: (3 hands 22-26 mm -> 8-11); seed 1 unchanged (8.2, 9.1); the default 24 hands 8.8 -> 9.4,
#: 8.8 -> 8.9 (one hand reaches a cheaper fit further from the truth). What is left is not the
#: starts': a fit that also kept the end started at the truth wherever that end costs less
#: gives seed 0 8.4 / 9.5 mm, seed 1 8.2 / 8.7 (the cheaper minimum is often the wronger one).
RESTART_DEPTHS = (0.85, 1.15)
RESTART_FLEXION = 0.2
#: Whether the restarts run the warm-up stage (a Cauchy loss at ``FitOptions.warmup_scale_px``)
#: before the final one. Off, a batch fits 7-34 % faster (``scripts/bench_real.py
#: --only-restarts``; one photo a call no faster), but the restarts end worse: PA-MPJPE 7.56 ->
#: 7.60 mm on the bench's hands, 7.65 -> 8.04 on the held-out test's (seed 11), so it stays on.
RESTART_WARMUP = True


def restart_points(y: np.ndarray, p: PhotoInput, hand: HandGeometry, camera: CameraModel) -> list:
    """Restarts (26,) from a fit ``y`` of photo ``p``: the palm moved along the first view's
    line of sight through its origin to :data:`RESTART_DEPTHS` times its distance, angles
    kept; the angles with every flexion at :data:`RESTART_FLEXION` (abductions and the
    palm kept); and the palm in its mirror pose (:func:`mirror_palm_pose`), angles kept,
    where the first view sees at least 4 palm landmarks."""
    y = np.asarray(y, float)
    r, t = p.first_view_pose()
    out = []
    for s in RESTART_DEPTHS:
        z = y.copy()
        # palm origin in the camera: r t_palm + t; scaled along its ray, back in the neck frame
        z[N_ANGLES:N_ANGLES + 3] = r.T @ (s * (r @ y[N_ANGLES:N_ANGLES + 3] + t) - t)
        out.append(z)
    a = np.reshape(y[:N_ANGLES], (5, 4)).copy()
    a[:, 1:] = RESTART_FLEXION
    out.append(np.concatenate([np.ravel(a), y[N_ANGLES:]]))
    palm = mirror_palm_pose(y, p, hand, camera)
    if palm is not None:
        out.append(np.concatenate([y[:N_ANGLES], palm]))
    return out


def mirror_palm_pose(y: np.ndarray, p: PhotoInput, hand: HandGeometry, camera: CameraModel):
    """The palm pose (6,) of the fit ``y``'s palm plane tilted the other way about the first
    view's line of sight: of the IPPE poses of the fitted shape's palm landmarks on the
    observed ones (:func:`~vpcalib.measure.starts.palm_plane_poses`), the one whose rotation
    is farther from the fit's. None where the view sees fewer than 4 palm landmarks."""
    import cv2

    y = np.asarray(y, float)
    q = p.view(0)
    poses = palm_plane_poses(q.observed_px, q.weight, hand, camera, np.reshape(y[:N_ANGLES], (5, 4)))
    if not poses:
        return None
    r, t = p.first_view_pose()
    palms = [palm_pose_from_camera(cv2.Rodrigues(rv)[0], tv, r, t) for rv, tv in poses]
    r_fit = cv2.Rodrigues(y[N_ANGLES + 3:])[0]
    # rotation angle between the two: arccos((tr(R1^T R2) - 1) / 2), farther = smaller trace
    return min(palms, key=lambda z: np.trace(r_fit.T @ cv2.Rodrigues(z[3:])[0]))


#: The landmarks each finger's angles move (thumb MCP..tip; finger PIP..tip).
_CHAIN = ((2, 3, 4), (6, 7, 8), (10, 11, 12), (14, 15, 16), (18, 19, 20))


def _best_of(rows, ys, vis1, owner, out, hand, cams, opts, warmup=True, contact_pads=None):
    """Run the batch (``cams``: each row's camera); per photo keep the lowest cost of the
    starts that ended in front of the camera and not mirrored (also against ``out``)."""
    n = len(rows)
    size = bucket_size(n)
    rows, ys, vis1, cams = (pad_rows(x, size) for x in (rows, ys, vis1, cams))
    if np.ndim(warmup):
        warmup = np.asarray(pad_rows(list(warmup), size))
    # always one camera per row: one compiled program whether the photos share a camera or not
    camera = stack_obs(cams)
    res = fit_photos(host_array(np.stack(ys)), stack_obs(rows), hand, camera, static_options(opts),
                     warmup_visible=host_array(np.stack(vis1)), warmup=warmup, contact_pads=contact_pads)
    res = jax.tree_util.tree_map(np.asarray, res)
    cost = np.where(np.isfinite(res.cost), res.cost, np.inf)
    obs_xy = np.stack([np.asarray(o.observed_px) for o in rows])
    vis = np.stack([np.asarray(o.visible) for o in rows])
    cost = np.where(_bad_end(res.landmarks_cam_mm, res.landmarks_px, obs_xy, vis), np.inf, cost)
    owner = np.asarray(owner)
    for k in set(owner.tolist()):
        idx = np.flatnonzero(owner == k)
        b = idx[np.argmin(cost[idx])]
        if not np.isfinite(cost[b]) or (isinstance(out[k], PhotoFit) and not cost[b] < out[k].cost):
            continue
        out[k] = jax.tree_util.tree_map(lambda x: x[b], res)


#: Palm triangle (wrist, index MCP, little MCP) whose winding in the image tells a hand
#: from its mirror image.
_PALM_TRIANGLE = (0, 5, 17)


def _bad_end(cam_mm, px, obs_px, vis) -> np.ndarray:
    """(N,) bool: fits with a landmark at or behind the camera (z <= 1 mm) in a view that
    sees the hand, or whose palm triangle winds the other way round than the observed one
    (a mirrored solution: the palm seen from the wrong side)."""
    seen = np.any(vis > 0, axis=-1)                                   # (N, V)
    behind = np.any(seen & (np.min(cam_mm[..., 2], axis=-1) <= 1.0), axis=-1)
    i, j, m = _PALM_TRIANGLE

    def winding(p):
        a, b = p[..., j, :] - p[..., i, :], p[..., m, :] - p[..., i, :]
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    w_obs, w_fit = winding(obs_px), winding(px)
    tri = np.all(vis[..., list(_PALM_TRIANGLE)] > 0, axis=-1)
    # only a clearly open triangle counts (a palm seen edge-on winds either way)
    span = np.max(np.linalg.norm(obs_px[..., list(_PALM_TRIANGLE), :] - obs_px[..., :1, :], axis=-1), axis=-1)
    clear = tri & (np.abs(w_obs) > 0.1 * span ** 2)
    mirrored = np.any(clear & (np.sign(w_obs) != np.sign(w_fit)), axis=-1)
    return behind | mirrored


def inlier_rms_px(f: PhotoFit) -> float:
    """RMS residual (px) over the landmarks the fit kept (robust weight >= 0.1 of
    the largest): a dropped wrong landmark does not make a fit look poor."""
    w, r = np.ravel(f.weights), np.ravel(f.residuals_px)
    keep = w >= 0.1 * max(float(np.max(w)), 1e-12)
    return float(np.sqrt(np.mean(r[keep] ** 2))) if np.any(keep) else np.inf

