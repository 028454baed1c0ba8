"""The whole pipeline on a built-in synthetic player (``vpcalib demo``).

* ``pipeline``  one function per stage and ``run_demo`` that chains them
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "DemoResult": "pipeline",
    "DemoSettings": "pipeline",
    "Headline": "pipeline",
    "STAGES": "pipeline",
    "attach_synthetic_truth": "pipeline",
    "format_result": "pipeline",
    "headline_numbers": "pipeline",
    "run_demo": "pipeline",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
