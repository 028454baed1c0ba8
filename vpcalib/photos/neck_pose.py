"""The neck's pose in a photo: from ArUco neck markers, or from marked points.

Neck frame: :mod:`vpcalib.core.neck` (mm; x along the neck from the nut, y from the
6th string to the 1st, z out of the fretboard). A pose maps neck points to the
camera, ``X_cam = R X_neck + t`` (:class:`vpcalib.photos.camera.Pose`).

**Neck markers.** Two printed strips (``vpcalib board``) are glued to stiff card
and clamped flush with the fretboard plane (z = 0) along both fretboard edges,
their inner edge on the edge of the fretboard and their NUT tick level with the
nut. Each ArUco marker (DICT_4X4_50, 18 mm) then sits at a known neck-frame
position, its centre 12 mm outside the fretboard edge. The bass strip carries
markers from the headstock to fret 19; the treble strip only where the hand
does not cover it (headstock, frets 11-19). :class:`NeckMarkerLayout` holds the
3D corners (a user with another layout writes ``neck_markers.json``).
:func:`neck_pose_from_markers` runs ``solvePnP`` (IPPE, planar; RANSAC when 6 or
more markers are seen) then ``solvePnPRefineLM`` and reports the RMS.

**Marked points** (photos without markers; ``data_schema/neck_points.schema.json``):
the user marks fret wires where they meet one edge of the fretboard
(``fret_edge``: fret n, edge bass|treble), the strings at the nut
(``nut_string``: string number 6..1), and optionally a string crossing a fret
wire (``string_fret``). :func:`register_points` fits the fretboard-plane
homography (no camera needed) and, with a camera, the neck pose.
:func:`image_to_string_fret` then maps any image point on the fretboard to
(string, fret).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.photos.aruco import aruco_dictionary
from vpcalib.photos.camera import Camera, Pose
from vpcalib.photos.image_io import try_read_image

NECK_DICTIONARY = "DICT_4X4_50"
NECK_MARKER_MM = 18.0
#: Gap between the fretboard edge and a marker's inner side, mm.
STRIP_GAP_MM = 3.0
#: Strip width across, mm (gap + marker + outer margin).
STRIP_WIDTH_MM = STRIP_GAP_MM + NECK_MARKER_MM + 5.0
_BASS_X = (-40.0, 40.0, 120.0, 200.0, 280.0, 355.0, 425.0)
_TREBLE_X = (-40.0, 280.0, 355.0, 425.0)


@dataclass(frozen=True)
class NeckMarker:
    """One ArUco marker on the neck.

    Attributes
    ----------
    id : int
        Marker id in the layout's dictionary.
    side : str
        ``"bass"`` or ``"treble"`` strip.
    along_mm : float
        Position of its centre along the strip from the NUT tick, mm.
    corners_mm : ndarray, shape (4, 3)
        Neck-frame corners in ArUco order (top-left, top-right, bottom-right,
        bottom-left of the printed marker).
    """

    id: int
    side: str
    along_mm: float
    corners_mm: np.ndarray

    @property
    def center_mm(self) -> np.ndarray:
        return np.asarray(self.corners_mm).mean(axis=0)


@dataclass(frozen=True)
class NeckMarkerLayout:
    """ArUco markers fixed on the neck at known neck-frame positions."""

    dictionary: str
    marker_mm: float
    markers: tuple

    @classmethod
    def default(cls, neck: NeckGeometry | None = None) -> "NeckMarkerLayout":
        """The printable strips of ``vpcalib board`` on ``neck`` (default neck)."""
        neck = neck or NeckGeometry()
        x_end = float(neck.fret_x(neck.n_frets))
        k = 0.5 * (neck.width_body_mm - neck.width_nut_mm) / x_end  # edge slope, per side
        s = NECK_MARKER_MM
        markers, mid = [], 0
        for side, xs, sign in (("bass", _BASS_X, -1.0), ("treble", _TREBLE_X, 1.0)):
            e = np.array([1.0, sign * k, 0.0]) / np.hypot(1.0, k)   # along the edge
            p = np.array([-e[1], e[0], 0.0])                        # in-plane normal, ~ +y
            for x in xs:
                edge = np.array([x, sign * float(neck.half_width(x)), 0.0])
                c = edge + sign * (STRIP_GAP_MM + s / 2) * p
                corners = np.array([c - s / 2 * e + s / 2 * p, c + s / 2 * e + s / 2 * p,
                                    c + s / 2 * e - s / 2 * p, c - s / 2 * e - s / 2 * p])
                markers.append(NeckMarker(mid, side, float(x * np.hypot(1.0, k)), corners))
                mid += 1
        return cls(NECK_DICTIONARY, s, tuple(markers))

    def by_id(self) -> dict:
        return {m.id: m for m in self.markers}

    def to_json(self) -> dict:
        return {"format": "vpcalib.neck_markers", "version": 1, "dictionary": self.dictionary,
                "marker_mm": float(self.marker_mm),
                "markers": [{"id": int(m.id), "side": m.side, "along_mm": float(m.along_mm),
                             "corners_mm": np.asarray(m.corners_mm, float).tolist()}
                            for m in self.markers]}

    @classmethod
    def from_json(cls, d: dict) -> "NeckMarkerLayout":
        return cls(d["dictionary"], float(d["marker_mm"]),
                   tuple(NeckMarker(int(m["id"]), m.get("side", ""), float(m.get("along_mm", 0.0)),
                                    np.asarray(m["corners_mm"], float)) for m in d["markers"]))


def read_layout(path) -> NeckMarkerLayout:
    """Read a ``neck_markers.json`` (as written by ``vpcalib board``)."""

    return NeckMarkerLayout.from_json(read_json(path, "neck_points"))


def strip_images(layout: NeckMarkerLayout, px_per_mm: float) -> list:
    """Printable strip images, one per side: list of (side, uint8 image, caption)."""
    import cv2

    dic = aruco_dictionary(layout.dictionary)
    out = []
    for side in ("bass", "treble"):
        ms = [m for m in layout.markers if m.side == side]
        if not ms:
            continue
        s = layout.marker_mm
        a0 = min(0.0, min(m.along_mm for m in ms) - s / 2) - 8.0
        a1 = max(m.along_mm for m in ms) + s / 2 + 8.0
        W = int(round((a1 - a0) * px_per_mm))
        H = int(round(STRIP_WIDTH_MM * px_per_mm))
        img = np.full((H, W), 255, np.uint8)
        edge_row = 0 if side == "bass" else H - 1
        cv2.line(img, (0, edge_row), (W - 1, edge_row), 0, max(1, int(0.3 * px_per_mm)))
        nut_col = int(round((0.0 - a0) * px_per_mm))
        cv2.line(img, (nut_col, 0), (nut_col, H - 1), 0, max(1, int(0.3 * px_per_mm)))
        mp = int(round(s * px_per_mm))
        for m in ms:
            tile = cv2.aruco.generateImageMarker(dic, m.id, mp, borderBits=1)
            c0 = int(round((m.along_mm - s / 2 - a0) * px_per_mm))
            r_in = STRIP_GAP_MM if side == "bass" else STRIP_WIDTH_MM - STRIP_GAP_MM - s
            r0 = int(round(r_in * px_per_mm))
            img[r0:r0 + mp, c0:c0 + mp] = tile
        caption = (f"Neck marker strip, {side} side: {layout.dictionary}, markers {s:g} mm, ids "
                   f"{', '.join(str(m.id) for m in ms)}. Print at 100 %, glue to card, lay the solid edge "
                   f"on the fretboard edge ({side} side) with the NUT tick level with the nut.")
        out.append((side, img, caption))
    return out


# ------------------------------------------------------------- from markers

@dataclass(frozen=True)
class NeckPoseResult:
    """The neck pose in one photo.

    Attributes
    ----------
    ok : bool
    pose : Pose or None
        Neck -> camera.
    rms_px : float or None
        Reprojection RMS over the inlier corners, px.
    marker_ids : tuple of int
        Markers found (and used).
    method : str
        ``"markers"`` or ``"points"``.
    message : str
        Why it failed, or notes.
    image : str
    reason : str
        Why it failed, as a code to decide by ("" for none of those below):
        :data:`MISFIT` (the points fit no neck pose in this camera: another focal length
        may lift it), :data:`vpcalib.photos.neck_detect.HAND_SIDE` (line detection found
        the neck but not its treble side: the hand's landmarks may tell it).
    """

    ok: bool
    pose: Pose | None
    rms_px: float | None
    marker_ids: tuple = ()
    method: str = "markers"
    message: str = ""
    image: str = ""
    reason: str = ""


def detect_neck_markers(image, layout: NeckMarkerLayout) -> dict:
    """ArUco markers of the layout in an image.

    Parameters
    ----------
    image : ndarray, (H, W) or (H, W, 3) uint8 (BGR)

    Returns
    -------
    dict
        ``{id: corners (4, 2) float64 px}`` for layout markers found.
    """
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(aruco_dictionary(layout.dictionary), params)
    corners, ids, _ = det.detectMarkers(gray)
    known = layout.by_id()
    out = {}
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel()):
        if int(i) in known:
            out[int(i)] = c.reshape(4, 2).astype(float)
    return out


def pose_from_correspondences(obj_mm, img_px, camera: Camera) -> tuple:
    """Planar PnP (IPPE, falling back to SQPnP) + Levenberg-Marquardt refinement.

    Parameters
    ----------
    obj_mm : array_like, shape (N, 3)
        Object points (neck frame, mm), N >= 4.
    img_px : array_like, shape (N, 2)
        Their pixels, OpenCV (x, y), distorted.
    camera : Camera

    Returns
    -------
    (Pose, rms_px float)
    """
    import cv2

    obj = np.asarray(obj_mm, float).reshape(-1, 3)
    img = np.asarray(img_px, float).reshape(-1, 2)
    ok, r, t = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, r, t = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_SQPNP)
    r, t = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, r, t)
    pose = Pose(r.ravel(), t.ravel())
    e = camera.project(obj, pose) - img
    return pose, float(np.sqrt(np.mean(np.sum(e * e, 1))))


def _marker_ransac(objs: list, imgs: list, camera: Camera, thr_px: float) -> np.ndarray:
    """Inlier markers by exhaustive marker-pair hypotheses (OpenCV's point RANSAC
    picks near-degenerate samples on long thin strips; markers are few)."""
    import itertools

    import cv2

    n = len(objs)
    obj_all = np.concatenate(objs)
    img_all = np.concatenate(imgs)
    best, best_score = np.ones(n, bool), -1.0
    for i, j in itertools.combinations(range(n), 2):
        ok, r, t = cv2.solvePnP(np.concatenate([objs[i], objs[j]]), np.concatenate([imgs[i], imgs[j]]),
                                camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        proj = cv2.projectPoints(obj_all, r, t, camera.K, camera.dist)[0].reshape(-1, 2)
        err = np.linalg.norm(proj - img_all, axis=1).reshape(n, 4).max(axis=1)
        inl = err < thr_px
        score = inl.sum() - 1e-3 * np.mean(np.minimum(err, thr_px))
        if score > best_score:
            best, best_score = inl, score
            if inl.all():
                break   # every marker agrees: no outlier to find
    return best


def neck_pose_from_markers(image, camera: Camera, layout: NeckMarkerLayout | None = None, *,
                           min_markers: int = 2, ransac_from: int = 6,
                           ransac_px: float = 3.0) -> NeckPoseResult:
    """Neck pose from the ArUco neck markers of one photo.

    Parameters
    ----------
    image : ndarray, uint8 (H, W[, 3]) BGR
    camera : Camera
    layout : NeckMarkerLayout, optional (default layout)
    min_markers : int
        Fewer markers found and the photo fails (one marker's 4 corners
        leave the pose badly conditioned).
    ransac_from : int
        Reject outlier markers (RANSAC over marker pairs) when at least this
        many are found.
    ransac_px : float
        A marker is an inlier when all its corners reproject within this, px.
    """
    layout = layout or NeckMarkerLayout.default()
    found = detect_neck_markers(image, layout)
    if len(found) < min_markers:
        return NeckPoseResult(False, None, None, tuple(sorted(found)),
                              message=f"{len(found)} neck markers found (need {min_markers}): no marker "
                                      f"strip in view, or not {layout.dictionary}")
    known = layout.by_id()
    ids = sorted(found)
    objs = [known[i].corners_mm for i in ids]
    imgs = [found[i] for i in ids]
    inl = np.ones(len(ids), bool)
    if len(ids) >= ransac_from:
        inl = _marker_ransac(objs, imgs, camera, ransac_px)
        if inl.sum() < min_markers:
            inl[:] = True
    used = tuple(i for i, k in zip(ids, inl) if k)
    pose, rms = pose_from_correspondences(np.concatenate([o for o, k in zip(objs, inl) if k]),
                                          np.concatenate([m for m, k in zip(imgs, inl) if k]), camera)
    msg = "" if len(used) == len(ids) else f"markers {sorted(set(ids) - set(used))} rejected as outliers"
    return NeckPoseResult(True, pose, rms, used, "markers", msg)


def neck_poses_for_photos(paths, camera: Camera, layout: NeckMarkerLayout | None = None) -> list:
    """:func:`neck_pose_from_markers` over photo files, each in ``camera`` turned and scaled to
    it (:meth:`Camera.for_photo`); a bad photo gives a failed result."""
    out = []
    for p in paths:
        img, why = try_read_image(p)
        if img is None:
            out.append(NeckPoseResult(False, None, None, message=why, image=str(p)))
            continue
        try:
            # the calibration turned and scaled to this photo, as measure does
            cam = camera.for_photo(p, (img.shape[1], img.shape[0]))
        except InputError as e:
            out.append(NeckPoseResult(False, None, None, image=str(p), message=e.message))
            continue
        r = neck_pose_from_markers(img, cam, layout)
        out.append(NeckPoseResult(r.ok, r.pose, r.rms_px, r.marker_ids, r.method, r.message, str(p)))
    return out


# ------------------------------------------------------------- marked points

POINT_KINDS = ("fret_edge", "nut_string", "string_fret")


def neck_point_mm(point: dict, neck: NeckGeometry, *, where: str = "") -> np.ndarray:
    """Neck-frame position (3,) mm of a marked point (see module doc)."""
    kind = point.get("kind")
    z = neck.string_height_mm
    if kind == "fret_edge":
        n = int(point["fret"])
        x = float(neck.fret_x(n))
        edge = point.get("edge", "treble")
        if edge not in ("bass", "treble"):
            raise InputError(f"edge must be 'bass' or 'treble', got {edge!r}", field=f"{where}.edge")
        return np.array([x, (-1.0 if edge == "bass" else 1.0) * float(neck.half_width(x)), 0.0])
    if kind in ("nut_string", "string_fret"):
        num = int(point["string"])
        if not 1 <= num <= N_STRINGS:
            raise InputError(f"string must be 1..6 (6 = low E), got {num}", field=f"{where}.string")
        x = 0.0 if kind == "nut_string" else float(neck.fret_x(int(point["fret"])))
        return np.array([x, float(neck.string_y(N_STRINGS - num, x)), z])
    raise InputError(f"unknown point kind {kind!r}", field=f"{where}.kind", fix=f"use one of {POINT_KINDS}")


@dataclass(frozen=True)
class Registration:
    """A photo registered to the fretboard plane.

    Attributes
    ----------
    H_img_to_neck : ndarray, shape (3, 3)
        Homography from image pixels (undistorted ideal pixels when ``camera``
        is given, raw pixels otherwise) to fretboard-plane (x, y) mm.
    camera : Camera or None
    pose : Pose or None
        Neck -> camera, when the camera is known.
    rms_px : float
        Reprojection RMS of the marked points, px.
    """

    H_img_to_neck: np.ndarray
    camera: Camera | None
    pose: Pose | None
    rms_px: float
    n_points: int = 0
    extra: dict = field(default_factory=dict, compare=False)


#: A registration is refused when its RMS exceeds this many px ...
MIN_REFUSE_PX = 3.0
#: ... or this fraction of the image diagonal (marked points' noise is ~0.2 % of it on real photos).
REFUSE_DIAG_FRAC = 0.006
#: A renumbering of the fret marks (a wire hidden under a finger, or the first marked wire is not
#: wire 1) must lower the homography RMS by this factor per changed assumption.
RENUMBER_GAIN = 1.5
#: Renumberings are searched only when the given numbering's RMS exceeds this fraction of
#: the refusal threshold (a right numbering fits at the marks' noise).
RENUMBER_GATE_FRAC = 0.4
#: "auto" keeps the fitted-focal camera only if its RMS is at most this factor (+0.5 px) of the
#: free homography's: a cropped web photo's principal point is not at its centre.
FOCAL_MAX_RATIO = 1.5


def _cv_error_line(e) -> str:
    """The one informative line of a cv2.error."""
    s = str(e).strip().splitlines()
    return (s[-1] if s else "cv2.error").strip()[:160]


def _free_homography(P2, uv) -> tuple:
    """Homography fretboard plane (N, 2) mm -> image (N, 2) px and its image RMS (inf on failure)."""
    import cv2

    try:
        H, _ = cv2.findHomography(np.asarray(P2, float), np.asarray(uv, float), 0)
    except cv2.error:
        return None, float("inf")
    if H is None or not np.all(np.isfinite(H)):
        return None, float("inf")
    pr = cv2.perspectiveTransform(np.asarray(P2, float).reshape(-1, 1, 2), H).reshape(-1, 2)
    return H, float(np.sqrt(np.mean(np.sum((pr - uv) ** 2, 1))))


def _dlt_rms(P2, uv) -> float:
    """Image RMS (px) of the least-squares (normalised DLT) homography plane -> image:
    a fast score for ranking fret numberings (the kept fit is OpenCV's)."""
    P2 = np.asarray(P2, float)
    uv = np.asarray(uv, float)

    def norm(a):
        c = a.mean(0)
        s = np.sqrt(2.0) / max(np.sqrt(np.mean(np.sum((a - c) ** 2, 1))), 1e-12)
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])

    Ta, Tb = norm(P2), norm(uv)
    a = P2 @ Ta[:2, :2].T + Ta[:2, 2]
    b = uv @ Tb[:2, :2].T + Tb[:2, 2]
    n = len(a)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2], A[0::2, 2] = a, 1.0
    A[0::2, 6:8], A[0::2, 8] = -b[:, :1] * a, -b[:, 0]
    A[1::2, 3:5], A[1::2, 5] = a, 1.0
    A[1::2, 6:8], A[1::2, 8] = -b[:, 1:] * a, -b[:, 1]
    H = np.linalg.inv(Tb) @ np.linalg.svd(A)[2][-1].reshape(3, 3) @ Ta
    q = np.column_stack([P2, np.ones(n)]) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        pr = q[:, :2] / q[:, 2:]
    e = np.sum((pr - uv) ** 2, 1)
    return float(np.sqrt(np.mean(e))) if np.all(np.isfinite(e)) else float("inf")


def _fret_hypotheses(points: list, max_changes: int = 2):
    """(n_changes, {point index: fret}) renumberings of the largest same-edge run of
    fret_edge marks: the first mark one wire off, and/or up to ``max_changes`` gaps
    between consecutive marks flipped between 1 wire (none hidden) and 2 (one hidden)."""
    import itertools

    groups = {}
    for k, p in enumerate(points):
        if p.get("kind") == "fret_edge":
            groups.setdefault(p.get("edge", "treble"), []).append(k)
    if not groups:
        return
    idx = max(groups.values(), key=len)
    if len(idx) < 3:
        return
    idx = sorted(idx, key=lambda k: int(points[k]["fret"]))
    base = [int(points[k]["fret"]) for k in idx]
    gaps = [b - a for a, b in zip(base, base[1:])]
    for d0 in (0, 1, -1):
        if base[0] + d0 < 1:
            continue
        for nc in range(max_changes + 1 - abs(d0)):
            for ch in itertools.combinations(range(len(gaps)), nc):
                if d0 == 0 and nc == 0:
                    continue
                g = [(1 if x != 1 else 2) if j in ch else x for j, x in enumerate(gaps)]
                new = list(np.cumsum([base[0] + d0] + g).astype(int))
                yield abs(d0) + nc, dict(zip(idx, (int(v) for v in new)))


def _renumber(points, neck, uv_i, where, gate_px: float) -> tuple:
    """Points with the fret numbering that fits best (see :data:`RENUMBER_GAIN`); note or ''.

    Only searched when the given numbering fits worse than ``gate_px``."""
    P = np.array([neck_point_mm(p, neck, where=f"{where}[{k}]") for k, p in enumerate(points)])
    rms0 = _dlt_rms(P[:, :2], uv_i)
    if rms0 <= gate_px:
        return points, ""
    best = (rms0, 0, None)
    for n_changes, frets in _fret_hypotheses(points):
        Pc = P.copy()
        for k, n in frets.items():
            Pc[k] = neck_point_mm(dict(points[k], fret=n), neck)
        rms = _dlt_rms(Pc[:, :2], uv_i)
        if rms * RENUMBER_GAIN ** n_changes < best[0] * RENUMBER_GAIN ** best[1]:
            best = (rms, n_changes, frets)
    if best[2] is None:
        return points, ""
    new = [dict(p, fret=best[2][k]) if k in best[2] else p for k, p in enumerate(points)]
    old = [int(p["fret"]) for p in points if p.get("kind") == "fret_edge"]
    nw = [int(p["fret"]) for p in new if p.get("kind") == "fret_edge"]
    return new, (f"fret marks renumbered {old} -> {nw} (RMS {rms0:.1f} -> {best[0]:.1f} px): "
                 f"a wire hidden or the first marked wire is not wire 1")


def register_points(points: list, neck: NeckGeometry, camera: Camera | None = None, *,
                    image_size=None, model: str = "auto", renumber: bool = True,
                    where: str = "$.points", what: str = "marked points") -> Registration:
    """Register a photo from marked fret and string points.

    Parameters
    ----------
    points : list of dict
        ``{"kind", "fret"?, "edge"?, "string"?, "xy_px": [x, y]}`` (module doc).
    neck : NeckGeometry
    camera : Camera, optional
        Known camera: undistort, and solve the neck pose too.
    image_size : (width, height), optional
        The photo's size: sets the refusal threshold, and for an unknown
        camera allows a fitted-focal pinhole (square pixels, principal point
        at the image centre, no distortion, ``cv2.calibrateCamera`` on the one
        view).
    model : {"auto", "homography", "focal"}
        Unknown camera only: a free homography, the fitted-focal pinhole, or
        (``"auto"``) the pinhole when it fits about as well as the homography
        (:data:`FOCAL_MAX_RATIO`; it constrains points off the two marked
        lines better) and the homography otherwise (cropped or distorted
        photos).
    renumber : bool
        Try renumbering the fret marks of one edge (a wire skipped under a
        finger, or the first mark not on wire 1); kept when the RMS falls by
        :data:`RENUMBER_GAIN` per change, and reported in ``extra["note"]``.
    where : str
        Where the points came from, for error messages (a JSON path or a photo).
    what : str
        What the points are, for error messages ("marked points", or the
        wires and strings line detection found).

    Returns
    -------
    Registration
        ``extra`` holds ``model`` ("pose", "focal" or "homography"),
        ``refuse_px`` and any ``note``.

    Raises
    ------
    InputError
        Fewer than 4 points, all on one line, OpenCV cannot fit them, or the
        fit's RMS is far above the marks' noise (above
        max(:data:`MIN_REFUSE_PX`, :data:`REFUSE_DIAG_FRAC` x image diagonal)).
    """
    import cv2

    if model not in ("auto", "homography", "focal"):
        raise ValueError(f"model must be auto, homography or focal, got {model!r}")
    if len(points) < 4:
        raise InputError(f"{len(points)} points marked; need at least 4", field=where,
                         fix="mark fret wires along one fretboard edge and the strings at the nut")
    try:
        uv = np.array([p["xy_px"] for p in points], float).reshape(len(points), 2)
    except (KeyError, ValueError, TypeError):
        raise InputError("each point needs xy_px = [x, y]", field=where) from None
    if not np.all(np.isfinite(uv)):
        raise InputError("a marked point is not finite", field=where)
    P = np.array([neck_point_mm(p, neck, where=f"{where}[{k}]") for k, p in enumerate(points)])
    q = P[:, :2] - P[:, :2].mean(0)
    sv = np.linalg.svd(q, compute_uv=False)
    if sv[1] < 1e-3 * sv[0]:
        raise InputError("all marked points lie on one line of the fretboard", field=where,
                         fix="mark fret wires along one edge AND the strings at the nut")
    quv = uv - uv.mean(0)
    suv = np.linalg.svd(quv, compute_uv=False)
    if suv[1] < 1e-3 * max(suv[0], 1e-9):
        raise InputError("the marked points lie on one line of the image (or on one pixel)", field=where,
                         fix="mark fret wires along one edge AND the strings at the nut")
    size = tuple(camera.image_size) if camera is not None else image_size
    diag = float(np.hypot(*size)) if size is not None else float(np.hypot(*np.ptp(uv, axis=0)))
    refuse_px = max(MIN_REFUSE_PX, REFUSE_DIAG_FRAC * diag)
    extra = {"plane_z_mm": 0.0, "refuse_px": refuse_px}
    try:
        uv_i = camera.undistort_px(uv) if camera is not None else uv
    except cv2.error as e:
        raise InputError(f"OpenCV could not undistort the points: {_cv_error_line(e)}", field=where) from None
    if renumber:
        points, note = _renumber(points, neck, uv_i, where, RENUMBER_GATE_FRAC * refuse_px)
        if note:
            extra["note"] = note
            P = np.array([neck_point_mm(p, neck) for p in points])
    Hf, rms_h = _free_homography(P[:, :2], uv_i)
    pose, rms = None, None
    try:
        if camera is None and image_size is not None and model in ("auto", "focal"):
            try:
                cam_f = _estimate_camera(P, uv, image_size)
                pose_f, rms_f = pose_from_correspondences(P, uv, cam_f)
            except (cv2.error, InputError):
                if model == "focal":
                    raise
                cam_f, rms_f = None, float("inf")
            if cam_f is not None and (model == "focal" or rms_f <= FOCAL_MAX_RATIO * rms_h + 0.5):
                camera, pose, rms = cam_f, pose_f, rms_f
                extra.update(camera_estimated=True, f_px=cam_f.fx)
            else:
                extra["focal_rejected"] = (f"fitted-focal pinhole RMS {rms_f:.1f} px vs free homography "
                                           f"{rms_h:.1f} px: cropped or distorted photo")
        elif camera is not None:
            pose, rms = pose_from_correspondences(P, uv, camera)
    except cv2.error as e:
        raise InputError(f"OpenCV could not fit the neck pose: {_cv_error_line(e)}", field=where,
                         fix="check the points' fret and string numbers") from None
    if pose is not None:
        R, t = pose.R, np.asarray(pose.tvec_mm, float)
        H = np.linalg.inv(camera.K @ np.column_stack([R[:, 0], R[:, 1], t]))   # ideal px -> plane
        H /= H[2, 2]
        extra["model"] = "focal" if extra.get("camera_estimated") else "pose"
    else:
        if Hf is None:
            raise InputError(f"could not fit a homography to the {what}", field=where)
        H = np.linalg.inv(Hf)
        H /= H[2, 2]
        rms = rms_h
        extra["model"] = "homography"
    if not rms <= refuse_px:
        raise InputError(f"{what} fit the neck geometry only to {rms:.1f} px RMS (refused above "
                         f"{refuse_px:.1f} px)", field=where,
                         fix="check fret numbers (wire 1 is the first after the nut), string numbers "
                             "(6 = low E) and the edge", reason=MISFIT)
    extra["points"] = points          # as renumbered
    return Registration(H, camera, pose, float(rms), len(points), extra)


#: The reason code (``InputError.reason``, ``NeckPoseResult.reason``) of :func:`register_points`'s
#: refusal of a fit far above the marks' noise: with a guessed camera, another focal length may
#: lift it (not a fault of the points themselves).
MISFIT = "misfit"


def board_facing(pose: Pose) -> float:
    """The cosine between the fretboard's normal (the neck frame's +z, out of the board) and
    the direction from the board to the camera: > 0 where the camera sees the board's face,
    as in every photo of a real neck; < 0 where the pose has it seen from behind, which is how
    a registration with the modelled (right-handed) neck explains a mirrored one: a
    left-handed guitar, or strings numbered from the wrong side. On the 50 real guitar photos
    whose marks register: 0.76 to 0.99; the same marks mirrored left-right: -0.99 to -0.76."""
    n = np.asarray(pose.R, float)[:, 2]
    t = np.asarray(pose.tvec_mm, float)
    return float(n @ -t / max(float(np.linalg.norm(t)), 1e-12))


def board_heading_points_mm(neck: NeckGeometry) -> np.ndarray:
    """(3, 2) board-plane points (x, y) mm whose images :func:`board_heading_px` takes: the
    middle of the nut, the middle line at fret 12, the nut's bass (6th-string) end."""
    return np.array([[0.0, 0.0], [float(neck.fret_x(12)), 0.0], [0.0, -float(neck.half_width(0.0))]])


def board_heading_px(nut_px, body_px, bass_px) -> tuple | None:
    """The image direction ``(dx, dy)`` from the nut towards the body, for the hand detector
    (``detect_fretting_hand(neck_heading_px=)``), from three board points in the image
    (:func:`board_heading_points_mm`): the middle of the nut (``nut_px``), a point further along
    the middle line (``body_px``), and the nut's bass (6th-string) end (``bass_px``). Reversed where the board is seen mirrored:
    the turn from along the neck to across it (bass to treble) is then the other way on screen
    (negative cross product for a right-handed guitar seen from its face: the marks of the real
    guitar photos, 59 of 59). None where the points are not finite or the first two coincide."""
    nut, body, bass = (np.asarray(v, float) for v in (nut_px, body_px, bass_px))
    along, across = body - nut, nut - bass
    if not (np.all(np.isfinite(along)) and np.all(np.isfinite(across))) or not np.any(along):
        return None
    mirrored = along[0] * across[1] - along[1] * across[0] > 0
    return tuple(float(v) for v in (-along if mirrored else along))


#: Why a neck whose board faces away from the camera (:func:`board_facing` < 0) is not used.
MIRRORED_NECK = ("the board faces away from the camera in the neck's pose: a left-handed guitar (the "
                 "mirror image of the modelled right-handed one), a photo a phone's front camera saved mirrored, "
                 "or strings numbered from the wrong side; for a left-handed player or a mirrored selfie, mirror "
                 "the photos and their marks left-right")


def _focal_from_homography(P2, uv, cx: float, cy: float) -> float | None:
    """Closed-form focal length (px; square pixels, principal point (cx, cy)) of the
    plane -> image homography (Zhang's two constraints, averaged); None if degenerate."""
    import cv2

    try:
        H, _ = cv2.findHomography(np.asarray(P2, float), np.asarray(uv, float), 0)
    except cv2.error:
        return None
    if H is None:
        return None
    H = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]]) @ H
    h = H / np.linalg.norm(H[:, 0])
    f2 = []
    den = h[2, 0] * h[2, 1]
    if abs(den) > 1e-12:
        f2.append(-(h[0, 0] * h[0, 1] + h[1, 0] * h[1, 1]) / den)
    den = h[2, 0] ** 2 - h[2, 1] ** 2
    if abs(den) > 1e-12:
        f2.append(-(h[0, 0] ** 2 + h[1, 0] ** 2 - h[0, 1] ** 2 - h[1, 1] ** 2) / den)
    f2 = [v for v in f2 if np.isfinite(v) and v > 0]
    return float(np.sqrt(np.mean(f2))) if f2 else None


def _estimate_camera(P, uv, image_size) -> Camera:
    """Focal length (square pixels, centred principal point, no distortion) and pose
    from one planar view: ``cv2.calibrateCamera`` started from the closed-form focal
    length of the homography, else the best of a few starting focal lengths."""
    import cv2

    W, H = int(image_size[0]), int(image_size[1])
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO
             | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    f_cf = _focal_from_homography(P[:, :2], uv, cx, cy)
    starts = [f_cf] if f_cf is not None and 0.2 * W < f_cf < 10 * W else [0.6 * W, 1.0 * W, 1.6 * W]
    best = None
    for f0 in starts:
        K0 = np.array([[f0, 0, cx], [0, f0, cy], [0, 0, 1.0]])
        try:
            rms, K, _, _, _ = cv2.calibrateCamera([P.astype(np.float32)], [uv.astype(np.float32)], (W, H),
                                                  K0, np.zeros(5), flags=flags)
        except cv2.error:
            continue
        if np.isfinite(rms) and K[0, 0] > 0 and (best is None or rms < best[0]):
            best = (rms, K)
    if best is None:
        raise InputError("could not fit a camera to the marked points", field="$.points",
                         fix="mark more points (both fretboard edges help)")
    return Camera(best[1], np.zeros(5), (W, H), {"estimated": True})


def image_to_neck_mm(uv, reg: Registration) -> np.ndarray:
    """Image points (N, 2) px -> fretboard-plane points (N, 2) mm (x, y)."""
    import cv2

    uv = np.asarray(uv, float).reshape(-1, 2)
    if reg.pose is not None:
        # Ray through the undistorted pixel, intersected with the string plane.
        n = cv2.undistortPoints(uv.reshape(-1, 1, 2), reg.camera.K, reg.camera.dist).reshape(-1, 2)
        rays = np.column_stack([n, np.ones(len(n))])
        R, t = reg.pose.R, np.asarray(reg.pose.tvec_mm, float)
        o = -R.T @ t                      # camera centre, neck frame
        d = rays @ R                      # ray directions in the neck frame (R^T r)
        z0 = float(reg.extra.get("plane_z_mm", 0.0))
        s = (z0 - o[2]) / d[:, 2]
        return (o[None, :] + s[:, None] * d)[:, :2]
    uvi = reg.camera.undistort_px(uv) if reg.camera is not None else uv
    return cv2.perspectiveTransform(uvi.reshape(-1, 1, 2), reg.H_img_to_neck).reshape(-1, 2)


def neck_mm_to_image_px(mm, reg: Registration) -> np.ndarray:
    """Fretboard-plane points (N, 2) mm (x, y) -> raw image points (N, 2) px: the inverse
    of :func:`image_to_neck_mm`, through the inverse homography (and the registration's
    camera distortion, where it has one)."""
    import cv2

    H = np.linalg.inv(reg.H_img_to_neck)
    uv = cv2.perspectiveTransform(np.asarray(mm, float).reshape(-1, 1, 2), H).reshape(-1, 2)
    if reg.camera is not None and np.any(reg.camera.dist):
        n = cv2.undistortPoints(uv.reshape(-1, 1, 2), reg.camera.K, None).reshape(-1, 2)
        pts = np.column_stack([n, np.ones(len(n))])
        uv = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), reg.camera.K, reg.camera.dist)[0].reshape(-1, 2)
    return uv


@dataclass(frozen=True)
class StringFret:
    """Where a fretboard point lies.

    Attributes
    ----------
    string_index : int
        0 = 6th (low E) .. 5 = 1st, as in chord files.
    string_number : int
        6..1, as players count.
    fret : int
        n for a point between fret wire n-1 and n (1 = first fret space);
        0 behind the nut.
    x_mm, y_mm : float
        Neck-frame position.
    on_board : bool
        Inside the fretboard outline (between nut and last fret, within its width).
    """

    string_index: int
    string_number: int
    fret: int
    x_mm: float
    y_mm: float
    on_board: bool


def neck_to_string_fret(x_mm: float, y_mm: float, neck: NeckGeometry) -> StringFret:
    """(string, fret) of a fretboard-plane point."""
    x, y = float(x_mm), float(y_mm)
    L = neck.scale_length_mm
    if x <= 0:
        fret = 0
    elif x >= L:
        fret = neck.n_frets + 1
    else:
        fret = int(np.ceil(-12.0 * np.log2(1.0 - x / L) - 1e-9))
    spacing = neck.nut_spacing_mm + max(x, 0.0) / L * (neck.saddle_spacing_mm - neck.nut_spacing_mm)
    s = int(np.clip(np.rint((y / spacing + 0.5) * (N_STRINGS - 1)), 0, N_STRINGS - 1))
    on = 0 < x <= float(neck.fret_x(neck.n_frets)) and abs(y) <= float(neck.half_width(max(x, 0.0)))
    return StringFret(s, N_STRINGS - s, fret, x, y, bool(on))


def image_to_string_fret(uv, reg: Registration, neck: NeckGeometry) -> list:
    """Image points (N, 2) px -> list of :class:`StringFret`."""
    return [neck_to_string_fret(x, y, neck) for x, y in image_to_neck_mm(uv, reg)]


def registration_from_json(photo: dict, camera: Camera | None = None) -> Registration:
    """A photo entry of a ``neck.json`` (``vpcalib camera --neck`` / ``--points``) back
    as a :class:`Registration`.

    Parameters
    ----------
    photo : dict
        One ``photos[*]`` entry with status ``ok``: ``pose`` (needs ``camera``)
        and/or ``homography_img_to_neck``.
    camera : Camera, optional
        The document's camera; a pose without it is ignored for the homography.

    Raises
    ------
    InputError
        A failed entry, or one with neither a pose nor a homography.
    """
    if photo.get("status", "ok") != "ok":
        raise InputError(f"not registered: {photo.get('message', 'failed')}", field="$.photos[*].status")
    rms = float(photo.get("rms_px", 0.0))
    pose = Pose.from_json(photo["pose"]) if photo.get("pose") and camera is not None \
        and not photo.get("camera_estimated") else None
    if pose is not None:
        R, t = pose.R, np.asarray(pose.tvec_mm, float)
        H = np.linalg.inv(camera.K @ np.column_stack([R[:, 0], R[:, 1], t]))
        return Registration(H / H[2, 2], camera, pose, rms, len(photo.get("points", [])),
                            {"plane_z_mm": 0.0, "model": "pose"})
    if photo.get("homography_img_to_neck") is None:
        raise InputError("entry has neither a pose with a camera nor a homography",
                         field="$.photos[*].homography_img_to_neck")
    H = np.asarray(photo["homography_img_to_neck"], float)
    # a fitted-focal camera has no distortion: its homography maps raw pixels
    return Registration(H, None, None, rms, len(photo.get("points", [])),
                        {"plane_z_mm": 0.0, "model": photo.get("model", "homography")})
