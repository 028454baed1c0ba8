"""``vpcalib report``: one HTML file and one PDF with every stage's figures."""
from __future__ import annotations

from vpcalib.cli.args import input_dir, input_file, output_dir
from vpcalib.core.errors import InputError
from vpcalib.report.build import MOTION_FPS, build_report
from vpcalib.report.study import build_study_report


def add_parser(sub):
    p = sub.add_parser("report", help="HTML + PDF report of a calibration (figures with captions)",
                       description="Gather the figures of the pipeline into DIR/report.html (self-contained, "
                                   "images embedded) and DIR/report.pdf: photo overlays, reprojection "
                                   "residuals, measured vs predicted angles, parameter recovery (with --truth), "
                                   "posterior corner plot and traces, chord gallery, transition "
                                   "trajectories. Sections whose input is missing are listed as not available.")
    p.add_argument("--measurements", default=None, type=input_file(), help="measurements.json (vpcalib measure)")
    p.add_argument("--calibration", default=None, type=input_file(), help="calibration.json (vpcalib calibrate)")
    p.add_argument("--posterior", default=None, type=input_file(), help="posterior summary JSON (vpcalib summarize)")
    p.add_argument("--chain", default=None, type=input_file(), help="posterior chain .h5 (vpcalib sample), for traces")
    p.add_argument("--truth", default=None, type=input_file(), help="truth.json of a synthetic set: parameter recovery")
    p.add_argument("--table", default=None, type=input_file(), help="pose table JSON (default: solved at the calibrated θ)")
    p.add_argument("--frames", default=None, type=input_file(), help="frames.json (vpcalib animate --frames-out)")
    p.add_argument("--photos", default=None, type=input_dir(), help="folder of the photos (default: beside --truth or "
                                                  "--measurements)")
    p.add_argument("--progression", default=None,
                   help="progression to plot when no --frames, e.g. 'C:1 G:1' (as vpcalib animate reads it; "
                        f"each chord at least one frame of the motion figures, {MOTION_FPS:g} fps)")
    p.add_argument("--plan", default=None, type=input_file(),
                   help="voicing plan JSON (vpcalib voicing): the chosen shapes as fretboard diagrams "
                        "and every candidate's cost")
    p.add_argument("--study", default=None,
                   help="study_summary.json of `vpcalib study`: per-player numbers and the population of "
                        "calibrated parameters (a0, weights) with their intervals (alone: not with the others)")
    p.add_argument("--link-images", action="store_true",
                   help="link figures/*.png from the HTML instead of embedding them")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys

    if args.study:
        others = [k for k in ("measurements", "calibration", "posterior", "chain", "truth", "table", "frames",
                              "plan") if getattr(args, k)]
        if others:
            raise InputError("--study makes a report of its own", field="--" + others[0],
                             fix="drop the other inputs, or make two reports")
        res = build_study_report(args.study, args.out, embed=not args.link_images)
        for s, r in res.skipped:
            print(f"stage not available: {s}: {r}")
        print(f"wrote {res.html} and {res.pdf} ({len(res.figures)} figures)")
        return 0
    if not (args.measurements or args.calibration or args.table or args.plan):
        raise InputError("nothing to report", field="--measurements/--calibration/--table/--plan",
                         fix="give at least one of --measurements, --calibration, --table, --plan (or --study)")
    say = (lambda m: print(m, file=sys.stderr, flush=True))  # noqa: E731
    res = build_report(args.out, measurements=args.measurements, calibration=args.calibration,
                       posterior=args.posterior, chain=args.chain, truth=args.truth, table=args.table,
                       frames=args.frames, photos=args.photos, progression=args.progression,
                       embed=not args.link_images, progress=say, plan=args.plan)
    # each section left out was said as it happened (stderr): here only how many
    skipped = f"; {len(res.skipped)} section(s) not available, listed above and in the report" if res.skipped else ""
    print(f"wrote {res.html} and {res.pdf} ({len(res.figures)} figures{skipped})")
    return 0
