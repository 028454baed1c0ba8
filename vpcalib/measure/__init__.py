"""The measurement stage: photos -> per-photo joint angles.

* ``fit``     the per-photo kinematic fit (landmarks -> angles and palm pose)
* ``folder``  a folder of photos -> ``measurements.json`` (``measure_folder``)
* ``locate``  fingertips -> (string, fret) with a confidence (``locate_folder``)
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "CameraModel": "fit",
    "FitOptions": "fit",
    "HandFit": "fit",
    "PhotoFit": "fit",
    "PhotoInput": "fit",
    "PhotoObs": "fit",
    "PlayerFit": "fit",
    "check_input": "fit",
    "fit_hand": "fit",
    "fit_many": "fit",
    "fit_photos": "fit",
    "fit_player": "fit",
    "initial_guesses": "fit",
    "inlier_rms_px": "fit",
    "landmarks_camera": "fit",
    "multiview_guesses": "fit",
    "palm_pose_from_camera": "fit",
    "project_px": "fit",
    "scaled_hand": "fit",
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
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
