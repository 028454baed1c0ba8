"""The live fit of the annotation page: one photo's landmarks -> the fitted hand.

Glue over the measure stage's per-photo fit (:func:`vpcalib.measure.fit_many`):
the hand model is fitted to the photo's 21 landmarks (in the neck frame when
the neck pose is known, from the neck markers or the marked neck points, else
in the camera frame), re-projected, and each landmark's residual returned so
a wrong point stands out. With a known neck and a chord label, each
fingertip's (string, fret) is compared with the label.

Without a camera file the camera is a guess (square pixels, principal point
at the centre, focal length from the marked neck points when there are
enough, else 1.2 x the image's larger side); the page says so.
Pixel coordinates are OpenCV (x, y).
"""
from __future__ import annotations

import threading
import time

import numpy as np

from vpcalib.core.chords import analyse, load_library
from vpcalib.core.errors import InputError
from vpcalib.core.hand import FINGER_NAMES, LANDMARK_NAMES, TIP_LANDMARKS, hand_from_length
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.measure import FitOptions, PhotoFit, PhotoInput, fit_many
from vpcalib.photos.camera import Camera, Pose
from vpcalib.photos.camera_model import CameraModel
from vpcalib.photos.neck_pose import neck_pose_from_markers, neck_to_string_fret, register_points

#: Guessed focal length without a camera, x the image's larger side.
GUESS_FOCAL = 1.2


def guessed_camera(size) -> Camera:
    """Square pixels, centred principal point, no distortion, f = GUESS_FOCAL x max(w, h)."""
    w, h = int(size[0]), int(size[1])
    f = GUESS_FOCAL * max(w, h)
    return Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]), np.zeros(5), (w, h),
                  {"estimated": True})


class LiveFit:
    """Fits one photo at a time for the page (thread-safe; one fit runs at a time).

    Parameters
    ----------
    session : vpcalib.annotate.session.Session
    camera : Camera, optional
    chords : str
        ``"builtin"`` or a chord-library path (labels refer to its ids).
    sigma_px : float
        Landmark noise of hand annotation (px).
    """

    def __init__(self, session, camera: Camera | None = None, chords: str = "builtin",
                 neck: NeckGeometry | None = None, sigma_px: float = 2.0):
        self.session, self.camera = session, camera
        self.neck = neck or NeckGeometry()
        self.library = {p.id: p for p in load_library(chords)}
        self.hand = hand_from_length()
        self.opts = FitOptions(sigma_px=sigma_px, robust_scale_px=2.5 * sigma_px, warmup_scale_px=8.0 * sigma_px)
        self._lock = threading.Lock()
        self._markers: dict = {}      # photo name -> neck pose from the markers (or None)
        self._last_y: dict = {}       # photo name -> last fitted y (warm start)

    def chord_ids(self) -> list[str]:
        return sorted(self.library)

    def _photo_camera(self, name: str, size) -> tuple:
        """(the calibration turned and scaled to this photo, as measure does, or None; the reason
        it does not carry over, or "")."""
        if self.camera is None:
            return None, ""
        try:
            return self.camera.for_photo(self.session.paths[name], size), ""
        except InputError as e:
            return None, f"the calibration does not fit this photo ({e.message}): camera guessed"

    def _marker_pose(self, name: str, camera: Camera | None):
        if camera is None:
            return None
        if name not in self._markers:
            img = self.session.image(name)
            res = neck_pose_from_markers(img, camera) if img is not None else None
            self._markers[name] = res.pose if res is not None and res.ok else None
        return self._markers[name]

    def neck_view(self, name: str, size, neck_points: list) -> dict:
        """The photo's camera, neck pose and fret grid: ``{camera, pose, method, message, grid,
        camera_note}``."""
        known, note = self._photo_camera(name, size)
        cam = known if known is not None else guessed_camera(size)
        pose, method, message = self._marker_pose(name, known), "markers", ""
        if pose is None and len(neck_points) >= 4:
            try:
                reg = register_points(neck_points, self.neck, known,
                                      image_size=None if known is not None else size)
                pose, method = reg.pose, "points"
                cam = reg.camera or cam
                message = f"neck from {len(neck_points)} marked points, RMS {reg.rms_px:.1f} px"
            except InputError as e:
                message = e.one_line()
        elif pose is None:
            message = f"{len(neck_points)} neck points marked (need 4: fret wires on one edge + the nut)"
        else:
            message = "neck from the neck markers"
        grid = self._grid(cam, pose) if pose is not None else None
        return {"camera": cam, "pose": pose, "method": method if pose is not None else "", "message": message,
                "grid": grid, "camera_note": note}

    def _grid(self, cam: Camera, pose: Pose) -> dict:
        n = self.neck
        xs = n.fret_x(np.arange(n.n_frets + 1))
        frets = []
        for x in xs:
            hw = float(n.half_width(x))
            frets.append(cam.project(np.array([[x, -hw, 0.0], [x, hw, 0.0]]), pose).tolist())
        strings = []
        xx = np.linspace(0.0, float(xs[-1]), 8)
        for s in range(N_STRINGS):
            pts = np.column_stack([xx, [float(n.string_y(s, x)) for x in xx], np.full(xx.size, n.string_height_mm)])
            strings.append(cam.project(pts, pose).tolist())
        return {"frets": frets, "strings": strings}

    def warm_up(self) -> float:
        """Compile the fit programs (first run only; the compile cache keeps them). Seconds taken."""
        t0 = time.perf_counter()
        ph = next((p for p in self.session.photos if not p.error and sum(v > 0 for v in p.vis) >= 8), None)
        if ph is None:
            return 0.0
        xy, w = ph.arrays()
        self._last_y.pop(ph.name, None)
        self.fit(ph.name, xy, w, ph.neck_points, ph.chord)      # fresh starts (PnP, re-check)
        self.fit(ph.name, xy, w, ph.neck_points, ph.chord)      # warm start (the live refit)
        self._last_y.pop(ph.name, None)
        return time.perf_counter() - t0

    def fit(self, name: str, xy_px, weight, neck_points, chord: str, remember: bool = True) -> dict:
        """Fit photo ``name``; the page's overlay.

        Parameters
        ----------
        xy_px : (21, 2) float array  OpenCV px, NaN where missing
        weight : (21,) float array   fit weight (0 missing)
        neck_points : list of dict   marked neck points
        chord : str                  the chord label ('' none)

        Returns
        -------
        dict
            ``ok``, ``message``, ``landmarks_px`` (21 x [x, y]), ``residuals_px`` (21, None where
            not marked), ``rms_px``, ``outliers`` (names), ``neck`` (method, message, grid
            ``{frets, strings}`` polylines px or None), ``fingertips`` and ``warnings``, ``fit_ms``.
        """
        ph = next(p for p in self.session.photos if p.name == name)
        t0 = time.perf_counter()
        with self._lock:
            nk = self.neck_view(name, ph.size, list(neck_points))
            out = {"ok": False, "message": "", "neck": {"method": nk["method"], "message": nk["message"],
                                                       "grid": nk["grid"]},
                   "camera_guessed": self.camera is None or bool(nk["camera_note"]), "fingertips": [],
                   "warnings": [nk["camera_note"]] if nk["camera_note"] else []}
            pose = nk["pose"]
            an = self._analysis(chord, out["warnings"])
            press = np.asarray(an.targets.press, float) if an is not None and pose is not None else None
            inp = PhotoInput(np.asarray(xy_px, float), np.asarray(weight, float),
                             None if pose is None else pose.R,
                             None if pose is None else np.asarray(pose.tvec_mm, float), press,
                             float(self.neck.string_height_mm))
            cam = CameraModel.from_arrays(nk["camera"].K, nk["camera"].dist)
            y0 = self._last_y.get(name) if remember else None
            if y0 is not None:
                res = fit_many([inp], self.hand, cam, self.opts, y_start=[y0], recheck=False)[0]
            else:
                res = fit_many([inp], self.hand, cam, self.opts)[0]
            if isinstance(res, str):
                out["message"] = res
                self._last_y.pop(name, None)
            else:
                if remember:
                    self._last_y[name] = np.asarray(res.y)
                ov = self._overlay(res, weight, pose, nk["camera"], an, chord)
                ov["warnings"] = out["warnings"] + ov.get("warnings", [])
                out.update(ov)
        out["fit_ms"] = 1e3 * (time.perf_counter() - t0)
        return out

    def _analysis(self, chord: str, warnings: list):
        if not chord:
            return None
        pos = self.library.get(chord)
        if pos is None:
            warnings.append(f"chord label {chord!r} is not in the chord library")
            return None
        an = analyse(pos, self.neck)
        if an.status != "ok":
            warnings.append(f"chord {chord!r} cannot be played as written: {an.message}")
            return None
        return an

    def _overlay(self, f: PhotoFit, weight, pose, cam: Camera, an, chord: str) -> dict:
        w = np.asarray(weight, float)
        res = np.asarray(f.residuals_px, float)
        vis = w > 0
        outliers = [LANDMARK_NAMES[i] for i in range(21) if vis[i] and f.weights[i] < 0.1 * w[i]]
        out = {"ok": True, "landmarks_px": np.asarray(f.landmarks_px, float).tolist(),
               "residuals_px": [float(res[i]) if vis[i] else None for i in range(21)],
               "rms_px": float(f.reproj_rms_px), "outliers": outliers, "converged": bool(f.converged)}
        if pose is None:
            return out
        centre = -pose.R.T @ np.asarray(pose.tvec_mm, float)       # camera centre, neck frame
        z0 = float(self.neck.string_height_mm)
        expected = an.pressed if an is not None else (None,) * 5
        tips, warns = [], []
        for i, lm in enumerate(TIP_LANDMARKS):
            p = np.asarray(f.landmarks_mm[lm], float)
            height = float(p[2]) - z0
            d = p - centre
            hit = centre + d * ((z0 - centre[2]) / d[2]) if abs(d[2]) > 1e-9 else p
            sf = neck_to_string_fret(hit[0], hit[1], self.neck)
            # One view with an unfitted hand size pins the tip across the image far better
            # than in depth: (string, fret) is where its line of sight meets the strings;
            # the height is shown, not used to decide.
            exp = expected[i] if i < len(expected) else None
            tip = {"finger": FINGER_NAMES[i], "on_board": bool(sf.on_board),
                   "string": sf.string_number if sf.on_board else None, "fret": sf.fret if sf.on_board else None,
                   "height_mm": height, "expected_string": None if exp is None else int(N_STRINGS - exp[0]),
                   "expected_fret": None if exp is None else int(exp[1]), "warning": ""}
            if exp is not None and not sf.on_board:
                tip["warning"] = (f"{FINGER_NAMES[i]} is off the fretboard, but {chord} presses string "
                                  f"{tip['expected_string']} fret {tip['expected_fret']} with it")
            elif exp is not None and (sf.string_number, sf.fret) != (tip["expected_string"], tip["expected_fret"]):
                tip["warning"] = (f"{FINGER_NAMES[i]} is on string {sf.string_number} fret {sf.fret}, but "
                                  f"{chord} has it on string {tip['expected_string']} fret {tip['expected_fret']}")
            if tip["warning"]:
                warns.append(tip["warning"])
            tips.append(tip)
        out["fingertips"] = tips
        out["warnings"] = warns
        return out
