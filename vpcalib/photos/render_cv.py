"""Headless OpenCV preview: a cylinder hand on a fretboard (paper §4's display).

The hand is drawn as the paper drew it, as cylinders: one per bone between
landmarks (23 bones, ``n_sides`` = 16 faces around, ``n_rings`` along), a
palm plate of 4 triangles, and a disc ("ball") at each of the 21 joints so
that segments join smoothly; 372 polygons by default, 740 with
``n_rings=2`` (the paper's hand had about 800). Flat-shaded (ambient +
Lambert from a light fixed to the camera), back faces culled, painted far to
near; geometry, culling, shading and sorting are numpy-vectorised over a
chunk of frames, only the painting loops.

Depth order against the neck. The fretboard is a plane (neck frame
z = ``board_z_mm``); painting is split by that plane like a one-node BSP tree:
first the bones on the far side of the board from the camera, then the board
with its frets and strings, then the bones on the camera's side, each group
sorted far to near. A bone belongs to the side its axis midpoint is on; so
the palm and a thumb behind the neck are hidden by the board, fingers over it
are not.

Camera: a :class:`vpcalib.photos.camera.PosedCamera` (OpenCV pinhole, x right,
y down, z forward, no distortion, in the neck frame, mm). :func:`look_at` builds one; :func:`default_camera` frames the
hand and the frets it plays from an audience-like view (6th string at the top).
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from vpcalib.core.io import publish
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.photos.camera import Camera, PosedCamera
from vpcalib.photos.camera import look_at as camera_look_at

#: Bones drawn as cylinders: (landmark from, landmark to), MediaPipe indices.
BONES = (
    (0, 1), (0, 5), (0, 9), (0, 13), (0, 17),         # palm rays (wrist to chain bases)
    (5, 9), (9, 13), (13, 17),                          # knuckle line
    (1, 2), (2, 3), (3, 4),                             # thumb
    (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
    (13, 14), (14, 15), (15, 16), (17, 18), (18, 19), (19, 20),
)
#: Cylinder radius (mm, at its start and end) per bone, for a 185 mm hand;
#: finger widths about 17 mm at the proximal phalanx, tapering to the tip.
BONE_RADII_MM = np.array(
    [[11.0, 10.0]] + [[9.0, 9.0]] * 4 + [[8.5, 8.5]] * 3
    + [[10.0, 9.5], [9.5, 8.5], [8.5, 7.5]]
    + [[8.5, 7.8], [7.8, 7.0], [7.0, 6.3]] * 3 + [[7.5, 6.8], [6.8, 6.2], [6.2, 5.6]])
#: Palm plate triangles (landmark indices), closing the palm between the rays.
PALM_TRIANGLES = ((0, 1, 5), (0, 5, 9), (0, 9, 13), (0, 13, 17))


def look_at(eye_mm, target_mm, up=(0.0, -1.0, 0.0), fov_deg: float = 40.0,
            width_px: int = 640, height_px: int = 480) -> PosedCamera:
    """A camera at ``eye_mm`` looking at ``target_mm`` (neck frame, mm).

    ``up`` is the neck-frame direction that appears upwards (default −y: the
    6th string at the top, as the audience sees a right-handed player);
    ``fov_deg`` the horizontal field of view.
    """
    pose = camera_look_at(eye_mm, target_mm, down=-np.asarray(up, dtype=float))
    f = 0.5 * width_px / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, (width_px - 1) / 2], [0, f, (height_px - 1) / 2], [0, 0, 1.0]])
    return PosedCamera(Camera(K, np.zeros(5), (int(width_px), int(height_px))), pose.R, np.asarray(pose.tvec_mm))


#: Default viewing direction (neck frame, from the target towards the eye):
#: in front of the fretboard, a little from the treble side and the body.
DEFAULT_VIEW = (-0.1, 0.3, 1.0)


def default_camera(landmarks_mm, neck: NeckGeometry | None = None, width_px: int = 640,
                   height_px: int = 480, view=DEFAULT_VIEW, fov_deg: float = 40.0) -> PosedCamera:
    """A camera that frames every landmark of ``landmarks_mm`` (..., 21, 3) and
    the board under them, viewed from direction ``view`` (neck frame)."""
    neck = NeckGeometry() if neck is None else neck
    pts = np.asarray(landmarks_mm, dtype=float).reshape(-1, 3)
    x0, x1 = pts[:, 0].min(), pts[:, 0].max()
    board = np.array([[x0, -neck.half_width(x0), 0.0], [x1, neck.half_width(x1), 0.0]])
    pts = np.concatenate([pts, board])
    lo, hi = pts.min(0), pts.max(0)
    target = 0.5 * (lo + hi)
    radius = 0.5 * np.linalg.norm(hi - lo)
    d = np.asarray(view, dtype=float)
    d /= np.linalg.norm(d)
    fov_v = 2 * np.arctan(np.tan(np.radians(fov_deg) / 2) * height_px / width_px)
    dist = 1.05 * radius / np.sin(min(np.radians(fov_deg), fov_v) / 2)
    cam = look_at(target + dist * d, target, fov_deg=fov_deg, width_px=width_px, height_px=height_px)
    # Tighten: centre the projected bounding box and scale it to ~90 % of the image.
    for _ in range(2):
        uv, z = cam.project(pts)
        lo_px, hi_px = uv.min(0), uv.max(0)
        mid = 0.5 * (lo_px + hi_px) - cam.K[:2, 2]
        depth = float(np.median(z))
        target = target + cam.R.T @ np.array([mid[0] / cam.K[0, 0] * depth, mid[1] / cam.K[1, 1] * depth, 0.0])
        fill = max((hi_px[0] - lo_px[0]) / width_px, (hi_px[1] - lo_px[1]) / height_px) / 0.9
        dist *= fill
        cam = look_at(target + dist * d, target, fov_deg=fov_deg, width_px=width_px, height_px=height_px)
    return cam


@dataclass(frozen=True)
class Style:
    """Look of the preview (colours BGR, 0..255)."""

    n_sides: int = 16
    #: 1 ring: 372 polygons + 21 joint discs (fast); 2 rings: 740, like the
    #: paper's ~800 (the same picture, finer depth sorting, ~1.5x slower).
    n_rings: int = 1
    skin_bgr: tuple = (120, 160, 225)
    background_bgr: tuple = (40, 40, 40)
    board_bgr: tuple = (30, 55, 90)
    fret_bgr: tuple = (200, 200, 200)
    string_bgr: tuple = (215, 225, 230)
    nut_bgr: tuple = (225, 235, 240)
    ambient: float = 0.35
    #: Light direction in camera coordinates (towards the light): upper left, front.
    light_cam: tuple = (-0.4, -0.6, -0.7)
    board_z_mm: float = -3.0
    radius_scale: float = 1.0


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _landmark_radii() -> np.ndarray:
    # A joint ball gets the largest radius of the bone ends that meet there.
    r = np.zeros(21)
    for (i, j), (ri, rj) in zip(BONES, BONE_RADII_MM):
        r[i] = max(r[i], ri)
        r[j] = max(r[j], rj)
    return r


#: Radius (mm, 185 mm hand) of the ball drawn at each landmark.
LANDMARK_RADII_MM = _landmark_radii()


@dataclass
class HandMesh:
    """Polygons of hand poses (neck frame, mm), from :func:`hand_mesh`.

    Leading axes ``...`` are those of the landmarks given (one pose or a batch).

    Attributes
    ----------
    verts : (..., B, n_rings + 1, n_sides, 3) cylinder ring vertices per bone.
    quads : (Q, 4) int, indices into ``verts.reshape(..., -1, 3)`` of each side quad.
    quad_normals : (..., Q, 3) outward normals.
    quad_bone : (Q,) bone index of each quad.
    tris : (..., T, 3, 3) palm-plate triangles.
    balls : (..., 21, 3) joint-ball centres (the landmarks); ``ball_radii_mm`` (21,).
    bone_mid : (..., B, 3) bone axis midpoints.
    """

    verts: np.ndarray
    quads: np.ndarray
    quad_normals: np.ndarray
    quad_bone: np.ndarray
    tris: np.ndarray
    balls: np.ndarray
    ball_radii_mm: np.ndarray
    bone_mid: np.ndarray

    @property
    def n_polygons(self) -> int:
        """Polygons of one pose (side quads + palm triangles; joint discs not counted)."""
        return len(self.quads) + self.tris.shape[-3]


def _quad_index(nb: int, G: int, S: int) -> np.ndarray:
    b, g, s = np.meshgrid(np.arange(nb), np.arange(G), np.arange(S), indexing="ij")
    s1 = (s + 1) % S

    def flat(bb, gg, ss):
        return (bb * (G + 1) + gg) * S + ss

    return np.stack([flat(b, g, s), flat(b, g, s1), flat(b, g + 1, s1), flat(b, g + 1, s)],
                    axis=-1).reshape(-1, 4)


def hand_mesh(landmarks_mm, style: Style = Style(), hand_scale: float = 1.0) -> HandMesh:
    """Cylinder polygons for landmarks (..., 21, 3) (neck frame, mm), vectorised."""
    lm = np.asarray(landmarks_mm, dtype=float)
    b = np.asarray(BONES)
    p0, p1 = lm[..., b[:, 0], :], lm[..., b[:, 1], :]                 # (..., B, 3)
    scale = hand_scale * style.radius_scale
    r = BONE_RADII_MM * scale                                        # (B, 2)
    d = _unit(p1 - p0)
    ref = np.where(np.abs(d[..., 2:3]) < 0.9, np.array([0, 0, 1.0]), np.array([1.0, 0, 0]))
    e1 = _unit(np.cross(d, ref))
    e2 = np.cross(d, e1)
    S, G = style.n_sides, style.n_rings
    th = np.arange(S) * (2 * np.pi / S)
    ring = np.cos(th)[:, None] * e1[..., None, :] + np.sin(th)[:, None] * e2[..., None, :]  # (...,B,S,3)
    f = np.linspace(0.0, 1.0, G + 1)
    centres = p0[..., None, :] + f[:, None] * (p1 - p0)[..., None, :]  # (...,B,G+1,3)
    radii = r[:, :1] + f[None, :] * (r[:, 1:] - r[:, :1])               # (B,G+1)
    verts = centres[..., None, :] + radii[..., None, None] * ring[..., None, :, :]  # (...,B,G+1,S,3)
    nb = len(b)
    thm = th + np.pi / S
    n = np.cos(thm)[:, None] * e1[..., None, :] + np.sin(thm)[:, None] * e2[..., None, :]  # (...,B,S,3)
    lead = lm.shape[:-2]
    qn = np.broadcast_to(n[..., None, :, :], lead + (nb, G, S, 3)).reshape(lead + (-1, 3))
    return HandMesh(verts=verts, quads=_quad_index(nb, G, S), quad_normals=qn,
                    quad_bone=np.repeat(np.arange(nb), G * S), tris=lm[..., np.asarray(PALM_TRIANGLES), :],
                    balls=lm, ball_radii_mm=LANDMARK_RADII_MM * scale, bone_mid=0.5 * (p0 + p1))


class DrawList(NamedTuple):
    """What is painted for a batch of poses (arrays over frames F).

    Items of a frame are its side quads (``Q``), palm triangles (``T``) and
    joint balls (21), in that index order; ``order[f]`` lists them in
    painting order, the first ``n_visible[f]`` visible, the first
    ``n_back[f]`` of those beyond the board plane.

    Attributes
    ----------
    quads_px : (F, Q, 4, 2) int32 fixed-point pixels (shift 4).
    tris_px : (F, T, 3, 2) int32.
    balls_px : (F, 21, 2) int32; ``balls_r`` (F, 21) int radii (shift 4).
    colours : (F, Q + T + 21, 3) int BGR.
    order : (F, Q + T + 21) int.
    n_visible, n_back : (F,) int.
    """

    quads_px: np.ndarray
    tris_px: np.ndarray
    balls_px: np.ndarray
    balls_r: np.ndarray
    colours: np.ndarray
    order: np.ndarray
    n_visible: np.ndarray
    n_back: np.ndarray


@dataclass
class Renderer:
    """Draws hand poses with a fixed camera, neck and style.

    Parameters
    ----------
    camera : vpcalib.photos.camera.PosedCamera
    neck : NeckGeometry
    style : Style
    hand_scale : float
        Hand length / 185 mm (scales the cylinder radii).
    n_frets_shown : int
        Frets drawn (the board extends a little beyond the last one).
    """

    camera: PosedCamera
    neck: NeckGeometry = field(default_factory=NeckGeometry)
    style: Style = field(default_factory=Style)
    hand_scale: float = 1.0
    n_frets_shown: int = 12

    def __post_init__(self):
        st, cam, neck = self.style, self.camera, self.neck
        self._light = _unit(np.asarray(st.light_cam, dtype=float)) @ cam.R  # in the neck frame
        self._centre = cam.centre_mm
        self._cam_above = self._centre[2] > st.board_z_mm
        self._skin = np.asarray(st.skin_bgr, dtype=float)
        # Static board geometry, projected once (fixed-point pixels, shift 4).
        x_end = float(neck.fret_x(self.n_frets_shown)) + 15.0
        xs = np.linspace(-8.0, x_end, 16)
        hw = neck.half_width(xs)
        z = st.board_z_mm
        outline = np.concatenate([np.stack([xs, -hw, np.full_like(xs, z)], 1),
                                  np.stack([xs[::-1], hw[::-1], np.full_like(xs, z)], 1)])
        self._board = self._px(outline)
        fx = neck.fret_x(np.arange(1, self.n_frets_shown + 1))
        self._frets = [self._px(np.array([[x, -neck.half_width(x), z], [x, neck.half_width(x), z]]))
                       for x in fx]
        self._nut = self._px(np.array([[0.0, -neck.half_width(0.0), z], [0.0, neck.half_width(0.0), z]]))
        dots = [3, 5, 7, 9, 12]
        self._dots = [self._px(np.array([[0.5 * (neck.fret_x(n) + neck.fret_x(n - 1)), 0.0, z]]))[0]
                      for n in dots if n <= self.n_frets_shown]
        h = neck.string_height_mm
        self._strings = [self._px(np.array([[0.0, neck.string_y(s, 0.0), h],
                                            [x_end, neck.string_y(s, x_end), h]]))
                         for s in range(N_STRINGS)]
        self._string_w = [max(1, int(round(2.2 - 0.25 * s))) for s in range(N_STRINGS)]
        # Background alone and background + board, painted once; a frame
        # starts from one of them (copying is ~50x faster than filling).
        self._bg = np.empty((cam.height_px, cam.width_px, 3), np.uint8)
        self._bg[:] = st.background_bgr
        self._bg_board = self._bg.copy()
        self._draw_board(self._bg_board)
        self._board_mask = np.any(self._bg_board != self._bg, axis=2).astype(np.uint8)

    def _px(self, pts):
        uv, _ = self.camera.project(pts)
        return np.round(uv * 16).astype(np.int32)

    def _draw_board(self, img):
        st = self.style
        cv2.fillPoly(img, [self._board], st.board_bgr, cv2.LINE_AA, 4)
        for p in self._dots:
            cv2.circle(img, (int(p[0]), int(p[1])), 4 * 16, (170, 180, 190), -1, cv2.LINE_AA, 4)
        cv2.line(img, tuple(self._nut[0]), tuple(self._nut[1]), st.nut_bgr, 4, cv2.LINE_AA, 4)
        for f in self._frets:
            cv2.line(img, tuple(f[0]), tuple(f[1]), st.fret_bgr, 2, cv2.LINE_AA, 4)
        for s, w in zip(self._strings, self._string_w):
            cv2.line(img, tuple(s[0]), tuple(s[1]), st.string_bgr, w, cv2.LINE_AA, 4)

    def _shade(self, normals):
        lam = np.clip(normals @ self._light, 0.0, 1.0)
        k = self.style.ambient + (1.0 - self.style.ambient) * lam
        return k[..., None] * self._skin

    def draw_list(self, landmarks_mm) -> DrawList:
        """Painting order, pixels and colours for poses (F, 21, 3), vectorised over frames."""
        lm = np.asarray(landmarks_mm, dtype=float)
        mesh = hand_mesh(lm, self.style, self.hand_scale)
        cam, c, zb = self.camera, self._centre, self.style.board_z_mm
        F = lm.shape[0]
        V = mesh.verts.reshape(F, -1, 3)
        Vc = cam.to_camera(V)
        f_px = np.array([cam.K[0, 0], cam.K[1, 1]]) * 16
        c_px = cam.K[:2, 2] * 16
        Vpx = np.round(Vc[..., :2] / Vc[..., 2:] * f_px + c_px).astype(np.int32)
        quads_px = np.ascontiguousarray(Vpx[:, mesh.quads])              # (F,Q,4,2)
        # Side quads: back faces culled; depth of the centroid. Normals, and
        # so culling and shading, are per (bone, side), shared along the rings.
        vr = mesh.verts                                                  # (F,B,G+1,S,3)
        mid = 0.5 * (vr[:, :, :-1] + vr[:, :, 1:])
        qc = 0.5 * (mid + np.roll(mid, -1, axis=3))                      # (F,B,G,S,3)
        F_, B, G, S = qc.shape[:4]
        n_bs = mesh.quad_normals.reshape(F, B, G, S, 3)[:, :, 0]         # (F,B,S,3)
        vis_q = np.broadcast_to((np.sum(n_bs[:, :, None] * (c - qc), axis=-1) > 0), (F, B, G, S))
        vis_q = vis_q.reshape(F, -1)
        col_q = np.broadcast_to(self._shade(n_bs)[:, :, None], (F, B, G, S, 3)).reshape(F, -1, 3)
        dep_q = (qc @ cam.R[2] + cam.t[2]).reshape(F, -1)
        front_bone = (mesh.bone_mid[..., 2] > zb) == self._cam_above     # (F,B)
        front_q = np.broadcast_to(front_bone[:, :, None], (F, B, G * S)).reshape(F, -1)
        # Palm plate: double-sided (normal turned to the camera).
        T = mesh.tris
        tc = T.mean(2)
        tn = _unit(np.cross(T[:, :, 1] - T[:, :, 0], T[:, :, 2] - T[:, :, 0]))
        tn = tn * np.sign(np.einsum("fti,fti->ft", tn, c - tc))[..., None]
        col_t = 0.92 * self._shade(tn)
        Tc = cam.to_camera(T)
        tris_px = np.ascontiguousarray(np.round(Tc[..., :2] / Tc[..., 2:] * f_px + c_px).astype(np.int32))
        dep_t = Tc[..., 2].mean(2)
        front_t = (tc[..., 2] > zb) == self._cam_above
        # Joint balls: flat discs facing the camera, lit as a normal towards it;
        # sorted by their nearest point so that they sit on their bones.
        Bc = cam.to_camera(mesh.balls)
        balls_px = np.round(Bc[..., :2] / Bc[..., 2:] * f_px + c_px).astype(np.int32)
        balls_r = np.round(16 * cam.K[0, 0] * mesh.ball_radii_mm / Bc[..., 2]).astype(int)
        col_b = self._shade(_unit(c - mesh.balls))
        dep_b = Bc[..., 2] - mesh.ball_radii_mm
        front_b = (mesh.balls[..., 2] > zb) == self._cam_above
        dep = np.concatenate([dep_q, dep_t, dep_b], axis=1)
        front = np.concatenate([front_q, front_t, front_b], axis=1)
        vis = np.concatenate([vis_q, np.ones(front_t.shape, bool), np.ones(front_b.shape, bool)], axis=1)
        # Visible first; among them the far side of the board first; each far to near.
        order = np.lexsort((-dep, front, ~vis), axis=-1)
        colours = np.concatenate([col_q, col_t, col_b], axis=1).astype(int)
        return DrawList(quads_px=quads_px, tris_px=tris_px, balls_px=balls_px, balls_r=balls_r,
                        colours=colours, order=order, n_visible=vis.sum(1), n_back=(vis & ~front).sum(1))

    def _paint(self, img, dl: DrawList, f: int):
        nq, nt = dl.quads_px.shape[1], dl.tris_px.shape[1]
        quads, tris = dl.quads_px[f], dl.tris_px[f]
        balls, radii = dl.balls_px[f].tolist(), dl.balls_r[f].tolist()
        cols = dl.colours[f].tolist()
        n_back = int(dl.n_back[f])
        np.copyto(img, self._bg if n_back else self._bg_board)
        fill, circle, line8 = cv2.fillConvexPoly, cv2.circle, cv2.LINE_8
        for i, k in enumerate(dl.order[f, :int(dl.n_visible[f])].tolist()):
            if i == n_back and n_back:
                # The board occludes what lies beyond its plane.
                cv2.copyTo(self._bg_board, self._board_mask, img)
            if k < nq:
                fill(img, quads[k], cols[k], line8, 4)
            elif k < nq + nt:
                fill(img, tris[k - nq], cols[k], line8, 4)
            else:
                j = k - nq - nt
                circle(img, balls[j], radii[j], cols[k], -1, line8, 4)
        if n_back and n_back == int(dl.n_visible[f]):
            cv2.copyTo(self._bg_board, self._board_mask, img)
        return img

    def render(self, landmarks_mm, out: np.ndarray | None = None) -> np.ndarray:
        """One frame (height, width, 3) uint8 BGR of the pose ``landmarks_mm`` (21, 3)."""
        img = np.empty_like(self._bg) if out is None else out
        return self._paint(img, self.draw_list(np.asarray(landmarks_mm)[None]), 0)

    def render_all(self, landmarks_mm, chunk: int = 64, reuse_buffer: bool = False):
        """Yield one frame per pose of ``landmarks_mm`` (n, 21, 3).

        Geometry, culling, shading and sorting are computed ``chunk`` frames
        at a time (numpy, vectorised); only the painting loops per frame.
        With ``reuse_buffer`` every frame is painted into the same array
        (consume it before the next one), which saves an allocation.
        """
        lm = np.asarray(landmarks_mm, dtype=float)
        buf = np.empty_like(self._bg)
        for start in range(0, lm.shape[0], chunk):
            dl = self.draw_list(lm[start:start + chunk])
            for f in range(dl.order.shape[0]):
                yield self._paint(buf if reuse_buffer else np.empty_like(self._bg), dl, f)


def renderer_for(landmarks_mm, neck: NeckGeometry | None = None, width_px: int = 640,
                 height_px: int = 480, hand_length_mm: float = 185.0, **camera_kw) -> Renderer:
    """A :class:`Renderer` whose default camera frames all of ``landmarks_mm``."""
    neck = NeckGeometry() if neck is None else neck
    lm = np.asarray(landmarks_mm, dtype=float)
    n_frets = int(np.clip(np.searchsorted(neck.fret_x(np.arange(neck.n_frets + 1)),
                                          lm[..., 0].max()) + 2, 5, neck.n_frets))
    cam = default_camera(lm, neck, width_px, height_px, **camera_kw)
    return Renderer(camera=cam, neck=neck, hand_scale=hand_length_mm / 185.0, n_frets_shown=n_frets)


def write_video(path: str | os.PathLike, frames, fps: float, png_dir: str | os.PathLike | None = None) -> int:
    """Write BGR frames (an iterable of (h, w, 3) uint8) to an MP4 (``mp4v``), atomically.

    The video goes to a temporary file in the same folder and is renamed when
    complete. With ``png_dir``, every frame is also written as
    ``frame_00000.png`` there. Returns the number of frames written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if png_dir is not None:
        Path(png_dir).mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix or ".mp4", dir=path.parent)
    os.close(fd)
    writer = None
    n = 0
    try:
        for img in frames:
            if writer is None:
                h, w = img.shape[:2]
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                if not writer.isOpened():
                    raise RuntimeError(f"OpenCV cannot write an mp4v video to {path}")
            writer.write(img)
            if png_dir is not None:
                cv2.imwrite(str(Path(png_dir) / f"frame_{n:05d}.png"), img)
            n += 1
        if writer is None:
            raise ValueError("write_video: no frames")
        writer.release()
        writer = None
        publish(tmp, path)
    finally:
        if writer is not None:
            writer.release()
        if os.path.exists(tmp):
            os.unlink(tmp)
    return n
