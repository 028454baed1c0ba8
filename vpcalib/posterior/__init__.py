"""The posterior of a calibration: its density, sampling run, summaries, predictions.

* ``density``     the calibration's log-posterior for a batch of walkers
* ``run``         loading a calibration, sampling it, summarising the chain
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
    "run_table": "predictive",
    "BatchedLogPosterior": "run",
    "Calibration": "run",
    "PosteriorDraws": "run",
    "SyntheticCalibration": "run",
    "batched_log_posterior": "run",
    "calibration_fingerprint": "run",
    "chain_length_needed": "run",
    "check_same_calibration": "run",
    "default_walkers": "run",
    "format_summary": "run",
    "initial_walkers": "run",
    "interval_coverage": "run",
    "load_calibration": "run",
    "load_draws": "run",
    "sample_posterior": "run",
    "single_log_posterior": "run",
    "summarize_chain": "run",
    "synthetic_calibration": "run",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
