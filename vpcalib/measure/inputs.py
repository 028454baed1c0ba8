"""What the fit is given: one photo's landmarks and neck pose (:class:`PhotoInput`,
numpy) and its array form under jit (:class:`PhotoObs`, a pytree)."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.errors import InputError
from vpcalib.core.hand import N_LANDMARKS
from vpcalib.photos.camera_model import CameraModel

#: Fewest landmarks a photo needs.
MIN_LANDMARKS = 6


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
    noise_px : () array           this photo's landmark noise as a multiple of ``FitOptions.sigma_px``
                                  (data, not a static option: a new noise level does not recompile)
    robust_px : () array          this photo's robust (and warm-up) scale as a multiple of
                                  ``FitOptions.robust_scale_px`` times ``noise_px`` (the errors
                                  are in units of the photo's noise): at least the hand model's own
                                  misfit (``FitOptions.model_error_frac``), so that landmarks of a
                                  real hand the model cannot fit exactly are not dropped
    prior_w : () array            this photo's weight of the angle prior: 1 / its ``prior_scale``
    """

    observed_px: jax.Array
    visible: jax.Array
    r_nc: jax.Array
    t_nc_mm: jax.Array
    press: jax.Array
    board_z_mm: jax.Array
    noise_px: jax.Array = 1.0
    robust_px: jax.Array = 1.0
    prior_w: jax.Array = 1.0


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
    camera : CameraModel or None    this photo's camera (another image size, mirrored); None: the
                                    camera given to :func:`fit_many`
    mirrored : bool                 the image x axis was mirrored (a right hand fitted as the
                                    model's left one, :func:`mirrored_input`)
    noise_scale : float             this photo's landmark noise as a multiple of
                                    ``FitOptions.sigma_px`` (a detector's error grows with the
                                    hand's size in pixels: ``vpcalib measure`` without
                                    ``--sigma-px``); its robust scale scales with it
    prior_scale : float             the sigma of this photo's angle prior as a multiple of
                                    ``FitOptions.prior_sigma`` (data, as ``noise_scale``:
                                    ``vpcalib measure`` tightens it for detector landmarks)
    """

    observed_px: np.ndarray
    weight: np.ndarray
    r_nc: np.ndarray | None = None
    t_nc_mm: np.ndarray | None = None
    press: np.ndarray = None
    board_z_mm: float = 0.0
    camera: CameraModel | None = None
    mirrored: bool = False
    noise_scale: float = 1.0
    prior_scale: float = 1.0

    def __post_init__(self):
        for name in ("noise_scale", "prior_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"PhotoInput.{name} must be a positive number, not {v!r}")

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

    def first_view_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The first view's neck->camera pose ``(r (3, 3), t_mm (3,))``; identity and zero
        without a neck (the fit is then in the camera frame)."""
        r = np.eye(3) if self.r_nc is None else np.reshape(np.asarray(self.r_nc, float), (-1, 3, 3))[0]
        t = np.zeros(3) if self.t_nc_mm is None else np.reshape(np.asarray(self.t_nc_mm, float), (-1, 3))[0]
        return r, t

    def obs(self, n_views: int | None = None, noise_px: float = 1.0, robust_px: float = 1.0) -> PhotoObs:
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
        # host_array: jnp.asarray of NumPy compiles a small program per shape (docs/speed.md)
        return PhotoObs(observed_px=host_array(xy), visible=host_array(w), r_nc=host_array(r),
                        t_nc_mm=host_array(t),
                        press=host_array(np.zeros(5) if self.press is None else self.press, dtype=float),
                        board_z_mm=host_array(float(self.board_z_mm)), noise_px=host_array(float(noise_px)),
                        robust_px=host_array(float(robust_px)), prior_w=host_array(1.0 / float(self.prior_scale)))


def check_input(p: PhotoInput) -> str:
    """Why a photo cannot be fitted ('' when it can)."""
    w = np.asarray(p.weight)
    n = int(np.sum(w > 0))
    if n == 0:
        return "no hand landmarks found (no hand in the photo, or no markers on it)"
    if n < MIN_LANDMARKS:
        return f"only {n} hand landmarks found (need at least {MIN_LANDMARKS})"
    return ""


def stack_obs(items):
    """Stack pytrees (PhotoObs, PhotoFit) along a new leading axis."""
    def stack(*xs):
        # host data is stacked on the host and sent once: jnp.stack compiles a
        # program per leaf shape and batch size (24 in the full demo)
        if any(isinstance(x, jax.core.Tracer) for x in xs):
            return jnp.stack(xs)
        return host_array(np.stack([np.asarray(x) for x in xs]))

    return jax.tree_util.tree_map(stack, *items)



def points_box_diagonal_px(xy_px, weight=None) -> float | None:
    """Diagonal (px) of the box around the points seen: ``xy_px`` (..., 2), those finite and
    (where ``weight`` is given, same leading shape) of weight > 0; None for fewer than 2."""
    xy = np.asarray(xy_px, float).reshape(-1, 2)
    seen = np.all(np.isfinite(xy), axis=1)
    if weight is not None:
        seen &= np.asarray(weight, float).ravel() > 0
    pts = xy[seen]
    return float(np.linalg.norm(np.ptp(pts, axis=0))) if len(pts) >= 2 else None


def box_diagonal_px(p: PhotoInput) -> float:
    """Diagonal (px) of the box around the landmarks seen (all views): the hand's size in the image."""
    d = points_box_diagonal_px(p.observed_px, p.weight)
    return 0.0 if d is None else d


#: All landmarks within this of the origin, on an image this many times larger: normalised
#: coordinates (MediaPipe's [0, 1] output) mistaken for pixels.
NORMALISED_MAX = 1.5
NORMALISED_IMAGE_MIN_PX = 16


def check_pixel_coordinates(xy_px, weight, image_size, where: str = "") -> None:
    """Refuse landmarks in normalised [0, 1] coordinates instead of pixels.

    Raises
    ------
    InputError
        When every landmark seen lies within [0, 1.5] px while the image is
        at least 16 px a side: fitted as pixels, such a hand would sit tens
        of metres away.
    """
    w = np.asarray(weight, float).reshape(-1)
    xy = np.asarray(xy_px, float).reshape(-1, 2)[w > 0]
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) and min(image_size) >= NORMALISED_IMAGE_MIN_PX and np.all(np.abs(xy) <= NORMALISED_MAX):
        raise InputError(f"{where + ': ' if where else ''}all {len(xy)} landmarks lie within "
                         f"[0, {NORMALISED_MAX:g}] on a {int(image_size[0])}x{int(image_size[1])} px image: "
                         "normalised coordinates, not pixels",
                         fix="multiply x by the image width and y by its height (OpenCV pixel coordinates)")


def mirror_camera(camera: CameraModel) -> CameraModel:
    """The camera of the x-mirrored image ``u' = 2 cx - u``: skew and tangential p2 change sign
    (the rest of OpenCV's model is even in x)."""
    k = np.asarray(camera.k_matrix, float).copy()
    d = np.asarray(camera.dist, float).copy()
    k[0, 1] = -k[0, 1]
    d[3] = -d[3]
    return CameraModel(k_matrix=host_array(k), dist=host_array(d))


def mirrored_input(p: PhotoInput, camera: CameraModel) -> PhotoInput:
    """A right hand as the model's left one: image x mirrored about the principal point.

    The mirror image of a right hand is a left hand; it is fitted in the
    mirrored camera (:func:`mirror_camera`) and its angles are the right
    hand's. Only without a neck (the palm pose is then in the mirrored camera
    frame, x negated): a mirrored neck would be a left-handed guitar, which
    the neck model does not describe.

    Raises
    ------
    ValueError
        For an input with a known neck pose.
    """
    if p.neck_known:
        raise ValueError("a right hand can be mirrored only without a neck pose (left-handed guitars "
                         "are not modelled)")
    cam = p.camera if p.camera is not None else camera
    cx = float(np.asarray(cam.k_matrix)[0, 2])
    xy = np.asarray(p.observed_px, float).copy()
    xy[..., 0] = 2 * cx - xy[..., 0]
    return replace(p, observed_px=xy, camera=mirror_camera(cam), mirrored=not p.mirrored)
