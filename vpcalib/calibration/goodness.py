"""Goodness of fit: do the energy minima at θ̂ fit the measurements within their stated noise?

The outer loss is a sum of whitened residuals (W Σ Wᵀ = I). Where the energy
model reaches the measured poses and the measurements' covariances are right,
each photo's angle χ² is a χ² variable with 20 degrees of freedom (6 for a
measured palm), and their sum over the fitted photos one with n − p_eff, p_eff
the parameters the data (not the prior) set. The Laplace standard errors and
the determinability report assume exactly that: a χ²/dof of c means they are
understated by about √c.

:func:`fit_quality` gives the summary calibration.json stores (``fit_quality``),
:func:`misfit_warning` the one line that `vpcalib calibrate`, `vpcalib sample`
and the report show when the verdict is ``"misfit"``.
"""
from __future__ import annotations

import numpy as np

from vpcalib.calibration.outer import FitResult
from vpcalib.core.energy import N_ANGLES

__all__ = ["MODEL_ERROR_SD_FACTOR", "ALPHA", "N_WORST", "fit_quality", "misfit_warning", "worst_photo_lines",
           "fit_summary"]

#: Model error tolerated, as a factor on the measurements' stated sd: their
#: covariances are propagated from an assumed landmark noise (``--sigma-px``)
#: through a linearised hand fit, and the energy model is an idealisation, so
#: neither is right to better than about a factor 2. Residuals up to twice the
#: stated noise (χ²/dof up to 4 beyond the χ² quantile) pass; beyond that the std
#: errors are understated by more than 2×, which changes what an interval means.
MODEL_ERROR_SD_FACTOR = 2.0
#: False-alarm probability of each overall test (angles, palm) for a model that
#: fits; the per-photo outlier test splits it over the photos (Bonferroni), so a
#: set that fits names no photo with this probability.
ALPHA = 0.01
#: Photos listed in the warning, worst first.
N_WORST = 5
#: Palm coordinates per photo (position mm, rotation rad).
_N_PALM = 6


def _limit_per_dof(dof, alpha):
    """χ²/dof a fitting model exceeds with probability ``alpha``, times the model-error tolerance."""
    from scipy.stats import chi2

    dof = np.asarray(dof, float)
    return MODEL_ERROR_SD_FACTOR ** 2 * chi2.ppf(1.0 - alpha, dof) / dof


def _effective_parameters(result: FitResult) -> float:
    """p_eff = tr(J_dᵀJ_d (JᵀJ)⁻¹) = P − Σ_k scale·cov_kk/prior_sd_k²: the prior's share removed
    (a linear-Gaussian identity; with the prior off every parameter counts)."""
    prob = result.problem
    full = np.nan_to_num(np.asarray(result.cov, float), nan=0.0)
    sd = np.asarray(prob.prior_sd, float)
    if float(prob.prior_scale) == 0.0:
        # no prior: the data set what they can, the rank (laplace's pseudo-inverse where deficient)
        return float(np.linalg.matrix_rank(full))
    p = len(sd) - float(prob.prior_scale) * float(np.sum(np.diag(full) / sd ** 2))
    return float(np.clip(p, 0.0, len(sd)))


def _block(chi2_sum: float, n: int, keep: float) -> dict:
    dof = max(n * keep, 1.0)
    per = chi2_sum / dof
    lim = float(_limit_per_dof(dof, ALPHA))
    return {"chi2": float(chi2_sum), "n": int(n), "dof": float(dof), "per_dof": float(per),
            "expected_per_dof": 1.0, "limit_per_dof": lim, "fits": bool(per <= lim)}


def _photo_excess(chi2_k: np.ndarray, dof_k: np.ndarray, n_photos: int) -> np.ndarray:
    """Each photo's χ² over its outlier threshold (0 where it has no such data).

    The threshold is the χ²(dof_k) quantile at ALPHA/N times the model-error
    tolerance, times the typical photo's misfit (median χ² over the median of
    χ²(dof), at least 1): an outlier stands out from the other photos, so a
    model that misses every photo alike names none (its cause is elsewhere).
    """
    from scipy.stats import chi2

    has = dof_k > 0
    out = np.zeros(len(chi2_k))
    if not has.any():
        return out
    scale = max(1.0, float(np.median(chi2_k[has] / chi2.median(dof_k[has]))))
    thr = scale * _limit_per_dof(dof_k[has], ALPHA / n_photos) * dof_k[has]
    out[has] = chi2_k[has] / thr
    return out


def _within_chord(result: FitResult) -> dict | None:
    """χ²/dof of the measured angles of photos of one chord around their precision-weighted
    mean: model-free (no θ enters), so a large value says the photos disagree among
    themselves. For Gaussian noise of the stated covariances it is χ²(20 (m − 1)) per chord."""
    prob = result.problem
    ids = np.asarray(prob.info.chord_ids)
    a = np.asarray(prob.a_hat, float)
    w = np.asarray(prob.w_a, float)
    c2, dof = 0.0, 0
    for c in dict.fromkeys(ids.tolist()):
        k = np.flatnonzero(ids == c)
        if len(k) < 2:
            continue
        lam = np.einsum("kji,kjl->kil", w[k], w[k])             # precisions (W Σ Wᵀ = I)
        mean = np.linalg.solve(lam.sum(axis=0), np.einsum("kij,kj->i", lam, a[k]))
        r = np.einsum("kij,kj->ki", w[k], a[k] - mean)
        c2 += float(np.sum(r ** 2))
        dof += N_ANGLES * (len(k) - 1)
    if dof == 0:
        return None
    lim = float(_limit_per_dof(dof, ALPHA))
    return {"chi2": c2, "dof": dof, "per_dof": c2 / dof, "limit_per_dof": lim, "fits": bool(c2 / dof <= lim)}


def _likely_cause(blocks: list, outliers: list, keep: float, within: dict | None) -> dict:
    n_out = len(outliers)
    if n_out:
        rest = np.ones(len(blocks[0][0]), bool)
        rest[[o["index"] for o in outliers]] = False
        if all(_block(float(c[rest].sum()), int(d[rest].sum()), keep)["fits"] for c, d in blocks):
            return {"code": "wrong_labels",
                    "text": f"{n_out} photo(s) carry the misfit and the others fit without them: check their "
                            "chord labels (a wrong label asks for another chord's pose) or their measurement"}
    also = (f"; {n_out} photo(s) stand out beyond that: check their chord labels" if n_out else "")
    if within is None:
        return {"code": "unknown",
                "text": "photos of several different hands/players, wrong chord labels, or poses the energy "
                        "model cannot reach (no chord has 2+ photos to tell these apart)" + also}
    if not within["fits"]:
        return {"code": "several_hands",
                "text": f"photos of the same chord disagree with each other (χ²/dof {within['per_dof']:.3g} around "
                        "their mean, no model involved): several different hands/players or inconsistent chord "
                        "labels (or noise larger than stated, --sigma-px); one θ describes one player, so "
                        "calibrate each player's photos on their own" + also}
    return {"code": "unreachable_poses",
            "text": "photos of the same chord agree with each other but the energy minima do not reach them: "
                    "poses the energy model cannot reach (or a bias of the measurement)" + also}


def fit_quality(result: FitResult, residuals: list[dict]) -> dict:
    """The goodness-of-fit summary of a fit (``fit_quality`` in calibration.json).

    Parameters
    ----------
    result : FitResult
    residuals : list of dict   :func:`vpcalib.calibration.evaluate.photo_residuals` of ``result``

    Returns
    -------
    dict: ``verdict`` ("fits" / "misfit"), ``angles`` and ``palm`` (χ², n, dof,
    per_dof, expected_per_dof, limit_per_dof, fits; palm None when no photo
    has one), ``total``, ``p_eff``, ``std_errors_understated_by`` (√ of the
    total χ²/dof, at least 1), ``outliers`` (photos far beyond the others,
    worst first) and ``worst`` (the N_WORST worst photos), each photo with
    ``index`` (into ``residuals``), ``image``, ``chord``, its χ²/dof of angles
    and palm and ``excess`` (χ² over its outlier threshold); ``within_chord``
    (photos of one chord around their mean, None without repeats),
    ``likely_cause`` (``code``, ``text``; None when it fits), ``alpha`` and
    ``model_error_sd_factor``.
    """
    prob = result.problem
    n = len(residuals)
    c_a = np.array([r["chi2_angles"] for r in residuals], float)
    c_p = np.array([r.get("chi2_palm", 0.0) for r in residuals], float)
    d_a = np.full(n, N_ANGLES)
    # a zero whitening: the photo has no palm measurement or the config does not use it
    d_p = np.array([_N_PALM if np.any(w) else 0 for w in np.asarray(prob.w_palm)])
    p_eff = _effective_parameters(result)
    n_data = int(d_a.sum() + d_p.sum())
    # the fitted parameters' share of the data, spread evenly over the residuals
    keep = max(1.0 - p_eff / n_data, 1.0 / n_data)
    angles = _block(float(c_a.sum()), int(d_a.sum()), keep)
    palm = _block(float(c_p.sum()), int(d_p.sum()), keep) if d_p.any() else None
    total = _block(float(c_a.sum() + c_p.sum()), n_data, keep)
    blocks = [(c_a, d_a)] + ([(c_p, d_p)] if palm else [])
    fits = angles["fits"] and (palm is None or palm["fits"])
    excess = np.maximum(_photo_excess(c_a, d_a, n), _photo_excess(c_p, d_p, n))
    order = np.argsort(-excess, kind="stable")

    def row(k):
        return {"index": int(k), "image": residuals[k].get("image", ""), "chord": residuals[k]["chord"],
                "chi2_angles_per_dof": float(c_a[k] / d_a[k]),
                "chi2_palm_per_dof": float(c_p[k] / d_p[k]) if d_p[k] else None, "excess": float(excess[k])}

    outliers = [row(k) for k in order if excess[k] > 1.0]
    within = _within_chord(result)
    return {"verdict": "fits" if fits else "misfit", "angles": angles, "palm": palm, "total": total,
            "p_eff": p_eff, "std_errors_understated_by": float(np.sqrt(max(1.0, total["per_dof"]))),
            "outliers": outliers, "worst": [row(k) for k in order[:N_WORST]], "within_chord": within,
            "likely_cause": None if fits else _likely_cause(blocks, outliers, keep, within),
            "alpha": ALPHA, "model_error_sd_factor": MODEL_ERROR_SD_FACTOR}


def _per_dof_text(fq: dict) -> str:
    parts = [f"{k} {fq[k]['per_dof']:.3g} (limit {fq[k]['limit_per_dof']:.2g})"
             for k in ("angles", "palm") if fq.get(k)]
    return "χ²/dof " + ", ".join(parts) + ", expected 1"


def misfit_warning(fq: dict | None) -> str | None:
    """One line for a ``"misfit"`` verdict (None otherwise): the χ²/dof, how far the std errors
    are understated, the likely cause and the worst photos."""
    if not fq or fq.get("verdict") != "misfit":
        return None
    worst = ", ".join(f"{w['image'] or '#' + str(w['index'])} ({w['chord']})" for w in fq["worst"][:3])
    cause = (fq.get("likely_cause") or {}).get("text", "")
    return (f"the calibrated model does NOT fit the measurements: {_per_dof_text(fq)}; std errors and "
            f"'determined' labels are understated by about x{fq['std_errors_understated_by']:.2g} "
            f"(sqrt(χ²/dof)); likely cause: {cause}; worst photos: {worst}")


def worst_photo_lines(fq: dict) -> list[str]:
    """One line per worst photo (the outliers marked), for the command line."""
    out = set(o["index"] for o in fq.get("outliers", []))
    lines = []
    for w in fq.get("worst", []):
        palm = "" if w["chi2_palm_per_dof"] is None else f", palm {w['chi2_palm_per_dof']:.3g}"
        lines.append(f"  {w['image'] or '#' + str(w['index'])} ({w['chord']}): χ²/dof angles "
                     f"{w['chi2_angles_per_dof']:.3g}{palm}{'  <- outlier' if w['index'] in out else ''}")
    return lines


def fit_summary(fq: dict | None) -> str:
    """A short verdict for a summary line: never 'ok' for a misfit."""
    if not fq:
        return "goodness of fit not computed"
    word = "fits its measurements" if fq["verdict"] == "fits" else "MISFIT: does not fit its measurements"
    return f"{word} ({_per_dof_text(fq)})"
