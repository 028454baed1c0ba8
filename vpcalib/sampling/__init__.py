"""Generic MCMC machinery over any batched log-probability (emcee).

* ``chain``    a resumable emcee run with an HDF5 chain, convergence checks
* ``moves``    Laplace-proposal and HMC moves
* ``warmup``   HMC warm-up of the metric and step size
* ``reparam``  non-centred coordinates for funnels (HMC)
* ``workers``  helper processes that evaluate parts of a batch
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "ChainReport": "chain",
    "SamplerSettings": "chain",
    "acceptance_from_chain": "chain",
    "autocorr_time": "chain",
    "convergence": "chain",
    "tau_moved": "chain",
    "flat_draws": "chain",
    "min_walkers": "chain",
    "open_chain": "chain",
    "read_chain": "chain",
    "read_metadata": "chain",
    "report_from_file": "chain",
    "run_chain": "chain",
    "tau_history": "chain",
    "write_metadata": "chain",
    "HMCMove": "moves",
    "LaplaceMove": "moves",
    "default_moves": "moves",
    "laplace_factor": "moves",
    "Funnel": "reparam",
    "funnel_at": "reparam",
    "Adaptation": "warmup",
    "WarmupSettings": "warmup",
    "metric_from_draws": "warmup",
    "n_leapfrog_for": "warmup",
    "warm_up": "warmup",
    "windows_for": "warmup",
    "HelperPool": "workers",
    "available_cores": "workers",
    "resolve_workers": "workers",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
