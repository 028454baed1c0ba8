"""Evaluation: predictions at calibrated parameters, the hold-out check, per-photo
residuals, and (for synthetic players) measured angles against the true ones and
the calibrated θ against the player's true θ."""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from vpcalib.calibration.layout import GAUGE_ENTRY, WEIGHT_FIELDS
from vpcalib.calibration.objective import SolverStatic, solve_batch, split_residuals
from vpcalib.calibration.outer import FitResult
from vpcalib.calibration.problem import initial_batch, layout_of_document, measurement_context, usable_photos
from vpcalib.core import aot
from vpcalib.core._jax import host_array, jax
from vpcalib.core.batch import pad_array
from vpcalib.core.chords import ChordTargets, stack_targets
from vpcalib.core.energy import N_ANGLES
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import POLISHED, LevenbergMarquardt

__all__ = ["measured_vs_true", "observed_dofs", "true_theta", "parameter_recovery", "minima", "Prediction",
           "predict", "angle_errors_deg", "rms", "photo_residuals", "evaluate_holdout", "holdout_indices"]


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


def minima(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
           solver: LevenbergMarquardt = POLISHED, batch_size: int | None = None) -> jax.Array:
    """y* (N, 26) of a batch of chords under ``params``: the core minimiser from
    its default start, polished to an exact fixed point (as in the fit).

    ``batch_size``: solve the batch padded to this many chords (its last
    chord repeated, the copies dropped from the result), so that a batch of
    another size reuses a program already compiled for that size (the
    held-out chords the calibration's; each chord is solved on its own, so
    the padding does not change the minima).
    """
    n = int(targets.tip_mm.shape[0])
    padded = batch_size is not None and int(batch_size) > n
    if padded:
        targets = jax.tree_util.tree_map(lambda x: host_array(pad_array(np.asarray(x), int(batch_size))), targets)
    # aot: the same program as the calibration's solve_minima (inside a trace: the plain call)
    # y0 as a host array: a jit output is a committed array, and the argument
    # shardings are part of the compiled program (the fit's y0 is not committed)
    y0 = host_array(np.asarray(initial_batch(params, targets, hand)))
    y = aot.call(solve_batch, params, targets, hand, y0, SolverStatic(solver))
    return host_array(np.asarray(y)[:n]) if padded else y


class Prediction(NamedTuple):
    """Energy minima of a batch: ``a`` (N, 5, 4) normalised, ``palm`` (N, 6), ``y`` (N, 26)."""

    a: np.ndarray
    palm: np.ndarray
    y: np.ndarray


def predict(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
            solver: LevenbergMarquardt = LevenbergMarquardt(), batch_size: int | None = None) -> Prediction:
    """The energy minima of chords under ``params`` (see :func:`minima`)."""
    y = np.asarray(minima(params, targets, hand, solver, batch_size))
    return Prediction(a=y[:, :N_ANGLES].reshape(-1, 5, 4), palm=y[:, N_ANGLES:], y=y)


def angle_errors_deg(a_pred, a_ref, hand: HandGeometry) -> np.ndarray:
    """Per-DOF angle differences in degrees, shape (N, 5, 4), from normalised (N, 5, 4)."""
    rng = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    return (np.asarray(a_pred) - np.asarray(a_ref)) * rng


def rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x ** 2)))


#: One compiled program (eagerly the einsums and the rest compile one by one).
_split_residuals = jax.jit(split_residuals)


def photo_residuals(result: FitResult) -> list[dict]:
    """Per photo: chord, angle residual RMS/max (deg), chi² of angles and palm."""
    prob = result.problem
    y = np.asarray(prob.y_warm)
    ra, rp, _ = _split_residuals(host_array(result.theta), host_array(y), prob)
    err = angle_errors_deg(y[:, :N_ANGLES].reshape(-1, 5, 4), np.asarray(prob.a_hat).reshape(-1, 5, 4),
                           prob.hand)
    out = []
    for k, cid in enumerate(prob.info.chord_ids):
        out.append({"image": prob.info.images[k], "chord": cid, "rms_deg": rms(err[k]),
                    "max_abs_deg": float(np.max(np.abs(err[k]))),
                    "chi2_angles": float(np.sum(np.asarray(ra[k]) ** 2)),
                    "chi2_palm": float(np.sum(np.asarray(rp[k]) ** 2)),
                    "a_pred": y[k, :N_ANGLES].reshape(5, 4).tolist()})
    return out


def evaluate_holdout(measurements: dict, indices, params: EnergyParams, reference: EnergyParams,
                     *, path: str = "<measurements>", solver: LevenbergMarquardt | None = None,
                     batch_size: int | None = None) -> dict:
    """Predicted angles of held-out photos under θ̂ and under the reference preset.

    Errors are against the measured angles, and also against the true
    minimum when a synthetic photo carries ``diagnostics.synthetic_truth``.
    ``batch_size``: solve padded to this many chords (pass the calibration's
    photo count: its compiled solve then serves the held-out chords too).
    """
    solver = solver or POLISHED
    warns: list = []
    hand, neck, lib_by_id = measurement_context(measurements, path, warns)
    keep = set(indices)
    photos = [x for x in usable_photos(measurements, lib_by_id, neck, path, (), warns) if x[0] in keep]
    if not photos:
        return {"photos": [], "summary": {}}
    targets = stack_targets([t for _, _, t in photos])
    a_fit = predict(params, targets, hand, solver, batch_size).a
    a_ref = predict(reference, targets, hand, solver, batch_size).a
    rows, e_fit_m, e_ref_m, e_fit_t, e_ref_t = [], [], [], [], []
    for k, (idx, p, _) in enumerate(photos):
        a_meas = np.asarray(p["a"], float)
        row = {"index": idx, "image": p.get("image", ""), "chord": p["chord"],
               "rms_deg_vs_measured": rms(angle_errors_deg(a_fit[k], a_meas, hand)),
               "rms_deg_vs_measured_reference": rms(angle_errors_deg(a_ref[k], a_meas, hand)),
               "a_pred": a_fit[k].tolist()}
        e_fit_m.append(angle_errors_deg(a_fit[k], a_meas, hand))
        e_ref_m.append(angle_errors_deg(a_ref[k], a_meas, hand))
        truth = (p.get("diagnostics") or {}).get("synthetic_truth")
        if truth:
            a_true = np.asarray(truth["a"], float)
            row["rms_deg_vs_truth"] = rms(angle_errors_deg(a_fit[k], a_true, hand))
            row["rms_deg_vs_truth_reference"] = rms(angle_errors_deg(a_ref[k], a_true, hand))
            e_fit_t.append(angle_errors_deg(a_fit[k], a_true, hand))
            e_ref_t.append(angle_errors_deg(a_ref[k], a_true, hand))
        rows.append(row)
    summary = {"n": len(rows), "rms_deg_vs_measured": rms(e_fit_m),
               "rms_deg_vs_measured_reference": rms(e_ref_m)}
    if e_fit_t:
        summary["rms_deg_vs_truth"] = rms(e_fit_t)
        summary["rms_deg_vs_truth_reference"] = rms(e_ref_t)
    return {"photos": rows, "summary": summary}


def holdout_indices(measurements: dict, holdout, seed: int = 0) -> list[int]:
    """Photo indices to hold out: ``holdout`` is an int K (K distinct chords, chosen
    with ``seed``, all their photos) or a list of chord ids."""
    photos = measurements.get("photos", [])
    ok = [(k, p["chord"]) for k, p in enumerate(photos) if p.get("status") == "ok"]
    chords = sorted({c for _, c in ok})
    if isinstance(holdout, int):
        if holdout <= 0:
            return []
        if holdout > len(chords) - 2:
            raise InputError(f"cannot hold out {holdout} of {len(chords)} chords", field="--holdout",
                             fix="leave at least 2 chords for fitting")
        rng = np.random.default_rng(seed)
        names = set(rng.choice(chords, size=holdout, replace=False).tolist())
    else:
        names = set(holdout)
        missing = names - set(chords)
        if missing:
            raise InputError(f"held-out chord(s) {', '.join(sorted(missing))} have no usable photo",
                             field="--holdout", fix=f"choose among {', '.join(chords)}")
    return [k for k, c in ok if c in names]
