"""``vpcalib calibrate``: fit a⁰ and the energy weights to measured chord poses."""
from __future__ import annotations

import vpcalib.calibration as cal
from vpcalib.calibration.goodness import fit_summary, worst_photo_lines
from vpcalib.cli.args import EXIT_PARTIAL, SEED, input_file, int_range, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.implicit import ADJOINTS
from vpcalib.core.io import output_lock, read_json, write_json
from vpcalib.core.params import load_params


def add_parser(sub):
    p = sub.add_parser("calibrate", help="fit a0 and the energy weights to measurements",
                       description="Fit the energy parameters θ (relaxed angles a0, log-weights, palm "
                                   "prior) so that the energy minimum of each photographed chord "
                                   "matches its measured angles (bilevel fit, implicit gradients). "
                                   "Writes data_schema/calibration.schema.json. Exit status 3: "
                                   "written but flagged (a misfit, not a usable model, or not "
                                   "converged; the WARNING lines say which).")
    p.add_argument("measurements", type=input_file(), help="measurements.json from `vpcalib measure`")
    p.add_argument("--out", default="calibration.json", type=output_file(), help="output calibration file (JSON)")
    p.add_argument("--config", default=None, type=input_file(),
                   help="calibration config JSON (data_schema/calibration_config.schema.json): "
                        "parameter sharing, prior, reference preset")
    p.add_argument("--holdout", default=None,
                   help="held-out chords: a number K (K chords chosen at random, see --seed) or "
                        "comma-separated chord ids; they are not fitted, only predicted")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the --holdout K choice")
    p.add_argument("--max-iter", type=int_range(1, 100_000), default=None, help="outer iterations (default: config, 60)")
    p.add_argument("--adjoint", choices=ADJOINTS, default="structured",
                   help="reverse pass of the implicit gradient through each chord's minimum: "
                        "'structured' (default; exact Hessian from the energy's structure) or "
                        "'jaxopt' (jaxopt's custom_fixed_point; same gradients, slower)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(run=run)
    return p


def _holdout_arg(text):
    if text is None:
        return None
    text = text.strip()
    if text.isdigit():
        return int(text)
    return [s.strip() for s in text.split(",") if s.strip()]


def run(args) -> int:
    import sys
    import time

    meas = read_json(args.measurements, "measurements")
    cfg = cal.load_config(args.config)
    if args.max_iter is not None:
        cfg["max_iter"] = args.max_iter
    hold = _holdout_arg(args.holdout)
    if hold is None and cfg.get("holdout"):
        hold = list(cfg["holdout"])
    try:
        hold_idx = cal.holdout_indices(meas, hold, args.seed) if hold else []
    except InputError as e:
        raise InputError(e.message, path=str(args.measurements), field=e.field, fix=e.fix) from None
    cfg["holdout"] = sorted({meas["photos"][k]["chord"] for k in hold_idx})
    warnings: list = []
    problem = cal.build_problem(meas, cfg, path=str(args.measurements), exclude=hold_idx,
                                warnings=warnings, adjoint=args.adjoint)
    quiet = args.quiet
    say = (lambda *a: None) if quiet else (lambda m: print(m, file=sys.stderr, flush=True))  # noqa: E731
    # inputs checked: a second `vpcalib calibrate` into the same --out meanwhile is refused in one
    # line (core.io.output_lock), instead of both fitting and saying "wrote"; the inputs'
    # warnings only once the lock is held, so that the refusal is the one line
    with output_lock(args.out, "this calibration"):
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        say(f"calibrating {len(problem.theta_names)} parameters on {problem.n_photos} photos "
            f"({len(set(problem.info.chord_ids))} chords; {len(hold_idx)} held out"
            + (f": {', '.join(cfg['holdout'])}" if hold_idx else "") + "); first call compiles")
        t0 = time.perf_counter()
        result = cal.fit(problem, progress=None if quiet else cal.progress_printer())
        say(f"{'converged' if result.converged else 'NOT converged'} ({result.message}) after "
            f"{result.iterations} iterations, loss {result.loss_initial:.4g} -> {result.loss:.4g}, "
            f"{time.perf_counter() - t0:.1f} s")
        if not result.converged:
            # said now, even with --quiet (the exit status is 3 for it); stored in the document
            warnings.append(f"outer fit did not converge: {result.message}")
            print(f"WARNING: {warnings[-1]}", file=sys.stderr)
        holdout = None
        if hold_idx:
            holdout = cal.evaluate_holdout(meas, hold_idx, result.params, load_params(cfg["reference"]),
                                           path=str(args.measurements), solver=problem.info.solver,
                                           batch_size=problem.n_photos)
            s = holdout["summary"]
            say(f"held-out photos: {s['n']}, angle RMS vs measured {s['rms_deg_vs_measured']:.2f} deg "
                f"(reference preset {s['rms_deg_vs_measured_reference']:.2f} deg)")
        weak = [d["name"] for d in result.determinability if d["status"] != "determined"]
        if weak:
            say(f"set mostly by the prior (weakly determined by these chords): {', '.join(weak)}")
        doc = cal.result_document(result, meas, measurements_path=str(args.measurements), holdout=holdout,
                                  warnings=warnings, holdout_photos=hold_idx)
        write_json(args.out, doc, "calibration")
    # what the document flagged beyond the fit's own warnings, as it stored them: a misfit (every
    # later number, std errors and posterior, rests on the fit) and a converged fit that is still an
    # unusable model (vpcalib.calibration.sanity); loud even with --quiet
    for w in doc["warnings"]:
        if w not in warnings:
            print(f"WARNING: {w}", file=sys.stderr)
    unusable = not doc["usability"]["usable"]
    fq = doc["fit_quality"]
    if fq.get("verdict") == "misfit":
        print("worst-fitting photos:", file=sys.stderr)
        for line in worst_photo_lines(fq):
            print(line, file=sys.stderr)
    res = [r["rms_deg"] for r in doc["residuals"]]
    print(f"wrote {args.out}: {len(result.theta)} parameters, fitted-photo angle RMS "
          f"{cal.rms(res):.2f} deg; {fit_summary(fq)}; " + (
              "NOT a usable model: see the WARNING lines above" if unusable else
              f"`vpcalib table --params {args.out}` makes the pose table"))
    # written but flagged (a misfit, an unusable model, an outer fit not converged): a script
    # that checks the status does not take it for a player's model
    flagged = unusable or fq.get("verdict") == "misfit" or not result.converged
    return EXIT_PARTIAL if flagged else 0
