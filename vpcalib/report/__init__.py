"""The report stage: every stage's figures gathered into HTML and PDF.

* ``build``  ``build_report`` and the figures it collects
* ``study``  ``build_study_report``: a study summary's players and population
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "ReportFigure": "build",
    "ReportResult": "build",
    "angles_measured_vs_predicted": "build",
    "build_report": "build",
    "compress_png": "build",
    "goodness_numbers": "build",
    "parameter_recovery_figure": "build",
    "photo_overlays": "build",
    "reprojection_residuals": "build",
    "write_documents": "build",
    "build_study_report": "study",
    "headline_figure": "study",
    "population_figure": "study",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
