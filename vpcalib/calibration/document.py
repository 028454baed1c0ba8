"""calibration.json: the document written for a fit, and reading one back.

:func:`load_calibration` reads a file once and solves nothing: θ̂, its
layout, covariance, hand and neck are what the later stages (tables,
voicing plans, reports, the sampler's set-up) need. Only the sampler needs
the whole bilevel problem with the inner minima at θ̂:
:func:`calibration_problem` rebuilds it from the embedded measurements.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpcalib.calibration.config import make_config
from vpcalib.calibration.evaluate import photo_residuals
from vpcalib.calibration.goodness import fit_quality, misfit_warning
from vpcalib.calibration.layout import (
    GAUGE_ENTRY,
    ThetaLayout,
    entry_name,
)
from vpcalib.calibration.objective import solve_minima
from vpcalib.calibration.outer import FitResult
from vpcalib.calibration.problem import CalibrationProblem, build_problem, layout_of_document, prior_of
from vpcalib.calibration.sanity import usability, usability_warnings
from vpcalib.core._jax import host_array
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry
from vpcalib.core.io import read_json
from vpcalib.core.params import EnergyParams


def sha256_of(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def result_document(result: FitResult, measurements: dict, *, measurements_path: str = "",
                    holdout: dict | None = None, warnings: list | None = None,
                    holdout_photos: list | None = None) -> dict:
    """The calibration.json document (data_schema/calibration.schema.json).

    Its ``fit_quality`` is :func:`vpcalib.calibration.goodness.fit_quality`;
    a misfit adds its line to ``warnings`` (the fit is still written), and so does a
    model that does not press its chords or ends parameters at a bound (``usability``,
    :func:`vpcalib.calibration.sanity.usability`).
    """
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
    residuals = photo_residuals(result)
    quality = fit_quality(result, residuals)
    misfit = misfit_warning(quality)
    # a converged fit can still be an unusable model: every calibrate stage writes it here
    usable = usability(result, measurements, measurements_path or "<measurements>")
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
        "residuals": residuals,
        "fit_quality": quality,
        "usability": usable,
        "holdout": holdout or {"photos": [], "summary": {}},
        "holdout_photos": list(holdout_photos or []),
        "warnings": list(warnings or []) + ([misfit] if misfit else []) + usability_warnings(usable),
        "measurements": {"path": str(measurements_path),
                         "sha256": sha256_of(measurements_path) if measurements_path and
                         os.path.exists(measurements_path) else "",
                         "document": measurements},
    }
    return doc


def calibration_fingerprint(doc: dict) -> str:
    """sha256 (first 16 hex) of what defines a calibration's posterior:
    θ names and values, covariance, config, hand and the embedded measurements.
    Formatting and timing fields do not enter."""
    keys = ("theta", "covariance", "config", "hand", "reference")
    core = {k: doc.get(k) for k in keys}
    meas = doc.get("measurements") or {}
    core["measurements"] = meas.get("document", meas.get("sha256"))
    blob = json.dumps(core, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class CalibrationFile:
    """A calibration.json, read once (nothing solved).

    Attributes
    ----------
    path : str
    doc : dict                      the document as read (schema-checked)
    layout : ThetaLayout            θ's layout (``$.theta.layout``)
    hand : HandGeometry             the calibrated player's hand
    names : tuple of str            θ names (P,)
    theta_hat : (P,) ndarray        the calibration optimum
    cov : (P, P) ndarray            its Laplace covariance
    std_errors : (P,) ndarray       Laplace standard errors (nan if undetermined)
    lower, upper : (P,) ndarray     the prior support
    determined : (P,) bool          the calibration's "determined" parameters
    fingerprint : str               see :func:`calibration_fingerprint`
    neck : dict or None             the measurements' neck (JSON)
    """

    path: str
    doc: dict
    layout: ThetaLayout
    hand: HandGeometry
    names: tuple
    theta_hat: np.ndarray
    cov: np.ndarray
    std_errors: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    determined: np.ndarray
    fingerprint: str
    neck: dict | None = None

    def unpack(self, theta) -> EnergyParams:
        """θ (P,) -> EnergyParams (traceable)."""
        return self.layout.unpack(theta)

    @property
    def params(self) -> EnergyParams:
        """The calibrated parameters, θ̂ unpacked."""
        return self.unpack(host_array(self.theta_hat, dtype=float))


def calibration_from_document(doc: dict, path: str = "<calibration>") -> CalibrationFile:
    """A :class:`CalibrationFile` of a calibration document already read."""
    layout = layout_of_document(doc)
    names = tuple(doc["theta"]["names"])
    theta = np.asarray(doc["theta"]["values"], float)
    P = len(names)
    se = np.array([np.nan if v is None else float(v) for v in doc["theta"]["std_errors"]])
    cov = np.asarray(doc.get("covariance") or np.diag(np.nan_to_num(se, nan=0.0) ** 2), float)
    if cov.shape != (P, P):
        raise InputError(f"covariance has shape {cov.shape}, expected ({P}, {P})", path=path,
                         field="$.covariance", fix="re-run `vpcalib calibrate`")
    # the support as the problem defines it (files before it was stored have none)
    _, _, lo, hi = prior_of(layout, make_config(doc["config"]))
    det = np.array([d.get("status") == "determined" for d in doc.get("determinability", [])]
                   or [True] * P)
    meas = (doc.get("measurements") or {}).get("document") or {}
    return CalibrationFile(path=path, doc=doc, layout=layout, hand=HandGeometry.from_json(doc["hand"]),
                           names=names, theta_hat=theta, cov=cov, std_errors=se,
                           lower=np.asarray(doc["theta"].get("lower", lo), float),
                           upper=np.asarray(doc["theta"].get("upper", hi), float),
                           determined=det, fingerprint=calibration_fingerprint(doc), neck=meas.get("neck"))


def load_calibration(calibration_json_path: str | os.PathLike) -> CalibrationFile:
    """Read a calibration.json once (InputError if unusable); solves nothing."""
    path = str(calibration_json_path)
    return calibration_from_document(read_json(path, "calibration"), path)


def calibration_problem(calib: CalibrationFile) -> CalibrationProblem:
    """The :class:`CalibrationProblem` of a calibration, at θ̂.

    Rebuilt from the measurements embedded in the file (the recorded path and
    sha256 say where they came from), its config and hold-out list;
    ``theta_hat`` is θ̂ and ``y_warm`` the inner minima there (the one solve).
    """
    doc = calib.doc
    prob = build_problem(doc["measurements"]["document"], doc["config"],
                         path=doc["measurements"].get("path") or calib.path,
                         exclude=doc.get("holdout_photos", []))
    if list(prob.theta_names) != list(calib.names):
        raise InputError("θ names in the file do not match its config", path=calib.path,
                         field="$.theta.names", fix="re-run `vpcalib calibrate`")
    theta = host_array(calib.theta_hat, dtype=float)
    return prob.replace(theta_hat=theta, y_warm=solve_minima(theta, prob))


def load_problem(calibration_json_path: str | os.PathLike) -> CalibrationProblem:
    """:func:`calibration_problem` of the file at ``calibration_json_path``."""
    return calibration_problem(load_calibration(calibration_json_path))
