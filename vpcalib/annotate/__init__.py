"""The annotation stage: mark and correct landmarks, neck points and chord labels in the browser.

* ``session``  a photo folder's editable state; pre-fill from sources; atomic saves with backups
* ``fit``      the live per-photo fit behind the page (the measure stage's fit)
* ``server``   the local web server (Starlette + uvicorn, 127.0.0.1 only) and its static page
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "DEFAULT_SOURCES": "session",
    "PhotoState": "session",
    "Session": "session",
    "annotations_source": "session",
    "detection_source": "session",
    "marker_set_source": "session",
    "markers_source": "session",
    "LiveFit": "fit",
    "guessed_camera": "fit",
    "make_app": "server",
    "make_server": "server",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
