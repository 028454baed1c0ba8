"""The measurement stage: photos -> per-photo joint angles.

* ``options``    the fit's hyperparameters (``FitOptions``)
* ``inputs``     one photo's landmarks and neck pose (``PhotoInput``, ``PhotoObs``)
* ``residuals``  model landmarks, pixel errors, robust loss, priors
* ``starts``     starting points (PnP palm poses)
* ``photo_fit``  the per-photo kinematic fit (``fit_photos``, ``fit_many``)
* ``hand_fit``   segment lengths jointly over photos (``fit_hand``)
* ``player``     all photos of one player (``fit_player``)
* ``intrinsics``  each photo's camera: calibration scaled, EXIF, or a fitted focal length
* ``quality``    whether a fit is plausible (``implausible``)
* ``locate``     fingertips -> (string, fret) with a confidence (``locate_folder``)
* ``press``      the press point: the pad of the distal segment
* ``contact``    pads on the string plane: the fit's contact term (``PadContact``)
* ``fitted_press`` the press point from the hand fitted to a photo (``fitted_press_points``)
* ``folder``     a folder of photos -> ``measurements.json`` (``measure_folder``)
* ``tip_agreement``  fingertips vs annotated ones, in local fret spacings (``TipAgreement``)
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "FitOptions": "options",
    "PhotoInput": "inputs",
    "PhotoObs": "inputs",
    "check_input": "inputs",
    "check_pixel_coordinates": "inputs",
    "mirrored_input": "inputs",
    "choose_cameras": "intrinsics",
    "photo_cameras": "intrinsics",
    "implausible": "quality",
    "landmarks_camera": "residuals",
    "scaled_hand": "residuals",
    "initial_guesses": "starts",
    "multiview_guesses": "starts",
    "palm_pose_from_camera": "starts",
    "PhotoFit": "photo_fit",
    "fit_many": "photo_fit",
    "fit_photos": "photo_fit",
    "inlier_rms_px": "photo_fit",
    "HandFit": "hand_fit",
    "fit_hand": "hand_fit",
    "PlayerFit": "player",
    "fit_player": "player",
    "PadContact": "contact",
    "FittedPress": "fitted_press",
    "fitted_press_points": "fitted_press",
    "TipLocation": "locate",
    "locate_folder": "locate",
    "locate_tips": "locate",
    "match_chord": "locate",
    "pad_point_mm": "locate",
    "position_tips": "locate",
    "press_points_mm": "locate",
    "MeasureOptions": "folder",
    "format_summary": "folder",
    "measure_folder": "folder",
    "read_labels": "folder",
    "shot_key": "folder",
    "TipAgreement": "tip_agreement",
    "half_fret_px": "tip_agreement",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
