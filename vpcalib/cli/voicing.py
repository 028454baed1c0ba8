"""``vpcalib voicing``: which position of each chord of a progression this player should use."""
from __future__ import annotations

from vpcalib.cli.args import HAND_MAX_MM, HAND_MIN_MM, finite_float, input_file, int_range, output_file
from vpcalib.cli.table import params_and_hand
from vpcalib.core.chords import load_library
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json, write_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import PRESETS
from vpcalib.core.solve import LevenbergMarquardt
from vpcalib.core.table import TIP_TOLERANCE_MM, progress_printer
from vpcalib.motion.animate import load_progression
from vpcalib.voicing.cost import load_config
from vpcalib.voicing.expected import DEFAULT_DRAWS, format_posterior, params_at, plan_voicings_posterior
from vpcalib.voicing.plan import format_plan, plan_voicings


def add_parser(sub):
    p = sub.add_parser(
        "voicing", help="choose the position of each chord of a progression (energy + Hermite changes)",
        description="For each chord of a progression, solve every position of it in the chord library "
                    "for this player's parameters, cost each shape (energy at its minimum) and each change "
                    "(the Hermite motion between minima), and choose the cheapest sequence by dynamic "
                    "programming; write the plan (data_schema/voicing_plan.schema.json), which "
                    "'vpcalib animate --plan' follows. Cost and weights: docs/voicing.md.")
    p.add_argument("--progression", required=True,
                   help="'C:1 G:1 Am:1 F:2' (NAME:SECONDS[:CHANGE_SECONDS]; NAME@K fixes position K) "
                        "or a progression JSON file")
    p.add_argument("--chords", default="builtin", type=input_file(presets=("builtin",)),
                   help="'builtin' or a chord-database JSON file (chords-db layout)")
    p.add_argument("--params", default="paper", type=input_file(presets=tuple(PRESETS)),
                   help="'paper', a params JSON, a calibration.json, or a posterior (posterior.json from "
                        "'vpcalib summarize', or posterior.h5): then the plan of least expected cost over "
                        "--draws draws, with how often each position wins; another vpcalib file (a "
                        "pose table) is refused")
    p.add_argument("--draws", type=int_range(1, 100_000), default=DEFAULT_DRAWS,
                   help=f"with a posterior: how many of its draws to cost the plan at (default {DEFAULT_DRAWS})")
    p.add_argument("--config", default=None, type=input_file(),
                   help="cost weights JSON (data_schema/voicing_config.schema.json); default docs/voicing.md")
    p.add_argument("--out", default="plan.json", type=output_file(), help="output plan (JSON)")
    p.add_argument("--table-out", default=None, type=output_file(),
                   help="also write the pose table of every position considered (for vpcalib animate --table)")
    p.add_argument("--hand-length-mm", type=finite_float(HAND_MIN_MM, HAND_MAX_MM, unit="mm"), default=None,
                   help="hand length (wrist crease to middle tip), mm; default 185, or the calibrated hand. "
                        "With a calibration.json it replaces the calibrated hand (a WARNING line says "
                        "so, as in vpcalib table); refused with a posterior")
    p.add_argument("--tolerance-mm", type=finite_float(0, 100, lo_open=True, unit="mm"), default=None,
                   help="fingertip error above which a position is unreachable (default 1.5)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    if args.hand_length_mm is not None and not args.hand_length_mm > 0:
        raise InputError("must be > 0", field="--hand-length-mm")
    if args.tolerance_mm is not None and not args.tolerance_mm > 0:
        raise InputError("must be > 0", field="--tolerance-mm")
    progression = load_progression(args.progression)
    config = load_config(args.config)
    params_src = str(args.params)
    if args.draws < 1:
        raise InputError(f"must be >= 1, got {args.draws}", field="--draws")
    # As in vpcalib table: the file is read once, and may carry the hand.
    doc = None if params_src in PRESETS or params_src.endswith(".h5") else read_json(params_src, None)
    if params_src.endswith(".h5") or (isinstance(doc, dict) and doc.get("format") == "vpcalib.posterior_summary"):
        return _run_posterior(args, progression, config)
    params, hand = params_and_hand(params_src, doc, args.hand_length_mm)
    library = load_library(args.chords)
    result = plan_voicings(progression, library, params, hand, config=config, solver=LevenbergMarquardt(),
                           tip_tolerance_mm=_tolerance(args),
                           chords_source=str(args.chords), params_source=params_src,
                           progress=None if args.quiet else progress_printer("solving"))
    write_json(args.out, result.doc, "voicing_plan")
    if args.table_out:
        write_json(args.table_out, result.table, "pose_table")
    print(format_plan(result.doc, args.out) + (f"\nwrote {args.table_out}" if args.table_out else ""))
    return 0


def _tolerance(args) -> float:
    return TIP_TOLERANCE_MM if args.tolerance_mm is None else args.tolerance_mm


def _run_posterior(args, progression, config) -> int:
    """``--params posterior.(json|h5)``: the plan of least expected cost over the draws."""
    # lazy: the posterior stage loads emcee and h5py (1.5 s), which planning
    # from a preset or a calibration never needs
    from vpcalib.posterior.summary import load_draws  # lazy: heavy stage
    if args.hand_length_mm is not None:
        raise InputError("a posterior plan uses the calibrated hand", field="--hand-length-mm",
                         fix="drop --hand-length-mm with a posterior --params")
    draws = load_draws(args.params, n_draws=args.draws)
    calib = draws.calib
    neck = NeckGeometry.from_json(calib.neck) if calib.neck else NeckGeometry()
    info = {"source": str(args.params), "calibration": {"path": calib.path, "fingerprint": calib.fingerprint},
            "converged": bool(draws.converged), "convergence_message": draws.message}
    library = load_library(args.chords)
    result = plan_voicings_posterior(
        progression, library, params_at(calib.unpack, draws.theta), calib.unpack(draws.median), calib.hand,
        neck, config, solver=LevenbergMarquardt(),
        tip_tolerance_mm=_tolerance(args), chords_source=str(args.chords),
        params_source=str(args.params), posterior_info=info,
        progress=None if args.quiet else progress_printer("solving (posterior median)"))
    write_json(args.out, result.doc, "voicing_plan")
    if args.table_out:
        write_json(args.table_out, result.table, "pose_table")
    print(format_plan(result.doc, args.out) + (f"\nwrote {args.table_out}" if args.table_out else ""))
    print(format_posterior(result.doc))
    if draws.theta.shape[0] < args.draws:
        print(f"note: the posterior holds {draws.theta.shape[0]} draws; all were used")
    if not draws.converged:
        print(f"warning: the posterior did not converge ({draws.message})")
    return 0
