"""The calibration stage: a⁰ and the energy weights fitted to measurements.

* ``config``     parameter sharing, prior, reference preset (:func:`make_config`)
* ``layout``     θ's layout (:class:`ThetaLayout`): pack, unpack, kinds, JSON
* ``problem``    the bilevel problem as a pytree (:func:`build_problem`; the maths)
* ``objective``  inner minima, whitened residuals, log-posterior, exact Jacobian
* ``outer``      the outer Levenberg-Marquardt fit and Laplace errors (:func:`fit`)
* ``goodness``   goodness of fit: χ² against the measurements' noise (:func:`fit_quality`)
* ``evaluate``   predictions, hold-out evaluation, comparison with synthetic truth
* ``synthetic``  synthetic measurements of a player
* ``sanity``     whether the calibrated model still presses its chords (:func:`usability_warnings`)
* ``flags``      what calibrate flagged, read back from calibration.json (:func:`calibration_flags`; imports nothing)
* ``document``   calibration.json: :func:`result_document`, :func:`load_calibration` (reads, solves nothing), :func:`calibration_problem`

``import vpcalib.calibration as cal`` then ``cal.fit(cal.build_problem(...))``:
every public name is here, loaded on first use.
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "DEFAULT_CONFIG": "config",
    "SHARING_CHOICES": "config",
    "load_config": "config",
    "make_config": "config",
    "CalibrationFile": "document",
    "calibration_fingerprint": "document",
    "calibration_from_document": "document",
    "calibration_problem": "document",
    "load_calibration": "document",
    "load_problem": "document",
    "result_document": "document",
    "sha256_of": "document",
    "fit_quality": "goodness",
    "misfit_warning": "goodness",
    "Prediction": "evaluate",
    "angle_errors_deg": "evaluate",
    "evaluate_holdout": "evaluate",
    "holdout_indices": "evaluate",
    "measured_vs_true": "evaluate",
    "minima": "evaluate",
    "observed_dofs": "evaluate",
    "parameter_recovery": "evaluate",
    "photo_residuals": "evaluate",
    "predict": "evaluate",
    "rms": "evaluate",
    "true_theta": "evaluate",
    "COL_NAMES": "layout",
    "GAUGE_ENTRY": "layout",
    "KINDS": "layout",
    "ThetaLayout": "layout",
    "WEIGHT_FIELDS": "layout",
    "build_layout": "layout",
    "entry_name": "layout",
    "SolverStatic": "objective",
    "initial_batch": "problem",
    "calibration_flags": "flags",
    "parameters_at_bounds": "sanity",
    "unpressed_chords": "sanity",
    "usability": "sanity",
    "usability_warnings": "sanity",
    "jacobian_at": "objective",
    "log_posterior": "objective",
    "log_prior": "objective",
    "minima_sensitivity": "objective",
    "outer_residuals": "objective",
    "residuals_and_minima": "objective",
    "residuals_at": "objective",
    "solve_batch": "objective",
    "solve_minima": "objective",
    "split_residuals": "objective",
    "FitResult": "outer",
    "fit": "outer",
    "laplace": "outer",
    "progress_printer": "outer",
    "CalibrationProblem": "problem",
    "ProblemInfo": "problem",
    "build_problem": "problem",
    "layout_of_document": "problem",
    "prior_of": "problem",
    "measurement_context": "problem",
    "pack_theta": "problem",
    "unpack_theta": "problem",
    "usable_photos": "problem",
    "synthetic_measurements": "synthetic",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
