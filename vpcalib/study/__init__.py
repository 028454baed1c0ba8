"""The study stage: many players' measure -> calibrate -> sample -> table runs on a Dask cluster.

* ``spec``     the study file, checked before anything runs (``load_study``)
* ``stages``   each stage a function of (input files, settings) -> output files, stamped with input hashes
* ``cluster``  a LocalCluster (one single-threaded worker process per core, spawn) or a remote scheduler
* ``run``      every player's stages as Dask tasks; failures recorded, dead workers retried
* ``summary``  per-player headline numbers and the population of calibrated parameters
* ``progress`` the per-player, per-stage progress table
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "STAGES": "spec",
    "PlayerSpec": "spec",
    "Study": "spec",
    "load_study": "spec",
    "StageResult": "stages",
    "run_stage": "stages",
    "start_client": "cluster",
    "worker_env": "cluster",
    "StudyRun": "run",
    "run_study": "run",
    "run_study_serial": "run",
    "build_summary": "summary",
    "ProgressTable": "progress",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
