"""``vpcalib measure``: photos of a still hand -> measured joint angles per photo."""
from __future__ import annotations

from vpcalib.cli.args import (
    EXIT_PARTIAL,
    HAND_MAX_MM,
    HAND_MIN_MM,
    finite_float,
    input_dir,
    input_file,
    int_range,
    output_file,
)
from vpcalib.core.errors import InputError
from vpcalib.core.hand import DEFAULT_HAND_LENGTH_MM
from vpcalib.core.io import write_json
from vpcalib.measure.folder import (
    DEFAULT_SIGMA_PX,
    DETECTOR_SIGMA_FRAC,
    LANDMARK_SOURCES,
    MeasureOptions,
    format_summary,
    measure_folder,
    photos_dir_from,
    unread_annotations,
)
from vpcalib.photos.camera import read_camera
from vpcalib.photos.detector import DEFAULT_TTA, TTA_PASSES
from vpcalib.photos.image_io import unread_photos


def add_parser(sub):
    p = sub.add_parser("measure", help="landmarks + per-photo fit: joint angles with uncertainties",
                       description="For each photo in DIR: chord label, neck pose (ArUco neck markers), "
                                   "the 21 hand landmarks (annotation file, coloured markers or the learned hand "
                                   "detector), and the "
                                   "fitted joint angles, palm pose and covariance; segment lengths are "
                                   "fitted jointly over the photos. Writes data_schema/measurements.schema.json. "
                                   "Pixel coordinates are OpenCV (x right, y down).")
    p.add_argument("dir", metavar="DIR", type=input_dir(),
                   help="folder of chord photos (+ labels.csv, optional annotations)")
    p.add_argument("--camera", default=None, type=input_file(),
                   help="camera.json from `vpcalib camera` (scaled to each photo's resolution; default: "
                        "EXIF focal length, else a focal length fitted per photo)")
    p.add_argument("--out", default="measurements.json", type=output_file(), help="output measurements (JSON)")
    p.add_argument("--chords", default="builtin", type=input_file(presets=("builtin",)),
                   help="'builtin' or the chord library the labels refer to")
    p.add_argument("--labels", default=None, type=input_file(),
                   help="chord labels: CSV 'image,chord' or JSON {image: chord} (default DIR/labels.csv, "
                        "DIR/labels.json, or a synthetic set's DIR/truth.json)")
    p.add_argument("--annotations", default=None, type=input_file(),
                   help="landmark annotations for DIR: COCO-keypoints JSON or CSV "
                        "(image,landmark,x,y,visibility); per-photo <stem>.json/.csv sidecars are also read")
    p.add_argument("--landmarks", choices=LANDMARK_SOURCES, default="auto",
                   help="where the 21 landmarks come from: auto (an annotation where a file has the photo, "
                        "else coloured markers where found, else the learned hand detector), detector, "
                        "markers or annotations (docs/measure.md)")
    p.add_argument("--no-detect", action="store_true", help="same as --landmarks annotations")
    p.add_argument("--neck-file", default=None, type=input_file(),
                   help="neck.json from `vpcalib camera --neck/--points` (default: each photo's ArUco strips, "
                        "else its marked imageN_frets.csv/_strings.csv)")
    p.add_argument("--hand-length-mm", type=finite_float(HAND_MIN_MM, HAND_MAX_MM), default=DEFAULT_HAND_LENGTH_MM,
                   help="starting hand length (wrist crease to middle tip), mm")
    p.add_argument("--fixed-hand", action="store_true",
                   help="keep the hand of --hand-length-mm (no segment-length fit)")
    p.add_argument("--sigma-px", type=finite_float(0, 100, lo_open=True), default=None,
                   help="landmark noise the fit assumes, px, the same for every photo (markers ~1, hand "
                        f"annotations ~2-3); default: {100 * DETECTOR_SIGMA_FRAC:g} %% of the hand's size in each "
                        f"photo for detector landmarks (their error grows with the resolution, at least "
                        f"{DEFAULT_SIGMA_PX:g} px), {DEFAULT_SIGMA_PX:g} px for markers and annotations")
    p.add_argument("--hand", choices=("auto", "left", "right"), default="auto",
                   help="which hand the photos show (the model is a left hand, a guitarist's fretting "
                        "hand; a right hand is mirrored and fitted as a left one); auto: the landmark "
                        "detector's handedness, else left with a warning")
    p.add_argument("--tta-passes", type=int_range(0, len(TTA_PASSES)), default=DEFAULT_TTA,
                   help="at most this many extra passes of the landmark model once the hand is found (crops "
                        "around it, mirrored and not; after two that agree no more), fused per point by the "
                        f"median; 0: the first pass alone (default {DEFAULT_TTA})")
    p.add_argument("--quiet", action="store_true", help="no per-photo lines")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys

    if not args.hand_length_mm > 0:
        raise InputError("must be > 0", field="--hand-length-mm")
    if args.sigma_px is not None and not args.sigma_px > 0:
        raise InputError("must be > 0", field="--sigma-px")
    camera = read_camera(args.camera) if args.camera else None
    opts = MeasureOptions(chords=args.chords, hand_length_mm=args.hand_length_mm,
                          fit_segments=not args.fixed_hand, annotations=args.annotations,
                          labels=args.labels, detect=not args.no_detect, sigma_px=args.sigma_px,
                          landmarks=args.landmarks, neck_file=args.neck_file, hand=args.hand,
                          tta_passes=args.tta_passes)
    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr))
    doc = measure_folder(args.dir, camera, opts, progress=progress)
    failed = [p for p in doc["photos"] if p["status"] == "failed"]
    # files in the folder that measure does not read (RAW photos, a COCO file by another name)
    notes = [n for n in (unread_photos(args.dir), unread_annotations(args.dir, opts)) if n]
    if len(failed) == len(doc["photos"]):
        # nothing usable: no measurements file (exit 2), rather than one of 0 photos
        first = failed[0].get("message", "") if failed else "no photos"
        raise InputError(f"none of the {len(doc['photos'])} photos could be measured (first: {first})",
                         path=args.dir, fix=notes[-1] if notes else
                         "check the labels, the markers or annotations, and --camera")
    # where the photos are, from the file's own folder: the report finds them without --photos
    doc["photos_dir"] = photos_dir_from(args.dir, args.out)
    write_json(args.out, doc, "measurements")
    print(format_summary(doc, args.out))
    for note in notes:                              # after the run: a refusal above stays one line
        print(f"note {args.dir}: {note}", file=sys.stderr)
    return EXIT_PARTIAL if failed else 0  # partial: the summary lists each failed photo
