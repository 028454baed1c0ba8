"""Benchmark of the posterior sampler (not a test).

1. Log-probability evaluations per second: emcee with the batched, jitted
   log-posterior (``vectorize=True``, one compiled call per half-ensemble)
   against emcee calling the jitted log-posterior one walker at a time
   (``vectorize=False``), same calibration, same walkers, same run.
   Also the rate of value-and-gradient evaluations (what the HMC move calls).
2. Wall time to a converged posterior (chain >= 50 τ) for a 12-chord
   calibration with `vpcalib sample`'s moves (``--move hmc``, the default, or
   ``mixed``), or, if the step/time budget ends first, the τ reached and the
   extrapolated time to 50 τ.

Usage::

    .venv/bin/python scripts/bench_sample.py [--chords 12] [--sharing small|default]
        [--move hmc|mixed] [--steps 4000] [--budget-s 600] [--compare-steps 20]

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
    ap.add_argument("--walkers", type=int, default=None, help="default: vpcalib's default for P")
    ap.add_argument("--move", choices=["hmc", "mixed"], default="hmc",
                    help="moves of the convergence run (part 2): vpcalib's default HMC, or Laplace "
                         "independence + stretch (--laplace-weight)")
    ap.add_argument("--laplace-weight", type=float, default=None,
                    help="probability of the Laplace move with --move mixed, and in part 1 (default "
                         "vpcalib's; 0: stretch only)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import emcee

    from vpcalib.calibrate import DEFAULT_CONFIG
    from vpcalib.player import default_player
    from vpcalib.moves import default_moves, laplace_factor
    from vpcalib.posterior import (DEFAULT_LAPLACE_WEIGHT, SMALL_SHARING, batched_log_posterior, default_walkers, initial_walkers,
                                   single_log_posterior, synthetic_calibration)
    from vpcalib.sampler import SamplerSettings, environment_threads, run_chain

    ids = CHORDS_12[:args.chords]
    sharing = SMALL_SHARING if args.sharing == "small" else DEFAULT_CONFIG["sharing"]
    t0 = time.perf_counter()
    syn = synthetic_calibration(default_player(), ids, sharing=sharing, seed=args.seed)
    res = syn.fit
    prob = res.problem
    P = len(prob.theta_names)
    lw = DEFAULT_LAPLACE_WEIGHT if args.laplace_weight is None else args.laplace_weight
    W = args.walkers or default_walkers(P, lw, args.move)
    print(f"calibration: {len(ids)} chords, {P} parameters, {W} walkers; built and fitted in "
          f"{time.perf_counter() - t0:.1f} s (compilation included); {environment_threads()} CPU cores")
    p0 = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, W, seed=args.seed)
    batched = batched_log_posterior(prob, chunk=W // 2)
    single = single_log_posterior(prob, anchor=batched.anchor)
    plain_single = single_log_posterior(prob, method="plain")
    plain_batched = batched_log_posterior(prob, chunk=W // 2, method="plain")
    t = time.perf_counter()
    for f in (batched, plain_batched):
        f(p0)
    single(p0[0])
    plain_single(p0[0])
    print(f"compiled the log-probabilities in {time.perf_counter() - t:.1f} s")
    ref = plain_batched(p0)
    print(f"    fast vs plain density at the start: max |diff| {np.max(np.abs(batched(p0) - ref)):.1e}")

    # part 1 only measures evaluation rates; with fewer than 2 P walkers
    # (HMC's default) emcee's stretch move refuses to run, so Laplace only
    lw1 = lw if W >= 2 * P else 1.0
    chol = laplace_factor(res.cov, width=np.asarray(prob.upper - prob.lower))
    moves = default_moves(res.theta, chol, lw1)

    def emcee_rate(fn, vectorize):
        calls = [0]

        def counted(x):
            calls[0] += (np.shape(x)[0] if vectorize else 1)
            return fn(x)

        s = emcee.EnsembleSampler(W, P, counted, vectorize=vectorize, moves=moves)
        t = time.perf_counter()
        s.run_mcmc(p0, args.compare_steps, progress=False, skip_initial_state_check=True)
        dt = time.perf_counter() - t
        return calls[0] / dt, dt

    rates = {}
    for name, fn, vec in [("batched", batched, True), ("single", single, False),
                          ("plain batched", plain_batched, True), ("plain single", plain_single, False)]:
        rates[name] = emcee_rate(fn, vec)
    print(f"[1] log-prob evals/s over {args.compare_steps} emcee steps ({W} walkers):")
    for name, (r, dt) in rates.items():
        print(f"    {name:14s} {r:8.1f}/s ({dt:.1f} s)")
    rb = rates["batched"][0]
    print(f"    batched / one walker per call (same fast density): {rb / rates['single'][0]:.2f}x (goal >= 20x)")
    print(f"    batched / plain one walker per call (the previous path): {rb / rates['plain single'][0]:.1f}x")
    print(f"    batched / plain batched: {rb / rates['plain batched'][0]:.1f}x; of the chords the corrector "
          f"left {100 * batched.newton_fraction:.1f} % to Newton, {100 * batched.fallback_fraction:.2f} % to the "
          f"full minimiser")

    batched.value_and_grad(p0)          # compile outside the timing
    t = time.perf_counter()
    for _ in range(3):
        batched.value_and_grad(p0)
    vg = 3 * W / (time.perf_counter() - t)
    print(f"    value and gradient (HMC): {vg:.1f} walker evals/s, {rb / vg:.2f}x the cost of a value")
    chain_lp = batched
    if args.move == "hmc":
        from vpcalib.moves import HMCMove
        chain_lp = batched_log_posterior(prob, chunk=W, anchor=batched.anchor)   # as `vpcalib sample`
        chain_lp.value_and_grad(p0)
        moves = [(HMCMove(chain_lp.value_and_grad, res.theta, chol), 1.0)]
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "bench.h5")
        rep = run_chain(chain_lp, p0, path, SamplerSettings(max_steps=args.steps, seed=args.seed, progress=False,
                                                           max_wall_s=args.budget_s),
                        names=prob.theta_names, moves=moves)
        print("[2] moves: HMC (Laplace-preconditioned)" if args.move == "hmc"
              else f"[2] moves: Laplace independence {lw:.2f}, stretch {1 - lw:.2f}")
    tau_max = float(np.nanmax(rep.tau))
    per_step = rep.wall_s / max(rep.steps_this_run, 1)
    need = 50 * tau_max
    print(f"    chords: {100 * chain_lp.newton_fraction:.1f} % to Newton, {100 * chain_lp.fallback_fraction:.2f} % "
          f"to the full minimiser (whole run)")
    print(f"    {rep.n_steps} steps in {rep.wall_s:.1f} s ({per_step * 1e3:.0f} ms/step, "
          f"{rep.n_logprob_evals / rep.wall_s:.0f} evals/s), acceptance {rep.acceptance:.2f}, max τ {tau_max:.1f}")
    print(f"    {rep.message}")
    if rep.converged:
        print(f"    wall time to a converged posterior: {rep.wall_s:.1f} s (goal <= 120 s)")
    else:
        print(f"    extrapolated wall time to 50 τ = {need:.0f} steps: {need * per_step:.0f} s (goal <= 120 s)")


if __name__ == "__main__":
    main()
