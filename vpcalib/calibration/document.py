"""calibration.json: the document written for a fit, and reading one back."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from vpcalib.calibration.evaluate import photo_residuals
from vpcalib.calibration.layout import (
    GAUGE_ENTRY,
    entry_name,
)
from vpcalib.calibration.objective import solve_minima
from vpcalib.calibration.outer import FitResult
from vpcalib.calibration.problem import CalibrationProblem, build_problem
from vpcalib.core._jax import jnp
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json


def sha256_of(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def result_document(result: FitResult, measurements: dict, *, measurements_path: str = "",
                    holdout: dict | None = None, warnings: list | None = None,
                    holdout_photos: list | None = None) -> dict:
    """The calibration.json document (data_schema/calibration.schema.json)."""
    prob = result.problem
    cfg = prob.config

    def f(x):
        return None if not np.isfinite(x) else float(x)

    theta = {"names": list(prob.theta_names), "values": [float(v) for v in result.theta],
             "std_errors": [f(v) for v in result.std_errors],
             "prior_mean": np.asarray(prob.prior_mean).tolist(), "prior_sd": np.asarray(prob.prior_sd).tolist(),
             "lower": np.asarray(prob.lower).tolist(), "upper": np.asarray(prob.upper).tolist(),
             "layout": prob.layout.to_json()}
    cov = np.where(np.isfinite(result.cov), result.cov, 0.0)
    doc = {
        "format": "vpcalib.calibration", "version": 1,
        "params": result.params.to_json(),
        "hand": prob.hand.to_json(),
        "reference": cfg["reference"],
        "gauge": {"fixed": f"{GAUGE_ENTRY[0]}[{entry_name(*GAUGE_ENTRY)}]",
                  "description": "the gamma group holding the index MCP flexion keeps its reference "
                                 "value; all fitted weights are relative to it"},
        "config": cfg,
        "theta": theta,
        "covariance": cov.tolist(),
        "determinability": result.determinability,
        "convergence": {"converged": bool(result.converged), "message": result.message,
                        "iterations": int(result.iterations), "n_evals": int(result.n_evals),
                        "loss_initial": float(result.loss_initial), "loss": float(result.loss),
                        "grad_norm": float(result.grad_norm), "wall_s": float(result.wall_s),
                        "history": [[int(i), float(lv), float(la)] for i, lv, la in result.history]},
        "residuals": photo_residuals(result),
        "holdout": holdout or {"photos": [], "summary": {}},
        "holdout_photos": list(holdout_photos or []),
        "warnings": list(warnings or []),
        "measurements": {"path": str(measurements_path),
                         "sha256": sha256_of(measurements_path) if measurements_path and
                         os.path.exists(measurements_path) else "",
                         "document": measurements},
    }
    return doc




def load_problem(calibration_json_path: str | os.PathLike) -> CalibrationProblem:
    """Rebuild the :class:`CalibrationProblem` of a calibration.json.

    Uses the measurements embedded in the file (the recorded path and sha256
    say where they came from), its config and hold-out list, and sets
    ``theta_hat`` to the calibrated θ̂ and ``y_warm`` to the minima there.
    """

    path = str(calibration_json_path)
    doc = read_json(path, "calibration")
    meas = doc["measurements"]["document"]
    prob = build_problem(meas, doc["config"], path=doc["measurements"].get("path") or path,
                         exclude=doc.get("holdout_photos", []))
    if list(prob.theta_names) != list(doc["theta"]["names"]):
        raise InputError("θ names in the file do not match its config", path=path, field="$.theta.names",
                         fix="re-run `vpcalib calibrate`")
    theta = jnp.asarray(doc["theta"]["values"], dtype=float)
    y = solve_minima(theta, prob)
    return prob.replace(theta_hat=theta, y_warm=y)
