"""Benchmark of the posterior sampler (not a test).

1. Log-probability evaluations per second: emcee with the batched, jitted
   log-posterior (``vectorize=True``, one compiled call per half-ensemble)
   against emcee calling the jitted log-posterior one walker at a time
   (``vectorize=False``), same calibration, same walkers, same run.
2. Wall time to a converged posterior (chain >= 50 τ) for a 12-chord
   calibration, or, if the step/time budget ends first, the τ reached and the
   extrapolated time to 50 τ.

Usage::

    .venv/bin/python scripts/bench_sample.py [--chords 12] [--sharing small|default]
        [--steps 4000] [--budget-s 600] [--compare-steps 20]

Compilation is done before any timing. Prints ratios against the baseline.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

CHORDS_12 = ["C", "G", "Am", "D", "Em", "E", "A", "Dm", "F", "C7", "G7", "E7"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chords", type=int, default=12)
    ap.add_argument("--sharing", choices=["small", "default"], default="small")
    ap.add_argument("--steps", type=int, default=4000, help="step budget of the convergence run")
    ap.add_argument("--budget-s", type=float, default=600.0, help="wall budget of the convergence run")
    ap.add_argument("--compare-steps", type=int, default=20, help="emcee steps per mode in part 1")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import emcee

    from vpcalib.calibrate import DEFAULT_CONFIG
    from vpcalib.player import default_player
    from vpcalib.posterior import (SMALL_SHARING, batched_log_posterior, default_walkers, initial_walkers,
                                   single_log_posterior, synthetic_calibration)
    from vpcalib.sampler import SamplerSettings, environment_threads, run_chain

    ids = CHORDS_12[:args.chords]
    sharing = SMALL_SHARING if args.sharing == "small" else DEFAULT_CONFIG["sharing"]
    t0 = time.perf_counter()
    syn = synthetic_calibration(default_player(), ids, sharing=sharing, seed=args.seed)
    res = syn.fit
    prob = res.problem
    P = len(prob.theta_names)
    W = default_walkers(P)
    print(f"calibration: {len(ids)} chords, {P} parameters, {W} walkers; built and fitted in "
          f"{time.perf_counter() - t0:.1f} s (compilation included); {environment_threads()} CPU cores")
    p0 = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, W, seed=args.seed)
    batched = batched_log_posterior(prob, chunk=W // 2)
    single = single_log_posterior(prob)
    t = time.perf_counter()
    batched(p0)
    single(p0[0])
    print(f"compiled both log-probabilities in {time.perf_counter() - t:.1f} s")

    def emcee_rate(fn, vectorize):
        calls = [0]

        def counted(x):
            calls[0] += (np.shape(x)[0] if vectorize else 1)
            return fn(x)

        s = emcee.EnsembleSampler(W, P, counted, vectorize=vectorize)
        t = time.perf_counter()
        s.run_mcmc(p0, args.compare_steps, progress=False)
        dt = time.perf_counter() - t
        return calls[0] / dt, dt

    r_b, dt_b = emcee_rate(batched, True)
    r_s, dt_s = emcee_rate(single, False)
    print(f"[1] log-prob evals/s over {args.compare_steps} emcee steps: batched {r_b:.1f}/s ({dt_b:.1f} s), "
          f"one walker per call {r_s:.1f}/s ({dt_s:.1f} s); ratio batched/single = {r_b / r_s:.2f}x "
          f"(goal >= 20x)")

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "bench.h5")
        rep = run_chain(batched, p0, path, SamplerSettings(max_steps=args.steps, seed=args.seed, progress=False,
                                                           max_wall_s=args.budget_s),
                        names=prob.theta_names)
    tau_max = float(np.nanmax(rep.tau))
    per_step = rep.wall_s / max(rep.steps_this_run, 1)
    need = 50 * tau_max
    print(f"[2] {rep.n_steps} steps in {rep.wall_s:.1f} s ({per_step * 1e3:.0f} ms/step, "
          f"{rep.n_logprob_evals / rep.wall_s:.0f} evals/s), acceptance {rep.acceptance:.2f}, max τ {tau_max:.1f}")
    print(f"    {rep.message}")
    if rep.converged:
        print(f"    wall time to a converged posterior: {rep.wall_s:.1f} s (goal <= 120 s)")
    else:
        print(f"    extrapolated wall time to 50 τ = {need:.0f} steps: {need * per_step:.0f} s (goal <= 120 s)")


if __name__ == "__main__":
    main()
