"""Benchmark (not a test): calibration wall time, implicit-gradient LM vs a derivative-free search.

For each chord count: synthetic measurements of the default player (1.5 deg
noise), then

* the calibration fit (:func:`vpcalib.calibration.outer.fit`: Levenberg-Marquardt on
  the whitened outer residuals, Jacobians by implicit differentiation), timed
  after a first call that compiles;
* the same outer loss minimised by scipy's Powell method (derivative-free),
  with the same inner solver, warm-started from the previous evaluation's
  minima, from the same start, in the same run (capped at --dfo-maxfev
  evaluations).

Prints both wall times, both final losses and the ratio. Usage::

    .venv/bin/python scripts/bench_calibrate.py --chords 12,48 --dfo-chords 12 --dfo-maxfev 4000
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chords", default="12,48", help="comma-separated chord counts")
    ap.add_argument("--dfo-chords", default="12", help="chord counts that also run the Powell baseline")
    ap.add_argument("--dfo-maxfev", type=int, default=4000, help="Powell evaluation cap")
    ap.add_argument("--noise-deg", type=float, default=1.5)
    args = ap.parse_args(argv)

    from scipy.optimize import minimize

    import vpcalib.calibration as cal
    from vpcalib.core._jax import jax, jnp
    from vpcalib.core.chords import load_library
    from vpcalib.core.player import default_player

    pl = default_player()
    lib = load_library("builtin")
    dfo = {int(x) for x in args.dfo_chords.split(",") if x}
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    for n in [int(x) for x in args.chords.split(",")]:
        positions = lib[:n] if n <= len(lib) else [lib[k % len(lib)] for k in range(n)]
        meas = cal.synthetic_measurements(pl, positions, args.noise_deg, 0)
        prob = cal.build_problem(meas)
        t = time.perf_counter()
        cal.fit(prob)
        t_first = time.perf_counter() - t
        t = time.perf_counter()
        res = cal.fit(prob)
        t_fit = time.perf_counter() - t
        print(f"\n{n} chords, {len(prob.theta_names)} parameters")
        print(f"  implicit-gradient LM: {t_fit:8.2f} s after compilation (first call {t_first:.1f} s), "
              f"{res.iterations} iterations, {res.n_evals} solves, loss {res.loss_initial:.6g} -> "
              f"{res.loss:.6g}, {res.message}")
        if n not in dfo:
            continue
        state = {"y": prob.y_warm, "n": 0}
        lo, hi = np.asarray(prob.lower), np.asarray(prob.upper)

        def loss(theta):
            th = np.clip(theta, lo, hi)  # same support as the fit
            r, y = cal.residuals_and_minima(jnp.asarray(th), prob, state["y"])
            r = np.asarray(r)
            val = float(r @ r)
            if np.isfinite(val):
                state["y"] = y
            state["n"] += 1
            return val if np.isfinite(val) else 1e300

        loss(np.asarray(prob.theta_hat))  # compiled already; warm the cache of this closure
        state["y"], state["n"] = prob.y_warm, 0
        t = time.perf_counter()
        out = minimize(loss, np.asarray(prob.theta_hat), method="Powell",
                       options={"maxfev": args.dfo_maxfev, "xtol": 1e-8, "ftol": 1e-12})
        t_dfo = time.perf_counter() - t
        print(f"  Powell (derivative-free): {t_dfo:8.2f} s, {state['n']} solves, loss {out.fun:.6g} "
              f"({out.message.strip() if isinstance(out.message, str) else out.message})")
        better = "lower or equal" if res.loss <= out.fun * (1 + 1e-9) else "HIGHER"
        print(f"  ratio Powell / LM wall time: {t_dfo / t_fit:8.1f}x; LM loss is {better} "
              f"({res.loss:.6g} vs {out.fun:.6g})")


if __name__ == "__main__":
    main()
