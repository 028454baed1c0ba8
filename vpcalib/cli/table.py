"""``vpcalib table``: the chord-pose table of a library under a parameter set."""
from __future__ import annotations

import sys

from vpcalib.calibration.flags import calibration_flags
from vpcalib.cli.args import EXIT_PARTIAL, HAND_MAX_MM, HAND_MIN_MM, finite_float, input_file, output_file
from vpcalib.core.chords import load_library, select
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, hand_from_length, hand_length_of
from vpcalib.core.io import output_lock, read_json, write_json
from vpcalib.core.params import PRESETS, params_from_doc
from vpcalib.core.solve import LevenbergMarquardt
from vpcalib.core.table import TIP_TOLERANCE_MM, build_table, format_summary, progress_printer


def add_parser(sub):
    p = sub.add_parser("table", help="solve every chord position; write a pose table",
                       description="Solve the energy minimum of every position of a chord library "
                                   "and write a pose table (data_schema/pose_table.schema.json). Exit "
                                   "status 3: written, but some positions are unreachable for this model "
                                   "or the calibration is flagged (the summary says which).")
    p.add_argument("--chords", default="builtin", type=input_file(presets=("builtin",)),
                   help="'builtin' or a chord-database JSON file (chords-db layout)")
    p.add_argument("--params", default="paper", type=input_file(presets=tuple(PRESETS)),
                   help="'paper', a params JSON, a calibration.json, or a posterior (.json/.h5); another "
                        "vpcalib file (a pose table) is refused: give the source of its parameters")
    p.add_argument("--out", default="table.json", type=output_file(), help="output pose table (JSON)")
    p.add_argument("--select", default=None,
                   help="comma-separated position ids to solve (e.g. 'C,G,Am,F@1')")
    p.add_argument("--hand-length-mm", type=finite_float(HAND_MIN_MM, HAND_MAX_MM, unit="mm"), default=None,
                   help="hand length (wrist crease to middle tip), mm; default 185, or the "
                        "calibrated hand. With a calibration.json it replaces the calibrated hand (its "
                        "weights on another hand: a WARNING line says so); refused with a posterior")
    p.add_argument("--tolerance-mm", type=finite_float(0, 100, lo_open=True, unit="mm"), default=None,
                   help="fingertip error above which a position is 'unreachable' (default 1.5)")
    p.add_argument("--score", action="store_true",
                   help="also give each solved position its shape difficulty (the shape cost of "
                        "'vpcalib voicing', per term; field 'score') and print the easiest and hardest "
                        "positions of each chord")
    p.add_argument("--score-config", default=None, type=input_file(),
                   help="with --score: cost weights JSON (data_schema/voicing_config.schema.json; only the "
                        "shape weights energy_f, press, barre, palm_prior matter)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    lib = load_library(args.chords)
    if args.select:
        lib = select(lib, [s.strip() for s in args.select.split(",") if s.strip()],
                     path=str(args.chords))
    if not lib:
        raise InputError("the library holds no chord positions", path=str(args.chords), field="$.chords")
    if args.hand_length_mm is not None and not args.hand_length_mm > 0:
        raise InputError("must be > 0", field="--hand-length-mm")
    if args.score_config is not None and not args.score:
        raise InputError("--score-config needs --score", field="--score-config", fix="add --score")
    if args.score:
        # lazy: the voicing stage (and the motion stage under it) only for --score
        from vpcalib.voicing.cost import format_scores, load_config, score_table  # lazy: --score only
    config = load_config(args.score_config) if args.score else None
    params_src = str(args.params)
    warned: list = []       # printed once the output lock is held: a refused run says one line
    # The parameter file is read once: it says whether it is a posterior, and
    # may carry the player's fitted hand beside the parameters.
    doc = None if params_src in PRESETS or params_src.endswith(".h5") else read_json(params_src, None)
    if params_src.endswith(".h5") or (isinstance(doc, dict)
                                      and doc.get("format") == "vpcalib.posterior_summary"):
        # lazy: the posterior stage loads emcee and h5py (1.5 s), which a
        # table from a preset or a calibration never needs
        from vpcalib.posterior import predictive  # lazy: heavy stage
        from vpcalib.posterior.summary import load_draws  # lazy: heavy stage
        if args.hand_length_mm is not None:
            raise InputError("a posterior table uses the calibrated hand", field="--hand-length-mm",
                             fix="drop --hand-length-mm with a posterior --params")
        draws = load_draws(params_src)

        def solve():
            progress = None if args.quiet else progress_printer("solving (posterior median)")
            table = predictive.build_posterior_table(lib, draws, tip_tolerance_mm=args.tolerance_mm,
                                                     source=str(args.chords), progress=progress)
            return table, predictive.format_posterior_table(table)
    else:
        params, hand = params_and_hand(params_src, doc, args.hand_length_mm, warnings=warned)

        def solve():
            progress = None if args.quiet else progress_printer("solving")
            tol = TIP_TOLERANCE_MM if args.tolerance_mm is None else args.tolerance_mm
            return build_table(lib, params, hand, solver=LevenbergMarquardt(), tip_tolerance_mm=tol,
                               source=str(args.chords), params_source=params_src, progress=progress), ""
    # every input read and checked: a second `vpcalib table` into the same --out is refused now,
    # in one line, instead of both solving and saying "wrote" (the last writer's table kept)
    with output_lock(args.out, "this pose table"):
        for line in warned:
            print(line, file=sys.stderr)
        table, extra = solve()
        # a posterior table's scores are those of its central entries (the posterior median)
        scores = score_table(table, config.weights) if args.score else None
        write_json(args.out, table, "pose_table")
    print(format_summary(table, args.out))
    # what calibrate said of a calibration, again where its table is made
    flags = calibration_flags(doc) if isinstance(doc, dict) and doc.get("format") == "vpcalib.calibration" else []
    if flags:
        print(f"warning: this calibration {' and '.join(flags)} (vpcalib calibrate's warnings in "
              f"{params_src}): its table is not a player's", file=sys.stderr)
    if extra:
        print(extra)
    if scores is not None:
        print(format_scores(scores))
    # written but flagged (docs/cli.md): positions the model cannot play (the summary lists them),
    # or a calibration its own fit flagged; "invalid" positions are the library's (a chord as
    # written no hand plays), listed but not the model's failure
    not_ok = any(e["status"] == "unreachable" for e in table["positions"])
    return EXIT_PARTIAL if not_ok or flags else 0


#: The kinds of vpcalib file ``--params`` reads its parameters from (a posterior is read apart,
#: by its draws; a file without a format is an older params file).
PARAMS_FORMATS = ("vpcalib.params", "vpcalib.calibration")


def params_and_hand(params_src: str, doc, hand_length_mm=None, warnings: list | None = None):
    """(EnergyParams, HandGeometry) of a --params source: a preset (``doc`` None)
    or a parsed params/calibration document, whose fitted hand is used unless
    ``hand_length_mm`` is given (then one WARNING line says which hand it replaced: appended to
    ``warnings`` where given, for the caller to print once it holds its output lock, else printed
    on stderr).

    Another kind of vpcalib file (a pose table, which embeds the parameters it was solved with)
    is refused as :func:`vpcalib.core.io.validate` refuses a file of the wrong kind."""
    fmt = doc.get("format") if isinstance(doc, dict) else None
    if isinstance(fmt, str) and fmt.startswith("vpcalib.") and fmt not in PARAMS_FORMATS:
        src = doc.get("params_source")
        raise InputError(f"is a {fmt} file, not a params file", path=params_src, field="$.format",
                         fix="give 'paper', a params JSON, the calibration.json `vpcalib calibrate` writes or "
                             "a posterior" + (f"; this file's parameters came from {src}" if src else ""))
    params = PRESETS[params_src]() if doc is None else params_from_doc(doc, params_src)
    hand_doc = doc.get("hand") if isinstance(doc, dict) else None
    if hand_length_mm is not None:
        hand = hand_from_length(hand_length_mm)
        if isinstance(hand_doc, dict) and "segments_mm" in hand_doc:
            # an explicit flag is obeyed, loudly: the weights were fitted with the file's hand
            was = hand_length_of(HandGeometry.from_json(hand_doc))
            what = "calibrated hand" if fmt == "vpcalib.calibration" else "hand"
            line = (f"WARNING: the {what} of {params_src} is {was:.1f} mm, replaced by --hand-length-mm "
                    f"{hand_length_mm:g}: the poses are its weights on a hand they were not fitted to "
                    "(drop --hand-length-mm for the player's)")
            if warnings is None:
                print(line, file=sys.stderr)
            else:
                warnings.append(line)
    elif isinstance(hand_doc, dict) and "segments_mm" in hand_doc:
        hand = HandGeometry.from_json(hand_doc)
    else:
        hand = hand_from_length()
    return params, hand
