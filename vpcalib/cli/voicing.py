"""``vpcalib voicing``: which position of each chord of a progression this player should use."""
from __future__ import annotations

from vpcalib.core.chords import load_library
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, hand_from_length
from vpcalib.core.io import read_json, write_json
from vpcalib.core.params import PRESETS, params_from_doc
from vpcalib.core.solve import LevenbergMarquardt
from vpcalib.core.table import TIP_TOLERANCE_MM, progress_printer
from vpcalib.motion.animate import load_progression
from vpcalib.voicing.cost import load_config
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
    p.add_argument("--chords", default="builtin",
                   help="'builtin' or a chord-database JSON file (chords-db layout)")
    p.add_argument("--params", default="paper",
                   help="'paper', a params JSON or a calibration.json (posteriors: not supported yet)")
    p.add_argument("--config", default=None,
                   help="cost weights JSON (data_schema/voicing_config.schema.json); default docs/voicing.md")
    p.add_argument("--out", default="plan.json", help="output plan (JSON)")
    p.add_argument("--table-out", default=None,
                   help="also write the pose table of every position considered (for vpcalib animate --table)")
    p.add_argument("--hand-length-mm", type=float, default=None,
                   help="hand length (wrist crease to middle tip), mm; default 185, or the calibrated hand")
    p.add_argument("--tolerance-mm", type=float, default=None,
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
    if params_src.endswith(".h5"):
        raise InputError("planning with a posterior is not supported yet", path=params_src, field="--params",
                         fix="use the calibration.json it was sampled from, or 'paper'")
    # As in vpcalib table: the file is read once, and may carry the hand.
    doc = None if params_src in PRESETS else read_json(params_src, None)
    if isinstance(doc, dict) and doc.get("format") == "vpcalib.posterior_summary":
        raise InputError("planning with a posterior is not supported yet", path=params_src, field="--params",
                         fix="use the calibration.json it was sampled from, or 'paper'")
    params = PRESETS[params_src]() if doc is None else params_from_doc(doc, params_src)
    hand_doc = doc.get("hand") if isinstance(doc, dict) else None
    if args.hand_length_mm is not None:
        hand = hand_from_length(args.hand_length_mm)
    elif isinstance(hand_doc, dict) and "segments_mm" in hand_doc:
        hand = HandGeometry.from_json(hand_doc)
    else:
        hand = hand_from_length()
    library = load_library(args.chords)
    result = plan_voicings(progression, library, params, hand, config=config, solver=LevenbergMarquardt(),
                           tip_tolerance_mm=args.tolerance_mm or TIP_TOLERANCE_MM,
                           chords_source=str(args.chords), params_source=params_src,
                           progress=None if args.quiet else progress_printer("solving"))
    write_json(args.out, result.doc, "voicing_plan")
    if args.table_out:
        write_json(args.table_out, result.table, "pose_table")
    print(format_plan(result.doc, args.out) + (f"\nwrote {args.table_out}" if args.table_out else ""))
    return 0
