"""``vpcalib camera``: ChArUco intrinsics; neck poses from markers or marked points.

Three modes::

    vpcalib camera BOARD_PHOTOS --board BOARD --out camera.json [--yaml camera.yaml]
    vpcalib camera CHORD_PHOTOS --neck --camera camera.json --out neck.json
    vpcalib camera --points POINTS.json [--camera camera.json] --out neck.json

A photo that cannot be used gets one line on stderr and the rest are still
processed; the exit status is non-zero only when nothing usable remains.
"""
from __future__ import annotations

from vpcalib.cli.args import EXIT_PARTIAL, checked, input_file, input_path, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.io import write_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.board import parse_board
from vpcalib.photos.camera import calibrate_charuco, read_camera, write_camera, write_opencv_yaml
from vpcalib.photos.image_io import list_images, no_photos
from vpcalib.photos.neck_file import neck_document, read_points_source, register_marked_photos
from vpcalib.photos.neck_pose import NeckMarkerLayout, neck_poses_for_photos, read_layout


def add_parser(sub):
    p = sub.add_parser("camera", help="calibrate the camera (ChArUco); neck poses per photo",
                       description="Calibrate intrinsics and distortion from ChArUco board photos, or "
                                   "find the neck's pose in each photo from its ArUco neck markers "
                                   "(--neck) or from fret and string points marked on it (--points).")
    p.add_argument("photos", nargs="?", default=None, type=input_path(), help="folder of photos (or one photo)")
    p.add_argument("--board", default=None, type=checked(parse_board, "board spec"),
                   help="board spec: 'default', a JSON file, or 'SXxSY:SQUARE_MM:MARKER_MM:DICT[:legacy]'")
    p.add_argument("--out", required=True, type=output_file(), help="camera.json (calibration) or neck.json (--neck/--points)")
    p.add_argument("--yaml", default=None, type=output_file(), help="also export the camera as OpenCV YAML")
    p.add_argument("--model", choices=("auto", "k3=0", "k3"), default="auto",
                   help="distortion model: auto (default: chosen by leave-one-view-out error), k3=0, or k3")
    p.add_argument("--free-k3", action="store_true", help="same as --model k3")
    p.add_argument("--accept-unpinned", action="store_true",
                   help="write the camera even when the views do not pin the focal length (with a warning)")
    p.add_argument("--neck", action="store_true", help="neck poses from the ArUco neck markers")
    p.add_argument("--camera", default=None, type=input_file(), help="camera JSON for --neck / --points")
    p.add_argument("--markers", default=None, type=input_file(), help="neck-marker layout JSON (default: vpcalib board's)")
    p.add_argument("--points", default=None, type=input_path(),
                   help="marked neck points: a JSON file (neck_points schema) or a folder in the CSV layout "
                        "(imageN_frets.csv, imageN_strings.csv beside imageN.jpg)")
    p.add_argument("--points-model", choices=("auto", "homography", "focal"), default="auto",
                   help="without --camera: free homography, fitted-focal pinhole, or auto (default: the "
                        "pinhole only where it fits as well as the homography)")
    p.add_argument("--no-refine", action="store_true",
                   help="--points without --camera: do not refit to the strings seen in the photo")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)
    return p


def _say(msg):
    import sys

    print(msg, file=sys.stderr)


def run(args) -> int:
    if args.points:
        return _run_points(args)
    if args.photos is None:
        raise InputError("no photos given", field="PHOTOS", fix="give a folder of photos")
    if args.neck:
        return _run_neck(args)
    if args.board is None:
        raise InputError("--board is required to calibrate", field="--board",
                         fix="e.g. --board default, or --neck to find neck poses")
    return _run_calibrate(args)


def _run_calibrate(args) -> int:
    from pathlib import Path

    spec = args.board
    paths = list_images(args.photos)
    if not paths:
        raise no_photos(args.photos, fix="give the folder of the board photos")
    res = calibrate_charuco(paths, spec, model="k3" if args.free_k3 else args.model)
    for m in res.messages:
        _say(m)
    if res.camera is None:
        n_ok = sum(v.ok for v in res.views)
        raise InputError(f"only {n_ok} usable board views of {len(paths)} (need 3)", path=args.photos,
                         fix=f"photograph the board ({spec.describe()}) from 8-12 angles, or fix --board")
    if res.refused and not args.accept_unpinned:
        raise InputError(res.refused, path=args.photos,
                         fix="or --accept-unpinned to write it anyway (marked pinned: false)")
    if res.refused:
        _say(f"WARNING: {res.refused}; written anyway (--accept-unpinned), marked pinned: false")
    write_camera(args.out, res.camera)
    if args.yaml:
        write_opencv_yaml(args.yaml, res.camera)
    if not args.quiet:
        for v in res.views:
            if v.ok:
                print(f"  {Path(v.image).name}: {v.n_corners} corners, RMS {v.rms_px:.3f} px")
    K, sd = res.camera.K, res.camera.info["std"]
    print(f"calibrated from {sum(v.ok for v in res.views)} of {len(paths)} photos "
          f"(model {res.camera.info['model']}): fx {K[0, 0]:.2f}+-{sd['fx']:.2f} fy {K[1, 1]:.2f}+-{sd['fy']:.2f} "
          f"cx {K[0, 2]:.2f}+-{sd['cx']:.2f} cy {K[1, 2]:.2f}+-{sd['cy']:.2f} px, RMS {res.rms_px:.3f} px "
          f"-> {args.out}")
    return 0


def _run_neck(args) -> int:
    if args.camera is None:
        raise InputError("--neck needs the camera", field="--camera", fix="give camera.json from "
                         "'vpcalib camera BOARD_PHOTOS --board ...'")
    cam = read_camera(args.camera)
    layout = read_layout(args.markers) if args.markers else NeckMarkerLayout.default()
    paths = list_images(args.photos)
    if not paths:
        raise no_photos(args.photos, fix="give the folder of the neck photos")
    results = neck_poses_for_photos(paths, cam, layout)
    rows, n_ok = [], 0
    for r in results:
        if not r.ok:
            _say(f"{r.image}: {r.message}; skipped")
        else:
            n_ok += 1
            if not args.quiet:
                print(f"  {r.image}: {len(r.marker_ids)} markers, RMS {r.rms_px:.3f} px"
                      + (f" ({r.message})" if r.message else ""))
        rows.append({"image": str(r.image), "ok": r.ok, "method": "markers", "message": r.message,
                     "pose": r.pose.to_json() if r.pose else None, "rms_px": r.rms_px,
                     "marker_ids": list(r.marker_ids)})
    if n_ok == 0:
        raise InputError(f"no neck pose found in any of {len(paths)} photos", path=args.photos,
                         fix="the photos must show the neck-marker strips (vpcalib board)")
    write_json(args.out, neck_document(rows, cam, NeckGeometry()), "neck_points")
    print(f"neck pose in {n_ok} of {len(paths)} photos -> {args.out}")
    return EXIT_PARTIAL if n_ok < len(paths) else 0        # partial: the skipped photos are listed


def _run_points(args) -> int:
    doc, base = read_points_source(args.points)
    neck = NeckGeometry.from_json(doc["neck"]) if "neck" in doc else NeckGeometry()
    cam = read_camera(args.camera) if args.camera else None

    def say(image, reg, note):
        if reg is None:
            _say(f"{image}: refused: {note}; skipped")
        elif not args.quiet:
            print(f"  {image}: {reg.n_points} points, {reg.extra['model']}, RMS {reg.rms_px:.2f} px"
                  + (f" ({note})" if note else ""))

    rows = register_marked_photos(doc, base, neck, cam, model=args.points_model, refine=not args.no_refine,
                                  on_photo=say)
    n_ok = sum(r["ok"] for r in rows)
    if n_ok == 0:
        raise InputError("no photo could be registered", path=args.points,
                         fix="mark >= 4 points per photo: fret wires on one edge and the strings at the nut")
    write_json(args.out, neck_document(rows, cam, neck), "neck_points")
    print(f"registered {n_ok} of {len(doc['photos'])} photos -> {args.out}")
    return EXIT_PARTIAL if n_ok < len(rows) else 0          # partial: the refused photos are listed
