"""The press point from the FITTED hand (issue 18): detector landmarks + annotated tips ->
per-photo kinematic fit on the registered neck -> pad of each fitted distal segment.

For each registered photo:

1. the 21 landmarks of the fretting hand from the learned detector
   (:func:`vpcalib.photos.detector.detect_fretting_hand`, the neck's image box given),
   the annotated fingertip ends, where given, replacing the detected tips at
   :data:`ANNOTATED_TIP_WEIGHT`;
2. a neck -> camera pose per candidate camera (the registration's own camera and pose
   where it has one; else each of the measure stage's candidate focal lengths,
   :func:`vpcalib.measure.intrinsics.photo_cameras`, with the pose of the registered
   plane from its homography by IPPE);
3. the measure stage's per-photo fit (:func:`vpcalib.measure.photo_fit.fit_many`,
   one batched call over all photos and candidates per candidate hand size,
   :data:`HAND_LENGTHS_MM`), with the contact term (:mod:`vpcalib.measure.contact`:
   each seen fingertip's pad pulled robustly onto the registered string plane, which
   pins the depth a single view leaves free and, through the cost, picks the hand size
   and camera whose plane the hand touches); the lowest cost per photo kept; a fit
   :func:`vpcalib.measure.quality.implausible` finds implausible is dropped, one whose
   pads still lie (median) more than :data:`MAX_PAD_HEIGHT_MM` off the plane refused;
4. each finger's press point: the pad of the fitted distal segment
   (:func:`vpcalib.measure.press.pad_point_mm` on the fitted 3D tip and DIP, neck
   frame), seen from the camera and mapped onto the string plane through the
   registration (the pad's line of sight meets the plane there), and its height above
   the registered plane.

No label is used (the chord's pressed fingers are not given to the fit).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpcalib.core.hand import hand_from_length
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.contact import DIP_IDX, TIP_IDX, PadContact
from vpcalib.measure.inputs import PhotoInput
from vpcalib.measure.intrinsics import photo_cameras
from vpcalib.measure.options import FitOptions
from vpcalib.measure.photo_fit import PhotoFit, fit_many
from vpcalib.measure.press import PAD_BACK_MM, pad_point_mm
from vpcalib.measure.quality import implausible
from vpcalib.photos.camera import Camera
from vpcalib.photos.camera_model import CameraModel
from vpcalib.photos.detector import detect_fretting_hand
from vpcalib.photos.image_io import try_read_image
from vpcalib.photos.neck_pose import (
    Registration,
    board_heading_points_mm,
    board_heading_px,
    image_to_neck_mm,
    neck_mm_to_image_px,
)

#: Fit weight of an annotated fingertip end (the detector's points have weight <= 1): the
#: hand is bent to the annotated tips, the rest of it comes from the detector.
ANNOTATED_TIP_WEIGHT = 4.0
#: A fit whose pads lie (median over index..little) further than this off the registered
#: plane is refused: even with the contact term the hand went through the board or floats
#: above it, its depth is not pinned and its distal segments cannot be trusted. Without the
#: contact term the fits of the 60 real photos put the pads -110..+86 mm off the plane (20 mm
#: was then chosen); with it 10 mm was chosen among 5 / 10 / 20 / none on the even-numbered
#: photos (the same decode agreement as 5 mm, with twice the photos; docs/neck.md).
MAX_PAD_HEIGHT_MM = 10.0
#: How a fitted hand's press point is taken (:meth:`FittedPress.pads_mm`): ``along`` was chosen
#: over ``sight`` on the even-numbered real photos (22/29 vs 20/29 chord sets with the decode;
#: back offsets 2/3/5/7/9 mm tried, 3 mm best for both; docs/neck.md).
FITTED_MODE = "along"
#: The contact term of the fit (:mod:`vpcalib.measure.contact`): every seen fingertip's pad pulled
#: onto the registered string plane, robustly (a lifted finger floats).
CONTACT = PadContact()
#: Candidate hand lengths (wrist crease to middle tip, mm) of :func:`fit_hands`: the one scale a
#: single view cannot give; with the contact term the cost tells them apart (docs/neck.md: 20
#: of the 60 real photos pass the 10 mm gate with these three, 16 with 185 mm alone).
HAND_LENGTHS_MM = (165.0, 185.0, 205.0)
#: Fit settings: sigma 1 px, as ``vpcalib measure`` had before its per-photo detector noise
#: (1.3 % of the hand's size). With that noise here the opt-in fitted press got worse on the 60
#: real photos: chord sets 42 -> 39 of 59 with the decode, fewer hands kept (under 17), so it
#: stays at 1 px (test_locate_press_from_the_fitted_hand).
FIT_OPTIONS = FitOptions(sigma_px=1.0, robust_scale_px=2.5, warmup_scale_px=8.0)


@dataclass(frozen=True)
class FittedPress:
    """One photo's fitted hand, placed on the registered neck.

    Attributes
    ----------
    landmarks_mm : (21, 3) ndarray  fitted landmarks, neck frame of the registered plane (z = 0), mm
    R, t_mm : (3, 3), (3,) ndarray  neck -> camera pose of that frame
    camera : Camera                 the chosen candidate camera
    reg : Registration              the photo's registration
    reproj_rms_px : float           the fit's RMS over its landmarks, px
    """

    landmarks_mm: np.ndarray
    R: np.ndarray
    t_mm: np.ndarray
    camera: Camera
    reg: Registration
    reproj_rms_px: float

    @property
    def focal_px(self) -> float:
        return float(self.camera.K[0, 0])

    def _plane_mm(self, pts_mm) -> np.ndarray:
        """Neck-frame points (N, 3) mm -> where their lines of sight meet the registered plane (N, 2) mm."""
        import cv2

        cam = self.camera
        px = cv2.projectPoints(np.asarray(pts_mm, float) @ self.R.T + self.t_mm, np.zeros(3), np.zeros(3),
                               cam.K, cam.dist)[0].reshape(-1, 2)
        return image_to_neck_mm(px, self.reg)

    def pads_mm(self, back_mm: float = PAD_BACK_MM, mode: str = FITTED_MODE) -> np.ndarray:
        """(4, 2) string-plane press points of index..little, mm.

        ``sight``: the pad of the fitted distal segment (:func:`pad_point_mm`, ``back_mm``
        from the fitted tip towards the fitted DIP, in 3D) where its line of sight meets
        the registered plane; ``along``: the fitted tip's line of sight on the plane,
        moved ``back_mm`` along the fitted distal segment's direction on the plane.
        """
        lm = np.asarray(self.landmarks_mm, float)
        tip, dip = lm[list(TIP_IDX)], lm[list(DIP_IDX)]
        if mode == "sight":
            return self._plane_mm(pad_point_mm(tip, dip, back_mm))
        if mode == "along":
            d = dip[:, :2] - tip[:, :2]
            d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            return self._plane_mm(tip) + back_mm * d
        raise ValueError(f"mode must be 'sight' or 'along', got {mode!r}")

    def pad_height_mm(self, back_mm: float = PAD_BACK_MM) -> np.ndarray:
        """(4,) height of each fitted pad above the registered plane, mm (monocular depth: loose)."""
        lm = np.asarray(self.landmarks_mm, float)
        return pad_point_mm(lm[list(TIP_IDX)], lm[list(DIP_IDX)], back_mm)[:, 2]


def neck_box_px(reg: Registration, neck: NeckGeometry, n_frets: int = 12) -> tuple | None:
    """``(x0, y0, x1, y1)`` px of the fingerboard up to fret ``n_frets`` (15 mm margin),
    through the registration (raw pixels; None where it does not map)."""
    x_end = float(neck.fret_x(n_frets))
    mm = np.array([[x, s * (float(neck.half_width(x)) + 15.0)] for x in (-15.0, x_end) for s in (-1, 1)])
    uv = neck_mm_to_image_px(mm, reg)
    if not np.all(np.isfinite(uv)):
        return None
    return (*uv.min(0), *uv.max(0))


def plane_pose(reg: Registration, neck: NeckGeometry, camera: Camera):
    """(R (3, 3), t (3,) mm) neck -> camera of the registered plane (z = 0) for ``camera``,
    by IPPE on a grid of board points mapped through the registration; None when it fails
    or puts the camera behind the board."""
    import cv2

    if reg.pose is not None and reg.camera is camera:
        return reg.pose.R, np.asarray(reg.pose.tvec_mm, float)
    xs = [float(neck.fret_x(n)) for n in range(0, 8)]
    mm = np.array([[x, s * float(neck.half_width(x))] for x in xs for s in (-1.0, -0.3, 0.3, 1.0)])
    uv = neck_mm_to_image_px(mm, reg)
    obj = np.column_stack([mm, np.zeros(len(mm))])
    try:
        ok, rv, tv = cv2.solvePnP(obj, uv, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return None
    if not ok:
        return None
    R = cv2.Rodrigues(rv)[0]
    t = np.asarray(tv, float).ravel()
    if (-R.T @ t)[2] <= 0:                    # the camera must look at the string side
        return None
    return R, t


def neck_heading_px(reg: Registration, neck: NeckGeometry) -> tuple | None:
    """:func:`~vpcalib.photos.neck_pose.board_heading_px` through the registration; None where
    it does not map."""
    return board_heading_px(*neck_mm_to_image_px(board_heading_points_mm(neck), reg))


def _landmarks(img, reg, neck, tips_px, detector):
    """(xy (21, 2), weight (21,)) of the fretting hand, or None where no hand is found."""
    det = detect_fretting_hand(img, detector, neck_box_px=neck_box_px(reg, neck),
                               neck_heading_px=neck_heading_px(reg, neck))
    if det is None:
        return None
    xy = np.array(det.landmarks.xy_px, float)
    w = np.array(det.landmarks.weight, float)
    tips = np.asarray(tips_px, float).reshape(4, 2)
    for k, i in enumerate(TIP_IDX):
        if np.all(np.isfinite(tips[k])):
            xy[i], w[i] = tips[k], ANNOTATED_TIP_WEIGHT
    w = np.where(np.all(np.isfinite(xy), axis=1), w, 0.0)
    return xy, w


def hand_inputs(folder, regs: dict, tips: dict, neck: NeckGeometry, *, detector=None) -> tuple:
    """The fit's inputs of each registered photo with tips: the detector's landmarks (annotated tips
    replacing the detected ones) on each candidate camera's pose of the registered plane.

    Returns
    -------
    (why, rows, owner)
        ``why``: image name -> str for the photos that give no input; ``rows``: list of
        :class:`PhotoInput` (``press`` 1.0 for each finger index..little whose tip is given,
        the contact term's fingers; plane at z = 0); ``owner``: per row (name, camera, (R, t)).
    """
    folder = Path(folder)
    out, rows, owner = {}, [], []
    for name, reg in regs.items():
        if not isinstance(reg, Registration) or name not in tips:
            continue
        img, why = try_read_image(folder / name)
        if img is None:
            out[name] = why
            continue
        lm = _landmarks(img, reg, neck, tips[name], detector)
        if lm is None:
            out[name] = "no hand found by the hand detector"
            continue
        press = np.concatenate([[0.0], (lm[1][list(TIP_IDX)] > 0).astype(float)])
        size = (img.shape[1], img.shape[0])
        cams = [reg.camera] if reg.camera is not None else photo_cameras(folder / name, size)[0]
        n0 = len(rows)
        for cam in cams:
            pose = plane_pose(reg, neck, cam)
            if pose is None:
                continue
            rows.append(PhotoInput(lm[0], lm[1], pose[0], pose[1], press, 0.0, CameraModel.from_camera(cam)))
            owner.append((name, cam, pose))
        if len(rows) == n0:
            out[name] = "no camera pose of the registered plane"
    return out, rows, owner


def fit_hands(why: dict, rows: list, owner: list, regs: dict, *, opts: FitOptions = FIT_OPTIONS,
              contact: PadContact | None = CONTACT, max_height_mm: float = MAX_PAD_HEIGHT_MM,
              hand_lengths_mm=HAND_LENGTHS_MM) -> dict:
    """Fit :func:`hand_inputs`' rows in one batched call; per photo its :class:`FittedPress` or why not.

    The lowest cost over a photo's candidate cameras is kept (with ``contact``, that cost
    includes the pads' distance to each camera's plane, so it also picks the camera whose
    plane the hand touches); a fit whose pads (median) still lie further than
    ``max_height_mm`` off the plane is refused with the height.
    """
    out = dict(why)
    best = {}
    for length in (hand_lengths_mm if rows else ()):
        # the hand's size is the one scale the photo cannot give: each candidate is one more
        # batched call of the same compiled fit (the hand is data), the contact picks among them
        fits = fit_many(rows, hand_from_length(length), rows[0].camera, opts, n_starts=2, recheck=False,
                        contact_pads=contact)
        for p, f, (name, cam, pose) in zip(rows, fits, owner):
            if not isinstance(f, PhotoFit) or implausible(f, p, opts):
                continue
            if name not in best or float(f.cost) < float(best[name][0].cost):
                best[name] = (f, cam, pose)
    for name in dict.fromkeys(o[0] for o in owner):   # in the photos' order (a set's is per process)
        if name in out:
            continue
        if name not in best:
            out[name] = "no plausible hand fit"
            continue
        f, cam, (R, t) = best[name]
        fp = FittedPress(np.asarray(f.landmarks_mm, float), R, t, cam, regs[name], float(f.reproj_rms_px))
        h = float(np.median(fp.pad_height_mm()))
        out[name] = fp if abs(h) <= max_height_mm else (
            f"the fitted hand's pads lie {h:+.1f} mm off the string plane (more than {max_height_mm:g} mm "
            "with the contact term: its depth is not pinned)")
    return out


def fitted_press_points(folder, regs: dict, tips: dict, neck: NeckGeometry, *, detector=None,
                        opts: FitOptions = FIT_OPTIONS, max_height_mm: float = MAX_PAD_HEIGHT_MM,
                        contact: PadContact | None = CONTACT) -> dict:
    """Per photo, its :class:`FittedPress` or a str saying why no hand could be fitted.

    Parameters
    ----------
    folder : path
        The photos.
    regs : dict
        Image name -> :class:`Registration` (other values are skipped).
    tips : dict
        Image name -> (4, 2) annotated fingertip ends px (NaN = not given).
    neck : NeckGeometry
    detector : HandDetector, optional
        Default :func:`vpcalib.photos.detector.default_detectors`.
    opts : FitOptions
    max_height_mm : float
        Refuse a fit whose pads lie (median) further off the plane (:data:`MAX_PAD_HEIGHT_MM`).
    contact : PadContact or None
        The contact term (:mod:`vpcalib.measure.contact`, default :data:`CONTACT`); None: the
        fit without it (reprojection only).

    Returns
    -------
    dict
        Image name -> FittedPress or str.
    """
    why, rows, owner = hand_inputs(folder, regs, tips, neck, detector=detector)
    return fit_hands(why, rows, owner, regs, opts=opts, contact=contact, max_height_mm=max_height_mm)
