"""``vpcalib sample``: emcee posterior of a calibration, persisted to HDF5."""
from __future__ import annotations

from vpcalib.calibration.document import load_calibration
from vpcalib.calibration.goodness import misfit_warning
from vpcalib.cli.args import SEED, finite_float, input_file, int_range, output_file
from vpcalib.core.errors import InputError
from vpcalib.posterior.run import DEFAULT_LAPLACE_WEIGHT, sample_posterior
from vpcalib.posterior.summary import not_converged_fix, summarize_chain
from vpcalib.sampling.chain import SamplerSettings
from vpcalib.sampling.warmup import DEFAULT_WINDOWS, MIN_WARMUP_STEPS, WarmupSettings, windows_for

#: Step and walker budgets beyond any run this machine could finish (refused, not allocated).
MAX_STEPS = 10_000_000
MAX_WALKERS = 10_000


def add_parser(sub):
    p = sub.add_parser("sample", help="sample the posterior of a calibration (emcee, HDF5 chain)",
                       description="Run emcee on the calibration's log-posterior (same misfit, priors "
                                   "and gauge as `vpcalib calibrate`), walkers started around the "
                                   "optimum by its Laplace covariance; moves: Hamiltonian Monte Carlo "
                                   "preconditioned by the Laplace covariance (default), or Laplace "
                                   "independence proposals mixed with emcee's stretch move. Stops when the chain is >= "
                                   "--tau-factor autocorrelation times long or after --steps steps "
                                   "(the total, counting resumed steps). Ctrl-C stops cleanly after "
                                   "the current step; --resume continues a stopped or killed run. Exit "
                                   "status 3: the chain is written but NOT converged (one line says "
                                   "how to run it longer); 130: interrupted.")
    p.add_argument("calibration", type=input_file(), help="calibration.json written by `vpcalib calibrate`")
    p.add_argument("--out", default="posterior.h5", type=output_file((".h5", ".hdf5")), help="chain file (HDF5)")
    p.add_argument("--steps", type=int_range(1, MAX_STEPS), default=5000, help="total step budget (default 5000)")
    p.add_argument("--move", choices=["hmc", "mixed"], default="hmc",
                   help="hmc: Hamiltonian Monte Carlo, each walker its own chain (default); mixed: "
                        "Laplace independence proposals and emcee's stretch move (see --laplace-weight)")
    p.add_argument("--walkers", type=int_range(2, MAX_WALKERS), default=None, help="walkers (even; default 16 with --move hmc; "
                                                             "with --move mixed >= 2 x parameters, default "
                                                             "2 x parameters + 2, or 16 with "
                                                             "--laplace-weight 1)")
    p.add_argument("--laplace-weight", type=finite_float(0, 1), default=None,
                   help="with --move mixed: probability per step of the Laplace independence move "
                        "(the rest: emcee's stretch move); default 0.8, 0: stretch only")
    p.add_argument("--warmup", type=int_range(0, MAX_STEPS), default=None,
                   help="with --move hmc: warm-up steps before the chain (default 80; 0: none), in three "
                        "windows that move the metric and step size to the posterior; not stored "
                        "as draws. A resumed run keeps its stored warm-up")
    p.add_argument("--reparam", choices=["funnel", "marginal", "none"], default="funnel",
                   help="with --move hmc: the coordinates HMC runs in; funnel (default): each a⁰ that a "
                        "fitted γ group pulls is sampled relative to its spread given that log γ "
                        "(non-centred, with its Jacobian: the same posterior); marginal: the funnel, and "
                        "each log-weight through a sinh-arcsinh map fitted to its warm-up draws (for a "
                        "skewed weight with a wall); none: θ itself. A resumed run keeps its stored choice")
    p.add_argument("--trajectory", type=finite_float(0, 100, lo_open=True), default=None,
                   help="with --move hmc: leapfrog trajectory length (step x steps) in the metric's "
                        "whitened units, kept as the warm-up tunes the step (default 1.6; shorter: fewer "
                        "gradients a step, a larger τ). A resumed run keeps its stored value")
    p.add_argument("--workers", default="auto",
                   help="processes that share each log-posterior evaluation, one per core: 'auto' "
                        "(default: the cores this process may use, at most 4) or a number; 1: none. "
                        "Resume with the same value for a bit-identical continuation")
    p.add_argument("--resume", action="store_true", help="continue the chain in --out")
    p.add_argument("--seed", type=SEED, default=0, help="random seed of a fresh run")
    p.add_argument("--check-every", type=int_range(1, MAX_STEPS), default=100, help="steps between convergence checks")
    p.add_argument("--tau-factor", type=finite_float(0, 1e6, lo_open=True), default=50.0,
                   help="converged when the chain is this many autocorrelation times long")
    p.add_argument("--init-scale", type=finite_float(0, 100, lo_open=True), default=1.0,
                   help="spread of the starting walkers in Laplace standard deviations")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys

    import numpy as np

    for name in ("steps", "check_every"):
        if getattr(args, name) < 1:
            raise InputError("must be >= 1", field="--" + name.replace("_", "-"))
    if not args.tau_factor > 0 or not args.init_scale > 0:
        raise InputError("must be > 0", field="--tau-factor/--init-scale")

    lw = DEFAULT_LAPLACE_WEIGHT if args.laplace_weight is None else args.laplace_weight
    if not 0.0 <= lw <= 1.0:
        raise InputError(f"{lw} is not a probability", field="--laplace-weight", fix="give a number in [0, 1]")
    from pathlib import Path

    if Path(args.out).exists() and not args.resume:
        # hours of sampling are not overwritten by a forgotten flag
        raise InputError("exists", path=args.out,
                         fix="pass --resume to continue this chain, or delete it / choose another --out")
    if args.resume and not Path(args.out).exists():
        # a typo in the path would otherwise start a new chain without a word
        raise InputError("no chain to resume", path=args.out,
                         fix="check the --out path, or drop --resume to start a new chain")

    if args.warmup and args.move != "hmc":
        raise InputError("a warm-up is for --move hmc", field="--warmup", fix="drop --warmup or use --move hmc")
    try:
        windows = DEFAULT_WINDOWS if args.warmup is None else windows_for(args.warmup)
        warmup = (WarmupSettings(windows=windows) if args.trajectory is None
                  else WarmupSettings(windows=windows, trajectory=args.trajectory))
    except ValueError as e:
        raise InputError(str(e), field="--warmup", fix=f"give 0 (no warm-up) or >= {MIN_WARMUP_STEPS} steps") from None
    workers = args.workers
    if workers != "auto":
        try:
            workers = int(workers)
        except ValueError:
            workers = 0
        if workers < 1:
            raise InputError(f"{args.workers!r} is not a process count", field="--workers",
                             fix="give 'auto' or a whole number >= 1")
    calib = load_calibration(args.calibration)
    misfit = misfit_warning(calib.doc.get("fit_quality"))
    if misfit:
        # the chain samples the same misfit: its spread is understated as the Laplace errors are
        print(f"warning: the posterior of this calibration is overconfident: {misfit}")
    settings = SamplerSettings(max_steps=args.steps, check_every=args.check_every,
                               tau_factor=args.tau_factor, seed=args.seed, progress=not args.quiet)
    rep = sample_posterior(calib, args.out, settings, n_walkers=args.walkers, resume=args.resume,
                           init_scale=args.init_scale, move=args.move, laplace_weight=lw,
                           warmup=warmup, workers=workers, reparam=args.reparam)
    if rep.extra.get("warmup_steps"):
        print(f"warm-up: {rep.extra['warmup_steps']} steps in {rep.extra['warmup_s']:.1f} s (not stored as draws)")
    if rep.extra.get("workers", 1) > 1:
        print(f"each evaluation shared by {rep.extra['workers']} processes (--workers)")
    print(f"{rep.n_steps} steps x {rep.n_walkers} walkers ({rep.steps_this_run} this run, "
          f"{rep.wall_s:.1f} s, {rep.n_logprob_evals / max(rep.wall_s, 1e-9):.0f} log-prob evals/s); "
          f"acceptance {rep.acceptance:.2f}")
    if rep.extra.get("nan_log_prob"):
        print(f"warning: {rep.extra['nan_log_prob']} log-probability evaluations were NaN (counted as -inf)")
    print(f"  {'parameter':32s} {'tau (steps)':>11s}")
    for n, t in zip(rep.names, rep.tau):
        print(f"  {n:32s} {t:11.1f}" if np.isfinite(t) else f"  {n:32s} {'-':>11s}")
    print(rep.message)
    try:
        warnings = summarize_chain(args.out)["warnings"] if rep.n_steps >= 2 else []
    except InputError:
        warnings = []  # too few draws after burn-in to judge: the message above says it is not converged
    for w in warnings:
        print(f"warning: the posterior disagrees with calibrate: {w}")
    print(f"wrote {args.out}")
    if rep.stopped_by == "interrupted":
        return 130
    if not rep.converged:
        # done but flagged (docs/cli.md, status 3): the chain is written, its intervals are rough
        tau_max = float(np.max(rep.tau)) if len(rep.tau) and np.all(np.isfinite(rep.tau)) else None
        fix = not_converged_fix(args.calibration, args.out, rep.n_steps, tau_max, rep.tau_factor)
        print(f"vpcalib sample: {rep.message} ({fix})", file=sys.stderr)
        return 3
    return 0
