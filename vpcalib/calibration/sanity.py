"""Whether a calibrated model is usable: it must still press the chords it was fitted to.

A calibration can explain the measured angles by giving up the fingertips'
targets: the fingertip weight η pushed to its lower bound, the minima then
match the photos' angles and no chord of its pose table is playable. That
happens when the photos do not fit the model (measured on the 60 real guitar
photos of ``../shared/data/real``, sixty players' hands on sixty guitars:
log η at its bound of −7, every one of the 49 builtin positions unreachable,
the fingertips up to 49 mm off their strings). The fit converges and its loss
is a minimum, so nothing else says so: these checks do.
"""
from __future__ import annotations

import numpy as np

from vpcalib.calibration.outer import FitResult
from vpcalib.calibration.problem import measurement_context
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.table import BATCH, build_table

__all__ = ["parameters_at_bounds", "unpressed_chords", "usability", "usability_warnings"]

#: A parameter within this fraction of its range from a bound is "at" it.
AT_BOUND_FRAC = 1e-3


def parameters_at_bounds(result: FitResult) -> list[str]:
    """Names of the fitted parameters that ended at a bound, with the bound: ``"log_eta[hand] (lower)"``."""
    prob = result.problem
    th = np.asarray(result.theta, float)
    lo, hi = np.asarray(prob.lower, float), np.asarray(prob.upper, float)
    tol = AT_BOUND_FRAC * np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    out = []
    for name, v, a, b, t in zip(prob.theta_names, th, lo, hi, tol):
        if np.isfinite(a) and v <= a + t:
            out.append(f"{name} (lower)")
        elif np.isfinite(b) and v >= b - t:
            out.append(f"{name} (upper)")
    return out


def unpressed_chords(result: FitResult, positions: list, neck: NeckGeometry | None = None) -> list[dict]:
    """The chord positions the calibrated model does not press, as ``vpcalib table`` solves them.

    Parameters
    ----------
    result : FitResult
        The calibration (its parameters and the player's hand).
    positions : list of ChordPosition
        The chords to check: those of the fitted photos.
    neck : NeckGeometry, optional

    Returns
    -------
    list of dict
        Per unpressed position its ``id`` and the table's ``message`` (which fingertip misses
        by how many mm); empty when every position is ``ok``.
    """
    if not positions:
        return []
    # the solver's batch padded to the table's full batch: the program `vpcalib table` compiles
    # for a library, not one more for this many chords (a few s cold); each chord analysed once
    tab = build_table(list(positions), result.params, result.problem.hand, neck, min_batch=BATCH)
    bad = {e["id"]: e["message"] for e in tab["positions"] if e["status"] == "unreachable"}
    return [{"id": p.id, "message": bad[p.id]} for p in positions if p.id in bad]


def usability(result: FitResult, measurements: dict, path: str = "<measurements>") -> dict:
    """The calibration's usability report (``calibration.json``'s ``usability``).

    Returns
    -------
    dict
        ``usable`` (False when the model does not press some chord it was fitted to),
        ``n_chords``, ``unpressed`` (:func:`unpressed_chords`) and ``at_bounds``
        (:func:`parameters_at_bounds`: a warning, not a verdict: an a⁰ at a joint limit
        can be right).
    """
    _, neck, lib_by_id = measurement_context(measurements, path, [])
    positions = [lib_by_id[c] for c in dict.fromkeys(result.problem.info.chord_ids)]
    bad = unpressed_chords(result, positions, neck)
    return {"usable": not bad, "n_chords": len(positions), "unpressed": bad,
            "at_bounds": parameters_at_bounds(result)}


def usability_warnings(report: dict) -> list[str]:
    """One warning per failed check of a :func:`usability` report (empty when the model presses
    every chord it was fitted to and no parameter ends at a bound)."""
    out = []
    bad, edge = report.get("unpressed", []), report.get("at_bounds", [])
    if bad:
        eg = "; ".join(f"{b['id']}: {b['message']}" for b in bad[:3])
        out.append(f"the calibrated model does not press {len(bad)} of the {report['n_chords']} measured chords "
                   f"({eg}{'; ...' if len(bad) > 3 else ''}): its pose table is not playable. The photos do not "
                   "fit the model: photos of several players' hands, wrong chord labels, or necks registered "
                   "wrong; look at the photos with the largest residuals")
    if edge:
        out.append(f"{len(edge)} parameter(s) ended at a bound of their range: {', '.join(edge)}; "
                   "the data push them beyond what the model allows, and their standard errors mean little")
    return out
