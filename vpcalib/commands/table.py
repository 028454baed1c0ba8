"""``vpcalib table``: the chord-pose table of a library under a parameter set."""
from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("table", help="solve every chord position; write a pose table",
                       description="Solve the energy minimum of every position of a chord library "
                                   "and write a pose table (data_schema/pose_table.schema.json).")
    p.add_argument("--chords", default="builtin",
                   help="'builtin' or a chord-database JSON file (chords-db layout)")
    p.add_argument("--params", default="paper",
                   help="'paper', a params JSON, a calibration.json, or a posterior (.json/.h5)")
    p.add_argument("--out", default="table.json", help="output pose table (JSON)")
    p.add_argument("--select", default=None,
                   help="comma-separated position ids to solve (e.g. 'C,G,Am,F@1')")
    p.add_argument("--hand-length-mm", type=float, default=None,
                   help="hand length (wrist crease to middle tip), mm; default 185, or the "
                        "calibrated hand")
    p.add_argument("--tolerance-mm", type=float, default=None,
                   help="fingertip error above which a position is 'unreachable' (default 1.5)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    from ..chords import load_library, select
    from ..errors import InputError
    from ..hand import hand_from_length
    from ..io import write_json
    from ..params import load_params
    from ..table import TIP_TOLERANCE_MM, build_table, format_summary, progress_printer

    lib = load_library(args.chords)
    if args.select:
        lib = select(lib, [s.strip() for s in args.select.split(",") if s.strip()],
                     path=str(args.chords))
    if not lib:
        raise InputError("the library holds no chord positions", path=str(args.chords), field="$.chords")
    if args.hand_length_mm is not None and not args.hand_length_mm > 0:
        raise InputError("must be > 0", field="--hand-length-mm")
    params_src = str(args.params)
    hook = _posterior_hook(params_src)
    if hook is not None:
        return hook(args, lib)
    params = load_params(params_src)
    hand = hand_from_length(args.hand_length_mm or 185.0)
    hand = _hand_from_params_file(params_src, hand) if args.hand_length_mm is None else hand
    progress = None if args.quiet else progress_printer("solving")
    table = build_table(lib, params, hand, solver=_solver(),
                        tip_tolerance_mm=args.tolerance_mm or TIP_TOLERANCE_MM,
                        source=str(args.chords), params_source=params_src, progress=progress)
    write_json(args.out, table, "pose_table")
    print(format_summary(table, args.out))
    return 0


def _solver():
    from ..solve import LevenbergMarquardt

    return LevenbergMarquardt()


def _hand_from_params_file(src: str, default):
    """A calibration file may carry the player's fitted hand; use it if so."""
    if src in ("paper",) or not src.endswith(".json"):
        return default
    import json

    from ..hand import HandGeometry

    try:
        doc = json.loads(open(src).read())
    except (OSError, ValueError):
        return default
    if isinstance(doc, dict) and isinstance(doc.get("hand"), dict) and "segments_mm" in doc["hand"]:
        return HandGeometry.from_json(doc["hand"])
    return default


def _posterior_hook(src: str):
    """Posterior files (.h5, or a posterior summary) make a predictive table.

    Implemented by :mod:`vpcalib.posterior_table` once the uncertainty stage
    exists; returns None for plain parameter files.
    """
    if not (src.endswith(".h5") or _is_posterior_json(src)):
        return None
    try:
        from ..posterior_table import run_table
    except ModuleNotFoundError:
        from ..errors import InputError

        raise InputError("posterior tables need the uncertainty stage (vpcalib.posterior_table)",
                         path=src) from None
    return run_table


def _is_posterior_json(src: str) -> bool:
    if not src.endswith(".json"):
        return False
    import json

    try:
        doc = json.loads(open(src).read())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == "vpcalib.posterior_summary"
