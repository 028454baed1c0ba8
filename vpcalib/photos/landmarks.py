"""The 21 hand landmarks of a photo: detected from coloured markers, or imported.

Every point here is an OpenCV pixel coordinate ``(x, y)``: x to the right,
y down, the centre of the top-left pixel at (0, 0) (the pixel-index
convention COCO keypoints use too). Order and names are MediaPipe's
(:data:`vpcalib.core.hand.LANDMARK_NAMES`).

Sources
-------
* :func:`detect_markers` finds the coloured discs of :mod:`vpcalib.photos.markers`
  (hue = finger, tone = joint-level parity, chain order within a finger) and
  returns each landmark's centre with a confidence; landmarks not seen are
  listed as missing, never guessed.
* :func:`read_coco` reads COCO-keypoints JSON (``data_schema/annotations.schema.json``):
  one annotation per image, 21 keypoints as ``[x1, y1, v1, x2, ...]`` with COCO
  visibility (0 not labelled, 1 labelled but hidden, 2 visible).
* :func:`read_csv` reads a simple CSV: header ``image,landmark,x,y[,visibility]``,
  one row per point; ``landmark`` is an index 0..20 or a name; visibility as
  in COCO (default 2); the ``image`` column may be left out in a file that
  belongs to one photo (``<photo stem>.csv``).

A hidden-but-labelled point (COCO v = 1) is used with a quarter of the weight
of a visible one (its position is a guess of the annotator).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.hand import LANDMARK_NAMES
from vpcalib.core.io import read_csv_rows, read_json, validate, write_json
from vpcalib.photos import markers as mk

N_LANDMARKS = 21
#: Fit weight of a COCO v = 1 (labelled, hidden) keypoint.
HIDDEN_WEIGHT = 0.25


@dataclass(frozen=True)
class Landmarks2D:
    """The 21 landmarks of one photo.

    Attributes
    ----------
    xy_px : ndarray, shape (21, 2), float64
        OpenCV (x, y) pixel positions; NaN where missing.
    weight : ndarray, shape (21,), float64
        Fit weight in [0, 1]; 0 where missing.
    confidence : ndarray, shape (21,), float64
        Detector confidence in [0, 1] (annotations: 1 visible, 0.25 hidden, 0 missing).
    source : str
        ``"markers"`` or the annotation file the points came from.
    warnings : tuple of str
        Problems found that did not stop the photo (a point outside the image...).
    handedness : {"left", "right"} or None
        The person's hand, where the source says (the learned detector; a COCO
        annotation's optional ``"handedness"``); None: unknown (markers, CSV).
    """

    xy_px: np.ndarray
    weight: np.ndarray
    confidence: np.ndarray
    source: str
    warnings: tuple = field(default=())
    #: (landmark, alternative landmark) pairs: a lone marker of one tone on a
    #: finger could be either joint level of that tone (e.g. PIP or tip); the
    #: chain rule chose the first; the fit may try the other.
    ambiguous: tuple = field(default=())
    handedness: str | None = None

    def __post_init__(self):
        if self.handedness not in (None, "left", "right"):
            raise ValueError(f"handedness must be 'left', 'right' or None, not {self.handedness!r}")

    def swapped(self, pairs) -> "Landmarks2D":
        """A copy with each (landmark, alternative) point moved to the alternative."""
        xy, wt, conf = self.xy_px.copy(), self.weight.copy(), self.confidence.copy()
        for i, j in pairs:
            xy[[i, j]] = xy[[j, i]]
            wt[[i, j]] = wt[[j, i]]
            conf[[i, j]] = conf[[j, i]]
        return Landmarks2D(xy, wt, conf, self.source, self.warnings, (), self.handedness)

    @property
    def missing(self) -> list[int]:
        """Indices of the landmarks with no position."""
        return [i for i in range(N_LANDMARKS) if not self.weight[i] > 0]

    @property
    def from_detector(self) -> bool:
        """Whether the points come from the learned hand detector (``source`` starting with "detector",
        e.g. ``"detector:mediapipe"``), not markers or annotations."""
        return self.source.startswith("detector")

    @property
    def n_present(self) -> int:
        return N_LANDMARKS - len(self.missing)

    def missing_names(self) -> list[str]:
        return [LANDMARK_NAMES[i] for i in self.missing]

    def clipped_to(self, image_size, where: str = "") -> "Landmarks2D":
        """Drop points outside an image of ``(width, height)`` px, with a warning for each."""
        w, h = image_size
        xy, wt = self.xy_px.copy(), self.weight.copy()
        conf = self.confidence.copy()
        warns = list(self.warnings)
        for i in range(N_LANDMARKS):
            if wt[i] > 0:
                x, y = xy[i]
                if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
                    why = ("the detector's guess for a point out of view" if self.from_detector
                           else "check that coordinates are pixels, x right and y down")
                    warns.append(f"{where or self.source}: landmark {i} ({LANDMARK_NAMES[i]}) at "
                                 f"({x:.1f}, {y:.1f}) px lies outside the {w}x{h} image; ignored ({why})")
                    xy[i] = np.nan
                    wt[i] = 0.0
                    conf[i] = 0.0
        amb = tuple(p for p in self.ambiguous if wt[p[0]] > 0)
        return Landmarks2D(xy, wt, conf, self.source, tuple(warns), amb, self.handedness)


def _from_points(xy, vis, source: str, handedness: str | None = None) -> Landmarks2D:
    xy = np.asarray(xy, float).reshape(N_LANDMARKS, 2).copy()
    vis = np.asarray(vis, float).reshape(N_LANDMARKS)
    weight = np.where(vis >= 2, 1.0, np.where(vis >= 1, HIDDEN_WEIGHT, 0.0))
    weight = np.where(np.all(np.isfinite(xy), axis=1), weight, 0.0)
    xy[weight == 0] = np.nan
    return Landmarks2D(xy, weight, weight.copy(), source, handedness=handedness)


# --------------------------------------------------------------------------- COCO

@dataclass(frozen=True)
class AnnotationSet:
    """Annotations read from one file.

    Attributes
    ----------
    points : dict
        Image file name (base name) -> :class:`Landmarks2D`.
    errors : dict
        Image file name -> one-line message, for images whose annotation was
        unusable (the other images' points are still in ``points``).
    path : str
    """

    points: dict
    errors: dict
    path: str


def read_coco(path: str | os.PathLike, *, single_image: str | None = None, doc=None) -> AnnotationSet:
    """Read COCO-keypoints JSON (the subset in ``data_schema/annotations.schema.json``).

    Parameters
    ----------
    path : path
    single_image : str, optional
        The photo a sidecar file (``<stem>.json``) belongs to: its annotations
        are taken for that photo whatever their ``image_id`` says.
    doc : object, optional
        The file's JSON already parsed (:func:`vpcalib.core.io.read_json` with no schema):
        validated here, not read again.

    Returns
    -------
    AnnotationSet
        Per image: the 21 points (OpenCV (x, y) px, COCO pixel-index
        convention, no offset applied) or a message naming the file, the
        JSON path and the fix (wrong keypoint count, two hands, ...).

    Raises
    ------
    InputError
        If the file is not JSON or not COCO-keypoints layout at all.
    """

    if doc is None:
        doc = read_json(path, "annotations")
    else:
        validate(doc, "annotations", path=path)
    path = str(path)
    names = {}
    for k, im in enumerate(doc.get("images", [])):
        names[im["id"]] = Path(str(im["file_name"])).name
    points, errors = {}, {}
    seen: dict = {}
    for k, ann in enumerate(doc["annotations"]):
        img = single_image or names.get(ann.get("image_id"))
        where = f"$.annotations[{k}]"
        if img is None:
            errors[f"<image_id {ann.get('image_id')}>"] = InputError(
                f"image_id {ann.get('image_id')!r} is not in $.images", path=path, field=where,
                fix="list the image in 'images' with its file_name").one_line()
            continue
        kp = ann["keypoints"]
        if len(kp) != 3 * N_LANDMARKS:
            n = len(kp) / 3
            errors[img] = InputError(
                f"{len(kp)} numbers in keypoints ({n:g} keypoints); the 21-point hand layout needs 63 "
                "(x, y, visibility for each of 21 landmarks)", path=path, field=f"{where}.keypoints",
                fix="export the MediaPipe/OpenPose 21-keypoint hand layout").one_line()
            continue
        if img in seen:
            errors[img] = InputError(
                f"two hand annotations for {img} ({seen[img]} and {where})", path=path, field=where,
                fix="keep one annotation (the fretting hand) per image").one_line()
            points.pop(img, None)
            continue
        seen[img] = where
        if img in errors:
            continue
        arr = np.asarray(kp, float).reshape(N_LANDMARKS, 3)
        bad_v = [i for i in range(N_LANDMARKS) if arr[i, 2] not in (0, 1, 2)]
        if bad_v:
            errors[img] = InputError(
                f"visibility {arr[bad_v[0], 2]:g} of keypoint {bad_v[0]} is not 0, 1 or 2",
                path=path, field=f"{where}.keypoints[{3 * bad_v[0] + 2}]",
                fix="use COCO visibility flags: 0 not labelled, 1 hidden, 2 visible").one_line()
            continue
        # "handedness" (optional): the schema admits only "left" / "right"
        points[img] = _from_points(arr[:, :2], arr[:, 2], path, ann.get("handedness"))
    return AnnotationSet(points, errors, path)


def write_coco(path, points: dict, image_sizes: dict | None = None) -> None:
    """Write COCO-keypoints JSON for ``{image name: (xy_px (21, 2), visibility (21,))}``.

    Visibility in COCO flags (0, 1, 2); missing points are written as
    ``0, 0, 0``. The output validates against annotations.schema.json.
    """

    images, anns = [], []
    for k, (name, (xy, vis)) in enumerate(sorted(points.items())):
        im = {"id": k + 1, "file_name": name}
        if image_sizes and name in image_sizes:
            im["width"], im["height"] = (int(v) for v in image_sizes[name])
        images.append(im)
        kp = []
        for (x, y), v in zip(np.asarray(xy, float), np.asarray(vis)):
            kp += [0.0, 0.0, 0] if not v or not np.isfinite(x) else [float(x), float(y), int(v)]
        anns.append({"id": k + 1, "image_id": k + 1, "category_id": 1, "keypoints": kp,
                     "num_keypoints": int(np.sum(np.asarray(vis) > 0))})
    doc = {"images": images, "annotations": anns,
           "categories": [{"id": 1, "name": "hand", "keypoints": list(LANDMARK_NAMES)}]}
    write_json(path, doc, "annotations")


# --------------------------------------------------------------------------- CSV

def read_csv(path: str | os.PathLike, *, single_image: str | None = None) -> AnnotationSet:
    """Read landmarks from CSV (header ``image,landmark,x,y[,visibility]``).

    ``x``, ``y`` are OpenCV pixels. ``landmark`` is an index 0..20 or a name
    of :data:`vpcalib.core.hand.LANDMARK_NAMES`. Without an ``image`` column the
    file must belong to one photo (``single_image``). Landmarks without a row
    are missing. A bad row fails only its image.

    Raises
    ------
    InputError
        If the file is missing or its header lacks landmark/x/y.
    """
    path = str(path)
    header, rows = read_csv_rows(path, "annotation CSV")
    need = {"landmark", "x", "y"}
    if not need <= set(header) or ("image" not in header and single_image is None):
        missing = sorted(need - set(header)) + (["image"] if "image" not in header and single_image is None else [])
        raise InputError(f"CSV header lacks column(s) {', '.join(missing)}", path=path, field="header",
                         fix="first line 'image,landmark,x,y,visibility' (x, y in OpenCV pixels)")
    by_name = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    acc: dict = {}
    errors: dict = {}
    for k, row in rows:
        img = single_image or Path(row.get("image", "")).name
        line = f"line {k}"
        if img in errors:
            continue
        xy, vis = acc.setdefault(img, (np.full((N_LANDMARKS, 2), np.nan), np.zeros(N_LANDMARKS)))
        lm = row.get("landmark", "")
        idx = by_name.get(lm)
        if idx is None:
            try:
                idx = int(lm)
            except ValueError:
                idx = -1
        if not 0 <= idx < N_LANDMARKS:
            errors[img] = InputError(f"landmark {lm!r} is not an index 0..20 or a landmark name",
                                     path=path, field=line,
                                     fix="use MediaPipe indices 0..20 or names like 'index_tip'").one_line()
            continue
        try:
            # a decimal comma (a spreadsheet's ';'-separated CSV) is a decimal point
            x, y = (float(row[c].replace(",", ".")) for c in ("x", "y"))
            v = float(row.get("visibility") or 2)
        except ValueError:
            errors[img] = InputError(f"x/y/visibility not numbers ({row.get('x')!r}, {row.get('y')!r})",
                                     path=path, field=line, fix="write pixel coordinates as numbers").one_line()
            continue
        if v not in (0, 1, 2):
            errors[img] = InputError(f"visibility {v:g} is not 0, 1 or 2", path=path, field=line,
                                     fix="0 not labelled, 1 hidden, 2 visible").one_line()
            continue
        xy[idx] = (x, y)
        vis[idx] = v
    points = {img: _from_points(xy, vis, path) for img, (xy, vis) in acc.items() if img not in errors}
    return AnnotationSet(points, errors, path)


def read_annotations(path: str | os.PathLike, *, single_image: str | None = None) -> AnnotationSet:
    """COCO JSON (``.json``) or CSV (``.csv``) by file ending."""
    suffix = Path(path).suffix.lower()
    if suffix == ".json":
        return read_coco(path, single_image=single_image)
    if suffix == ".csv":
        return read_csv(path, single_image=single_image)
    raise InputError("unknown annotation format", path=str(path),
                     fix="use COCO-keypoints .json or .csv (image,landmark,x,y,visibility)")


# --------------------------------------------------------------------------- detection

@dataclass(frozen=True)
class DetectorOptions:
    """Tunables of :func:`detect_markers`.

    Attributes
    ----------
    min_area_px : int
        Smallest blob (pixels) taken as a marker.
    open_px : int
        Size of the morphological opening that removes thin fringes (blurred
        edges of a neighbouring disc of the same hue but the other tone).
    """

    min_area_px: int = 6
    open_px: int = 3


def _hue_lut() -> np.ndarray:
    """uint8 table hue (0..255) -> colour class of :mod:`vpcalib.photos.markers` (255: none)."""

    h = np.arange(256)
    out = np.full(256, 255, np.uint8)
    for k, hue in enumerate(mk.HUE_CV):
        d = np.abs(h - hue)
        d = np.minimum(d, 180 - d)
        out[(d <= mk.HUE_TOLERANCE_CV) & (h < 180)] = k
    return out


def _classes(hsv: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """Colour class per pixel (255: none) — :func:`vpcalib.photos.markers.classify_hsv` via a LUT."""
    import cv2

    cls = cv2.LUT(np.ascontiguousarray(hsv[..., 0]), lut)
    ok = cv2.inRange(hsv, (0, mk.SAT_MIN, mk.VALUE_MIN), (180, 255, 255))
    cls[ok == 0] = 255
    return cls


def _marker_box(hsv_small: np.ndarray, lut: np.ndarray):
    """Bounding box (x, y, w, h) of marker-coloured pixels, or None."""
    import cv2

    pts = cv2.findNonZero((_classes(hsv_small, lut) != 255).astype(np.uint8))
    return None if pts is None else cv2.boundingRect(pts)


#: A lone marker of its tone moves to the other joint level of that tone when it
#: is nearer (by this factor) to the other fingers' markers of that level.
RELABEL_RATIO = 0.75


def _nearest_same_level(xy, k: int, finger: int, level: int, skip) -> float:
    """Image distance (px) from landmark k's point to the nearest marker of joint
    ``level`` on the other fingers (index..little), leaving out those in ``skip``."""
    d = [np.hypot(*(xy[k] - xy[4 * g + level])) for g in range(1, 5)
         if g != finger and 4 * g + level not in skip and np.isfinite(xy[4 * g + level, 0])]
    return min(d) if d else np.inf


def _relabel_lone_blobs(xy, conf, ambiguous):
    """Re-assign lone-tone finger markers by their neighbours (in place); new ambiguity list.

    The chain rule (:func:`vpcalib.photos.markers.order_finger`) gives a finger's lone
    marker of a tone the level nearer the wrist (PIP rather than tip, MCP
    rather than DIP) unless the finger's two markers of the other tone place
    it along the chain. When only a fingertip shows (the rest of the finger
    hidden behind the others), that is wrong. The same joints of neighbouring
    fingers lie close together (the tips on the fretboard, the knuckles in a
    row), so the level whose markers on the other fingers (index..little,
    unambiguous ones) are nearest decides. The pair stays in the ambiguity
    list (swapped), so the fit still tries the other reading.
    """
    amb_idx = {i for pair in ambiguous for i in pair}
    out = []
    for got, other in ambiguous:
        f, lv_got = (got - 1) // 4, (got - 1) % 4 + 1        # finger 0 thumb .. 4 little; level 1..4
        lv_other = (other - 1) % 4 + 1
        # the thumb has no neighbour of its kind; both markers of the other tone
        # seen: the chain order along the finger already settles it
        tone2 = [4 * f + lv for lv in ((1, 3) if lv_got % 2 == 0 else (2, 4))]
        if f == 0 or all(np.isfinite(xy[i, 0]) for i in tone2):
            out.append((got, other))
            continue

        d_got, d_other = (_nearest_same_level(xy, got, f, lv, amb_idx) for lv in (lv_got, lv_other))
        if np.isfinite(d_other) and d_other < RELABEL_RATIO * d_got:
            xy[other], conf[other] = xy[got], conf[got]
            xy[got], conf[got] = np.nan, 0.0
            out.append((other, got))
        else:
            out.append((got, other))
    return tuple(out)


def detect_markers(image_bgr: np.ndarray, options: DetectorOptions = DetectorOptions()) -> Landmarks2D:
    """Find the 21 landmark markers (:mod:`vpcalib.photos.markers`) in a photo.

    Parameters
    ----------
    image_bgr : ndarray, shape (H, W, 3), uint8
        OpenCV BGR image.
    options : DetectorOptions

    Returns
    -------
    Landmarks2D
        Blob centroids, OpenCV (x, y) px (sub-pixel: the mean of the blob's
        pixel centres); confidence from the blob's area against the typical
        marker area of the photo and its roundness; landmarks not found are
        missing (weight 0), never invented.

    Notes
    -----
    Pixels are classed by hue (finger) and value (tone: light = joint levels
    2 and 4, deep = 1 and 3) per :func:`vpcalib.photos.markers.classify_hsv`; each
    (class, tone) mask is opened to cut the fringes where two discs of one
    finger touch, and its connected components are the blobs. A finger keeps
    its two largest blobs of each tone; :func:`vpcalib.photos.markers.order_finger`
    assigns levels by chain length from the wrist.
    """
    import cv2

    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected a BGR image (H, W, 3), got shape {img.shape}")
    lut = _hue_lut()
    xy = np.full((N_LANDMARKS, 2), np.nan)
    # Find where the markers are on a 4x smaller copy (cheap), then classify
    # only that box, with a margin for markers too small to show there.
    small = cv2.resize(img, (max(img.shape[1] // 4, 1), max(img.shape[0] // 4, 1)),
                       interpolation=cv2.INTER_AREA)
    box = _marker_box(cv2.cvtColor(small, cv2.COLOR_BGR2HSV), lut)
    if box is None:
        return Landmarks2D(xy, np.zeros(N_LANDMARKS), np.zeros(N_LANDMARKS), "markers")
    margin = 40
    x0, y0 = max(4 * box[0] - margin, 0), max(4 * box[1] - margin, 0)
    x1 = min(4 * (box[0] + box[2]) + margin, img.shape[1])
    y1 = min(4 * (box[1] + box[3]) + margin, img.shape[0])
    hsv = cv2.cvtColor(np.ascontiguousarray(img[y0:y1, x0:x1]), cv2.COLOR_BGR2HSV)
    cls = _classes(hsv, lut)
    light = hsv[..., 2] >= mk.TONE_SPLIT_V
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (options.open_px, options.open_px))
    # code = 2 * class + tone (light = 1); each (class, tone) is cut out by
    # the bounding box of its pixels, so the blob search runs on small crops.
    code = np.where(cls == 255, 255, 2 * cls.astype(np.int16) + light).astype(np.int16)
    ry, rx = np.nonzero(code != 255)
    rc = code[ry, rx]
    pad = options.open_px + 1
    blobs: dict = {}  # (class, tone) -> list of (area, cx, cy, roundness), largest first
    for v in np.unique(rc):
        sel = rc == v
        ya, yb = max(int(ry[sel].min()) - pad, 0), int(ry[sel].max()) + pad + 1
        xa, xb = max(int(rx[sel].min()) - pad, 0), int(rx[sel].max()) + pad + 1
        m = (code[ya:yb, xa:xb] == v).astype(np.uint8)
        if options.open_px > 1:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, kernel)
        n, _, stats, cent = cv2.connectedComponentsWithStats(m, connectivity=8)
        found = []
        for j in range(1, n):
            area = int(stats[j, cv2.CC_STAT_AREA])
            if area < options.min_area_px:
                continue
            cw, ch = stats[j, cv2.CC_STAT_WIDTH], stats[j, cv2.CC_STAT_HEIGHT]
            # a disc fills pi/4 of its bounding box; crescents (partly hidden) less
            roundness = min(1.0, area / (0.785 * cw * ch)) * min(cw, ch) / max(cw, ch)
            found.append((area, float(cent[j, 0]) + x0 + xa, float(cent[j, 1]) + y0 + ya,
                          float(roundness)))
        found.sort(reverse=True)
        blobs[(int(v) // 2, "light" if v % 2 else "deep")] = found
    conf = np.zeros(N_LANDMARKS)
    areas = [b[0] for v in blobs.values() for b in v[:2]]
    if not areas:
        return Landmarks2D(xy, np.zeros(N_LANDMARKS), conf, "markers")
    typical = float(np.median(areas))

    def score(b):
        return float(np.clip(b[0] / typical, 0.0, 1.0) * b[3])

    wrist = blobs.get((0, "light"), [])[:1]
    if wrist:
        xy[0] = wrist[0][1:3]
        conf[0] = score(wrist[0])
    ambiguous: list = []
    all_pts = np.array([b[1:3] for v in blobs.values() for b in v[:2]])
    origin = xy[0] if wrist else all_pts.mean(axis=0)
    for k in range(1, len(mk.CLASS_NAMES)):
        deep = blobs.get((k, "deep"), [])[:2]
        lite = blobs.get((k, "light"), [])[:2]
        if not deep and not lite:
            continue
        levels = mk.order_finger(origin, [b[1:3] for b in deep], [b[1:3] for b in lite])
        by_xy = {tuple(b[1:3]): b for b in deep + lite}
        for level, p in levels.items():
            i = mk.landmark_of(k, level)
            xy[i] = p
            conf[i] = score(by_xy[tuple(p)])
        for blobs_of_tone, pair in ((deep, (1, 3)), (lite, (2, 4))):
            if len(blobs_of_tone) == 1:
                got = [lv for lv in pair if lv in levels]
                if got:
                    other = pair[1] if got[0] == pair[0] else pair[0]
                    ambiguous.append((mk.landmark_of(k, got[0]), mk.landmark_of(k, other)))
    ambiguous = _relabel_lone_blobs(xy, conf, ambiguous)
    # A clean disc scores ~1 and a farther (smaller) one a little less; only
    # clearly clipped or odd-shaped blobs (partly hidden) lose fit weight.
    weight = np.where(np.isfinite(xy[:, 0]), np.clip(conf / 0.6, 0.05, 1.0), 0.0)
    conf = np.where(weight > 0, conf, 0.0)
    return Landmarks2D(xy, weight, conf, "markers", (), ambiguous)
