"""``vpcalib camera``: ChArUco intrinsics; neck poses from markers or marked points.

Three modes::

    vpcalib camera BOARD_PHOTOS --board BOARD --out camera.json [--yaml camera.yaml]
    vpcalib camera CHORD_PHOTOS --neck --camera camera.json --out neck.json
    vpcalib camera --points POINTS.json [--camera camera.json] --out neck.json

A photo that cannot be used gets one line on stderr and the rest are still
processed; the exit status is non-zero only when nothing usable remains.
"""
from __future__ import annotations

from vpcalib.cli.args import checked, input_file, input_path, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json, write_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.board import parse_board
from vpcalib.photos.camera import calibrate_charuco, list_images, read_camera, write_camera, write_opencv_yaml
from vpcalib.photos.neck_pose import NeckMarkerLayout, neck_poses_for_photos, read_layout, register_points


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
    p.add_argument("--free-k3", action="store_true", help="fit k3 too (default: k3 = 0)")
    p.add_argument("--neck", action="store_true", help="neck poses from the ArUco neck markers")
    p.add_argument("--camera", default=None, type=input_file(), help="camera JSON for --neck / --points")
    p.add_argument("--markers", default=None, type=input_file(), help="neck-marker layout JSON (default: vpcalib board's)")
    p.add_argument("--points", default=None, type=input_file(), help="marked neck points JSON (neck_points schema)")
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
        raise InputError("no images (.png/.jpg/.tif/.bmp) in the folder", path=args.photos)
    res = calibrate_charuco(paths, spec, fix_k3=not args.free_k3)
    for m in res.messages:
        _say(m)
    if res.camera is None:
        n_ok = sum(v.ok for v in res.views)
        raise InputError(f"only {n_ok} usable board views of {len(paths)} (need 3)", path=args.photos,
                         fix=f"photograph the board ({spec.describe()}) from 8-12 angles, or fix --board")
    write_camera(args.out, res.camera)
    if args.yaml:
        write_opencv_yaml(args.yaml, res.camera)
    if not args.quiet:
        for v in res.views:
            if v.ok:
                print(f"  {Path(v.image).name}: {v.n_corners} corners, RMS {v.rms_px:.3f} px")
    K = res.camera.K
    print(f"calibrated from {sum(v.ok for v in res.views)} of {len(paths)} photos: fx {K[0, 0]:.2f} "
          f"fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px, RMS {res.rms_px:.3f} px -> {args.out}")
    return 0


def _neck_doc(results, camera, neck) -> dict:
    photos = []
    for r in results:
        d = {"image": r["image"], "status": "ok" if r["ok"] else "failed", "method": r["method"]}
        for k in ("pose", "rms_px", "marker_ids", "homography_img_to_neck", "points", "camera_estimated"):
            if r.get(k) is not None:
                d[k] = r[k]
        if r.get("message"):
            d["message"] = r["message"]
        photos.append(d)
    doc = {"format": "vpcalib.neck_points", "version": 1, "neck": neck.to_json(), "photos": photos}
    if camera is not None:
        doc["camera"] = camera.to_json()
    return doc


def _run_neck(args) -> int:
    if args.camera is None:
        raise InputError("--neck needs the camera", field="--camera", fix="give camera.json from "
                         "'vpcalib camera BOARD_PHOTOS --board ...'")
    cam = read_camera(args.camera)
    layout = read_layout(args.markers) if args.markers else NeckMarkerLayout.default()
    paths = list_images(args.photos)
    if not paths:
        raise InputError("no images in the folder", path=args.photos)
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
    write_json(args.out, _neck_doc(rows, cam, NeckGeometry()), "neck_points")
    print(f"neck pose in {n_ok} of {len(paths)} photos -> {args.out}")
    return 0


def _image_size(photo: dict, points_path: str):
    """The photo's (width, height): from its entry, or read from the image file."""
    if "image_size" in photo:
        return tuple(photo["image_size"])
    from pathlib import Path

    import cv2

    p = Path(photo["image"])
    p = p if p.is_absolute() else Path(points_path).parent / p
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) if p.exists() else None
    if img is None:
        return None  # no size known: a free homography
    return (img.shape[1], img.shape[0])


def _run_points(args) -> int:
    doc = read_json(args.points, "neck_points")
    if doc["format"] != "vpcalib.neck_points":
        raise InputError("not a marked-points file", path=args.points, field="$.format",
                         fix="format must be 'vpcalib.neck_points'")
    neck = NeckGeometry.from_json(doc["neck"]) if "neck" in doc else NeckGeometry()
    cam = read_camera(args.camera) if args.camera else None
    rows, n_ok = [], 0
    for k, ph in enumerate(doc["photos"]):
        pts = ph.get("points", [])
        size = _image_size(ph, args.points) if cam is None else None
        try:
            reg = register_points(pts, neck, cam, image_size=size, where=f"$.photos[{k}].points")
        except InputError as e:
            _say(f"{args.points}: {ph['image']}: {e.one_line()}; skipped")
            rows.append({"image": ph["image"], "ok": False, "method": "points", "message": e.message,
                         "points": pts})
            continue
        n_ok += 1
        rows.append({"image": ph["image"], "ok": True, "method": "points", "points": pts,
                     "pose": reg.pose.to_json() if reg.pose else None, "rms_px": reg.rms_px,
                     "homography_img_to_neck": reg.H_img_to_neck.tolist(),
                     "camera_estimated": bool(reg.extra.get("camera_estimated", False))})
        if not args.quiet:
            print(f"  {ph['image']}: {reg.n_points} points, RMS {reg.rms_px:.3f} px")
    if n_ok == 0:
        raise InputError("no photo could be registered", path=args.points,
                         fix="mark >= 4 points per photo: fret wires on one edge and the strings at the nut")
    write_json(args.out, _neck_doc(rows, cam, neck), "neck_points")
    print(f"registered {n_ok} of {len(doc['photos'])} photos -> {args.out}")
    return 0
