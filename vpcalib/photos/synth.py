"""Synthetic photos with ground truth: a player's hand on each chord, and board views.

A synthetic player (:mod:`vpcalib.core.player`) holds each chord in its true pose,
the core's energy minimum under the player's θ
(:func:`vpcalib.core.solve.minimize_batch`); :func:`vpcalib.core.hand.forward_kinematics`
gives the 21 landmarks in the neck frame. Each photo is rendered with OpenCV
primitives:

* an ideal pinhole image is drawn at ``supersample`` x resolution with a
  margin: background, headstock, fretboard, nut, frets, strings, the guitar
  body, the two neck-marker strips (:mod:`vpcalib.photos.neck_pose`), the palm and
  finger segments as skin-coloured polygons/thick lines, and a coloured disc
  (:mod:`vpcalib.photos.markers`) of radius ``f R / Z`` on each landmark;
* things behind the fretboard plane (z < 0: the thumb, the palm) are drawn
  before the neck, the rest far-to-near, so nearer things occlude farther ones;
  a label image drawn alongside gives each marker's visible fraction;
* the ideal image is remapped through the camera's lens distortion
  (exact: output pixel -> ``cv2.undistortPoints`` -> ideal pixel), then a
  smooth lighting gain (0.85-1.1), Gaussian blur and Gaussian noise are applied.

A landmark is visible in the truth when at least half of its marker disc is
visible and its centre is inside the image. 2D truth is
``cv2.projectPoints`` of the 3D landmark with the true camera (distortion
included), OpenCV (x, y) px.
"""
from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from vpcalib.core.chords import analyse, stack_targets
from vpcalib.core.hand import forward_kinematics
from vpcalib.core.io import atomic_write_bytes, publish_tree, read_json, staging_dir, write_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.solve import LevenbergMarquardt, minimize_batch
from vpcalib.photos.aruco import aruco_dictionary
from vpcalib.photos.board import BoardSpec, board_image
from vpcalib.photos.camera import Camera, Pose, look_at
from vpcalib.photos.markers import MARKER_RADIUS_MM, MARKERS
from vpcalib.photos.neck_pose import STRIP_WIDTH_MM, NeckMarkerLayout

#: Default image size (width, height) px.
IMAGE_SIZE = (1280, 960)

SKIN_BGR = (140, 170, 215)
FINGER_WIDTH_MM = (19.0, 16.0, 16.5, 15.5, 13.5)
_BG_BGR = (95, 105, 112)
_FRETBOARD_BGR = (28, 32, 40)
_HEADSTOCK_BGR = (30, 50, 78)
_BODY_BGR = (120, 170, 210)
_FRET_BGR = (175, 178, 180)
_STRING_BGR = (200, 205, 200)
_LABEL_OTHER = 255
#: Below this neck-frame z (mm) a thing is behind the fretboard (a pressing
#: fingertip sits at z = 0, on the board, not behind it).
_BEHIND_Z_MM = -3.0


def default_camera(image_size=IMAGE_SIZE) -> Camera:
    """The synthetic camera: f = 1100 px at 1280 px width (≈ 60° horizontal FOV),
    principal point slightly off centre, mild barrel distortion.

    Intrinsics scale with the width; distortion is (-0.08, 0.02, 5e-4, -3e-4, 0).
    """
    w, h = int(image_size[0]), int(image_size[1])
    s = w / 1280.0
    K = np.array([[1100.0 * s, 0.0, 643.5 * s], [0.0, 1100.0 * s, 478.2 * h / 960.0], [0.0, 0.0, 1.0]])
    return Camera(K, np.array([-0.08, 0.02, 5e-4, -3e-4, 0.0]), (w, h))


@dataclass(frozen=True)
class RenderSettings:
    """Rendering knobs (all documented in docs/photos.md).

    noise_sigma : float      Gaussian image noise, grey levels (0..255).
    blur_sigma_px : float    Gaussian blur after distortion, px.
    gain_range : tuple       Lighting gain bounds (min, max) over the image.
    supersample : int        Ideal image drawn at this multiple of the resolution.
    margin_px : int          Margin of the ideal image beyond the frame, px.
    distance_mm : float      Camera distance to the fretboard target point.
    views : tuple of str     The camera rig of the chord photos: one photo per
                             view and chord, all of the same hand pose
                             (:data:`CHORD_VIEWS`; names of :data:`VIEW_POSES`).
    markers : bool           Draw the coloured landmark markers; False: the hand in
                             skin only (for the learned hand detector; the truth's
                             visibility is still that of the marker discs, drawn
                             into the label image alone).
    """

    noise_sigma: float = 2.0
    blur_sigma_px: float = 0.6
    gain_range: tuple = (0.85, 1.1)
    supersample: int = 2
    margin_px: int = 90
    distance_mm: float = 560.0
    views: tuple = ("top", "side")
    markers: bool = True


# ------------------------------------------------------------------ geometry

def chord_camera_pose(rng, anchor_x_mm: float, settings: RenderSettings) -> Pose:
    """A camera above the fretboard, a little towards the treble side, jittered."""
    tgt = np.array([175.0 + 0.15 * (anchor_x_mm - 60.0) + rng.uniform(-15, 15),
                    30.0 + rng.uniform(-10, 10), 0.0])
    d = np.array([rng.uniform(-0.12, 0.08), rng.uniform(0.18, 0.35), 1.0])
    eye = tgt + settings.distance_mm * rng.uniform(0.97, 1.04) * d / np.linalg.norm(d)
    roll = rng.uniform(-0.06, 0.06)
    down = np.array([np.sin(roll), -np.cos(roll), 0.0])
    return look_at(eye, tgt, down)


def side_camera_pose(rng, anchor_x_mm: float, settings: RenderSettings) -> Pose:
    """A camera low on the treble side, towards the body, looking up the neck at
    the palm side of the hand, jittered.

    From above the fretboard (:func:`chord_camera_pose`) the thumb is hidden
    behind the neck; from here (22° above the string plane, 62° from the
    treble side towards the bridge) it is seen past the treble edge, with
    the palm, while the neck markers stay in view.
    """
    tgt = np.array([100.0 + 0.5 * (anchor_x_mm - 60.0) + rng.uniform(-15, 15), 20.0 + rng.uniform(-10, 10),
                    -30.0])
    el = np.radians(22.0 + rng.uniform(-3, 3))
    az = np.radians(62.0 + rng.uniform(-5, 5))
    d = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    eye = tgt + 0.93 * settings.distance_mm * rng.uniform(0.97, 1.04) * d
    return look_at(eye, tgt, (0.0, 0.0, -1.0))


#: Chord-photo camera poses by view name: ``f(rng, anchor_x_mm, settings) -> Pose``.
VIEW_POSES = {"top": chord_camera_pose, "side": side_camera_pose}


def board_camera_pose(rng, spec, camera: Camera, margin_mm: float = 10.0, tries: int = 200) -> Pose:
    """A random board pose with the whole board (paper) in view."""
    import cv2

    w, h = spec.size_mm
    paper = np.array([[-margin_mm, -margin_mm, 0], [w + margin_mm, -margin_mm, 0],
                      [w + margin_mm, h + margin_mm, 0], [-margin_mm, h + margin_mm, 0]], float)
    c = np.array([w / 2, h / 2, 0.0])
    W, H = camera.image_size
    # The board fills the same part of the view whatever the image size: the
    # field of view is fixed (f = 1100 px at 1280 px width), so distance and
    # offsets are too (1280x960 as before; 640x480 sees the same views at half
    # the pixels); only the pixel margin scales. (The distance used to scale
    # with f, which put the board twice as large as a 640x480 frame.)
    s = camera.image_size[0] / 1280.0
    pad = 15.0 * s
    for _ in range(tries):
        ang = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.35, 0.35)])
        R = cv2.Rodrigues(ang)[0]
        D = rng.uniform(330.0, 520.0) * (camera.fx / (1100.0 * s))     # 1 for the default camera
        t = np.array([rng.uniform(-60, 60), rng.uniform(-45, 45), D]) - R @ c
        pose = Pose.from_Rt(R, t)
        uv = camera.project(paper, pose)
        if np.all(uv[:, 0] > pad) and np.all(uv[:, 0] < W - pad) and np.all(uv[:, 1] > pad) \
                and np.all(uv[:, 1] < H - pad) and np.all(pose.apply(paper)[:, 2] > 50):
            return pose
    raise RuntimeError("could not place the board in view; is the camera's focal length sensible?")


# ------------------------------------------------------------------ canvas

#: A neck marker counts as visible in the truth when fully in the frame, at least
#: 98 % unoccluded, and decodable: each of its 6 cells across (4 data + border)
#: at least this many px on its shortest projected side (a far, foreshortened
#: headstock marker in the side view is in frame but too small to read).
NECK_MARKER_MIN_CELL_PX = 3.0
_NECK_MARKER_CELLS = 6

#: Near clipping plane of the renderer, mm (the side view sits above the guitar
#: body, part of which is behind the camera).
_NEAR_MM = 20.0


def _clip_near(p_cam) -> np.ndarray:
    """A planar polygon (n, 3), camera frame, clipped to z >= :data:`_NEAR_MM`."""
    p = np.asarray(p_cam, float).reshape(-1, 3)
    if np.all(p[:, 2] >= _NEAR_MM):
        return p
    out = []
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        if a[2] >= _NEAR_MM:
            out.append(a)
        if (a[2] >= _NEAR_MM) != (b[2] >= _NEAR_MM):
            out.append(a + (_NEAR_MM - a[2]) / (b[2] - a[2]) * (b - a))
    return np.asarray(out).reshape(-1, 3)


class _Canvas:
    """Supersampled ideal-pinhole image with margin, plus a label image."""

    def __init__(self, camera: Camera, settings: RenderSettings, bg_bgr, rng):
        ss, m = settings.supersample, settings.margin_px
        W, H = camera.image_size
        self.ss, self.m = ss, m
        # pixel-centre convention: ideal px u <-> canvas px ss (u + m + 0.5) - 0.5
        self.K = np.array([[camera.fx * ss, 0, (camera.cx + m + 0.5) * ss - 0.5],
                           [0, camera.fy * ss, (camera.cy + m + 0.5) * ss - 0.5], [0, 0, 1.0]])
        self.shape = ((H + 2 * m) * ss, (W + 2 * m) * ss)
        yy = np.linspace(-1, 1, self.shape[0])[:, None, None]
        bg = np.asarray(bg_bgr, float)[None, None, :] * (1.0 + 0.12 * yy)
        self.img = np.broadcast_to(bg, self.shape + (3,)).astype(np.uint8).copy()
        self.lab = np.zeros(self.shape, np.uint8)

    def px(self, p_cam) -> np.ndarray:
        p = np.asarray(p_cam, float).reshape(-1, 3)
        z = np.maximum(p[:, 2], 1e-6)
        return np.column_stack([self.K[0, 0] * p[:, 0] / z + self.K[0, 2],
                                self.K[1, 1] * p[:, 1] / z + self.K[1, 2]])

    def _pts(self, p_cam):
        return np.round(self.px(p_cam) * 16).astype(np.int32)  # 4 fractional bits

    def poly(self, p_cam, bgr, label=_LABEL_OTHER):
        import cv2

        p_cam = _clip_near(p_cam)
        if len(p_cam) < 3:
            return
        pts = self._pts(p_cam).reshape(-1, 1, 2)
        cv2.fillPoly(self.img, [pts], bgr, cv2.LINE_8, 4)
        cv2.fillPoly(self.lab, [pts], int(label), cv2.LINE_8, 4)

    def line(self, a_cam, b_cam, width_mm, bgr, label=_LABEL_OTHER):
        import cv2

        a_cam, b_cam = np.asarray(a_cam, float), np.asarray(b_cam, float)
        if min(a_cam[2], b_cam[2]) < _NEAR_MM:         # cut at the near plane
            if max(a_cam[2], b_cam[2]) < _NEAR_MM:
                return
            s = (_NEAR_MM - a_cam[2]) / (b_cam[2] - a_cam[2])
            if a_cam[2] < _NEAR_MM:
                a_cam = a_cam + s * (b_cam - a_cam)
            else:
                b_cam = a_cam + s * (b_cam - a_cam)
        za = (a_cam[2] + b_cam[2]) / 2
        th = max(1, int(round(self.K[0, 0] * width_mm / max(za, 1e-6))))
        pa, pb = self._pts(np.stack([a_cam, b_cam]))
        cv2.line(self.img, tuple(pa), tuple(pb), bgr, th, cv2.LINE_8, 4)
        cv2.line(self.lab, tuple(pa), tuple(pb), int(label), th, cv2.LINE_8, 4)

    def disc(self, c_cam, radius_mm, bgr, label, draw: bool = True):
        import cv2

        c = self._pts(c_cam)[0]
        r = self.K[0, 0] * radius_mm / max(float(np.asarray(c_cam)[2]), 1e-6)
        if draw:                              # else in the label image only
            cv2.circle(self.img, tuple(c), int(round(r * 16)), bgr, -1, cv2.LINE_8, 4)
        cv2.circle(self.lab, tuple(c), int(round(r * 16)), int(label), -1, cv2.LINE_8, 4)
        return r

    def paste(self, tile, quad_cam, label=_LABEL_OTHER):
        """Warp a grey/BGR tile onto the projected quad (tile corners TL, TR, BR, BL)."""
        import cv2

        q = self.px(quad_cam).astype(np.float32)
        x0, y0 = np.floor(q.min(0)).astype(int) - 2
        x1, y1 = np.ceil(q.max(0)).astype(int) + 2
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.shape[1]), min(y1, self.shape[0])
        if x1 <= x0 or y1 <= y0:
            return
        th, tw = tile.shape[:2]
        src = np.float32([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]])
        M = cv2.getPerspectiveTransform(src, q - np.float32([x0, y0]))
        t3 = tile if tile.ndim == 3 else cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR)
        roi = self.img[y0:y1, x0:x1]
        warped = cv2.warpPerspective(t3, M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_TRANSPARENT, dst=roi.copy())
        mask = cv2.warpPerspective(np.full((th, tw), 255, np.uint8), M, (x1 - x0, y1 - y0),
                                   flags=cv2.INTER_NEAREST)
        roi[...] = warped
        self.lab[y0:y1, x0:x1][mask > 0] = label


@lru_cache(maxsize=8)
def _distortion_maps(K_key, dist_key, size, ss, m):
    import cv2

    K = np.array(K_key).reshape(3, 3)
    W, H = size
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, K, np.array(dist_key), None, None, None,
                                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)).reshape(-1, 2)
    # Canvas pixel centres: canvas px c maps to ideal px (c + 0.5)/ss - 0.5 - m.
    mx = ((K[0, 0] * n[:, 0] + K[0, 2] + m + 0.5) * ss - 0.5).reshape(H, W).astype(np.float32)
    my = ((K[1, 1] * n[:, 1] + K[1, 2] + m + 0.5) * ss - 0.5).reshape(H, W).astype(np.float32)
    return mx, my


def _finish(canvas: _Canvas, camera: Camera, settings: RenderSettings, rng) -> np.ndarray:
    """Distort, light, blur and add noise: the final uint8 BGR photo."""
    import cv2

    ss = canvas.ss
    img = cv2.GaussianBlur(canvas.img, (0, 0), 0.45 * ss) if ss > 1 else canvas.img
    mx, my = _distortion_maps(tuple(camera.K.ravel()), tuple(camera.dist), camera.image_size, ss, canvas.m)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    W, H = camera.image_size
    g0, g1 = settings.gain_range
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi)
    ramp = (np.cos(ang) * (xx / W - 0.5) + np.sin(ang) * (yy / H - 0.5)) * 2 / np.sqrt(2)  # in [-1, 1]
    mid, half = rng.uniform(g0 + 0.05, g1 - 0.05), 0.05
    gain = np.clip(mid + half * ramp, g0, g1)
    out *= gain[..., None]
    if settings.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), settings.blur_sigma_px)
    out += np.float32(settings.noise_sigma) * rng.standard_normal(out.shape, dtype=np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _in_frame(uv, size, pad=0.0) -> np.ndarray:
    W, H = size
    return (uv[:, 0] >= pad) & (uv[:, 0] <= W - 1 - pad) & (uv[:, 1] >= pad) & (uv[:, 1] <= H - 1 - pad)


# ------------------------------------------------------------------ chord photos

@dataclass(frozen=True)
class ChordPhoto:
    """One rendered chord photo and its truth."""

    image: np.ndarray           # (H, W, 3) uint8 BGR
    landmarks_px: np.ndarray    # (21, 2) OpenCV (x, y), distorted
    landmarks_cam_mm: np.ndarray
    visible: np.ndarray         # (21,) bool
    visible_fraction: np.ndarray
    neck_markers_visible: tuple


def render_chord_photo(landmarks_mm, pose: Pose, camera: Camera, neck=None, layout=None,
                       settings: RenderSettings = RenderSettings(), rng=None) -> ChordPhoto:
    """Render the hand (21 neck-frame landmarks, mm) on the neck, seen from ``pose``.

    Parameters
    ----------
    landmarks_mm : array_like, shape (21, 3)
        Neck-frame landmarks (MediaPipe order), mm.
    pose : Pose
        Neck -> camera.
    camera : Camera
    neck : NeckGeometry, optional
    layout : NeckMarkerLayout, optional
    settings : RenderSettings
    rng : numpy Generator, optional
    """
    import cv2

    neck = neck or NeckGeometry()
    layout = layout or NeckMarkerLayout.default(neck)
    rng = np.random.default_rng(0) if rng is None else rng
    cv = _Canvas(camera, settings, _BG_BGR, rng)
    P = pose.apply
    L = np.asarray(landmarks_mm, float).reshape(21, 3)
    Lc = P(L)
    x_end = float(neck.fret_x(neck.n_frets))

    # Items behind the fretboard plane first (palm, thumb), then the neck, then the rest.
    items = []  # (group, depth, kind, data)
    palm_idx = [0, 1, 5, 9, 13, 17]
    palm_group = 0 if L[palm_idx, 2].mean() < _BEHIND_Z_MM else 1
    items.append((palm_group, Lc[palm_idx, 2].mean() + 5, "poly", palm_idx))
    chains = [[0, 1, 2, 3, 4]] + [[5 + 4 * f, 6 + 4 * f, 7 + 4 * f, 8 + 4 * f] for f in range(4)]
    for f, ch in enumerate(chains):
        for a, b in zip(ch, ch[1:]):
            w = FINGER_WIDTH_MM[f] * (1.3 if (f == 0 and a == 0) else 1.0)
            zmid = (L[a, 2] + L[b, 2]) / 2
            items.append((0 if zmid < _BEHIND_Z_MM else 1, (Lc[a, 2] + Lc[b, 2]) / 2, "seg", (a, b, w)))
    seg_depth = {}
    for it in items:
        for j in (it[3][:2] if it[2] == "seg" else it[3]):
            seg_depth[j] = min(seg_depth.get(j, np.inf), it[1])
    for k in range(21):
        # The sticker sits on the skin facing the camera, a few mm nearer than the
        # joint centre, and always on top of its own finger's adjacent segments.
        depth = min(Lc[k, 2] - 9.0, seg_depth.get(k, np.inf) - 1e-3)
        items.append((0 if L[k, 2] < _BEHIND_Z_MM else 1, depth, "marker", k))
    hw = neck.half_width

    def draw_item(it):
        _, _, kind, d = it
        if kind == "poly":
            cv.poly(Lc[d], SKIN_BGR)
        elif kind == "seg":
            a, b, w = d
            cv.line(Lc[a], Lc[b], w, SKIN_BGR)
        else:
            m = MARKERS[d]
            cv.disc(Lc[d], MARKER_RADIUS_MM, m.bgr, d + 1, draw=settings.markers)

    behind = sorted([it for it in items if it[0] == 0], key=lambda it: -it[1])
    front = sorted([it for it in items if it[0] == 1], key=lambda it: -it[1])
    for it in behind:
        draw_item(it)
    # the guitar: body, headstock, fretboard, nut, frets, strings, marker strips
    cv.poly(P([[x_end + 2, -200, -5], [x_end + 400, -200, -5], [x_end + 400, 260, -5],
               [x_end + 2, 260, -5]]), _BODY_BGR)
    cv.poly(P([[-4, -hw(0) - 4, 0], [-4, hw(0) + 4, 0], [-200, 45, 0], [-200, -45, 0]]), _HEADSTOCK_BGR)
    cv.poly(P([[0, -hw(0), 0], [0, hw(0), 0], [x_end + 6, hw(x_end + 6), 0],
               [x_end + 6, -hw(x_end + 6), 0]]), _FRETBOARD_BGR)
    cv.poly(P([[-5, -hw(0) - 1, 0], [-5, hw(0) + 1, 0], [0, hw(0) + 1, 0], [0, -hw(0) - 1, 0]]),
            (215, 230, 235))
    for n in range(1, neck.n_frets + 1):
        x = float(neck.fret_x(n))
        cv.line(P([x, -hw(x), 0])[0], P([x, hw(x), 0])[0], 1.8, _FRET_BGR)
    for s in range(6):
        a = [0, float(neck.string_y(s, 0)), 0]
        b = [x_end + 6, float(neck.string_y(s, x_end + 6)), 0]
        cv.line(P(a)[0], P(b)[0], 1.4 - 0.15 * s, _STRING_BGR)
    dic = aruco_dictionary(layout.dictionary)
    tile_px = 6 * 20
    for side, sign in (("bass", -1.0), ("treble", 1.0)):
        ms = [m for m in layout.markers if m.side == side]
        if not ms:
            continue
        # one card per run of markers (a gap over 100 mm starts a new card)
        xs = sorted(m.center_mm[0] for m in ms)
        runs, cur = [], [xs[0]]
        for x in xs[1:]:
            if x - cur[-1] > 100.0:
                runs.append(cur)
                cur = []
            cur.append(x)
        runs.append(cur)
        for run in runs:
            xa, xb = run[0] - layout.marker_mm / 2 - 6, run[-1] + layout.marker_mm / 2 + 6
            strip = [[xa, sign * hw(xa), 0], [xb, sign * hw(xb), 0],
                     [xb, sign * (hw(xb) + STRIP_WIDTH_MM), 0], [xa, sign * (hw(xa) + STRIP_WIDTH_MM), 0]]
            cv.poly(P(strip), (235, 238, 240))
        for m in ms:
            tile = cv2.aruco.generateImageMarker(dic, m.id, tile_px, borderBits=1)
            cv.paste(tile, P(m.corners_mm), 100 + m.id)
    for it in front:
        draw_item(it)

    # visibility from the label image
    uv = camera.project(L, pose)
    frac = np.zeros(21)
    cpx = cv.px(Lc)
    for k in range(21):
        r = cv.K[0, 0] * MARKER_RADIUS_MM / max(Lc[k, 2], 1e-6)
        x0, y0 = int(max(cpx[k, 0] - r - 2, 0)), int(max(cpx[k, 1] - r - 2, 0))
        x1, y1 = int(min(cpx[k, 0] + r + 3, cv.shape[1])), int(min(cpx[k, 1] + r + 3, cv.shape[0]))
        if x1 <= x0 or y1 <= y0:
            continue
        frac[k] = min(1.0, np.count_nonzero(cv.lab[y0:y1, x0:x1] == k + 1) / (np.pi * r * r))
    visible = (frac >= 0.5) & _in_frame(uv, camera.image_size) & (Lc[:, 2] > 0)
    vis_markers = []
    for m in layout.markers:
        c_uv = camera.project(m.corners_mm, pose)
        if not _in_frame(c_uv, camera.image_size, 3).all():
            continue
        q = cv.px(P(m.corners_mm))
        x0, y0 = np.floor(q.min(0)).astype(int)
        x1, y1 = np.ceil(q.max(0)).astype(int)
        d1, d2 = q[2] - q[0], q[3] - q[1]
        area = 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])
        side_px = np.min(np.linalg.norm(c_uv - np.roll(c_uv, -1, axis=0), axis=1))
        if np.count_nonzero(cv.lab[max(y0, 0):y1, max(x0, 0):x1] == 100 + m.id) >= 0.98 * area \
                and side_px >= _NECK_MARKER_CELLS * NECK_MARKER_MIN_CELL_PX:
            vis_markers.append(m.id)
    img = _finish(cv, camera, settings, rng)
    return ChordPhoto(img, uv, Lc, visible, frac, tuple(vis_markers))


# ------------------------------------------------------------------ board photos

def render_board_photo(spec, pose: Pose, camera: Camera, settings: RenderSettings = RenderSettings(),
                       rng=None, margin_mm: float = 10.0) -> np.ndarray:
    """A photo of the ChArUco board (board frame: OpenCV's, mm) seen from ``pose``."""

    rng = np.random.default_rng(0) if rng is None else rng
    cv = _Canvas(camera, settings, (105, 112, 118), rng)
    ppmm = 8.0
    tile = board_image(spec, ppmm, margin_mm)
    h, w = tile.shape
    # The tile's outer pixel edges sit at board mm -margin and width + margin.
    x0, y0 = -margin_mm, -margin_mm
    x1, y1 = x0 + w / ppmm, y0 + h / ppmm
    quad = pose.apply([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    cv.paste(np.clip(tile.astype(int) * 0.92 + 10, 0, 255).astype(np.uint8), quad)
    return _finish(cv, camera, settings, rng)


# ------------------------------------------------------------------ sets

def _safe(chord_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", chord_id.replace("#", "s").replace("@", "_at"))


@dataclass(frozen=True)
class SynthSet:
    """What :func:`render_synthetic_set` wrote."""

    out_dir: Path
    truth: dict
    chord_images: tuple
    board_images: tuple
    skipped: tuple           # (chord id, reason)


def solve_true_poses(player, positions, neck=None, solver=None):
    """True poses (core minima under the player's θ) of the valid positions.

    Returns
    -------
    (valid positions list, Solution batched, skipped list of (id, reason))
    """

    neck = neck or NeckGeometry()
    valid, targets, skipped = [], [], []
    for pos in positions:
        an = analyse(pos, neck)
        if an.status != "ok":
            skipped.append((pos.id, an.message))
            continue
        valid.append(pos)
        targets.append(an.targets)
    if not valid:
        return valid, None, skipped
    sol = minimize_batch(player.params, stack_targets(targets), player.hand, solver or LevenbergMarquardt())
    return valid, sol, skipped


def render_synthetic_set(player, positions, out_dir, seed: int = 0, *, camera: Camera | None = None,
                         neck=None, layout=None, board=None, n_board_views: int = 12,
                         settings: RenderSettings = RenderSettings(), solver=None,
                         chords_source: str = "builtin", poses=None, progress=None) -> SynthSet:
    """Render chord photos and ChArUco board photos with ground truth.

    Parameters
    ----------
    player : vpcalib.core.player.Player
    positions : list of ChordPosition
        Chords to photograph (invalid ones are skipped and listed).
    out_dir : path
        Gets ``chord_NNN_<id>.png``, ``board/board_NN.png`` and ``truth.json``
        (``data_schema/synth_truth.schema.json``).
    seed : int
        Camera poses, lighting and noise are deterministic for ``seed``.
    camera : Camera, optional
        Default :func:`default_camera`.
    n_board_views : int
        Board photos (0 for none).
    poses : list of (a (5, 4), palm (6,)), optional
        Hand poses to render instead of the energy minima (one per position;
        the truth then records ``pose_source: "given"``). For tests of later
        stages that need photos but not the minimiser.

    Returns
    -------
    SynthSet
    """
    final = Path(out_dir)
    # rendered into a staging folder beside out_dir and published at the end
    # (truth.json last): a failed or killed run leaves no photos without truth
    out = staging_dir(final, "synth")
    try:
        res = _render_set(player, positions, out, final, seed, camera, neck, layout, board, n_board_views,
                          settings, chords_source, progress, solver, poses)
        publish_tree(out, final, last=("truth.json",))
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return res


def _render_set(player, positions, out, final, seed, camera, neck, layout, board, n_board_views, settings,
                chords_source, progress, solver, poses) -> SynthSet:
    import cv2

    camera = camera or default_camera()
    neck = neck or NeckGeometry()
    layout = layout or NeckMarkerLayout.default(neck)
    board = board or BoardSpec()
    rng = np.random.default_rng(seed)
    if poses is None:
        valid, sol, skipped = solve_true_poses(player, positions, neck, solver)
        true = [(np.asarray(sol.a[k], float), np.asarray(sol.palm[k], float),
                 np.asarray(sol.landmarks_mm[k], float), bool(np.asarray(sol.converged[k])),
                 np.asarray(sol.tip_error_mm[k], float)) for k in range(len(valid))]
    else:
        if len(poses) != len(positions):
            raise ValueError(f"poses has {len(poses)} entries for {len(positions)} positions")
        valid, skipped, true = list(positions), [], []
        for a, palm in poses:
            lm = np.asarray(forward_kinematics(np.asarray(a, float), np.asarray(palm, float), player.hand))
            true.append((np.asarray(a, float), np.asarray(palm, float), lm, False, np.zeros(5)))
    views = tuple(settings.views)
    bad = [v for v in views if v not in VIEW_POSES]
    if not views or bad:
        raise ValueError(f"unknown chord-photo view(s) {bad or views}: choose from {sorted(VIEW_POSES)}")
    photos, chord_paths = [], []
    n_done, n_all = 0, len(valid) * len(views) + n_board_views
    for k, pos in enumerate(valid):
        a, palm, lm, converged, tip_err = true[k]
        shot = f"chord_{k:03d}_{_safe(pos.id)}"
        for v, view in enumerate(views):
            pose = VIEW_POSES[view](rng, float(np.mean(lm[[8, 12, 16], 0])), settings)
            ph = render_chord_photo(lm, pose, camera, neck, layout, settings, rng)
            # several views of one pose: <shot>.view<N>.png, which `vpcalib measure` fits together
            name = f"{shot}.png" if len(views) == 1 else f"{shot}.view{v}.png"
            ok, buf = cv2.imencode(".png", ph.image)
            atomic_write_bytes(out / name, buf.tobytes())
            chord_paths.append(final / name)
            photos.append(_truth_photo(name, shot, view, pos, pose, a, palm, lm, ph, converged, tip_err))
            n_done += 1
            if progress:
                progress(n_done, n_all)
    boards, board_paths = [], []
    for k in range(n_board_views):
        pose = board_camera_pose(rng, board, camera)
        img = render_board_photo(board, pose, camera, settings, rng)
        name = f"board/board_{k:02d}.png"
        ok, buf = cv2.imencode(".png", img)
        atomic_write_bytes(out / name, buf.tobytes())
        board_paths.append(final / name)
        boards.append({"image": name, "pose": pose.to_json()})
        if progress:
            progress(len(valid) * len(views) + k + 1, n_all)
    truth = {"format": "vpcalib.synth_truth", "version": 1, "seed": int(seed),
             "image_size": list(camera.image_size),
             "player": player.to_json(), "camera": camera.to_json(), "neck": neck.to_json(),
             "neck_markers": layout.to_json(), "board": board.to_json(),
             "chords_source": str(chords_source),
             "pose_source": "energy_minimum" if poses is None else "given",
             "render": {"noise_sigma": settings.noise_sigma, "blur_sigma_px": settings.blur_sigma_px,
                        "gain_range": list(settings.gain_range), "supersample": settings.supersample,
                        "marker_radius_mm": MARKER_RADIUS_MM, "views": list(views),
                        "markers": bool(settings.markers)},
             "photos": photos, "board_photos": boards,
             "skipped": [{"chord": c, "reason": r} for c, r in skipped]}
    write_json(out / "truth.json", truth, "synth_truth")
    return SynthSet(final, truth, tuple(chord_paths), tuple(board_paths), tuple(skipped))


def _truth_photo(name, shot, view, pos, pose, a, palm, lm, ph, converged, tip_err) -> dict:
    return {"image": name, "shot": shot, "view": view, "chord": pos.id, "pose": pose.to_json(),
            "a": a.tolist(), "palm": palm.tolist(),
            "landmarks_mm": lm.tolist(), "landmarks_cam_mm": ph.landmarks_cam_mm.tolist(),
            "landmarks_px": ph.landmarks_px.tolist(), "visible": [bool(v) for v in ph.visible],
            "visible_fraction": [float(v) for v in ph.visible_fraction],
            "neck_markers_visible": [int(i) for i in ph.neck_markers_visible],
            "converged": converged, "tip_error_mm": tip_err.tolist()}


def read_truth(path) -> dict:
    """Read a ``truth.json`` (validated)."""

    return read_json(path, "synth_truth")
