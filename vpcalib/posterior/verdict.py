"""The posterior's own verdict on each parameter, checked against calibrate's Laplace report.

``vpcalib calibrate`` calls a parameter determined from the curvature at θ̂
(Laplace sd over prior sd, :func:`vpcalib.calibration.outer.laplace`). Where
the posterior is skewed or has a tail that follows the prior, that curvature
is far too sharp: the chain's spread shows it. Here the chain's sd is put
against the same two yardsticks, with calibrate's thresholds, and every
parameter where the chain says "less determined" than calibrate, or where its
sd is more than :data:`LAPLACE_RATIO_MAX` × the Laplace sd, is flagged with a
one-line reason: never silently wrong. A status that differs only because
the two sds sit either side of a threshold (within :data:`STATUS_RATIO_MIN`)
is reported, not flagged.
"""
from __future__ import annotations

import numpy as np

from vpcalib.calibration.outer import (  # noqa: F401 (re-exported)
    DETERMINED_MAX,
    WEAK_MAX,
    determinability_status,
    effective_prior_sd,
)

#: The chain's sd may exceed the Laplace sd by this factor before it is flagged.
LAPLACE_RATIO_MAX = 2.0
#: A status that differs from calibrate's is flagged only where the chain's sd is also
#: this much wider than the Laplace sd: a ratio of 0.24 against 0.26 on either side of a
#: threshold, with the two sds within a few %, is the threshold's noise (the demo's
#: a⁰[index.dip_flex]: chain sd 1.08 x Laplace's), not a calibration that is wrong.
STATUS_RATIO_MIN = 1.25
_RANK = {"determined": 0, "weak": 1, "prior": 2}


#: "determined" / "weak" / "prior" for an sd over prior-sd ratio (calibrate's thresholds).
status_of = determinability_status


def posterior_verdict(draws, names, laplace_std, prior_sd, laplace_status) -> list[dict]:
    """Per parameter: the chain's sd against the prior's and the Laplace sd, and a flag.

    Parameters
    ----------
    draws : (M, P) float           posterior draws of θ (after burn-in), M >= 2
    names : sequence of P str      θ names
    laplace_std : (P,) float       calibrate's Laplace sd (nan/None where undetermined)
    prior_sd : (P,) float          the prior sd calibrate's report uses (:func:`effective_prior_sd`)
    laplace_status : P str         calibrate's "determined" / "weak" / "prior"

    Returns
    -------
    list of P dicts: ``name``, ``chain_std``, ``prior_ratio`` (chain sd / prior sd),
    ``status`` (the chain's verdict), ``laplace_status``, ``laplace_ratio``
    (chain sd / Laplace sd, None where there is no Laplace sd), ``flag`` (bool)
    and ``reason`` (one line, "" when not flagged).
    """
    draws = np.asarray(draws, float)
    if draws.ndim != 2 or draws.shape[0] < 2:
        raise ValueError(f"draws must be (M >= 2, P), got shape {draws.shape}")
    P = draws.shape[1]
    lstd = np.array([np.nan if v is None else float(v) for v in laplace_std], float)
    psd = np.asarray(prior_sd, float)
    if len(names) != P or lstd.shape != (P,) or psd.shape != (P,) or len(laplace_status) != P:
        raise ValueError("names, laplace_std, prior_sd and laplace_status need one entry per column of draws")
    if not np.all(psd > 0):
        raise ValueError("prior_sd must be > 0")
    sd = draws.std(axis=0, ddof=1)
    out = []
    for k, n in enumerate(names):
        pr = float(sd[k] / psd[k])
        st, lst = status_of(pr), str(laplace_status[k])
        lr = float(sd[k] / lstd[k]) if np.isfinite(lstd[k]) and lstd[k] > 0 else None
        reasons = []
        if _RANK.get(st, 0) > _RANK.get(lst, 2) and (lr is None or lr > STATUS_RATIO_MIN):
            reasons.append(f"calibrate calls it {lst}, but the chain's sd is {pr:.2f} of the prior's ({st})")
        if lr is not None and lr > LAPLACE_RATIO_MAX:
            reasons.append(f"the chain's sd {sd[k]:.3g} is {lr:.1f}x the Laplace sd {lstd[k]:.3g}")
        out.append({"name": str(n), "chain_std": float(sd[k]), "prior_ratio": pr, "status": st,
                    "laplace_status": lst, "laplace_ratio": lr, "flag": bool(reasons),
                    "reason": "; ".join(reasons)})
    return out


def verdict_warnings(verdict: list[dict]) -> list[str]:
    """One line per flagged parameter: ``name: reason``."""
    return [f"{v['name']}: {v['reason']}" for v in verdict if v["flag"]]


def laplace_reference(calib) -> dict:
    """What :func:`posterior_verdict` needs from a calibration, for the chain's metadata.

    Parameters
    ----------
    calib : CalibrationFile

    Returns
    -------
    dict with ``laplace_status`` (P str, calibrate's report) and ``prior_sd``
    (P float, :func:`effective_prior_sd`); empty where the calibration has no
    determinability report (a file from before it).
    """
    doc = calib.doc
    det = doc.get("determinability") or []
    if len(det) != len(calib.names) or "prior_sd" not in doc.get("theta", {}):
        return {}
    scale = float(((doc.get("config") or {}).get("prior") or {}).get("scale", 1.0))
    return {"laplace_status": [str(d["status"]) for d in det],
            "prior_sd": effective_prior_sd(doc["theta"]["prior_sd"], scale).tolist()}
