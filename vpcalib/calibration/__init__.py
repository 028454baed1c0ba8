"""The calibration stage: a⁰ and the energy weights fitted to measurements.

* ``calibrate``  configuration, θ layout, the bilevel problem, its fit, Laplace
  errors, hold-out evaluation and the calibration document
* ``layout``     θ's layout (:class:`ThetaLayout`): pack, unpack, kinds, JSON
* ``evaluate``   measurements and calibrations against synthetic truth
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "ThetaLayout": "layout",
    "build_layout": "layout",
    "CalibrationProblem": "calibrate",
    "FitResult": "calibrate",
    "Prediction": "calibrate",
    "ProblemInfo": "calibrate",
    "angle_errors_deg": "calibrate",
    "build_problem": "calibrate",
    "determined_mask": "calibrate",
    "evaluate_holdout": "calibrate",
    "fit": "calibrate",
    "holdout_indices": "calibrate",
    "laplace": "calibrate",
    "load_config": "calibrate",
    "load_problem": "calibrate",
    "log_posterior": "calibrate",
    "log_prior": "calibrate",
    "make_config": "calibrate",
    "minima": "calibrate",
    "minima_sensitivity": "calibrate",
    "outer_loss": "calibrate",
    "outer_residuals": "calibrate",
    "pack_theta": "calibrate",
    "photo_residuals": "calibrate",
    "predict": "calibrate",
    "progress_printer": "calibrate",
    "residuals_and_minima": "calibrate",
    "result_document": "calibrate",
    "rms": "calibrate",
    "sha256_of": "calibrate",
    "solve_minima": "calibrate",
    "synthetic_measurements": "calibrate",
    "unpack_theta": "calibrate",
    "measured_vs_true": "evaluate",
    "observed_dofs": "evaluate",
    "parameter_recovery": "evaluate",
    "true_theta": "evaluate",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
