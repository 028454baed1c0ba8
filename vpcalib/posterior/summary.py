"""A chain's summary (posterior.json) and posterior draws checked against their calibration."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpcalib import __version__
from vpcalib.calibration.document import CalibrationFile, load_calibration
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.posterior.verdict import laplace_reference, posterior_verdict, verdict_warnings
from vpcalib.sampling.chain import (
    acceptance_from_chain,
    autocorr_time,
    convergence,
    flat_draws,
    read_chain,
    read_metadata,
)

SUMMARY_FORMAT = "vpcalib.posterior_summary"
#: Draws kept in a summary file for posterior-predictive tables.
SUMMARY_DRAWS = 200


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _verdict(meta: dict, draws, names, lstd):
    """The posterior's verdict (:func:`posterior_verdict`), or None where the
    chain's metadata and its calibration file lack calibrate's report."""
    ref = {k: meta[k] for k in ("laplace_status", "prior_sd") if k in meta}
    if len(ref) < 2:
        # a chain from before the reference was stored: its calibration, if still there
        try:
            ref = laplace_reference(_calibration_for(meta.get("calibration") or {}, ""))
        except InputError:
            return None
    if not ref or len(ref["laplace_status"]) != len(names):
        return None
    return posterior_verdict(draws, names, lstd, ref["prior_sd"], ref["laplace_status"])


def summarize_chain(path, *, discard: int | None = None, thin: int | None = None,
                    n_draws: int = SUMMARY_DRAWS, seed: int = 0) -> dict:
    """The posterior summary document of a chain file (posterior_summary schema).

    Per parameter: median, mean, sd, 5/95, 16/84 (68 %) and 2.5/97.5 (95 %)
    quantiles, τ, and the posterior's verdict against calibrate's Laplace
    report (:mod:`vpcalib.posterior.verdict`; ``warnings`` lists each
    disagreement); convergence state and message; up to ``n_draws`` thinned
    draws (chosen evenly with ``seed``) for predictive tables.
    """

    meta = read_metadata(path)
    chain, _ = read_chain(path)
    names = list(meta["names"])
    if chain.shape[0] < 2:
        raise InputError(f"the chain holds {chain.shape[0]} step(s); nothing to summarise",
                         path=str(path), field="/mcmc/chain", fix="run `vpcalib sample` (longer)")
    st = meta.get("settings", {})
    tau_factor = float(st.get("tau_factor", 50.0))
    ce = int(st.get("check_every", 100))
    prev = autocorr_time(chain[:chain.shape[0] - ce]) if chain.shape[0] > ce + 4 else None
    ok, tau, msg = convergence(chain, tau_factor, prev)
    draws, discard, thin = flat_draws(chain, tau if np.all(np.isfinite(tau)) else None,
                                      discard=discard, thin=thin)
    if draws.shape[0] < 2:
        raise InputError(f"after discarding {discard} and thinning by {thin}, {draws.shape[0]} draw(s) remain",
                         path=str(path), fix="use a longer chain or smaller --discard/--thin")

    acc = float(np.mean(acceptance_from_chain(chain)))
    q = np.quantile(draws, [0.025, 0.05, 0.16, 0.5, 0.84, 0.95, 0.975], axis=0)
    hat = meta.get("theta_hat") or [None] * len(names)
    lstd = meta.get("laplace_std") or [None] * len(names)
    params = []
    for k, n in enumerate(names):
        e = {"name": n, "median": float(q[3, k]), "mean": float(draws[:, k].mean()),
             "std": float(draws[:, k].std(ddof=1)), "q025": float(q[0, k]), "q05": float(q[1, k]),
             "q16": float(q[2, k]), "q84": float(q[4, k]), "q95": float(q[5, k]), "q975": float(q[6, k]),
             "tau": _num(tau[k])}
        if hat[k] is not None:
            e["theta_hat"] = float(hat[k])
        e["laplace_std"] = _num(lstd[k])
        params.append(e)
    verdict = _verdict(meta, draws, names, lstd)
    for e, v in zip(params, verdict or []):
        e["verdict"] = {k: v[k] for k in ("status", "laplace_status", "prior_ratio", "laplace_ratio", "flag",
                                          "reason")}
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(draws.shape[0], size=min(n_draws, draws.shape[0]), replace=False))
    corr = np.corrcoef(draws.T) if len(names) > 1 else np.ones((1, 1))
    tau_max = _num(np.max(tau)) if np.all(np.isfinite(tau)) else None
    return {
        "format": SUMMARY_FORMAT, "version": 1, "vpcalib_version": __version__,
        "chain": {"path": os.path.abspath(str(path)), "n_steps": int(chain.shape[0]),
                  "n_walkers": int(chain.shape[1]), "discard": int(discard), "thin": int(thin),
                  "n_draws": int(draws.shape[0])},
        "calibration": dict(meta.get("calibration") or {"path": "", "fingerprint": ""}),
        "names": names,
        "convergence": {"converged": bool(ok), "message": msg, "tau_factor": tau_factor,
                        "tau_max": tau_max,
                        "length_in_tau": None if tau_max is None else float(chain.shape[0] / tau_max),
                        "acceptance": _num(acc)},
        "parameters": params,
        "warnings": verdict_warnings(verdict) if verdict else [],
        "correlation": np.nan_to_num(corr).round(6).tolist(),
        "draws": draws[pick].tolist(),
    }


#: ``not_converged_fix`` asks for at most this many times the chain's stored steps at once.
MAX_STEP_GROWTH = 10


def not_converged_fix(calibration, chain, n_steps: int, tau_max=None, tau_factor: float = 50.0) -> str:
    """What to do about a chain that is not converged (``vpcalib sample`` / ``summarize`` exit 3):
    continue it, its stored steps kept, to twice its length or 1.25 x the ``tau_factor`` τ its
    largest τ estimate asks for, whichever is longer (a short chain's τ is an underestimate),
    but at most :data:`MAX_STEP_GROWTH` x its length: a τ that asks for more is a chain that
    barely moves, which the line then says, instead of asking for millions of steps."""
    cal = calibration or "CALIBRATION.json"
    n = max(int(n_steps), 1)
    steps = 2 * n
    need = None
    if tau_max is not None and np.isfinite(tau_max):
        need = int(np.ceil(1.25 * tau_factor * float(tau_max)))
        steps = min(max(steps, need), MAX_STEP_GROWTH * n)
    line = (f"fix: run it longer: vpcalib sample {cal} --out {chain} --resume --steps {steps} "
            "(--steps counts the stored steps), then summarize it again")
    if need is not None and need > steps:
        line += (f"; its largest τ ({float(tau_max):.0f} steps) asks for about {need} steps: a chain that barely "
                 "moves in some direction (vpcalib calibrate's warnings name parameters at their bounds, "
                 "which make such directions)")
    return line


def format_summary(doc: dict, max_lines: int = 40) -> str:
    """Readable lines: convergence statement, then one line per parameter."""
    c = doc["convergence"]
    lines = [c["message"],
             f"{doc['chain']['n_steps']} steps x {doc['chain']['n_walkers']} walkers, acceptance "
             f"{c['acceptance']:.2f}; burn-in {doc['chain']['discard']}, thin {doc['chain']['thin']}, "
             f"{doc['chain']['n_draws']} draws",
             f"  {'parameter':32s} {'median':>9s} {'68% interval':>21s} {'95% interval':>21s} {'tau':>6s}"]
    for e in doc["parameters"][:max_lines]:
        tau = "-" if e["tau"] is None else f"{e['tau']:.0f}"
        lines.append(f"  {e['name']:32s} {e['median']:9.4g} [{e['q16']:9.4g},{e['q84']:9.4g}] "
                     f"[{e['q025']:9.4g},{e['q975']:9.4g}] {tau:>6s}")
    if len(doc["parameters"]) > max_lines:
        lines.append(f"  ... {len(doc['parameters']) - max_lines} more in the file")
    lines += [f"warning: {w}" for w in doc.get("warnings", [])]
    return "\n".join(lines)


# -------------------------------------------------------------------- draws

@dataclass(frozen=True)
class PosteriorDraws:
    """θ draws with the calibration that interprets them.

    Attributes
    ----------
    theta : (M, P) ndarray
    median : (P,) ndarray      per-parameter posterior median
    calib : CalibrationFile
    source : str               the .h5 or summary file
    converged : bool
    message : str
    """

    theta: np.ndarray
    median: np.ndarray
    calib: CalibrationFile
    source: str
    converged: bool
    message: str


def _calibration_for(meta_cal: dict, source: str) -> CalibrationFile:
    path = (meta_cal or {}).get("path", "")
    # where it was, else a file of its name beside the posterior (a project copied or moved
    # as a whole); the fingerprint below decides whether it is the same calibration
    if path and not Path(path).exists() and (beside := Path(source).parent / Path(path).name).exists():
        path = str(beside)
    if not path or not Path(path).exists():
        raise InputError(f"the calibration this posterior was sampled from ({path or 'unknown'}) is not there, "
                         f"nor beside the posterior",
                         path=source, field="calibration.path",
                         fix="put that calibration.json back at its path or beside the posterior (or sample again)")
    calib = load_calibration(path)
    if calib.fingerprint != meta_cal.get("fingerprint"):
        raise InputError(f"{path} is not the calibration this posterior was sampled from "
                         f"(fingerprint {calib.fingerprint}, posterior expects {meta_cal.get('fingerprint')})",
                         path=source, field="calibration.fingerprint",
                         fix="restore that calibration, or run `vpcalib sample` again for this one")
    return calib


def load_draws(source, n_draws: int = SUMMARY_DRAWS, seed: int = 0) -> PosteriorDraws:
    """Posterior draws from a chain (.h5) or a summary (.json), checked against
    the calibration they came from."""
    source = str(source)
    if source.endswith(".json"):
        doc = read_json(source, "posterior_summary")
    else:
        doc = summarize_chain(source, n_draws=n_draws, seed=seed)
    calib = _calibration_for(doc["calibration"], source)
    if list(doc["names"]) != list(calib.names):
        raise InputError("posterior parameters differ from the calibration's θ names", path=source,
                         field="$.names", fix="sample again from this calibration")
    theta = np.asarray(doc["draws"], float)
    if theta.ndim != 2 or theta.shape[1] != len(calib.names):
        raise InputError(f"draws have shape {theta.shape}, expected (M, {len(calib.names)})", path=source,
                         field="$.draws", fix="re-run `vpcalib summarize`")
    med = np.array([e["median"] for e in doc["parameters"]])
    return PosteriorDraws(theta=theta[:n_draws], median=med, calib=calib, source=source,
                          converged=bool(doc["convergence"]["converged"]),
                          message=doc["convergence"]["message"])


