"""Benchmark of the posterior sampler (not a test).

1. Log-probability evaluations per second: emcee with the batched, jitted
   log-posterior (``vectorize=True``, one compiled call per half-ensemble)
   against emcee calling the jitted log-posterior one walker at a time
   (``vectorize=False``), same calibration, same walkers, same run.
   Also the rate of value-and-gradient evaluations (what the HMC move calls).
2. Wall time to a converged posterior (chain >= 50 τ) for a 12-chord
   calibration, run as `vpcalib sample` runs it (``--move hmc``, the default,
   after its warm-up, or ``mixed``) from the calibration written to a file;
   or, if the step/time budget ends first, the τ reached and the
   extrapolated time to 50 τ. The warm-up's time counts; the anchor's solve
   and compilation do not. Part 1 also times the batched density shared by
   ``--workers`` processes (vpcalib.sampling.workers), which part 2 uses.

Usage::

    .venv/bin/python scripts/bench_sample.py [--chords 12] [--sharing small|default]
        [--move hmc|mixed] [--warmup 80] [--reparam funnel|marginal|none] [--trajectory 1.6] [--workers auto] [--steps 4000]
        [--budget-s 600] [--compare-steps 20] [--skip-rates]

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
    ap.add_argument("--warmup", type=int, default=80, help="warm-up steps with --move hmc (0: none)")
    ap.add_argument("--reparam", choices=["funnel", "marginal", "none"], default="funnel",
                    help="HMC coordinates of part 2 (vpcalib sample --reparam): the funnel's non-centred "
                         "a⁰ (default) or θ itself (the previous sampler)")
    ap.add_argument("--trajectory", type=float, default=None,
                    help="leapfrog trajectory length of part 2 (vpcalib sample --trajectory; default 1.6)")
    ap.add_argument("--skip-rates", action="store_true", help="part 2 only")
    ap.add_argument("--workers", default="auto",
                    help="processes sharing each evaluation in part 1's extra row and in part 2 "
                         "(vpcalib sample --workers; default auto: one per core)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write-calibration", default=None, metavar="PATH",
                    help="write the benchmark calibration (calibration.json) to PATH and stop, for "
                         "`vpcalib sample PATH ...` pairs (docs/uncertainty.md)")
    args = ap.parse_args()

    from vpcalib.calibration.config import DEFAULT_CONFIG
    from vpcalib.core.player import default_player
    from vpcalib.posterior.run import DEFAULT_LAPLACE_WEIGHT, default_walkers, initial_walkers
    from vpcalib.posterior.synthetic import SMALL_SHARING, synthetic_calibration
    from vpcalib.sampling.workers import available_cores, resolve_workers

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
          f"{time.perf_counter() - t0:.1f} s (compilation included); {available_cores()} CPU cores")
    if args.write_calibration:
        import vpcalib.calibration as cal
        from vpcalib.core.io import write_json

        write_json(args.write_calibration, cal.result_document(res, syn.measurements), "calibration")
        print(f"wrote {args.write_calibration}")
        return
    p0 = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, W, seed=args.seed)
    workers = resolve_workers(args.workers if args.workers == "auto" else int(args.workers), W // 2)
    if not args.skip_rates:
        rates_part(args, prob, res, p0, W, P, lw, workers)
    convergence_part(args, res, syn, W, lw, workers)


def rates_part(args, prob, res, p0, W, P, lw, workers):
    import emcee

    from vpcalib.posterior.batched import batched_log_posterior, single_log_posterior
    from vpcalib.sampling.moves import default_moves, laplace_factor

    batched = batched_log_posterior(prob, chunk=W // 2)
    single = single_log_posterior(prob, anchor=batched.anchor)
    shared = batched_log_posterior(prob, chunk=W // 2, anchor=batched.anchor, workers=workers)
    plain_single = single_log_posterior(prob, method="plain")
    plain_batched = batched_log_posterior(prob, chunk=W // 2, method="plain")
    t = time.perf_counter()
    for f in (batched, plain_batched, shared):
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
    for name, fn, vec in [("batched", batched, True), (f"batched, {workers} proc", shared, True),
                          ("single", single, False),
                          ("plain batched", plain_batched, True), ("plain single", plain_single, False)]:
        rates[name] = emcee_rate(fn, vec)
    print(f"[1] log-prob evals/s over {args.compare_steps} emcee steps ({W} walkers):")
    for name, (r, dt) in rates.items():
        print(f"    {name:14s} {r:8.1f}/s ({dt:.1f} s)")
    rb = rates["batched"][0]
    print(f"    batched / one walker per call (same fast density): {rb / rates['single'][0]:.2f}x (goal >= 20x)")
    rs = rates[f"batched, {workers} proc"][0]
    print(f"    batched in {workers} processes (--workers) / one walker per call: {rs / rates['single'][0]:.2f}x; "
          f"/ batched in one process: {rs / rb:.2f}x")
    shared.close()
    print(f"    batched / plain one walker per call (the previous path): {rb / rates['plain single'][0]:.1f}x")
    print(f"    batched / plain batched: {rb / rates['plain batched'][0]:.1f}x; of the chords the corrector "
          f"left {100 * batched.newton_fraction:.1f} % to Newton, {100 * batched.fallback_fraction:.2f} % to the "
          f"full minimiser")

    # value against value-and-gradient at the same walkers (θ̂'s Laplace draws)
    vfn = batched_log_posterior(prob, chunk=W, anchor=batched.anchor)
    vfn(p0), vfn.value_and_grad(p0)     # compile outside the timing
    rate = {}
    for name, fn in (("value", vfn), ("value and gradient", vfn.value_and_grad)):
        t = time.perf_counter()
        for _ in range(5):
            fn(p0)
        rate[name] = 5 * W / (time.perf_counter() - t)
    print(f"    at the start walkers, one call of {W}: value {rate['value']:.1f} walker evals/s, value and "
          f"gradient (HMC) {rate['value and gradient']:.1f}/s: "
          f"{rate['value'] / rate['value and gradient']:.2f}x the cost of a value")
    # HMC's own call (value and gradient, all walkers at once) against the
    # same call one walker at a time, same density, same walkers
    one = batched_log_posterior(prob, chunk=1, anchor=batched.anchor)
    one.value_and_grad(p0[:1])
    t = time.perf_counter()
    for _ in range(5):
        for w in range(W):
            one.value_and_grad(p0[w:w + 1])
    r1 = 5 * W / (time.perf_counter() - t)
    print(f"    value and gradient one walker per call {r1:.1f}/s: batching {W} a call is "
          f"{rate['value and gradient'] / r1:.2f}x (goal >= 20x)")


def convergence_part(args, res, syn, W, lw, workers):
    # part 2 runs what `vpcalib sample` runs, from a calibration file
    import vpcalib.calibration as cal
    from vpcalib.calibration.document import load_calibration
    from vpcalib.core.io import write_json
    from vpcalib.posterior.run import sample_posterior
    from vpcalib.sampling.chain import SamplerSettings
    from vpcalib.sampling.warmup import WarmupSettings, windows_for

    traj = {} if args.trajectory is None else {"trajectory": args.trajectory}
    warmup = WarmupSettings(windows=windows_for(args.warmup), **traj) if args.move == "hmc" else None
    with tempfile.TemporaryDirectory() as d:
        write_json(os.path.join(d, "cal.json"), cal.result_document(res, syn.measurements), "calibration")
        calib = load_calibration(os.path.join(d, "cal.json"))
        path = os.path.join(d, "bench.h5")
        t = time.perf_counter()
        rep = sample_posterior(calib, path, SamplerSettings(max_steps=args.steps, seed=args.seed, progress=False,
                                                            max_wall_s=args.budget_s),
                               n_walkers=W, move=args.move, laplace_weight=lw, warmup=warmup,
                               workers=workers, reparam=args.reparam)
        total = time.perf_counter() - t
    if args.move == "hmc":
        print((f"[2] moves: HMC after a warm-up of {rep.extra['warmup_steps']} steps "
               f"({rep.extra['warmup_s']:.1f} s)" if rep.extra.get("warmup_steps")
               else "[2] moves: HMC (Laplace-preconditioned, no warm-up)") + f", coordinates: {args.reparam}")
    else:
        print(f"[2] moves: Laplace independence {lw:.2f}, stretch {1 - lw:.2f}")
    print(f"    each evaluation shared by {rep.extra['workers']} process(es) (--workers)")
    warm_s = rep.extra.get("warmup_s", 0.0)
    tau_max = float(np.nanmax(rep.tau))
    per_step = rep.wall_s / max(rep.steps_this_run, 1)
    need = 50 * tau_max
    print(f"    chain: {rep.n_steps} steps in {rep.wall_s:.1f} s ({per_step * 1e3:.0f} ms/step, "
          f"{rep.n_logprob_evals / rep.wall_s:.0f} evals/s), acceptance {rep.acceptance:.2f}, max τ {tau_max:.1f} "
          f"({rep.names[int(np.nanargmax(rep.tau))]}), median τ {np.nanmedian(rep.tau):.1f}")
    print(f"    {rep.message}")
    print(f"    set-up (anchor, compilation) {total - warm_s - rep.wall_s:.1f} s, not counted below")
    if rep.converged:
        print(f"    wall time to a converged posterior: {warm_s + rep.wall_s:.1f} s = warm-up {warm_s:.1f} s + "
              f"chain {rep.wall_s:.1f} s (goal <= 120 s)")
    else:
        print(f"    extrapolated wall time to 50 τ = {need:.0f} steps: {warm_s + need * per_step:.0f} s "
              f"(warm-up {warm_s:.0f} s included; goal <= 120 s)")


if __name__ == "__main__":
    main()
