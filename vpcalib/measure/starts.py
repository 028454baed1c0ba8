"""Starting points of the per-photo fit: palm pose by PnP, times starting shapes."""
from __future__ import annotations

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.energy import pack
from vpcalib.core.hand import N_LANDMARKS, R_NOMINAL, HandGeometry, landmarks_palm
from vpcalib.measure.inputs import MIN_LANDMARKS, PhotoInput
from vpcalib.photos.camera_model import CameraModel

#: Landmarks fixed in the palm frame (wrist and the four finger MCPs are
#: coplanar, p = 0): the pose initialisation uses them.
PALM_PLANE_LANDMARKS = (0, 5, 9, 13, 17)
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


def _in_front(rv, tv) -> bool:
    return bool(np.all(np.isfinite(rv)) and np.all(np.isfinite(tv)) and np.ravel(tv)[2] > 0)


def palm_plane_poses(observed_px, visible, hand: HandGeometry, camera: CameraModel,
                     a: np.ndarray) -> list:
    """The palm->camera poses ``(rvec, tvec)`` in front of the camera that fit the palm plane
    landmarks of the shape ``a`` (5, 4) to ``observed_px``: ``cv2.solvePnPGeneric`` (IPPE),
    which gives a plane's pose and its mirror ambiguity (the plane tilted the other way
    about the line of sight), best first. Empty with fewer than 4 palm landmarks seen."""
    import cv2

    idx = [i for i in PALM_PLANE_LANDMARKS if visible[i] > 0]
    if len(idx) < 4:
        return []
    obj = np.asarray(_palm_points(jnp.asarray(a, float), hand))[idx]
    img = np.asarray(observed_px, float)[idx]
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, np.asarray(camera.k_matrix),
                                                 np.asarray(camera.dist), flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return []
    return [(rv, tv) for rv, tv in zip(rvecs[:n], tvecs[:n]) if _in_front(rv, tv)]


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
    With fewer than 4 palm landmarks, or fewer than two IPPE poses in front of
    the camera (a pose behind it is rejected), ``cv2.solvePnP`` (SQPNP) on
    every landmark seen, the hand in each starting shape, adds a pose.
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
    poses = palm_plane_poses(observed_px, visible, hand, camera, np.full((5, 4), 0.5))
    if len(poses) < 2:
        # Too few palm points, or a palm pose behind the camera (a near-degenerate
        # palm, a hand of other proportions): a rough pose from every landmark seen,
        # on the hand in its starting shape (the fit then corrects shape and pose).
        vis = [i for i in range(N_LANDMARKS) if visible[i] > 0]
        if len(vis) >= MIN_LANDMARKS:
            img = np.asarray(observed_px, float)[vis]
            for s in start_angles:
                obj = np.asarray(_palm_points(jnp.asarray(start_a(s)), hand))[vis]
                try:
                    ok, rv, tv = cv2.solvePnP(obj, img, k, d, flags=cv2.SOLVEPNP_SQPNP)
                except cv2.error:
                    ok = False
                if ok and _in_front(rv, tv):
                    poses.append((rv, tv))
    out = []
    for rv, tv in poses:
        r_cp, _ = cv2.Rodrigues(rv)
        palm = palm_pose_from_camera(r_cp, tv, r_nc, t_nc_mm)
        for s in start_angles:
            out.append(np.asarray(pack(jnp.asarray(start_a(s)), jnp.asarray(palm))))
    return out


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

