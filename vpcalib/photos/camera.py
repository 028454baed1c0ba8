"""Camera model (OpenCV pinhole + distortion), rigid poses, ChArUco calibration.

The one camera model of the project: :class:`Camera` (intrinsics, distortion,
image size; camera.json I/O; :meth:`Camera.scaled_to` another resolution),
:class:`PosedCamera` (a camera with a neck->camera pose: the renderer's view)
and, for the fit, its JAX form :class:`vpcalib.photos.camera_model.CameraModel`
(``CameraModel.from_camera``).

Conventions: pixel coordinates are OpenCV (x right, y down, origin at the
centre of the top-left pixel); a pose maps neck (or board) frame points to the
camera frame, ``X_cam = R @ X + t`` with t in mm; distortion is OpenCV's
``(k1, k2, p1, p2, k3)``. The camera file (``data_schema/camera.schema.json``)::

    {"format": "vpcalib.camera", "version": 1,
     "image_size": [width_px, height_px],
     "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
     "dist": [k1, k2, p1, p2, k3],
     "rms_px": 0.21,                   # optional: calibration results
     "views": [{"image": ..., "rms_px": ..., "n_corners": ...}],
     "dropped": [{"image": ..., "reason": ...}],
     "board": {...board spec...}}

:func:`write_opencv_yaml` exports the same model in the layout of OpenCV's
calibration sample (``camera_matrix``, ``distortion_coefficients``,
``image_width``, ``image_height``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.io import atomic_write_bytes, read_json, write_json

# IMAGE_EXTS and list_images live with the image reader; importable from here too (their former place)
from vpcalib.photos.image_io import IMAGE_EXTS, exif_quarter_turns, list_images, try_read_image  # noqa: F401
from vpcalib.photos.intrinsics import MODELS, advice, choose_model, fit_models, pinning


def aspect_tolerance(size_a, size_b) -> float:
    """How far (as a relative scale or aspect) two image sizes ``(w, h)`` px may differ and still
    be the same aspect ratio: one pixel of rounding on either side, ``1 / min(size_a) +
    1 / min(size_b)``. Shared by :meth:`Camera.scaled_to` (a resized photo of the calibrated
    camera) and :func:`vpcalib.measure.intrinsics.exif_cropped` (a photo cropped since the
    camera wrote it)."""
    return 1.0 / min(size_a) + 1.0 / min(size_b)


@dataclass(frozen=True)
class Pose:
    """A rigid transform: ``X_cam = R @ X_obj + t``.

    Attributes
    ----------
    rvec_rad : ndarray, shape (3,), float64
        Rotation vector (Rodrigues), rad.
    tvec_mm : ndarray, shape (3,), float64
        Translation, mm (the object origin in camera coordinates).
    """

    rvec_rad: np.ndarray
    tvec_mm: np.ndarray

    @property
    def R(self) -> np.ndarray:
        """Rotation matrix, (3, 3)."""
        import cv2

        return cv2.Rodrigues(np.asarray(self.rvec_rad, float).reshape(3, 1))[0]

    @classmethod
    def from_Rt(cls, R, t) -> "Pose":
        import cv2

        return cls(cv2.Rodrigues(np.asarray(R, float))[0].ravel(), np.asarray(t, float).ravel())

    def apply(self, points_mm) -> np.ndarray:
        """Object-frame points (N, 3) mm to camera frame (N, 3) mm."""
        p = np.asarray(points_mm, float).reshape(-1, 3)
        return p @ self.R.T + np.asarray(self.tvec_mm, float)

    def to_json(self) -> dict:
        return {"rvec_rad": [float(v) for v in np.ravel(self.rvec_rad)],
                "tvec_mm": [float(v) for v in np.ravel(self.tvec_mm)],
                "R": [[float(v) for v in row] for row in self.R]}

    @classmethod
    def from_json(cls, d: dict) -> "Pose":
        return cls(np.asarray(d["rvec_rad"], float), np.asarray(d["tvec_mm"], float))


def look_at(eye_mm, target_mm, down) -> Pose:
    """Pose (object -> camera) of a camera at ``eye_mm`` looking at ``target_mm``.

    Parameters
    ----------
    eye_mm, target_mm : (3,) array_like
        Camera centre and the point it looks at, object frame, mm.
    down : (3,) array_like
        The object-frame direction that points down the image (made
        orthogonal to the viewing direction).

    Returns
    -------
    Pose
        Rows of R: camera x (right), y (down), z (forward); t = -R eye.
    """
    eye = np.asarray(eye_mm, dtype=float)
    fwd = np.asarray(target_mm, dtype=float) - eye
    if np.linalg.norm(fwd) == 0:
        raise ValueError("look_at: eye and target coincide")
    fwd /= np.linalg.norm(fwd)
    dn = np.asarray(down, dtype=float)
    dn = dn - fwd * (dn @ fwd)
    if np.linalg.norm(dn) < 1e-9:
        raise ValueError("look_at: 'down' is parallel to the viewing direction")
    dn /= np.linalg.norm(dn)
    R = np.stack([np.cross(dn, fwd), dn, fwd])
    return Pose.from_Rt(R, -R @ eye)


def pose_error(est: Pose, true: Pose) -> tuple:
    """(translation error mm, rotation error deg) between two poses."""
    import cv2

    dR = est.R @ true.R.T
    ang = float(np.linalg.norm(cv2.Rodrigues(dR)[0]))
    return float(np.linalg.norm(np.asarray(est.tvec_mm) - np.asarray(true.tvec_mm))), float(np.degrees(ang))


@dataclass(frozen=True)
class Camera:
    """An OpenCV camera.

    Attributes
    ----------
    K : ndarray, shape (3, 3), float64
        Intrinsic matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], px.
    dist : ndarray, shape (5,), float64
        Distortion (k1, k2, p1, p2, k3).
    image_size : tuple of int
        (width, height) px.
    info : dict
        Calibration results carried along (rms_px, views, dropped, board).
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple
    info: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        K = np.asarray(self.K, float)
        if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"Camera.K must be 3x3 with fx, fy > 0, got {K.tolist()}")
        d = np.zeros(5)
        dd = np.asarray(self.dist, float).ravel()
        if dd.size > 5:
            raise ValueError("Camera.dist holds at most 5 coefficients (k1, k2, p1, p2, k3)")
        d[:dd.size] = dd
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def scaled_to(self, width_px: int, height_px: int) -> "Camera":
        """The same camera at another resolution (fx, fy, cx, cy scaled; distortion kept).

        A photo taken at another resolution of the same sensor (a phone's
        smaller image setting, a video frame) is the calibrated image resized:
        intrinsics scale by ``width_px / image_size[0]``. Pixel centres are
        OpenCV's (origin at the centre of the top-left pixel), so ``c' =
        (c + 0.5) s - 0.5``.

        Raises
        ------
        InputError
            When the aspect ratio differs (a crop or another camera: the
            calibration does not carry over).
        """
        w0, h0 = self.image_size
        w, h = int(width_px), int(height_px)
        if w <= 0 or h <= 0:
            raise InputError(f"image size {w}x{h} px is not positive", field="image_size")
        if (w, h) == (w0, h0):
            return self
        sx, sy = w / w0, h / h0
        tol = aspect_tolerance((w0, h0), (w, h))
        if abs(sx - sy) > tol and abs(w / h0 - h / w0) <= tol:
            # photos are read upright (their EXIF orientation): a phone held the other way
            raise InputError(f"photo is {w}x{h} px, the camera was calibrated at {w0}x{h0} px: the same "
                             f"aspect turned (portrait against landscape), its calibration does not carry over",
                             field="image_size", fix="hold the phone as for the board photos, or calibrate "
                             "it held this way (vpcalib camera), or measure without --camera")
        if abs(sx - sy) > tol:
            raise InputError(f"photo is {w}x{h} px (aspect {w / h:.4f}) but the camera was calibrated at "
                             f"{w0}x{h0} px (aspect {w0 / h0:.4f}): a different aspect ratio is a crop or "
                             f"another camera, its calibration does not carry over",
                             field="image_size", fix="calibrate this camera at this resolution "
                             "(vpcalib camera), or measure without --camera")
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        info = dict(self.info)
        info["scaled_from"] = [int(w0), int(h0)]
        return Camera(K, self.dist, (w, h), info)

    def rotated(self, quarter_turns: int) -> "Camera":
        """The same camera for its image turned ``quarter_turns`` x 90 deg clockwise.

        A phone held the other way round: the photo's pixels are the sensor's, turned
        (EXIF orientation 6 is one turn, 3 two, 8 three). One clockwise turn maps pixel
        (u, v) of a W x H image to (H - 1 - v, u) of an H x W one; the camera frame turns
        about its axis with it (X' = -Y, Y' = X), so fx and fy swap, cx' = H - 1 - cy,
        cy' = cx, the radial distortion is unchanged and the tangential one turns with
        the frame (p1' = p2, p2' = -p1).

        Raises
        ------
        InputError
            For a skewed K (its skew would need a term K cannot hold once turned).
        """
        k = int(quarter_turns) % 4
        if k == 0:
            return self
        if abs(self.K[0, 1]) > 1e-9 * self.fx:
            raise InputError("a camera with a skewed K cannot be turned a quarter turn", field="K",
                             fix="calibrate the camera from photos held this way round")
        K, d, (w, h) = self.K.copy(), self.dist.copy(), self.image_size
        for _ in range(k):
            K = np.array([[K[1, 1], 0.0, h - 1 - K[1, 2]], [0.0, K[0, 0], K[0, 2]], [0.0, 0.0, 1.0]])
            d[2], d[3] = d[3], -d[2]
            w, h = h, w
        info = dict(self.info)
        # the frame it is now in, in EXIF quarter turns from the sensor
        info["exif_quarter_turns"] = (int(self.info.get("exif_quarter_turns", 0)) + k) % 4
        if k % 2 and isinstance(info.get("std"), dict):
            # the standard deviations turn with K (p1, p2 swap, signs aside)
            std = dict(info["std"])
            for a, b in (("fx", "fy"), ("cx", "cy"), ("p1", "p2")):
                if a in std and b in std:
                    std[a], std[b] = std[b], std[a]
            info["std"] = std
        return Camera(K, d, (w, h), info)

    def for_photo(self, path, image_size) -> "Camera":
        """This calibration in the photo ``path`` read upright: turned by its EXIF quarter turns
        against the board photos' (where the calibration recorded them, ``info
        ["exif_quarter_turns"]``: a phone held the other way), then scaled to ``image_size``
        (another resolution of the same sensor). A calibration without the record (written
        before vpcalib kept it) is in its upright board photos' frame and only scaled.

        Parameters
        ----------
        path : path
            The photo (its EXIF orientation: :func:`vpcalib.photos.image_io.exif_quarter_turns`).
        image_size : (width_px, height_px)
            The photo as read (upright).

        Raises
        ------
        InputError
            From :meth:`scaled_to`, when the photo has another aspect ratio.
        """
        cam = self
        if "exif_quarter_turns" in self.info:
            cam = cam.rotated((exif_quarter_turns(path) - int(self.info["exif_quarter_turns"])) % 4)
        return cam.scaled_to(*image_size)

    def project(self, points_mm, pose: Pose | None = None) -> np.ndarray:
        """Project 3D points to pixels (with distortion).

        Parameters
        ----------
        points_mm : array_like, shape (N, 3)
            Points in the object frame of ``pose`` (camera frame if None), mm.
        pose : Pose, optional

        Returns
        -------
        ndarray, shape (N, 2), float64
            OpenCV pixel coordinates (x, y).
        """
        import cv2

        p = np.asarray(points_mm, float).reshape(-1, 3)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        r = np.zeros(3) if pose is None else np.asarray(pose.rvec_rad, float)
        t = np.zeros(3) if pose is None else np.asarray(pose.tvec_mm, float)
        uv, _ = cv2.projectPoints(p, r, t, self.K, self.dist)
        return uv.reshape(-1, 2)

    def undistort_px(self, uv) -> np.ndarray:
        """Remove lens distortion from pixel points (N, 2) -> ideal pinhole pixels (N, 2)."""
        import cv2

        uv = np.asarray(uv, float).reshape(-1, 1, 2)
        return cv2.undistortPoints(uv, self.K, self.dist, P=self.K).reshape(-1, 2)

    def to_json(self) -> dict:
        d = {"format": "vpcalib.camera", "version": 1,
             "image_size": [int(self.image_size[0]), int(self.image_size[1])],
             "K": [[float(v) for v in row] for row in self.K],
             "dist": [float(v) for v in self.dist]}
        d.update(self.info)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Camera":
        info = {k: v for k, v in d.items() if k not in ("format", "version", "image_size", "K", "dist")}
        return cls(np.asarray(d["K"], float), np.asarray(d["dist"], float), tuple(d["image_size"]), info)


@dataclass(frozen=True)
class PosedCamera:
    """A :class:`Camera` placed in the neck frame: ``x_cam = R x_neck + t`` (the renderer's view).

    Attributes
    ----------
    camera : Camera
        Intrinsics and image size (the renderer ignores distortion; its
        cameras have none).
    R : (3, 3) ndarray
        Neck-to-camera rotation (rows: camera x right, y down, z forward).
    t : (3,) ndarray
        Neck-to-camera translation, mm.
    """

    camera: Camera
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "R", np.asarray(self.R, float).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, float).reshape(3))

    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    @property
    def width_px(self) -> int:
        return int(self.camera.image_size[0])

    @property
    def height_px(self) -> int:
        return int(self.camera.image_size[1])

    @property
    def pose(self) -> Pose:
        return Pose.from_Rt(self.R, self.t)

    @property
    def centre_mm(self) -> np.ndarray:
        """Camera centre in the neck frame, mm."""
        return -self.R.T @ self.t

    def to_camera(self, points_mm) -> np.ndarray:
        """Neck-frame points (..., 3) -> camera-frame points (..., 3), mm."""
        return np.asarray(points_mm, dtype=float) @ self.R.T + self.t

    def project(self, points_mm) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole pixel coordinates (..., 2) (OpenCV x right, y down) and depth (...,) mm
        of neck-frame points (no distortion: vectorised numpy for the renderer)."""
        pc = self.to_camera(points_mm)
        z = pc[..., 2]
        uv = pc[..., :2] / z[..., None] * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, z

    def to_json(self) -> dict:
        return {"K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
                "width_px": self.width_px, "height_px": self.height_px}


def read_camera(path) -> Camera:
    """Read a camera JSON file (validated against camera.schema.json)."""
    d = read_json(path, "camera")
    try:
        return Camera.from_json(d)
    except ValueError as e:
        raise InputError(str(e), path=str(path), field="$.K") from None


def write_camera(path, cam: Camera) -> None:
    """Write a camera JSON file atomically (validated)."""
    write_json(path, cam.to_json(), "camera")


def write_opencv_yaml(path, cam: Camera) -> None:
    """Export to OpenCV FileStorage YAML (calibration-sample layout), atomically."""
    import os
    import tempfile

    import cv2

    fd, tmp = tempfile.mkstemp(suffix=".yaml")
    os.close(fd)
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(cam.image_size[0]))
        fs.write("image_height", int(cam.image_size[1]))
        fs.write("camera_matrix", cam.K)
        fs.write("distortion_coefficients", cam.dist.reshape(1, 5))
        if "rms_px" in cam.info:
            fs.write("avg_reprojection_error", float(cam.info["rms_px"]))
        fs.release()
        atomic_write_bytes(path, Path(tmp).read_bytes())
    finally:
        os.unlink(tmp)


# ---------------------------------------------------------------- calibration

@dataclass(frozen=True)
class ViewResult:
    """One calibration photo: corners found, or why it was dropped."""

    image: str
    n_corners: int
    ok: bool
    reason: str = ""
    rms_px: float | None = None


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate_charuco`."""

    camera: Camera | None
    rms_px: float | None
    views: tuple            # ViewResult per photo, in input order
    messages: tuple         # one line per dropped (or suspicious) photo
    refused: str = ""       # why the intrinsics are not pinned (and what views would pin them); "" = pinned


#: Fewer ChArUco corners than this in a view and it is dropped.
MIN_CORNERS = 8
#: A view reprojecting worse than this (px) gets a warning.
HIGH_VIEW_RMS_PX = 2.0


def detect_charuco(gray, spec) -> tuple:
    """ChArUco corners of one grey image.

    Returns
    -------
    (corners (N, 2) float64 px, ids (N,) int, n_markers int)
    """
    import cv2

    det = cv2.aruco.CharucoDetector(spec.cv_board())
    corners, ids, mcorners, mids = det.detectBoard(gray)
    nm = 0 if mids is None else len(mids)
    if corners is None or ids is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, int), nm
    return corners.reshape(-1, 2).astype(float), ids.ravel().astype(int), nm


def calibrate_charuco(paths, spec, *, fix_k3: bool | None = None, model: str | None = None,
                      min_corners: int = MIN_CORNERS) -> Calibration:
    """Intrinsics and distortion from ChArUco board photos.

    Photos that cannot be read, show no board, show too few corners or have
    another image size are dropped with a message (a photo held the other way round
    than the first is turned back by their EXIF orientations first, and K is in the
    first photo's frame: ``info["exif_quarter_turns"]``); the rest are calibrated
    with ``cv2.calibrateCameraExtended`` on ``board.matchImagePoints`` pairs.
    The distortion model is chosen from the data (leave-one-view-out RMS,
    :mod:`vpcalib.photos.intrinsics`) unless one is asked for; each
    intrinsic's standard deviation goes into ``camera.info["std"]``. When the
    focal length or principal point is not pinned (fx to about 1 %),
    ``refused`` says why and which views would pin it: callers must not use
    the camera as good (``vpcalib camera`` exits 2).

    Parameters
    ----------
    paths : list of path
    spec : vpcalib.photos.board.BoardSpec
    fix_k3 : bool, optional
        Old switch: True = model ``"k3=0"``, False = ``"k3"``.
    model : {"auto", "k3=0", "k3"}, optional
        Distortion model (default ``"auto"``: chosen from the data).
    min_corners : int

    Returns
    -------
    Calibration
        ``camera`` is None when fewer than 3 views remain.
    """
    board = spec.cv_board()
    views, msgs, obj_pts, img_pts, used = [], [], [], [], []
    size = None
    for path in paths:
        path = str(path)
        img, why = try_read_image(path, "gray")
        if img is None:
            views.append(ViewResult(path, 0, False, why))
            msgs.append(f"{path}: {why}; skipped")
            continue
        # every view in the first photo's frame: a phone held the other way is turned back
        # by the two photos' EXIF orientations (the sensor is the same)
        turns = exif_quarter_turns(path)
        if size is None:
            size, turns0 = (img.shape[1], img.shape[0]), turns
        elif (turns0 - turns) % 4:
            img = np.ascontiguousarray(np.rot90(img, -((turns0 - turns) % 4)))
            msgs.append(f"{path}: held the other way than the first photo (EXIF orientation): turned "
                        f"{90 * ((turns0 - turns) % 4)} deg clockwise into its frame")
        if (img.shape[1], img.shape[0]) != size:
            r = f"image size {img.shape[1]}x{img.shape[0]} differs from the first photo's {size[0]}x{size[1]}"
            views.append(ViewResult(path, 0, False, r))
            msgs.append(f"{path}: {r}; skipped")
            continue
        corners, ids, nm = detect_charuco(img, spec)
        if len(ids) < min_corners:
            if nm == 0:
                r = (f"no ArUco markers of {spec.dictionary} found: no board in the photo, or the "
                     f"board spec's dictionary does not match it")
            elif len(ids) == 0:
                r = (f"{nm} ArUco markers but no ChArUco corners: the board spec ({spec.describe()}) "
                     f"does not match the photo (check squares, marker ids and the legacy flag)")
            else:
                r = f"only {len(ids)} ChArUco corners (need {min_corners})"
            views.append(ViewResult(path, len(ids), False, r))
            msgs.append(f"{path}: {r}; skipped")
            continue
        op, ip = board.matchImagePoints(corners.reshape(-1, 1, 2).astype(np.float32),
                                        ids.reshape(-1, 1).astype(np.int32))
        obj_pts.append(op.reshape(-1, 3).astype(np.float32))
        img_pts.append(ip.reshape(-1, 2).astype(np.float32))
        used.append(len(views))
        views.append(ViewResult(path, len(ids), True))
    if len(obj_pts) < 3:
        return Calibration(None, None, tuple(views), tuple(msgs))
    if model is None:
        model = "auto" if fix_k3 is None else ("k3=0" if fix_k3 else "k3")
    names = MODELS if model == "auto" else (model,)
    fits = fit_models(obj_pts, img_pts, size, names)
    fit, why_model = choose_model(fits) if model == "auto" else (fits[0], f"model {model} asked for")
    K, dist, rms = fit.K, fit.dist, fit.rms_px
    for k, vi in enumerate(used):
        v = views[vi]
        views[vi] = ViewResult(v.image, v.n_corners, True, "", fit.view_rms_px[k])
    unpinned = pinning(fit, fits, size)
    refused = ""
    if unpinned:
        refused = (f"camera not pinned by {len(obj_pts)} views: {'; '.join(unpinned)}; "
                   f"{advice(fit, img_pts, size)}")
    info = {"rms_px": float(rms),
            "views": [{"image": Path(v.image).name, "n_corners": v.n_corners, "rms_px": v.rms_px}
                      for v in views if v.ok],
            "dropped": [{"image": Path(v.image).name, "reason": v.reason} for v in views if not v.ok],
            "board": spec.to_json(),
            "std": {k: float(v) for k, v in fit.std.items()},
            "model": fit.name,
            "model_choice": {"reason": why_model, "models": {f.name: f.summary() for f in fits}},
            "pinned": not unpinned,
            # the frame K is in: EXIF quarter turns from the sensor's (measure turns K to each photo's)
            "exif_quarter_turns": int(turns0)}
    if refused:
        info["warning"] = refused
    cam = Camera(K, dist, size, info)
    for v in views:
        if v.ok and v.rms_px > HIGH_VIEW_RMS_PX:
            msgs.append(f"{v.image}: reprojection RMS {v.rms_px:.2f} px is high: blurred photo, or the "
                        f"board spec ({spec.describe()}) does not match it; kept")
    return Calibration(cam, float(rms), tuple(views), tuple(msgs), refused)
