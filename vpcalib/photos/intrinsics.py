"""Intrinsics that know when they do not know: uncertainty, model choice, refusal.

A ChArUco calibration from few views can return a focal length far off with
a reprojection RMS as good as the right answer (focal length, distortion and
the views' distances trade off). This module makes that visible:

* :func:`fit_model` runs ``cv2.calibrateCameraExtended`` and keeps each
  intrinsic's standard deviation (OpenCV's, from the Jacobian scaled by the
  residual variance);
* :func:`held_out_rms` is the leave-one-view-out reprojection RMS: calibrate on
  all views but one, find that view's pose with the result, measure its error.
  A distortion model that over- or under-fits shows it here, not in the RMS;
* :func:`choose_model` picks the distortion model with the lowest held-out
  RMS (a richer model must beat a simpler one by :data:`RICHER_MUST_WIN`);
* :func:`pinning` says whether the focal length and principal point are pinned
  (relative standard deviation of fx, fy at most :data:`MAX_REL_STD_F`, i.e.
  the 2-sigma interval within about 1 %; of cx, cy at most
  :data:`MAX_REL_STD_C` of the image size; the candidate models agree on fx
  within :data:`MAX_MODEL_SPREAD`), and if not, how many more views at which
  angles would pin them (:func:`advice`).

Distortion models (OpenCV names): ``"k3=0"`` = (k1, k2, p1, p2) with k3 fixed
at 0; ``"k3"`` = all five (k1, k2, p1, p2, k3).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Distortion models tried, simplest first.
MODELS = ("k3=0", "k3")
#: A richer model is chosen only if its held-out RMS is below this fraction of the simpler one's.
RICHER_MUST_WIN = 0.95
#: fx, fy pinned when their standard deviation is at most this fraction (2 sigma ~ 1 %).
MAX_REL_STD_F = 0.005
#: cx, cy pinned when their standard deviation is at most this fraction of the image width/height.
MAX_REL_STD_C = 0.01
#: Candidate models that fit about as well (held-out RMS within 1/RICHER_MUST_WIN... 1.5x)
#: must agree on fx within this fraction, or the data cannot tell the focal length.
MAX_MODEL_SPREAD = 0.01
#: Names of OpenCV's stdDeviationsIntrinsics entries kept.
STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
#: A view tilted by more than this (deg) about an axis covers that direction.
TILT_DEG = 20.0


def model_flags(name: str) -> int:
    """OpenCV calibration flags of a distortion model name (see module doc)."""
    import cv2

    if name == "k3=0":
        return cv2.CALIB_FIX_K3
    if name == "k3":
        return 0
    raise ValueError(f"unknown distortion model {name!r}; use one of {MODELS}")


@dataclass(frozen=True)
class ModelFit:
    """One distortion model fitted to all views.

    Attributes
    ----------
    name : str
    K : ndarray (3, 3) px
    dist : ndarray (5,)
    rms_px : float
        Overall reprojection RMS, px.
    std : dict
        Standard deviation of fx, fy, cx, cy (px) and k1, k2, p1, p2, k3.
    rvecs, tvecs : tuple of ndarray (3,)
        Board -> camera pose of each view (rad, board units).
    view_rms_px : tuple of float
        Per-view RMS, px.
    held_out_rms_px : float or None
        Leave-one-view-out RMS (None with fewer than 4 views).
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    std: dict
    rvecs: tuple
    tvecs: tuple
    view_rms_px: tuple
    held_out_rms_px: float | None = None

    def summary(self) -> dict:
        """JSON-ready: fx, held-out RMS, RMS."""
        d = {"fx": float(self.K[0, 0]), "rms_px": float(self.rms_px)}
        if self.held_out_rms_px is not None:
            d["held_out_rms_px"] = float(self.held_out_rms_px)
        return d


def _rms(obj, img, r, t, K, dist) -> float:
    import cv2

    proj, _ = cv2.projectPoints(np.asarray(obj, float), r, t, K, dist)
    e = proj.reshape(-1, 2) - np.asarray(img, float).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(e * e, 1))))


def fit_model(obj_pts, img_pts, size, name: str) -> ModelFit:
    """``cv2.calibrateCameraExtended`` with one distortion model.

    Parameters
    ----------
    obj_pts : list of ndarray (N_i, 3) float32
        Board points of each view (board frame).
    img_pts : list of ndarray (N_i, 2) float32
        Their pixels, OpenCV (x, y).
    size : (width, height) px
    name : str
        A model of :data:`MODELS`.
    """
    import cv2

    out = cv2.calibrateCameraExtended(list(obj_pts), list(img_pts), tuple(size), None, None,
                                      flags=model_flags(name))
    rms, K, dist, rvecs, tvecs, std_in = out[:6]
    dist = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()[:5]
    std_in = np.asarray(std_in, float).ravel()
    std = {n: float(std_in[k]) for k, n in enumerate(STD_NAMES) if k < std_in.size}
    rv = tuple(np.asarray(r, float).ravel() for r in rvecs)
    tv = tuple(np.asarray(t, float).ravel() for t in tvecs)
    per = tuple(_rms(o, i, r, t, K, dist) for o, i, r, t in zip(obj_pts, img_pts, rv, tv))
    return ModelFit(name, np.asarray(K, float), dist, float(rms), std, rv, tv, per)


def held_out_rms(obj_pts, img_pts, size, name: str) -> float | None:
    """Leave-one-view-out reprojection RMS, px (None with fewer than 4 views).

    Each view in turn is left out; the camera is calibrated on the others and
    the left-out view's pose is found with it (``solvePnP``, which absorbs
    the 6 pose parameters but not a wrong focal length or distortion).
    """
    import cv2

    n = len(obj_pts)
    if n < 4:
        return None
    sq, cnt = 0.0, 0
    for j in range(n):
        o = [obj_pts[k] for k in range(n) if k != j]
        i = [img_pts[k] for k in range(n) if k != j]
        try:
            _, K, dist, _, _ = cv2.calibrateCamera(o, i, tuple(size), None, None, flags=model_flags(name))
            ok, r, t = cv2.solvePnP(np.asarray(obj_pts[j], float), np.asarray(img_pts[j], float), K, dist,
                                    flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error:
            return float("inf")
        if not ok:
            return float("inf")
        e = _rms(obj_pts[j], img_pts[j], r, t, K, dist)
        sq += e * e * len(obj_pts[j])
        cnt += len(obj_pts[j])
    return float(np.sqrt(sq / cnt))


def fit_models(obj_pts, img_pts, size, models=MODELS) -> list:
    """:func:`fit_model` with :func:`held_out_rms` for each model name."""
    out = []
    for name in models:
        f = fit_model(obj_pts, img_pts, size, name)
        h = held_out_rms(obj_pts, img_pts, size, name)
        out.append(ModelFit(f.name, f.K, f.dist, f.rms_px, f.std, f.rvecs, f.tvecs, f.view_rms_px, h))
    return out


def choose_model(fits: list) -> tuple:
    """The model to keep: (ModelFit, reason str).

    The lowest held-out RMS wins, a richer model (later in the list) only by
    beating the simpler one's by the factor :data:`RICHER_MUST_WIN`; without
    held-out errors (3 views) the simplest model is kept.
    """
    best = fits[0]
    if best.held_out_rms_px is None:
        return best, "3 views: no held-out check, simplest model kept"
    for f in fits[1:]:
        if f.held_out_rms_px is not None and f.held_out_rms_px < RICHER_MUST_WIN * best.held_out_rms_px:
            best = f
    parts = ", ".join(f"{f.name} {f.held_out_rms_px:.3f}" for f in fits)
    return best, f"lowest leave-one-view-out RMS (px: {parts})"


def pinning(chosen: ModelFit, fits: list, size) -> list:
    """Why the intrinsics are NOT pinned: a list of short reasons (empty = pinned)."""
    W, H = float(size[0]), float(size[1])
    why = []
    for n in ("fx", "fy"):
        rel = chosen.std.get(n, np.inf) / chosen.K[0 if n == "fx" else 1, 0 if n == "fx" else 1]
        if not rel <= MAX_REL_STD_F:
            why.append(f"{n} uncertain by {100 * rel:.1f} % (1 sigma; need <= {100 * MAX_REL_STD_F:.1f} %)")
    for n, full in (("cx", W), ("cy", H)):
        s = chosen.std.get(n, np.inf)
        if not s <= MAX_REL_STD_C * full:
            why.append(f"{n} uncertain by {s:.1f} px (need <= {MAX_REL_STD_C * full:.1f} px)")
    ref = chosen.held_out_rms_px
    if ref is not None:
        for f in fits:
            if f is chosen or f.held_out_rms_px is None or f.held_out_rms_px > 1.5 * ref:
                continue
            spread = abs(f.K[0, 0] / chosen.K[0, 0] - 1.0)
            if spread > MAX_MODEL_SPREAD:
                why.append(f"distortion models {chosen.name} and {f.name} fit about as well but their fx "
                           f"differ by {100 * spread:.1f} %")
    return why


def _tilts_deg(rvecs) -> np.ndarray:
    """(n, 2) board tilt about the camera's x (top/bottom) and y (left/right) axes, deg."""
    import cv2

    out = []
    for r in rvecs:
        nrm = cv2.Rodrigues(np.asarray(r, float).reshape(3, 1))[0][:, 2]   # board normal, camera frame
        nrm = nrm if nrm[2] > 0 else -nrm
        out.append([np.degrees(np.arctan2(nrm[1], nrm[2])), np.degrees(np.arctan2(nrm[0], nrm[2]))])
    return np.asarray(out).reshape(-1, 2)


def advice(chosen: ModelFit, img_pts, size) -> str:
    """How many more views, at which angles, would pin the intrinsics (one sentence)."""
    n = len(chosen.rvecs)
    rel = max(chosen.std.get("fx", np.inf) / chosen.K[0, 0], chosen.std.get("fy", np.inf) / chosen.K[1, 1])
    # The standard deviation falls about as 1/sqrt(views) for views like these.
    need = int(np.ceil(n * (rel / MAX_REL_STD_F) ** 2)) if np.isfinite(rel) else 2 * n
    more = int(np.clip(need - n, 2, 30))
    tl = _tilts_deg(chosen.rvecs)
    angles = []
    if not np.any(tl[:, 0] > TILT_DEG):
        angles.append("top edge tilted away")
    if not np.any(tl[:, 0] < -TILT_DEG):
        angles.append("bottom edge tilted away")
    if not np.any(tl[:, 1] > TILT_DEG):
        angles.append("left edge tilted away")
    if not np.any(tl[:, 1] < -TILT_DEG):
        angles.append("right edge tilted away")
    W, H = float(size[0]), float(size[1])
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in img_pts])
    r = np.hypot((pts[:, 0] - W / 2) / (W / 2), (pts[:, 1] - H / 2) / (H / 2))
    if np.quantile(r, 0.98) < 0.8 * np.sqrt(2):
        angles.append("board reaching into the image corners")
    how = ", ".join(angles) if angles else f"varied tilts of {TILT_DEG:.0f}-45 deg"
    return f"add about {more} more board views ({how})"
