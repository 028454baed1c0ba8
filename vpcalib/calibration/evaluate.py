"""Measurements and calibrations against synthetic ground truth: measured angles
against the true ones, calibrated θ against the player's true θ."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vpcalib.calibration.calibrate import (
    angle_errors_deg,
    layout_of_document,
    rms,
)
from vpcalib.calibration.layout import GAUGE_ENTRY, WEIGHT_FIELDS
from vpcalib.core.hand import HandGeometry
from vpcalib.core.params import EnergyParams

__all__ = ["measured_vs_true", "observed_dofs", "true_theta", "parameter_recovery"]


def measured_vs_true(measurements: dict, truth: dict) -> dict:
    """Measured joint angles against the synthetic truth, per photo and overall.

    Returns dict: ``n`` photos compared, ``rms_deg`` over all DOFs,
    ``rms_deg_seen`` over the DOFs some view of the shot shows (:func:`observed_dofs`), ``seen_fraction``,
    ``per_photo`` list of (image, chord, rms_deg), ``reproj_median_px``.
    """

    hand = HandGeometry.from_json(measurements["hand"])
    by_image = {Path(p["image"]).name: p for p in truth["photos"]}
    # a shot's views share one pose: a DOF is in view if any view shows it
    vis_of_shot = {}
    for p in truth["photos"]:
        key = p.get("shot", p["image"])
        v = np.asarray(p["visible"], bool)
        vis_of_shot[key] = vis_of_shot[key] | v if key in vis_of_shot else v
    errs, rows, rep, seen = [], [], [], []
    for p in measurements["photos"]:
        t = by_image.get(Path(p["image"]).name)
        if p.get("status") == "failed" or t is None or "a" not in p:
            continue
        e = angle_errors_deg(np.asarray(p["a"], float), np.asarray(t["a"], float), hand)
        errs.append(e)
        seen.append(observed_dofs(vis_of_shot[t.get("shot", t["image"])]))
        rows.append((p["image"], p["chord"], rms(e)))
        rep.append(float(p["reproj_rms_px"]))
    e, v = np.asarray(errs), np.asarray(seen, bool)
    return {"n": len(rows), "rms_deg": rms(e) if errs else None, "per_photo": rows,
            "rms_deg_seen": rms(e[v]) if errs and v.any() else None,
            "seen_fraction": float(v.mean()) if errs else None,
            "reproj_median_px": float(np.median(rep)) if rep else None}


def observed_dofs(visible) -> np.ndarray:
    """(5, 4) bool: DOFs a photo shows, from the truth's 21 landmark visibilities.

    A DOF counts as shown when its joint's landmark and the next one out are
    visible (abduction and the first flexion: the chain base and the next
    joint). The measurement stage's accuracy is stated on these.
    """
    ob = np.zeros((5, 4), bool)
    for i in range(5):
        lv = [bool(visible[1 + 4 * i + k]) for k in range(4)]
        ob[i, 0] = ob[i, 1] = lv[0] and lv[1]
        ob[i, 2] = lv[1] and lv[2]
        ob[i, 3] = lv[2] and lv[3]
    return ob


def true_theta(calibration: dict, player: dict) -> np.ndarray:
    """The synthetic player's θ in the calibration's layout.

    The energy is invariant to a common scale of the weights, so the player's
    weights are first scaled to the calibration's gauge (the fixed γ entry
    keeps its reference value). Reads the layout only: nothing is solved.
    """
    layout = layout_of_document(calibration)
    p_true = EnergyParams.from_json(player["params"])
    f, idx = GAUGE_ENTRY
    scale = float(np.asarray(getattr(layout.ref, f))[idx]) / float(np.asarray(getattr(p_true, f))[idx])
    p_true = p_true.replace(**{w: np.asarray(getattr(p_true, w)) * scale for w in WEIGHT_FIELDS})
    return layout.pack(p_true)


def parameter_recovery(calibration: dict, player: dict, posterior: dict | None = None) -> dict:
    """Calibrated θ against the player's true θ.

    Returns dict with ``names``, ``theta``, ``se``, ``truth``, ``determined``
    (P,) arrays, ``a0_rms_deg`` (a0 entries that are determined, in degrees of
    their joint's range), ``within_2se`` (fraction of determined entries with
    |θ̂ - θ| < 2 SE) and, with a posterior, ``coverage_95`` (fraction of all
    entries whose 95 % interval holds the truth) and ``q025``/``q975``.
    """

    names = list(calibration["theta"]["names"])
    theta = np.asarray(calibration["theta"]["values"], float)
    se = np.array([np.nan if v is None else v for v in calibration["theta"]["std_errors"]], float)
    truth = true_theta(calibration, player)
    det = np.array([d.get("status") == "determined" for d in calibration.get("determinability", [])]
                   or [True] * len(names))
    hand = HandGeometry.from_json(calibration["hand"])
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0])).ravel()
    layout = layout_of_document(calibration)
    a0_err = [(theta[k] - truth[k]) * float(np.mean(span[layout.rows_of(k)]))
              for k, kind in enumerate(layout.kinds) if kind == "a0" and det[k]]
    ok = det & np.isfinite(se)
    out = {"names": names, "theta": theta, "se": se, "truth": truth, "determined": det,
           "a0_rms_deg": float(np.sqrt(np.mean(np.square(a0_err)))) if a0_err else None,
           "within_2se": float(np.mean(np.abs(theta[ok] - truth[ok]) < 2 * se[ok])) if ok.any() else None}
    if posterior is not None and list(posterior["names"]) == names:
        lo = np.array([e["q025"] for e in posterior["parameters"]])
        hi = np.array([e["q975"] for e in posterior["parameters"]])
        out.update(q025=lo, q975=hi, coverage_95=float(np.mean((lo <= truth) & (truth <= hi))))
    return out
