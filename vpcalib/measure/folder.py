"""The measurement stage: a folder of photos -> per-photo joint angles (DESIGN §5).

For each photo in a folder:

1. the chord it is labelled with (``labels.csv`` / ``labels.json`` in the folder,
   or the ``chord`` of each photo of a synthetic set's ``truth.json``: nothing
   else of the truth is read);
2. the neck pose: a ``--neck-file`` neck.json entry, else the ArUco neck markers
   (:mod:`vpcalib.photos.neck_pose`), else the photo's marked neck points (the folder's
   ``neck_points.json``, written by ``vpcalib annotate``, or ``<stem>_frets.csv`` /
   ``_strings.csv``), else the fret wires and strings found in the photo by line detection
   (:mod:`vpcalib.photos.neck_detect`); a photo with none is fitted in the camera frame
   (no string/fret then);
3. the 21 landmarks, from the source :attr:`MeasureOptions.landmarks` names:
   an annotation (``<photo stem>.json`` COCO keypoints or ``<photo stem>.csv``
   next to the photo, or a folder-wide ``annotations.json`` / ``annotations.csv``),
   the coloured markers (:mod:`vpcalib.photos.landmarks`), or the learned hand
   detector (:mod:`vpcalib.photos.detector`: the fretting hand, the one whose
   fingertips lie over the neck where the neck was found); ``auto`` takes the
   first of these a photo has (markers count outright when at least
   :data:`CLEAR_MARKER_LANDMARKS` are found, and when at least
   :data:`MIN_MARKER_LANDMARKS` are found and the detector finds no hand);
4. the fit (:mod:`vpcalib.measure.player`): segment lengths jointly over all photos, then
   each photo's angles, palm pose and covariance;
5. each fingertip's string and fret, checked against the chord label.

Photos named ``<shot>.view<N>.<ext>`` are views of one hand pose taken at
once by a camera rig (``vpcalib synth``'s default): each view has its own
landmarks and neck pose, and one fit explains them all; the shot is one
entry of the output (the first view's name; the others under ``views`` and
``diagnostics.views``).

A photo that cannot be used (unreadable, wrong size, no hand, a bad
annotation) gets ``status: "failed"`` and one message; the others go on.
Pixel coordinates everywhere are OpenCV (x, y). The result is the
``data_schema/measurements.schema.json`` document.
"""
from __future__ import annotations

import itertools
import json
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vpcalib.core.chords import analyse, load_library
from vpcalib.core.errors import InputError
from vpcalib.core.hand import (
    DEFAULT_HAND_LENGTH_MM,
    FINGER_NAMES,
    LANDMARK_NAMES,
    TIP_LANDMARKS,
    HandGeometry,
    hand_from_length,
)
from vpcalib.core.io import check_interrupt, read_csv_rows, read_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.inputs import (
    MIN_LANDMARKS,
    PhotoInput,
    check_pixel_coordinates,
    mirrored_input,
    points_box_diagonal_px,
)
from vpcalib.measure.intrinsics import choose_cameras, exif_cropped, exif_focal_35mm, photo_cameras
from vpcalib.measure.options import FitOptions
from vpcalib.measure.player import SCALE_NOT_PINNED, PlayerFit, fit_player
from vpcalib.measure.press import pad_point_mm
from vpcalib.measure.quality import UNCERTAIN_HAND, implausible, poor_fit, uncertain_hand
from vpcalib.photos.camera_model import CameraModel
from vpcalib.photos.detector import DEFAULT_TTA, detect_fretting_hand
from vpcalib.photos.image_io import (
    by_name_key,
    is_greyscale,
    list_images,
    name_key,
    no_photos,
    try_read_image,
)
from vpcalib.photos.landmarks import AnnotationSet, detect_markers, read_annotations
from vpcalib.photos.neck_csv import csv_photo_points
from vpcalib.photos.neck_detect import HAND_SIDE, neck_pose_from_lines
from vpcalib.photos.neck_file import read_neck_file
from vpcalib.photos.neck_pose import (
    MIRRORED_NECK,
    MISFIT,
    NeckMarkerLayout,
    NeckPoseResult,
    board_facing,
    board_heading_points_mm,
    board_heading_px,
    image_to_neck_mm,
    neck_pose_from_markers,
    neck_to_string_fret,
    register_points,
)

#: A grey photo's one warning (how much it loses: docs/measure.md, scripts/greyscale_photos.py).
GREYSCALE_WARNING = ("a greyscale photo: the hand detector finds far fewer hands without colour, and the neck's "
                     "line detection needs skin colour (use the colour original)")
#: A lifted fingertip stands at most about this far off the string plane (mm); fitted tips
#: farther off (median over the chord's fingers) are a hand whose depth the photo does not pin.
MAX_LIFT_MM = 40.0
#: A fitted fingertip this close to the string plane (mm) counts as pressing.
#: Generous: a single view places a tip well across the image but less well
#: in depth; a lifted finger is usually 15+ mm up.
TOUCH_MM = 12.0
#: Landmarks whose final robust weight is below this are reported as outliers.
OUTLIER_WEIGHT = 0.1
LABEL_FILES = ("labels.csv", "labels.json")
#: Without ``sigma_px``: the noise the fit assumes for a photo's detector landmarks, as a
#: fraction of the hand's box diagonal in that photo (a learned detector's error grows with the
#: hand's size in pixels: the same hand at 4x the resolution is 4x as far off in px). 1.3 %
#: is the 4 px that the real guitar photos' figures were measured with, at their median hand
#: (310 px); with a fixed 4 px, a phone photo at 4032 px moved joint angles by up to 0.32 of
#: their range against the same photo at 1/4 the size.
DETECTOR_SIGMA_FRAC = 0.013
#: Without ``sigma_px``: the noise assumed for markers and annotations, px.
DEFAULT_SIGMA_PX = 1.0
#: The angle prior's sigma (normalised units) for a shot with detector landmarks; markers and
#: annotations keep ``FitOptions.prior_sigma`` (1.0). A detector's points are off by ~4 % of the
#: hand (its TTA points on the real hand photos), and from one view the fit then trades the
#: fingers' flexion against depth: on ``scripts/bench_real.py --only-3d``'s one-view hands at that
#: noise, PA-MPJPE 7.96-8.61 mm with 1.0, 7.00-7.81 with 0.6 (seeds 0-3); real fitted tips 171 ->
#: 172 of 190. Not for markers: on the demo's two-view marker shots 0.6 pulls a partly seen thumb
#: off its landmarks (docs/measure.md, "The angle prior").
DETECTOR_PRIOR_SIGMA = 0.6
#: Marked neck points per photo (``data_schema/neck_points.schema.json``, ``vpcalib.neck_points``).
NECK_POINTS_FILE = "neck_points.json"
ANNOTATION_FILES = ("annotations.json", "annotations.csv", "landmarks.csv")
#: Where the landmarks of a photo come from (``MeasureOptions.landmarks``).
LANDMARK_SOURCES = ("auto", "detector", "markers", "annotations")
#: ``auto`` takes the markers of a photo when at least this many are found
#: (what the fit needs), else the detector.
MIN_MARKER_LANDMARKS = MIN_LANDMARKS
#: Markers that make a photo a marked hand in ``auto`` without asking the
#: detector. A marked hand in view shows most of its 21 markers (12-20 on the
#: synthetic sets); a photo of a bare hand can show a few stray blobs of marker
#: colours (up to 10 on the 60 real guitar photos), so with fewer than this the
#: learned detector is asked first and the markers are used only if it finds no hand.
CLEAR_MARKER_LANDMARKS = 12
#: Folder files that are never a photo's sidecar annotation.
_NOT_SIDECAR = {"truth", "labels", "annotations", "landmarks", "camera", "measurements", "neck_points"}


@dataclass(frozen=True)
class MeasureOptions:
    """Settings of :func:`measure_folder`.

    Attributes
    ----------
    chords : str
        ``"builtin"`` or a chord-library path the labels refer to.
    hand_length_mm : float
        Starting hand (wrist crease to middle tip); fixed when ``fit_segments`` is False.
    fit_segments : bool
        Fit the segment lengths jointly over the photos (needs photos with a
        known neck and pressing fingers).
    annotations : str or None
        An annotation file (COCO JSON / CSV) for the folder, besides sidecars.
    labels : str or None
        A labels file (CSV ``image,chord`` or JSON ``{image: chord}``).
    detect : bool
        Find landmarks in the image (markers, detector) where a photo has no
        annotation; False is ``landmarks="annotations"``.
    sigma_px : float or None
        Landmark noise assumed by the fit (px), the same for every photo; annotations by
        hand: ~2-3. None (default): :data:`DETECTOR_SIGMA_FRAC` of the hand's box diagonal
        for detector landmarks (per photo), :data:`DEFAULT_SIGMA_PX` for markers and
        annotations.
    landmarks : str
        ``"auto"`` (an annotation where a file has the photo, else markers where
        found, else the detector), ``"detector"``, ``"markers"`` or ``"annotations"``.
    detector : HandDetector or sequence of them, optional
        The learned detector (default :func:`vpcalib.photos.detector.default_detectors`).
    neck_file : str or None
        A ``neck.json`` (``vpcalib camera --neck`` / ``--points``): its poses are used
        for the photos it registers. Otherwise each photo uses its ArUco neck strips,
        else its marked frets and strings (``<stem>_frets.csv`` / ``_strings.csv``).
    hand : str
        ``"left"``, ``"right"`` (mirrored and fitted as the model's left hand;
        only without a neck) or ``"auto"`` (the landmarks' ``handedness``
        where the detector gives one, else left with a warning).
    tta_passes : int
        At most this many landmark-model passes of test-time augmentation after the fretting
        hand is found (crops around it, mirrored and not, no palm detector; the third and later
        only where the first two disagree; :func:`vpcalib.photos.detector.tta_detection`);
        0: the first pass alone. Default :data:`vpcalib.photos.detector.DEFAULT_TTA`.
    detector_skip : int
        Pass over the first this many copies of a photo in which the detector finds a hand
        (``detect_fretting_hand(skip=)``); the refit of a photo whose first hand failed the fit
        sets it to 1 (:func:`_next_hand_fallback`).
    """

    chords: str = "builtin"
    hand_length_mm: float = DEFAULT_HAND_LENGTH_MM
    fit_segments: bool = True
    annotations: str | None = None
    labels: str | None = None
    detect: bool = True
    sigma_px: float | None = None
    landmarks: str = "auto"
    detector: object = None
    neck_file: str | None = None
    hand: str = "auto"
    tta_passes: int = DEFAULT_TTA
    detector_skip: int = 0


@dataclass
class _Photo:
    path: Path
    chord: str = ""
    status: str = "ok"
    message: str = ""
    warnings: list = field(default_factory=list)
    landmarks: object = None
    neck: object = None
    analysis: object = None
    timing: dict = field(default_factory=dict)
    views: list = field(default_factory=list)   # the views fitted together (self first)
    detection: object = None                     # the detector's Detection, where it gave the landmarks
    cameras: list = field(default_factory=list)  # candidate cameras (Camera), the chosen first
    intrinsics: str = ""                          # where they come from (measure.intrinsics)
    mirrored: bool = False                        # a right hand, fitted mirrored
    right_on_neck: bool = False                   # the detector's right hand fitted as the neck's left
    uncertain: str = ""                           # quality.uncertain_hand's warning, where it has one
    neck_plane: object = None                     # a Registration without a pose (_neck_plane)


#: ``<shot>.view<N>.<ext>``: photos of one hand pose taken at once by several
#: cameras (a rig); they are fitted together (one set of angles).
_VIEW_RE = re.compile(r"^(?P<shot>.+)\.view(?P<view>\d+)$")


def shot_key(path: Path) -> str:
    """The shot a photo belongs to: its stem without a ``.view<N>`` suffix."""
    m = _VIEW_RE.match(path.stem)
    return m.group("shot") if m else path.stem


def _group_views(photos: list) -> list:
    """Per shot, the primary photo (``.views`` = the usable views, neck found first);
    photos that failed are kept as they are; other views of a shot are folded in."""
    groups: dict = {}
    for ph in photos:
        groups.setdefault(shot_key(ph.path), []).append(ph)
    out = []
    for g in groups.values():
        if len(g) == 1:
            g[0].views = [g[0]]
            out.append(g[0])
            continue
        out += [ph for ph in g if ph.status != "ok"]
        ok = [ph for ph in g if ph.status == "ok"]
        if not ok:
            continue
        # Every view needs its own neck pose to join the neck-frame fit.
        use = [ph for ph in ok if ph.neck is not None] or ok[:1]
        prim = use[0]
        prim.views = use
        for ph in ok:
            if ph not in use:
                prim.warnings.append(f"view {ph.path.name} left out of the joint fit: its neck was not found")
        for ph in use[1:]:
            prim.warnings += [f"view {ph.path.name}: {w}" for w in ph.warnings if w not in prim.warnings]
            if ph.chord != prim.chord:
                prim.warnings.append(f"view {ph.path.name} is labelled {ph.chord!r}, {prim.path.name} "
                                     f"{prim.chord!r}: used {prim.chord!r}")
        out.append(prim)
    return out


# --------------------------------------------------------------------------- inputs

def label_for(labels: dict, name: str) -> str:
    """The chord label of the photo ``name`` ('' for none); file names also match without
    case (a camera's ``IMG_1.JPG`` listed as ``img_1.jpg``) and without their ending
    (``IMG_1`` for ``IMG_1.HEIC``), and in another Unicode normal form (:func:`name_key`:
    a name made on macOS, typed in the labels file)."""
    if name in labels:
        return labels[name]
    low, stem = name_key(name).lower(), name_key(Path(name).stem).lower()
    return next((v for k, v in labels.items() if name_key(k).lower() in (low, stem)), "")


def _chord_hint(chord: str, lib: dict) -> str:
    """'; did you mean ...?' with the library's ids nearest ``chord`` ('' for none)."""
    import difflib

    near = [k for k in lib if k.lower() == chord.strip().lower()] or \
        difflib.get_close_matches(chord.strip(), list(lib), n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(repr(k) for k in near)}?" if near else ""


def unread_annotations(folder, options: "MeasureOptions") -> str:
    """One line naming the COCO-looking JSON files in ``folder`` that measure does not read
    (only ``annotations.json`` and ``<photo stem>.json`` are; '' where there are none)."""
    p = Path(folder)
    reads_annotations = not options.detect or options.landmarks in ("auto", "annotations")
    if not p.is_dir() or options.annotations or not reads_annotations:
        return ""
    stems = {name_key(q.stem) for q in list_images(p)}
    known = set(ANNOTATION_FILES) | set(LABEL_FILES) | {NECK_POINTS_FILE}
    left = []
    for q in sorted(p.glob("*.json")):
        if q.name in known or name_key(q.stem) in stems or q.stat().st_size > 50_000_000:
            continue
        try:
            doc = json.loads(q.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and "annotations" in doc and "images" in doc:
            left.append(q.name)
    if not left:
        return ""
    return (f"{', '.join(left)} look(s) like COCO annotations but measure reads only annotations.json and "
            f"<photo stem>.json: give --annotations {left[0]} to use it")


def photos_dir_from(photos, out_path) -> str:
    """The folder of ``photos`` (a folder, or one photo) relative to the folder of the measurements
    file ``out_path``: the document's ``photos_dir``, where the report looks for the photos."""
    import os

    src = os.path.abspath(photos)
    return os.path.relpath(src if os.path.isdir(src) else os.path.dirname(src),
                           os.path.dirname(os.path.abspath(out_path)))


def unmatched_labels(labels: dict, names: list) -> list:
    """The labelled file names that match none of the photos ``names`` (as :func:`label_for` matches)."""
    return sorted(k for k in labels if not any(label_for({k: "x"}, n) for n in names))


def read_labels(folder: Path, labels: str | None) -> tuple[dict, str]:
    """Chord label per image file name, and where they came from.

    ``labels`` names the file; without it the folder's ``labels.csv`` / ``labels.json``
    (:data:`LABEL_FILES`), or a synthetic set's ``truth.json``.

    Raises
    ------
    InputError
        A file that does not read as labels, or a folder holding both ``labels.csv`` and
        ``labels.json`` that label a photo differently (which one the user meant is unknown).
    """
    if labels:
        p = Path(labels)
        if not p.exists():
            raise InputError("labels file not found", path=str(p), fix="check the path")
        return _label_file(p), str(p)
    found = [(p, _label_file(p)) for p in (folder / n for n in LABEL_FILES) if p.exists()]
    if len(found) == 2:
        (p0, a), (p1, b) = found

        def other(n, labs):  # n's label in labs, names matched either way as label_for matches them
            return label_for(labs, n) or next((v for k, v in labs.items() if label_for({n: 1}, k)), "")

        # a photo labelled in one file only differs too; b's spelling only where a has none
        differ = sorted({n for n in a if other(n, b) != a[n]} | {n for n in b if not other(n, a)})
        if differ:
            n = differ[0]
            raise InputError(f"{p0.name} and {p1.name} label {len(differ)} photo(s) differently (e.g. {n}: "
                             f"{other(n, a) or 'no label'!r} against {other(n, b) or 'no label'!r})",
                             path=str(folder), field=p1.name,
                             fix=f"keep one of the two files, or choose one with --labels {p0}")
    if found:
        return found[0][1], str(found[0][0])
    truth = folder / "truth.json"
    if truth.exists():
        try:
            doc = json.loads(truth.read_text())
            out = {Path(ph["image"]).name: str(ph["chord"]) for ph in doc.get("photos", [])}
            return out, str(truth)
        except (ValueError, KeyError, TypeError, AttributeError):
            pass
    return {}, ""


def _label_file(p: Path) -> dict:
    """The labels of one CSV (``image,chord``) or JSON (``{image: chord}``) file."""
    if p.suffix.lower() == ".json":
        doc = read_json(p, None)
        if not isinstance(doc, dict) or not all(isinstance(v, str) for v in doc.values()):
            raise InputError("labels JSON must be an object {image file name: chord id}", path=str(p),
                             fix='e.g. {"IMG_001.jpg": "C", "IMG_002.jpg": "F@1"}')
        return {Path(k).name: v for k, v in doc.items()}
    header, rows = read_csv_rows(p, "labels file")
    if not {"image", "chord"} <= set(header):
        raise InputError("labels CSV needs a header 'image,chord'", path=str(p), field="header",
                         fix="first line 'image,chord', then one photo per line")
    out, line_of = {}, {}
    for k, r in rows:
        name = Path(r["image"]).name
        if not name:
            continue
        if name in out and out[name] != r["chord"]:
            raise InputError(f"{name} is labelled twice: {out[name]!r} (line {line_of[name]}) and "
                             f"{r['chord']!r}", path=str(p), field=f"line {k}", fix="keep one label per photo")
        out[name], line_of[name] = r["chord"], k
    return out


def read_neck_points(folder: Path) -> dict:
    """Marked neck points per image file name from ``folder/neck_points.json`` ({} when absent),
    keyed by :func:`~vpcalib.photos.image_io.name_key` (look a photo up by ``name_key(name)``).
    ``vpcalib annotate`` reads the folder's file with it too.

    Raises
    ------
    InputError
        For a file that is not the ``vpcalib.neck_points`` format.
    """
    path = folder / NECK_POINTS_FILE
    if not path.exists():
        return {}
    doc = read_json(path, "neck_points")
    if doc.get("format") != "vpcalib.neck_points":
        raise InputError("not a file of marked neck points", path=str(path), field="format",
                         fix="format must be 'vpcalib.neck_points' (vpcalib annotate writes it)")
    return {name_key(Path(p["image"]).name): list(p.get("points", [])) for p in doc.get("photos", [])}


def _neck_plane(path: Path, image_size, neck, marked: dict, lines_memo: dict):
    """Where the photo's neck is registered but fits no pose in any candidate camera (``MISFIT``:
    a cropped photo's longer focal length, a lens's distortion), its plane in the image: the
    marked points' free homography (:func:`register_points`, ``model="homography"``), else line
    detection's registration (kept in ``lines_memo`` by :func:`neck_pose_from_lines`); None
    where neither is at hand."""
    points = (marked or {}).get(name_key(path.name), [])
    try:
        # the marked points :func:`_neck_for` used: neck_points.json's where 4 or more, else the CSV's
        if len(points) < 4 and Path(f"{path.with_suffix('')}_frets.csv").exists():
            points, _ = csv_photo_points(path)
        if len(points) >= 4:
            return register_points(points, neck, None, image_size=image_size, model="homography",
                                   where=f"{path.name}: marked points")
    except InputError:
        return None
    return lines_memo.get("lines+hand") or lines_memo.get("lines")


def _plane_fingertips(f, ph: _Photo, neck) -> list:
    """The fingertips' nearest (string, fret) where the neck has a plane in the image but no pose
    (:func:`_neck_plane`): the fitted distal pad's image point (its projected tip moved towards
    the projected DIP by the pad's share of the segment, :func:`pad_point_mm`) mapped onto the
    neck's plane; ``pressing`` and ``height_mm`` None (not measured without a pose)."""
    cells, tips = _label_cells(ph), []
    for i, lm in enumerate(TIP_LANDMARKS):
        tip3, dip3 = np.asarray(f.landmarks_mm[lm], float), np.asarray(f.landmarks_mm[lm - 1], float)
        share = float(np.linalg.norm(pad_point_mm(tip3, dip3) - tip3)) / max(float(np.linalg.norm(dip3 - tip3)), 1e-9)
        tip2, dip2 = np.asarray(f.landmarks_px[lm], float), np.asarray(f.landmarks_px[lm - 1], float)
        (x, y), = image_to_neck_mm(tip2 + share * (dip2 - tip2), ph.neck_plane)
        tips.append(_tip_entry(i, neck_to_string_fret(float(x), float(y), neck), cells[i]))
    return tips


def _label_cells(ph: _Photo) -> list:
    """Per finger thumb..little, the chord label's (string 1..6, fret) for it, or (None, None)."""
    pressed = ph.analysis.pressed if ph.analysis is not None else ()
    return [(None, None) if i >= len(pressed) or pressed[i] is None else (int(6 - pressed[i][0]), int(pressed[i][1]))
            for i in range(len(TIP_LANDMARKS))]


def _tip_entry(i: int, sf, cell: tuple, pressing: bool | None = None, height_mm: float | None = None) -> dict:
    """Finger ``i``'s entry of a photo's ``fingertips``: its cell ``sf``
    (:func:`neck_to_string_fret`) as ``string`` / ``fret`` where it presses, and as
    ``nearest_*`` always; ``pressing`` and ``height_mm`` None where not measured (no pose)."""
    return {"finger": FINGER_NAMES[i], "pressing": pressing,
            "string": sf.string_number if pressing else None, "fret": sf.fret if pressing else None,
            "nearest_string": sf.string_number, "nearest_fret": sf.fret,
            "x_mm": float(sf.x_mm), "y_mm": float(sf.y_mm), "height_mm": height_mm,
            "expected_string": cell[0], "expected_fret": cell[1]}


def _neck_from_points(points: list, neck, camera, markers_res, name: str):
    """The neck pose from marked points (a NeckPoseResult, ``ok`` False with the reason)."""
    try:
        reg = register_points(points, neck, camera, where=f"{NECK_POINTS_FILE}: {name}")
    except InputError as e:
        return NeckPoseResult(False, None, None, method="points",
                              message=f"{markers_res.message}; marked points: {e.one_line()}", reason=e.reason)
    return NeckPoseResult(True, reg.pose, float(reg.rms_px), (), "points",
                          f"{reg.n_points} marked neck points", name)


def _annotation_for(path: Path, folder_sets: list):
    """(Landmarks2D or None, error message or '') for one photo."""

    for suffix in (".json", ".csv"):
        side = path.with_suffix(suffix)
        if side.exists() and side.stem not in _NOT_SIDECAR:
            try:
                s = read_annotation_set(side, single_image=path.name)
            except InputError as e:
                return None, e.one_line()
            return _annotation_in(s, path.name) or (None, f"{side}: no annotation in the file")
    for s in folder_sets:
        got = _annotation_in(s, path.name)
        if got:
            return got
    return None, ""


def read_annotation_set(path, single_image: str | None = None) -> AnnotationSet:
    """:func:`~vpcalib.photos.landmarks.read_annotations`, its points and errors keyed by
    :func:`~vpcalib.photos.image_io.name_key` (as :func:`_annotation_in` looks them up)."""
    s = read_annotations(path, single_image=single_image)
    return replace(s, points=by_name_key(s.points), errors=by_name_key(s.errors))


def _annotation_in(s: AnnotationSet, name: str) -> tuple | None:
    """(points, "") or (None, error) of the photo ``name`` in an annotation set read by
    :func:`read_annotation_set`; None where the set does not have it."""
    key = name_key(name)
    err = s.errors.get(key)
    if err is not None:
        return None, err
    pts = s.points.get(key)
    return None if pts is None else (pts, "")


def _neck_box_px(neck_res, camera, neck) -> tuple | None:
    """``(x0, y0, x1, y1)`` px of the fingerboard (15 mm margin) where the neck pose is known."""
    if neck_res is None:
        return None
    x_end = float(neck.fret_x(neck.n_frets))
    corners = [[x, s * (float(neck.half_width(x)) + 15.0), 0.0] for x in (-15.0, x_end + 15.0) for s in (-1, 1)]
    uv = np.asarray(camera.project(np.array(corners), neck_res.pose), float)
    if not np.all(np.isfinite(uv)):
        return None
    return (*uv.min(0), *uv.max(0))


def _neck_heading_px(neck_res, camera, neck) -> tuple | None:
    """:func:`~vpcalib.photos.neck_pose.board_heading_px` of the neck pose where it is known."""
    if neck_res is None:
        return None
    mm = np.column_stack([board_heading_points_mm(neck), np.zeros(3)])
    return board_heading_px(*np.asarray(camera.project(mm, neck_res.pose), float))


def _landmarks_for(img, path: Path, sets: list, options: MeasureOptions, neck_box_px, expected_hand=None,
                   neck_heading_px=None):
    """(Landmarks2D or None, one-line error or '', Detection or None) of one photo,
    from the source ``options.landmarks`` names (module docstring, step 3). ``expected_hand``
    and ``neck_heading_px``: the fretting hand the neck implies and its direction in the photo
    (``detect_fretting_hand(expected_hand=, neck_heading_px=)``)."""
    mode = options.landmarks if options.detect else "annotations"
    if mode in ("auto", "annotations"):
        ann, err = _annotation_for(path, sets)
        if err or ann is not None:
            return ann, err, None
        if mode == "annotations":
            return None, f"{path.name}: no annotation" + ("" if options.detect else " (and detection is off)"), None
    found = None
    if mode in ("auto", "markers"):
        found = detect_markers(img)
        if mode == "markers" or found.n_present >= CLEAR_MARKER_LANDMARKS:
            return found, "", None
    # --hand left/right names the fretting hand: with both hands in view, the detector takes that one
    det = detect_fretting_hand(img, options.detector, neck_box_px=neck_box_px, tta=options.tta_passes,
                               skip=options.detector_skip,
                               hand=options.hand if options.hand in ("left", "right") else None,
                               expected_hand=expected_hand if options.hand == "auto" else None,
                               neck_heading_px=neck_heading_px)
    if det is None and found is not None and found.n_present >= MIN_MARKER_LANDMARKS:
        return found, "", None          # a marked hand seen in part, and no hand the detector knows
    if det is None:
        why = "no hand found by the hand detector" + (" (and no markers)" if mode == "auto" else "")
        return None, f"{path.name}: {why}", None
    return det.landmarks, "", det


# --------------------------------------------------------------------------- the stage

def measure_folder(folder, camera, options: MeasureOptions = MeasureOptions(), *, neck=None,
                   layout=None, progress=None, only=None) -> dict:
    """Measure every photo in ``folder``; return the measurements document.

    Parameters
    ----------
    folder : path
        Photos (``.png``/``.jpg``/...) and optional labels and annotations.
    camera : vpcalib.photos.camera.Camera or None
        A calibration, scaled to each photo's resolution; None: each photo's
        EXIF focal length, else a fitted one (:mod:`vpcalib.measure.intrinsics`).
    options : MeasureOptions
    neck : NeckGeometry, optional
    layout : NeckMarkerLayout, optional
        Neck markers (default: the printable strips of ``vpcalib board``).
    progress : callable(str), optional
        Called with one line per photo.
    only : set of str, optional
        Measure only the photos of these file names.

    Returns
    -------
    dict
        Valid against ``data_schema/measurements.schema.json``.

    Raises
    ------
    InputError
        For a missing folder, a folder without photos, or a bad labels /
        folder-wide annotation file (one line naming file, field and fix).
    """
    folder = Path(folder)
    if options.landmarks not in LANDMARK_SOURCES:
        raise InputError(f"unknown landmark source {options.landmarks!r}", field="--landmarks",
                         fix="one of " + ", ".join(LANDMARK_SOURCES))
    if not folder.is_dir():
        raise InputError("no such folder", path=str(folder), fix="give the folder of chord photos")
    paths = [p for p in list_images(folder) if only is None or p.name in only]
    if not paths:
        raise no_photos(folder, fix="give the folder of chord photos")
    neck = neck or NeckGeometry()
    layout = layout or NeckMarkerLayout.default(neck)
    labels, labels_src = read_labels(folder, options.labels)
    lib = {p.id: p for p in load_library(options.chords)}
    sets = []
    ann_files = [Path(options.annotations)] if options.annotations else [folder / n for n in ANNOTATION_FILES]
    for p in ann_files:
        if p.exists() or options.annotations:
            sets.append(read_annotation_set(p))
    if options.hand not in ("auto", "left", "right"):
        raise InputError(f"hand {options.hand!r} is not 'auto', 'left' or 'right'", field="--hand")
    if options.neck_file and camera is None:
        raise InputError("a neck.json holds poses for a known camera", path=str(options.neck_file),
                         field="--neck-file", fix="give the camera it was registered with (--camera); without "
                         "one, leave --neck-file out: measure registers each photo's marks or lines itself")
    given = read_neck_file(options.neck_file, camera)
    marked = read_neck_points(folder)
    photos: list[_Photo] = []
    for path in paths:
        check_interrupt()                   # a Ctrl-C that a callback swallowed stops here too
        ph = _Photo(path)
        photos.append(ph)
        ph.chord = label_for(labels, path.name)
        t0 = time.perf_counter()
        img, why = try_read_image(path)
        if img is None:
            # the reason is the photo's one message: no label warnings about a photo never looked at
            ph.status, ph.message = "failed", f"{path.name}: {why}"
            continue
        if not ph.chord:
            ph.warnings.append("no chord label" + (f" in {labels_src}" if labels_src else
                                                   " (add labels.csv with 'image,chord')"))
        elif ph.chord not in lib:
            ph.warnings.append(f"chord label {ph.chord!r} is not in the chord library ({options.chords})"
                               + _chord_hint(ph.chord, lib))
        else:
            an = analyse(lib[ph.chord], neck)
            if an.status == "ok":
                ph.analysis = an
            else:
                ph.warnings.append(f"chord {ph.chord!r} cannot be played as written: {an.message}")
        image_size = (img.shape[1], img.shape[0])
        if is_greyscale(img):
            ph.warnings.append(GREYSCALE_WARNING)
        try:
            ph.cameras, ph.intrinsics = photo_cameras(path, image_size, camera)
            if ph.intrinsics == "fitted" and exif_focal_35mm(path) is not None:
                ph.warnings.append(exif_cropped(path, image_size))
        except InputError as e:
            ph.status, ph.message = "failed", f"{path.name}: {e.message}"
            continue
        t1 = time.perf_counter()
        # the neck first: the detector takes the hand on the neck
        lines_memo: dict = {}           # line detection's findings, kept for the retry with the hand
        res, j = _neck_in_cameras(path, img, ph.cameras, layout, neck, given, marked, memo=lines_memo)
        ph.neck, ph.cameras = (res, _narrowed(ph.cameras, res, j)) if res.ok else (None, ph.cameras)
        t2 = time.perf_counter()
        # a right-handed guitar's neck (not seen mirrored): its fretting hand is the left
        ann, err, ph.detection = _landmarks_for(img, path, sets, options, _neck_box_px(ph.neck, ph.cameras[0], neck),
                                                "left" if ph.neck is not None and not _mirrored(res) else None,
                                                _neck_heading_px(ph.neck, ph.cameras[0], neck))
        if err:
            ph.status, ph.message = "failed", err
            continue
        check_pixel_coordinates(ann.xy_px, ann.weight, image_size, where=f"{path.name} ({ann.source})")
        ann = ann.clipped_to(image_size, where=f"{path.name} ({ann.source})")
        if not res.ok and res.reason == HAND_SIDE:
            # line detection found the neck but not its treble side: the hand's knuckles tell it
            # (the strips were looked for already: not again; the wires found are kept, only
            # the side and the fits after it are redone)
            again, j = _neck_in_cameras(path, img, ph.cameras, layout, neck, given, marked,
                                        hand_px=ann.xy_px, markers=False, memo=lines_memo)
            res = again                 # found, or the reason it still is not (past the side)
            if again.ok:
                ph.neck, ph.cameras = again, _narrowed(ph.cameras, again, j)
        ph.warnings += list(ann.warnings)
        ph.landmarks = ann
        if _mirrored(res):
            # a mirrored neck: it told the detector where the neck is, the fit goes without it
            res, ph.neck = _unmirrored_neck(res), None
        if not res.ok and res.reason == MISFIT:
            ph.neck_plane = _neck_plane(path, image_size, neck, marked, lines_memo)
        if not res.ok and ph.neck_plane is not None:
            ph.warnings.append(f"neck registered in the image, but in no candidate camera as a pose ({res.message}): "
                               "fitted in the camera frame; each fingertip's nearest string and fret from the neck's "
                               "plane in the image, whether it presses not measured")
        elif not res.ok:
            ph.warnings.append(f"neck not found ({res.message}): fitted in the camera frame, no string/fret")
        ph.timing = {"read_ms": 1e3 * (t1 - t0), "landmarks_ms": 1e3 * (time.perf_counter() - t2),
                     "neck_ms": 1e3 * (t2 - t1)}
        if progress:
            neck_says = "found" if ph.neck else "not found" if ph.neck_plane is None else "in the image, no pose"
            progress(f"{path.name}: {ann.n_present} landmarks ({ann.source}), neck {neck_says}")

    sigma = DEFAULT_SIGMA_PX if options.sigma_px is None else float(options.sigma_px)
    opts = FitOptions(sigma_px=sigma, robust_scale_px=2.5 * sigma, warmup_scale_px=8.0 * sigma)
    n_images = sum(1 for ph in photos if ph.status == "ok")
    photos = _group_views(photos)
    todo = [ph for ph in photos if ph.status == "ok"]
    for ph in todo:
        _set_hand(ph, options.hand)
    todo = [ph for ph in todo if ph.status == "ok"]
    hand0 = hand_from_length(options.hand_length_mm)
    # intrinsics "fitted": the candidate focal length whose fit costs least
    t_cam = time.perf_counter()
    n_guess = sum(len(ph.cameras) > 1 for ph in todo)
    if progress and n_guess:
        progress(f"choosing the focal length of {n_guess} photo(s) with no camera known "
                 f"(each fitted at up to {max(len(ph.cameras) for ph in todo)} candidates; first run compiles) …")
    chosen = choose_cameras([_photo_input(ph, [v.landmarks for v in ph.views], neck, options) for ph in todo],
                            [[_camera_model(ph, c) for c in ph.cameras] for ph in todo], hand0, opts)
    for ph, j in zip(todo, chosen):
        if j != 0:
            _reregister_necks(ph, ph.cameras[j], layout, neck, given, marked)
        ph.cameras = [ph.cameras[j]]
    intrinsics_s = time.perf_counter() - t_cam
    inputs = [_photo_input(ph, [v.landmarks for v in ph.views], neck, options) for ph in todo]
    # Alternative landmark sets where a lone marker's joint level is ambiguous:
    # every combination of swaps over the ambiguous fingers (at most 3 fingers;
    # 2 per view of a multi-view shot), one view at a time.
    alternatives, alt_lms = [], []
    for ph in todo:
        lms = []
        for v, view in enumerate(ph.views):
            # the thumb last: it is the finger most often hidden, its swaps help least
            amb = sorted(view.landmarks.ambiguous, key=lambda p: (p[0] <= 4, p[0]))[:3 if len(ph.views) == 1 else 2]
            lms += [(v, view.landmarks.swapped(c)) for r in range(1, len(amb) + 1)
                    for c in itertools.combinations(amb, r)]
        alt_lms.append(lms)
        alternatives.append([_photo_input(ph, [l if u == v else w.landmarks for u, w in enumerate(ph.views)],
                                          neck, options) for v, l in lms])
    cam = inputs[0].camera if inputs else None
    t0 = time.perf_counter()
    if progress and inputs:
        progress(f"fitting {len(inputs)} photo(s): the hand's segment lengths jointly, then each photo …")
    pf = fit_player(inputs, hand0, cam, opts, fit_segments=options.fit_segments,
                    alternatives=alternatives) if inputs else PlayerFit(hand0, [], None, "no photo to fit")
    for ph, lms, c in zip(todo, alt_lms, pf.chosen or []):
        if c >= 0:
            v, new = lms[c]
            view = ph.views[v]
            moved = [f"{LANDMARK_NAMES[i]} -> {LANDMARK_NAMES[j]}" for i, j in view.landmarks.ambiguous
                     if not np.array_equal(new.xy_px[j], view.landmarks.xy_px[j], equal_nan=True)]
            view.landmarks = new
            ph.warnings.append("marker joint level re-assigned by the fit (lone marker of its tone)"
                               + (f" in {view.path.name}" if len(ph.views) > 1 else "") + ": " + ", ".join(moved))
    fit_s = time.perf_counter() - t0
    out_photos = []
    k = 0
    for ph in photos:
        if ph.status != "ok":
            out_photos.append(_failed(ph))
            continue
        f = pf.fits[k]
        k += 1
        if isinstance(f, str):
            ph.status, ph.message = "failed", f"{ph.path.name}: {f}"
            out_photos.append(_failed(ph))
            continue
        why = implausible(f, inputs[k - 1], opts)
        if ph.detection is not None:
            d = ph.detection
            ph.uncertain = uncertain_hand(d.tta_found, d.tta_run, d.neck_search, tta_asked=options.tta_passes > 0,
                                          right_on_neck=ph.right_on_neck)
        if ph.mirrored:
            f = _unmirrored(f, float(ph.cameras[0].cx))
        out_photos.append(_photo_json(ph, f, pf.hand, neck))
        out_photos[-1].update(mirrored=ph.mirrored, intrinsics=ph.intrinsics,
                              focal_px=[ph.cameras[0].fx, ph.cameras[0].fy],
                              sigma_px=opts.sigma_px * float(inputs[k - 1].noise_scale),
                              prior_sigma=opts.prior_sigma * float(inputs[k - 1].prior_scale))
        if why:
            # the fit is kept for diagnosis, its verdict is "failed"
            out_photos[-1].update(status="failed", message=f"{ph.path.name}: {why}")
        else:
            if poor := poor_fit(out_photos[-1]["reproj_rms_px"],
                                points_box_diagonal_px(ph.landmarks.xy_px, ph.landmarks.weight)):
                out_photos[-1]["warnings"].append(poor)
            if ph.uncertain:
                out_photos[-1]["warnings"].append(ph.uncertain)
    length = options.hand_length_mm * (float(np.exp(pf.hand_fit.log_scale)) if pf.hand_fit is not None else 1.0)
    if options.landmarks == "auto" and options.detect:
        _detector_fallback(out_photos, photos, folder, camera, options, neck, layout, length)
    if options.tta_passes > 0:
        _single_pass_fallback(out_photos, photos, folder, camera, options, neck, layout, length)
    if options.detect and options.landmarks in ("auto", "detector") and options.detector_skip == 0:
        _next_hand_fallback(out_photos, photos, folder, camera, options, neck, layout, length)
    hf = pf.hand_fit
    hand_fit = {"fitted": hf is not None, "message": pf.message, "reason": pf.reason,
                "start_hand_length_mm": float(options.hand_length_mm),
                # "neck": the size measured from pressed tips on a known neck; "assumed": the
                # --hand-length-mm kept (2D landmarks alone show proportions, not size)
                "scale_source": pf.scale_source, "n_photos": int(pf.n_hand_photos)}
    if hf is not None:
        hand_fit.update({"scale": float(np.exp(hf.log_scale)),
                         "finger_factors": [float(v) for v in np.exp(hf.log_finger)],
                         "n_steps": int(hf.n_steps), "converged": bool(hf.converged),
                         "hand_length_mm": float(options.hand_length_mm * np.exp(hf.log_scale))})
    n_fit = sum(1 for p in out_photos if p["status"] != "failed")
    return {"format": "vpcalib.measurements", "version": 1, "chords_source": str(options.chords),
            "labels_source": labels_src, **({"camera": camera.to_json()} if camera is not None else {}),
            # against the whole folder: `paths` is all of it unless `only` selects (a refit)
            **({"labels_unmatched": unmatched} if only is None and (unmatched := unmatched_labels(
                labels, [p.name for p in paths])) else {}),
            "hand": pf.hand.to_json(),
            "hand_fit": hand_fit, "neck": neck.to_json(),
            "timing": {"fit_s": fit_s, "fit_ms_per_photo": 1e3 * fit_s / max(n_fit, 1),
                       "intrinsics_s": intrinsics_s,
                       "fit_ms_per_image": 1e3 * fit_s / max(n_images, 1)},
            "photos": out_photos}


def _refit(out_photos: list, photos: list, which, folder: Path, camera, options: MeasureOptions, neck, layout,
           hand_length_mm: float, why: str, how: str, unconfirmed: bool = False) -> None:
    """The failed single-view photos for which ``which(photo)`` holds measured again with
    ``options``, keeping the folder's hand length; a refit that is plausible replaces the failed
    entry (in place in ``out_photos``), with a warning that says what failed (``why``, and the
    reason) and ``how`` the photo was fitted instead. ``unconfirmed``: the refit's landmarks are
    ones the test-time augmentation asked for did not confirm (:func:`_single_pass_fallback`): the
    refit warns that its hand is uncertain (:func:`vpcalib.measure.quality.uncertain_hand`)."""
    by = {ph.path.name: ph for ph in photos}
    redo = {o["image"]: o for o in out_photos
            if o["status"] == "failed" and (ph := by.get(o["image"])) is not None and not ph.views[1:] and which(ph)}
    if not redo:
        return
    again = measure_folder(folder, camera, replace(options, fit_segments=False, hand_length_mm=hand_length_mm),
                           neck=neck, layout=layout, only=set(redo))
    for o in again["photos"]:
        if o["status"] == "failed":
            continue
        k = next(i for i, p in enumerate(out_photos) if p["image"] == o["image"])
        o["warnings"] = list(o.get("warnings", [])) + [
            f"{why} ({redo[o['image']]['message'].split(': ', 1)[-1]}); {how}, with the folder's hand length"]
        if unconfirmed and (d := o.get("diagnostics", {}).get("detector")):
            # the refit ran without test-time passes; the user asked for them
            o["warnings"] = [w for w in o["warnings"] if not w.startswith(UNCERTAIN_HAND)] + [
                uncertain_hand(d["tta_found"], d["tta_run"], d["neck_search"], tta_asked=True,
                               right_on_neck=d["right_on_neck"])]
        out_photos[k] = o


def _detector_fallback(out_photos: list, photos: list, folder: Path, camera, options: MeasureOptions,
                       neck, layout, hand_length_mm: float) -> None:
    """Photos that ``auto`` fitted from their coloured markers, whose fit failed, fitted again
    from the learned detector's landmarks (in place in ``out_photos``), where that fit is plausible.

    ``auto`` takes a photo's markers without asking the detector when it finds many
    (:data:`CLEAR_MARKER_LANDMARKS`); on a photo with no markers, stray blobs of marker
    colours (clothes, stickers, a large photo's speckle) can pass that count. The fit of
    such "markers" is refused as implausible, and the hand in the photo is still there.
    (Markers taken with fewer were taken because the detector found no hand: not asked again.)
    """
    def which(ph):
        return (ph.landmarks is not None and ph.landmarks.source == "markers"
                and ph.landmarks.n_present >= CLEAR_MARKER_LANDMARKS)

    _refit(out_photos, photos, which, folder, camera, replace(options, landmarks="detector"), neck, layout,
           hand_length_mm, "the coloured markers failed the fit", "fitted from the hand detector's landmarks")


def _single_pass_fallback(out_photos: list, photos: list, folder: Path, camera, options: MeasureOptions,
                          neck, layout, hand_length_mm: float) -> None:
    """Photos whose test-time-augmented landmarks failed the fit, fitted again from the first
    detector pass alone (in place in ``out_photos``), where that fit is plausible.

    The fused points of the mirrored passes can disagree with the first pass about which
    side of the palm faces the camera (the thumb placed on the other side): a hand no start
    fits. On the 60 real guitar photos that is 3-5 photos; fitted from the first pass, 2 of
    them have every tip within half a fret. The refit keeps the hand size of the folder's fit
    (its length; not its per-finger factors) and says so in a warning.
    """
    _refit(out_photos, photos, lambda ph: ph.detection is not None and ph.detection.tta_found > 0,
           folder, camera, replace(options, tta_passes=0), neck, layout, hand_length_mm,
           "the test-time-augmented landmarks failed the fit", "fitted from the first detector pass alone",
           unconfirmed=True)


def _next_hand_fallback(out_photos: list, photos: list, folder: Path, camera, options: MeasureOptions,
                        neck, layout, hand_length_mm: float) -> None:
    """Photos whose detected hand still failed the fit, fitted again from the next copy of the
    photo in which the detector finds a hand (in place in ``out_photos``), where that fit is
    plausible.

    The detector keeps the first copy (original, tiles, turns, padding) that shows a hand; a
    hand the fit refuses (implausible: landmarks of a hand turned over, or of another hand) may
    be the palm detector's mistake on that copy, and the next copy's hand the right one. On the
    60 real guitar photos: image57 (fitted tips 0 -> 4 of 4) and image123 (0 -> 1 of 3).

    A hand from the search along the neck is not retried: the search runs only where no copy
    shows a hand, so there is no next one. Each fallback flips one setting (landmarks, TTA,
    skip) and runs only while it is unflipped, so the refits nest at most three deep.
    """
    def which(ph):
        return ph.detection is not None and not ph.detection.neck_search

    _refit(out_photos, photos, which, folder, camera,
           replace(options, detector_skip=1), neck, layout, hand_length_mm,
           "the hand the detector found first failed the fit", "fitted from the next copy that shows a hand")


def _reregister_necks(ph: _Photo, camera, layout, neck, given: dict, marked: dict) -> None:
    """The neck poses of a shot's views again, in the camera chosen for it: they were found with
    its first candidate camera (the per-photo fit does not mind, its palm pose absorbs a rigid
    neck pose; the fingertips' strings and frets and the contacts of the hand fit do)."""
    for v in ph.views:
        if v.neck is None:
            continue
        if v.neck.method == "points":
            # marked points (the markers were not found: they do not depend on the camera):
            # registered again without reading the photo (~50 ms a photo: reading, ArUco search)
            res = _neck_for(v.path, None, camera, layout, neck, given, marked, markers=False)
        else:
            img = try_read_image(v.path)[0]
            hand = v.landmarks.xy_px if v.landmarks is not None else None
            res = (_neck_for(v.path, img, camera, layout, neck, given, marked, hand_px=hand)
                   if img is not None else None)
        if res is not None and res.ok and not _mirrored(res):
            v.neck = res
        elif res is not None and res.ok:
            ph.warnings.append(f"neck of {v.path.name} in the fitted camera: {MIRRORED_NECK}; its pose is the one "
                               f"found with a {float(v.cameras[0].fx):.0f} px focal length")
        else:
            ph.warnings.append(f"neck of {v.path.name} not found again in the fitted camera: its pose is the "
                               f"one found with a {float(v.cameras[0].fx):.0f} px focal length")


def _set_hand(ph: _Photo, hand: str) -> None:
    """Which hand the shot shows (``ph.mirrored``), or why it cannot be fitted."""
    # the landmark source's word (the detector, an annotation's "handedness"), where it has one
    detected = ph.landmarks.handedness if ph.landmarks is not None else None
    given = detected if hand == "auto" else hand
    on_neck = any(v.neck is not None for v in ph.views)
    from_detector = ph.landmarks is not None and ph.landmarks.from_detector
    if hand == "auto" and detected == "right" and on_neck and from_detector:
        # MediaPipe's handedness is unreliable on a fretting hand seen from the
        # player's side (docs/measure.md); the neck says which hand frets
        ph.warnings.append("the hand detector saw a right hand; on the neck of a right-handed guitar (as this "
                           "neck's pose shows) the fretting hand is the left: fitted as left")
        given = "left"
        ph.right_on_neck = True
    if hand != "auto" and detected is not None and detected != hand and not on_neck:
        # the user's word is kept, but the landmarks may be of the other hand (the only one found);
        # on a neck the detector's word means little (above) and the neck decides
        ph.warnings.append(f"the landmarks are of a {detected} hand ({ph.landmarks.source}), --hand says {hand}: "
                           f"fitted as the {hand} hand; if the photo shows a {hand} hand, this is the other one")
    if given is None:
        # on a neck, the fretting hand of the modelled (right-handed) guitar is a left hand
        if not on_neck:
            ph.warnings.append("handedness unknown: fitted as a left hand (the model's); give --hand right "
                               "for a right hand")
        given = "left"
    if given == "right":
        if on_neck:
            ph.status = "failed"
            ph.message = (f"{ph.path.name}: a right fretting hand on a neck (a left-handed guitar) is not "
                          f"modelled: its neck's pose shows a right-handed guitar (the board faces the camera); "
                          f"without --hand right it is fitted as the left hand the neck implies")
        ph.mirrored = True


def _unmirrored(f, cx: float):
    """A mirrored photo's fit back in the photo's own pixels and camera frame (x flipped);
    its angles and palm pose stay those of the mirrored (left) hand."""
    px = np.array(f.landmarks_px, float)
    px[..., 0] = 2 * cx - px[..., 0]
    cam = np.array(f.landmarks_cam_mm, float)
    cam[..., 0] = -cam[..., 0]
    return replace(f, landmarks_px=px, landmarks_cam_mm=cam)


def _camera_model(ph: _Photo, camera) -> CameraModel:
    return CameraModel.from_camera(camera)


def _photo_input(ph: _Photo, lms: list, neck, options: MeasureOptions):
    """The fit input of a shot: its views' landmarks ``lms`` and neck poses, in its camera
    (mirrored for a right hand), with its noise (:func:`noise_scale`) and its angle prior
    (:data:`DETECTOR_PRIOR_SIGMA` where any view's landmarks come from the detector)."""
    p = _neck_input(ph, lms, neck)
    cam = _camera_model(ph, ph.cameras[0])
    p = replace(p, camera=cam, noise_scale=noise_scale(lms, options.sigma_px), prior_scale=prior_scale(lms))
    return mirrored_input(p, cam) if ph.mirrored else p


def detector_prior_scale() -> float:
    """The ``PhotoInput.prior_scale`` of detector landmarks: :data:`DETECTOR_PRIOR_SIGMA` over
    ``FitOptions.prior_sigma``."""
    return DETECTOR_PRIOR_SIGMA / FitOptions.prior_sigma


def prior_scale(lms: list) -> float:
    """A shot's angle prior sigma as a multiple of ``FitOptions.prior_sigma``:
    :func:`detector_prior_scale` where any view's landmarks come from the detector, else 1."""
    return detector_prior_scale() if any(lm.from_detector for lm in lms) else 1.0


def noise_scale(lms: list, sigma_px: float | None) -> float:
    """A shot's landmark noise as a multiple of the fit's ``sigma_px``: 1 where ``sigma_px`` is
    given or no view's landmarks come from the detector; else :data:`DETECTOR_SIGMA_FRAC` of the
    hand's box diagonal (median over the views, px) over :data:`DEFAULT_SIGMA_PX`, and never
    below it (a detector is not more exact than a pixel). One noise for the whole shot: the
    detector's where any of its views has detector landmarks."""
    if sigma_px is not None or not any(lm.from_detector for lm in lms):
        return 1.0
    sizes = [d for lm in lms if (d := points_box_diagonal_px(lm.xy_px, lm.weight)) is not None and d > 0]
    if not sizes:
        return 1.0
    return max(DETECTOR_SIGMA_FRAC * float(np.median(sizes)), DEFAULT_SIGMA_PX) / DEFAULT_SIGMA_PX


def _neck_input(ph: _Photo, lms: list, neck):
    press = None
    if ph.analysis is not None and ph.neck is not None:
        press = np.asarray(ph.analysis.targets.press, float)
    z = float(neck.string_height_mm)
    if len(ph.views) == 1:
        r = t = None
        if ph.neck is not None:
            r, t = ph.neck.pose.R, np.asarray(ph.neck.pose.tvec_mm, float)
        return PhotoInput(lms[0].xy_px, lms[0].weight, r, t, press, z)
    return PhotoInput(np.stack([l.xy_px for l in lms]), np.stack([l.weight for l in lms]),
                      np.stack([v.neck.pose.R for v in ph.views]),
                      np.stack([np.asarray(v.neck.pose.tvec_mm, float) for v in ph.views]), press, z)


def _neck_in_cameras(path: Path, img, cameras: list, layout, neck, given: dict, marked: dict,
                     hand_px=None, markers: bool = True, memo: dict | None = None) -> tuple:
    """(the neck pose, the index of the camera it was found in): :func:`_neck_for` in the first
    of the photo's candidate cameras, and where its points fit no pose there (a focal length
    guessed: "fitted" intrinsics), in the next ones. The candidates before the one returned
    are those the neck refuses: the caller drops them, so the neck narrows the focal length.
    ``markers`` False: the strips are not looked for (not found before). ``memo``: as for
    :func:`neck_pose_from_lines` (one per photo; a new one where not given)."""
    memo = {} if memo is None else memo     # the line registration, made once for all the cameras
    res = _neck_for(path, img, cameras[0], layout, neck, given, marked, markers=markers, hand_px=hand_px,
                    memo=memo)
    if res.ok or res.reason != MISFIT:
        return res, 0
    for j, cam in enumerate(cameras[1:], 1):
        # the strips were not found in the first camera: they are not looked for again
        again = _neck_for(path, img, cam, layout, neck, given, marked, markers=False, hand_px=hand_px,
                          memo=memo)
        if again.ok:
            return again, j
    return res, 0


def _narrowed(cameras: list, res: NeckPoseResult, j: int) -> list:
    """The candidate cameras from the one the neck was found in (``j``); all of them where the
    neck is mirrored (not used by the fit, so it narrows nothing)."""
    return cameras if _mirrored(res) else cameras[j:]


def _mirrored(res: NeckPoseResult) -> bool:
    """Whether a neck pose sees the board from behind (:func:`board_facing`): a mirrored neck,
    which the model does not have."""
    return res.ok and board_facing(res.pose) < 0


def _unmirrored_neck(res: NeckPoseResult) -> NeckPoseResult:
    """``res``, or why a mirrored neck (:func:`_mirrored`) is not used."""
    return NeckPoseResult(False, None, None, (), res.method, MIRRORED_NECK, res.image) if _mirrored(res) else res


def _neck_for(path: Path, img, camera, layout, neck, given: dict, marked: dict | None = None,
              markers: bool = True, hand_px=None, memo: dict | None = None):
    """The photo's neck pose: a neck.json entry, else its ArUco strips, else its marked
    points (``neck_points.json``, then the frets and strings CSV layout) registered
    with the camera, else its fret wires and strings found by line detection (the hand's
    landmarks ``hand_px``, where given, tell its treble side). ``markers`` False: the strips
    are not looked for (a photo where they were not found before; ``img`` may then be None
    for marked points). ``memo``: as for :func:`neck_pose_from_lines`. ``given`` and ``marked``
    are keyed by :func:`~vpcalib.photos.image_io.name_key` (:func:`read_neck_file`,
    :func:`read_neck_points`)."""
    key = name_key(path.name)
    pose = given.get(key)
    if pose is not None:
        return pose
    res = (neck_pose_from_markers(img, camera, layout) if markers else
           NeckPoseResult(False, None, None, message="no neck markers found before"))
    points = (marked or {}).get(key, [])
    if not res.ok and len(points) >= 4:
        return _neck_from_points(points, neck, camera, res, path.name)
    if res.ok:
        return res
    if not Path(f"{path.with_suffix('')}_frets.csv").exists():
        # nothing marked: the fret wires and strings found in the photo (issue 18)
        lines = neck_pose_from_lines(img, neck, camera, where=path.name, hand_px=hand_px, memo=memo)
        return lines if lines.ok else replace(res, message=f"{res.message}; {lines.message}", reason=lines.reason)
    try:
        pts, _ = csv_photo_points(path)
        reg = register_points(pts, neck, camera, where=f"{path.name}: marked points")
    except InputError as e:
        return NeckPoseResult(False, None, None, message=f"{res.message}; marked points refused: {e.message}",
                              reason=e.reason)
    return NeckPoseResult(True, reg.pose, reg.rms_px, (), "points", reg.extra.get("note", ""), str(path))


def _failed(ph: _Photo) -> dict:
    return {"image": ph.path.name, "chord": ph.chord, "status": "failed", "message": ph.message,
            "warnings": list(ph.warnings)}


def _fingertips(f, ph: _Photo, neck, doubt: str = "is the chord label right?") -> tuple[list, list]:
    """The fingertips' (string, fret) on the neck, and warnings where they differ from the
    labelled chord's (``doubt``: what the warning asks the user to suspect)."""
    tips, warns, off, on = [], [], [], 0
    cells = _label_cells(ph)
    r, t = ph.neck.pose.R, np.asarray(ph.neck.pose.tvec_mm, float)
    centre = -r.T @ t                                   # camera centre, neck frame
    z0 = float(neck.string_height_mm)
    for i, lm in enumerate(TIP_LANDMARKS):
        # The string is pressed by the pad of the distal segment, not the tip's end.
        p = pad_point_mm(np.asarray(f.landmarks_mm[lm], float), np.asarray(f.landmarks_mm[lm - 1], float))
        height = float(p[2]) - z0
        # Where the pad's line of sight meets the string plane: the image
        # pins that down better than the pad's depth.
        d = p - centre
        hit = centre + d * ((z0 - centre[2]) / d[2]) if abs(d[2]) > 1e-9 else p
        x, y = float(hit[0]), float(hit[1])
        sf = neck_to_string_fret(x, y, neck)
        pressing = bool(abs(height) < TOUCH_MM and sf.on_board)
        e_str, e_fret = cells[i]
        tips.append(_tip_entry(i, sf, cells[i], pressing, height))
        if e_str is None:
            continue
        if not pressing:
            off.append(height)
            if abs(height) < TOUCH_MM:      # on the string plane, but beside the board
                where = "beside the fingerboard"
            else:
                where = f"{abs(height):.0f} mm " + ("above the strings" if height > 0 else "below the strings' plane")
            warns.append(f"{FINGER_NAMES[i]} finger is {where}, but chord {ph.chord} "
                         f"presses string {e_str} fret {e_fret} with it ({doubt})")
        else:
            on += 1
            if (sf.string_number, sf.fret) != (e_str, e_fret):
                warns.append(f"{FINGER_NAMES[i]} finger is on string {sf.string_number} fret {sf.fret}, but "
                             f"chord {ph.chord} has it on string {e_str} fret {e_fret} ({doubt})")
    if off and (np.median(np.abs(off)) > MAX_LIFT_MM or (on == 0 and len(off) >= 2)):
        # the chord's fingers far off the string plane (beyond a lifted finger's reach) or none on
        # it: the hand's depth against the neck is in doubt, not the label
        return tips, [f"the fitted fingertips the chord {ph.chord} presses lie {np.median(np.abs(off)):.0f} mm "
                      f"(median of {len(off)}) off the string plane: this photo does not pin the hand's depth "
                      "against the neck, so their strings and frets are not measured (a chord label cannot "
                      "be checked)"]
    return tips, warns


def _view_fit(f, v: int):
    """View ``v`` of a multi-view fit as a single-view one."""
    from dataclasses import replace

    return replace(f, landmarks_cam_mm=f.landmarks_cam_mm[v], landmarks_px=f.landmarks_px[v],
                   residuals_px=f.residuals_px[v], weights=f.weights[v])


def _view_json(view: _Photo, f) -> dict:
    """Per-view arrays of a shot's other views (single-view fit ``f`` of that view)."""
    lm = view.landmarks
    vis = lm.weight > 0
    res = f.residuals_px[vis]
    out = {"image": view.path.name, "landmarks_cam_mm": np.asarray(f.landmarks_cam_mm).tolist(),
           "landmarks_px": np.asarray(f.landmarks_px).tolist(),
           "observed_px": [None if not vis[i] else [float(v) for v in lm.xy_px[i]] for i in range(21)],
           "residuals_px": [None if not vis[i] else float(f.residuals_px[i]) for i in range(21)],
           "reproj_rms_px": float(np.sqrt(np.mean(res ** 2))) if res.size else 0.0,
           "landmark_source": lm.source, "missing": lm.missing_names(),
           "outliers": [LANDMARK_NAMES[i] for i in range(21)
                        if vis[i] and f.weights[i] < OUTLIER_WEIGHT * lm.weight[i]]}
    if view.neck is not None:
        out["neck"] = {"method": view.neck.method, "rms_px": float(view.neck.rms_px),
                       "markers": [int(i) for i in view.neck.marker_ids]}
    out.update({k: float(v) for k, v in view.timing.items()})
    return out


def _photo_json(ph: _Photo, f, hand: HandGeometry, neck) -> dict:
    views = ph.views or [ph]
    extra = []
    if np.ndim(f.residuals_px) == 2:             # a multi-view shot: view 0 at the top level
        extra = [_view_json(view, _view_fit(f, v)) for v, view in enumerate(views) if v > 0]
        joint_rms = float(f.reproj_rms_px)
        f = _view_fit(f, 0)
    lm = ph.landmarks
    neck_known = ph.neck is not None
    obs = [None if not lm.weight[i] > 0 else [float(v) for v in lm.xy_px[i]] for i in range(21)]
    res = [None if not lm.weight[i] > 0 else float(f.residuals_px[i]) for i in range(21)]
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    sd_deg = np.sqrt(np.clip(np.diag(f.a_cov), 0, None)).reshape(5, 4) * span
    # robust weight relative to the input weight: the fit's own verdict
    outliers = [LANDMARK_NAMES[i] for i in range(21)
                if lm.weight[i] > 0 and f.weights[i] < OUTLIER_WEIGHT * lm.weight[i]]
    warnings = list(ph.warnings)
    if outliers:
        why = "wrong or occluded marker?" if lm.source == "markers" else "mislocated or occluded point?"
        warnings.append(f"landmark(s) {', '.join(outliers)} disagree with the fitted hand and were "
                        f"down-weighted ({why})")
    if not bool(f.converged):
        warnings.append(f"fit stopped at its iteration cap ({int(f.n_steps)} steps) before converging")
    status = "ok" if ph.analysis is not None else "unlabelled"
    out = {"image": ph.path.name, "chord": ph.chord, "status": status, "neck_known": neck_known,
           "landmark_source": lm.source, "a": np.asarray(f.a).tolist(), "a_cov": _sym(f.a_cov)}
    if lm.handedness is not None:
        out["handedness"] = lm.handedness
    if neck_known:
        out["palm"] = np.asarray(f.palm).tolist()
        out["palm_cov"] = _sym(f.palm_cov)
    else:
        out["palm_camera"] = np.asarray(f.palm).tolist()
        out["palm_camera_cov"] = _sym(f.palm_cov)
    rms = float(f.reproj_rms_px)
    if extra:
        # this view's own RMS at the top level (the joint one is in the diagnostics)
        r = np.asarray(f.residuals_px)[lm.weight > 0]
        rms = float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0
    out.update({"landmarks_cam_mm": np.asarray(f.landmarks_cam_mm).tolist(),
                "landmarks_px": np.asarray(f.landmarks_px).tolist(),
                "observed_px": obs, "residuals_px": res, "reproj_rms_px": rms})
    if neck_known:
        # a poor fit's fingertips say little about the label: its own warning says why
        doubt = ("the hand's fit is poor, see its warning" if poor_fit(rms, points_box_diagonal_px(lm.xy_px, lm.weight))
                 else "the detector is uncertain of the hand, see its warning" if ph.uncertain
                 else "is the chord label right?")
        tips, warns = _fingertips(f, ph, neck, doubt)
        out["fingertips"] = tips
        warnings += warns
    elif ph.neck_plane is not None:
        out["fingertips"] = _plane_fingertips(f, ph, neck)
        out["neck_plane"] = True
    else:
        out["fingertips"] = []
    out["warnings"] = warnings
    diag = {"landmark_source": lm.source, "n_landmarks": lm.n_present, "missing": lm.missing_names(),
            "outliers": outliers, "converged": bool(f.converged), "n_steps": int(f.n_steps),
            "cost": float(f.cost), "a_sd_deg": sd_deg.tolist(),
            "confidence": [float(v) for v in lm.confidence]}
    if neck_known:
        diag["neck"] = {"method": ph.neck.method, "rms_px": float(ph.neck.rms_px),
                        "markers": [int(i) for i in ph.neck.marker_ids]}
    if ph.detection is not None:
        d = ph.detection
        diag["detector"] = {"handedness": d.handedness, "score": float(d.score), "variant": d.variant,
                            "box_px": [float(v) for v in d.box_px], "tta_found": d.tta_found,
                            "tta_run": d.tta_run, "neck_search": d.neck_search,
                            "right_on_neck": ph.right_on_neck}
    diag.update({k: float(v) for k, v in ph.timing.items()})
    if extra:
        out["views"] = [v.path.name for v in views]
        diag["views"] = extra
        diag["joint_reproj_rms_px"] = joint_rms
    out["diagnostics"] = diag
    return out


def _sym(m) -> list:
    m = np.asarray(m, float)
    return (0.5 * (m + m.T)).tolist()


def format_summary(doc: dict, out_path) -> str:
    """A few lines for the terminal: photos ok/failed, RMS, warnings."""
    ph = doc["photos"]
    ok = [p for p in ph if p["status"] != "failed"]
    on_neck = sum(bool(p.get("neck_known")) for p in ok)
    on_plane = sum(bool(p.get("neck_plane")) for p in ok)
    lines = [f"wrote {out_path}: {len(ok)} of {len(ph)} photos fitted"
             + (f", {on_neck} of them on a registered neck (fingertip strings and frets, and the hand's "
                f"size, come from those only)" if ok and on_neck < len(ok) else "")
             + (f"; {on_plane} with the neck in the image but no pose (the fingertips' nearest string "
                f"and fret only)" if on_plane else "")]
    if ok and on_neck < len(ok):
        # what a user does about it: the neck marked by hand registers where nothing was found
        lines.append("  to give the others a neck, mark its frets and strings: `vpcalib annotate` (mode \"neck "
                     "points\"), or IMAGE_frets.csv and IMAGE_strings.csv beside each photo (docs/neck.md)")
    if ok:
        rms = np.array([p["reproj_rms_px"] for p in ok])
        # and as a share of each hand's size in its photo: px mean little across resolutions
        seen = [[o if o is not None else (np.nan, np.nan) for o in p.get("observed_px", [])] for p in ok]
        frac = np.array([p["reproj_rms_px"] / max(points_box_diagonal_px(xy) or 0.0, 1e-9)
                         for p, xy in zip(ok, seen)])
        lines.append(f"  reprojection RMS median {np.median(rms):.2f} px, max {np.max(rms):.2f} px "
                     f"({100 * np.median(frac):.1f} % and {100 * np.max(frac):.1f} % of the hand's size)")
    hf = doc.get("hand_fit", {})
    if hf.get("fitted") and hf.get("scale_source") == "assumed":
        lines.append(f"  hand: finger proportions fitted on {hf.get('n_photos', 0)} photo(s); size ASSUMED "
                     f"{hf['hand_length_mm']:.1f} mm (--hand-length-mm), not measured: "
                     + (hf["message"].split("; ")[0] if hf.get("reason") == SCALE_NOT_PINNED else "no neck contact"))
    elif hf.get("fitted"):
        lines.append(f"  hand: scale {hf['scale']:.3f} of {hf['start_hand_length_mm']:g} mm "
                     f"(hand length {hf['hand_length_mm']:.1f} mm, from {hf.get('n_photos', 0)} photo(s) on the "
                     f"neck{'' if hf.get('n_photos', 0) > 1 else ': weakly measured'})")
    elif hf.get("message"):
        lines.append(f"  hand: {hf['message']}")
    if left := doc.get("labels_unmatched"):
        lines.append(f"  note: {len(left)} label row(s) of {doc.get('labels_source') or 'the labels'} match no "
                     f"photo ({', '.join(left[:4])}{', ...' if len(left) > 4 else ''}): a typo, or another file "
                     f"ending?")
    for p in ph:
        if p["status"] == "failed":
            lines.append(f"  FAILED {p['message']}")
        for w in p.get("warnings", []):
            lines.append(f"  warning {p['image']}: {w}")
    return "\n".join(lines)
