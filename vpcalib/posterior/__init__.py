"""The posterior of a calibration: its density, sampling run, summaries, predictions.

* ``density``     the calibration's log-posterior for a batch of walkers
* ``batched``     the log-posterior in blocks of walkers (one compiled size; helper processes)
* ``run``         sampling: initial walkers, warm-up, the resumable chain
* ``summary``     a chain's summary and posterior draws checked against their calibration
* ``verdict``     the chain's own verdict on each parameter against calibrate's Laplace report
* ``synthetic``   synthetic calibrated players for tests and benchmarks
* ``predictive``  posterior-predictive pose tables
* ``plots``       posterior figures
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "LogProb": "density",
    "log_posterior_and_grad_batch": "density",
    "log_posterior_batch": "density",
    "sampling_anchor": "density",
    "Figure": "plots",
    "corner_plot": "plots",
    "predictive_bands": "plots",
    "tau_plot": "plots",
    "trace_plot": "plots",
    "Predictive": "predictive",
    "build_posterior_table": "predictive",
    "predict_draws": "predictive",
    "format_posterior_table": "predictive",
    "BatchedLogPosterior": "batched",
    "batched_log_posterior": "batched",
    "single_log_posterior": "batched",
    "check_same_calibration": "run",
    "default_walkers": "run",
    "initial_walkers": "run",
    "sample_posterior": "run",
    "funnel_of": "run",
    "PosteriorDraws": "summary",
    "format_summary": "summary",
    "load_draws": "summary",
    "not_converged_fix": "summary",
    "summarize_chain": "summary",
    "laplace_reference": "verdict",
    "posterior_verdict": "verdict",
    "verdict_warnings": "verdict",
    "SyntheticCalibration": "synthetic",
    "chain_length_needed": "synthetic",
    "interval_coverage": "synthetic",
    "synthetic_calibration": "synthetic",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
